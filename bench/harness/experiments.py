"""Experiments: the seed papers' tables and figures (``paper``) and the CI accuracy gate (``ci``).

Each experiment is data (EXPERIMENTS below: scenes, method runs, reports) executed by
:func:`run`: captures are rendered and detected once (verified caches), calibrations run as
cached jobs on Dask (bench.runtime.executor), metrics come from bench.harness.metrics, and every report states
its definitions, units, split and seeds, with a provenance record beside it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from uwbench.bench.harness import report
from uwbench.bench.harness.conditions import CONDITIONS, condition_note, with_condition
from uwbench.bench.harness.metrics import METRICS, SPLITS, score, summary
from uwbench.bench.harness.oracle import truth_calibration
from uwbench.bench.harness.pipeline import (  # noqa: F401
    _heldout_spec,
    cached_calibration,
    calibrate_cached,
    calibrate_cached_many,
    camera_subset,
    expected_cost,
    lockstep_units,
    prepare,
    scene,
    write_observations,
)
from uwbench.bench.harness.pipeline import preset_spec as _spec
from uwbench.bench.harness.provenance import provenance
from uwbench.bench.runtime.executor import JobPool, map_jobs
from uwbench.core.errors import DataError
from uwbench.core.files import atomic_write_json
from uwbench.methods import available as available_methods
from uwbench.methods.calibration import Calibration
from uwbench.methods.observations import load_observations

# The seed papers' own numbers, for the tables beside ours.
SUN_TABLE3 = [4.2749, 6.8761, 7.3536, 6.5965, 9.1818, 9.9528, 1.7927, 8.0620, 12.3986, 20.9183]
SUN_TABLE4 = [2.8960, 1.6936, 1.9811, 3.3712, 5.0023, 2.7538, 4.3243, 3.9146, 0.4683, 0.3065]
SUN_TABLE6 = [0.1776, 0.1513, 0.1737, 0.1772, 0.1939, 0.2168, 0.1965, 0.2381, 0.2184, 0.2146]
SUN_TABLE7 = {"li_efl": (0.1544, 0.4213, 0.2590), "bashar_linear": (0.2047, 0.4166, 0.3276), "sun_ga": (0.1264, 0.2285, 0.1958)}
LIU_TABLE1 = {"normal": {"truth": (0, 0, 1), "initial": (-0.161, -0.109, 0.981), "optimized": (-0.006, -0.013, 0.999)},
              "d0_mm": {"truth": 30, "initial": 38.121, "optimized": 30.191},
              "mean_reprojection_px": {"truth": 0, "initial": 5.889, "optimized": 0.078}}
# Liu's real rig: in-air stereo extrinsics (Table 2) and the underwater calibration (Table 3); rotation vectors (rad), T (mm).
LIU_TABLE2_RIG = {"R_a": (-0.046, 0.451, -0.017), "T_a": (-1147.532, 5.206, 257.982)}
LIU_TABLE3 = {"left": {"normal": (-0.0035, -0.0301, 0.9995), "d0_mm": 21.636},
              "right": {"normal": (0.0049, -0.0292, 0.9996), "d0_mm": 17.505},
              "R_w": (-0.045, 0.442, -0.030), "T_w": (-1148.776, 12.644, 252.121)}

# Liu Table 4 (section 3.3): the ball bar under water, 10 postures (mm).
LIU_TABLE4 = {
    "d1": [149.76, 150.15, 151.24, 150.29, 150.68, 150.95, 150.73, 150.85, 150.92, 151.92],
    "d1_error": [-0.4, 0.1, 1.1, 0.2, 0.6, 0.8, 0.6, 0.7, 0.8, 1.8],
    "d2": [150.63, 150.97, 149.93, 150.15, 151.15, 150.62, 150.92, 150.72, 150.35, 149.27],
    "d2_error": [0.5, 0.8, -0.20, 0.1, 1.1, 0.5, 0.8, 0.6, 0.2, -0.9],
    "d_is": [499.16, 498.77, 498.93, 498.39, 499.51, 498.46, 499.27, 498.13, 498.73, 499.34],
    "d_is_error": [1.4, 1.1, 1.2, 0.7, 1.8, 0.7, 1.6, 0.4, 1.0, 1.6],
    "sd": {"d1": 0.8, "d2": 0.6, "d_is": 1.2},
}
SPHERE_STEREO_METHODS = ["zhang", "liu_4d", "refractive_ba"]  # measure as calibrated rigs
SPHERE_MONO_METHODS = ["li_efl", "bashar_linear", "sun_ga"]  # per camera + zhang's in-air stereo extrinsics

MONO_METHODS = ["zhang", "li_efl", "bashar_linear", "sun_ga", "liu_4d", "refractive_ba"]
STEREO_METHODS = ["zhang", "li_efl", "bashar_linear", "liu_4d", "refractive_ba"]  # sun_ga is monocular
TABLE7_OPTIONS = {"zhang": {"set": "water"}, "liu_4d": {"held_out": ""}}
# sun_ga is a random algorithm: its rows are the median [min–max] over these GA seeds, each run with
# the paper's protocol and operators (sun_ga's defaults, stated here so the tables say what ran).
SUN_GA_SEEDS = (0, 1, 2, 3, 4)
SUN_GA_OPTIONS = {"operators": "paper", "final_extrinsics": "none"}


@dataclass
class Context:
    out: Path
    root: Path
    workers: int | None = None
    scheduler: str | None = None
    progress: bool = True
    conditions: tuple[str, ...] = ("clean",)  # the paper experiment's imaging conditions (bench.harness.conditions)
    condition: str = "clean"  # the one being run
    pool: object = None  # bench.runtime.executor.JobPool of the run: one cluster for all its batches
    on_scenes_ready: object = None  # paper_condition calls it once its first scene is rendered and detected
    before_scenes: object = None  # paper_condition calls it before it asks for captures (paper: a background failure raises)
    started: float = field(default_factory=time.perf_counter)
    setups: dict = field(default_factory=dict)
    provenance: dict | None = None  # computed once, when the run ends (bench.harness.provenance)

    @property
    def cache(self) -> Path:
        return self.root / ".calibrations"

    def calibrate(self, jobs: dict[str, tuple[str, Path, dict]], desc: str) -> dict[str, Calibration]:
        """{label: (method, observations path, options)} -> {label: Calibration}, as cached Dask jobs.

        The calibrations already cached are read here. A method that runs several calibrations
        together (sun_ga's lockstep: the same results, its GA populations scored in one batch) gets
        one job per worker, its calibrations dealt out by expected cost; the others one job each.
        """
        labels = list(jobs)
        done = {k: cached_calibration(jobs[k][0], jobs[k][1], jobs[k][2], self.cache) for k in labels}
        n_workers = self.pool.workers if self.pool is not None else (self.workers or os.cpu_count() or 1)
        units = lockstep_units([k for k in labels if done[k] is None], lambda k: jobs[k][0], lambda k: jobs[k][2], n_workers)
        if units:
            # Each job's labels share their method (lockstep_units groups by method).
            args = [(jobs[ks[0]][0], [str(jobs[k][1]) for k in ks], [jobs[k][2] for k in ks], str(self.cache)) for ks in units]
            out = map_jobs(calibrate_cached_many, args, workers=self.workers, scheduler=self.scheduler, desc=desc,
                           progress=self.progress, cost=[sum(expected_cost(jobs[k][0], jobs[k][2]) for k in ks) for ks in units],
                           pool=self.pool, sizes=[len(ks) for ks in units])
            for ks, results in zip(units, out):
                done.update(zip(ks, results))
        return {k: Calibration.from_dict(done[k]) for k in labels}


# --------------------------------------------------------------------------- scenes


# --------------------------------------------------------------------------- the paper


def _spread(values) -> str:
    """'median [min–max]' of a GA row's values over the seeds (— when none); '(n/N seeds)' when some are missing."""
    values = list(values)
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
    if not len(v):
        return "—"
    n = "" if len(v) == len(values) else f" ({len(v)}/{len(values)} seeds)"
    return f"{np.median(v):.4f} [{v.min():.4f}–{v.max():.4f}]{n}"


def _per_image(c: Calibration, key: str = "per_image_reprojection_px") -> dict[int, float]:
    """sun_ga's per-image numbers from ``extra`` (JSON keys are strings after the cache); none for a run
    that did not converge (a board placed inside the glass, which Sun's Eq. 10 still solves, scores 1e21 px)."""
    return {int(k): float(v) for k, v in c.extra.get(key, {}).items() if v is not None} if c.converged else {}


def sun_per_image_table(runs: dict, truth: dict | None = None, seeds=SUN_GA_SEEDS, refit: dict | None = None) -> pd.DataFrame:
    """Tables 3, 4, 6 from ``runs[(strategy, seed)]``: per image the median [min–max] over the GA seeds of
    sun_ga's own per-image error (extra), the GA's t_z, beside the paper's; ``refit[seed]``: strategy 3's
    per-image errors with the poses re-fitted (sun_ga.refit_per_image), a column of ours."""
    n = max(len(_per_image(c)) for c in runs.values())
    true_tz = [v["camera_from_board"]["cam0"]["t"][2] for v in truth["sets"]["water"]] if truth else [None] * n
    rows = []
    for i in range(n):
        row = {"image": i + 1, "t_z true (mm)": true_tz[i]}
        for k, paper in ((1, SUN_TABLE3), (2, SUN_TABLE4), (3, SUN_TABLE6)):
            row[f"S{k} ours"] = _spread(_per_image(runs[(k, s)]).get(i) for s in seeds)
            if k != 3:
                row[f"S{k} GA t_z (mm)"] = _spread(_per_image(runs[(k, s)], "per_image_tz_mm").get(i) for s in seeds)
            row[f"S{k} paper"] = paper[i] if i < len(paper) else None
        if refit is not None:
            row["S3 re-fit (ours)"] = _spread(refit[s].get(i) for s in seeds)
        rows.append(row)
    avg = {"image": "Average", "t_z true (mm)": None}
    for k, paper in ((1, SUN_TABLE3), (2, SUN_TABLE4), (3, SUN_TABLE6)):
        avg[f"S{k} ours"] = _spread(np.mean(list(_per_image(runs[(k, s)]).values())) if _per_image(runs[(k, s)]) else None
                                    for s in seeds)
        if k != 3:
            avg[f"S{k} GA t_z (mm)"] = None
        avg[f"S{k} paper"] = float(np.mean(paper))
    if refit is not None:
        avg["S3 re-fit (ours)"] = _spread(np.mean(list(refit[s].values())) if refit[s] else None for s in seeds)
    return pd.DataFrame(rows + [avg])


def sun_ga_jobs(obs, strategies=(1, 2, 3), seeds=SUN_GA_SEEDS) -> dict:
    """The sun_ga runs of Tables 3/4/6/7: SUN_GA_OPTIONS per strategy and seed."""
    return {(k, s): ("sun_ga", obs, {"strategy": k, "seed": s, **SUN_GA_OPTIONS}) for k in strategies for s in seeds}


def _sun_ga_settings_note(c: Calibration) -> str:
    ga = c.extra.get("ga", {})
    return (f"protocol {c.extra.get('protocol', '?')}; operators '{ga.get('operators')}' (tournament {ga.get('tournament_k')}, "
            f"crossover p {ga.get('crossover_prob')}, mutation p {ga.get('mutation_prob')}), population {ga.get('population')}")


def sun_tables(ctx: Context, sun: dict) -> dict:
    from uwbench.methods.sun_ga import refit_per_image

    runs = ctx.calibrate(sun_ga_jobs(sun["obs"]), "sun_ga strategies x GA seeds")
    # Our re-fit column: the same strategy-3 runs with final_extrinsics=lsq's poses, computed here
    # (least squares on the GA's result) rather than by running each GA again.
    obs = load_observations(sun["obs"])
    refit = {s: refit_per_image(runs[(3, s)], obs) for s in SUN_GA_SEEDS}
    df = sun_per_image_table(runs, sun["truth"], refit=refit)
    times = {k: float(np.median([runs[(k, s)].runtime_s for s in SUN_GA_SEEDS])) for k in (1, 2, 3)}
    rejected = [f"S{k} seed {s}" for (k, s), c in runs.items() if not c.converged]
    bounds = runs[(1, SUN_GA_SEEDS[0])].extra.get("translation_bounds_mm", {})
    text = report.header(
        "Sun et al. 2024, Tables 3, 4 and 6 — per-image re-projection error of the GA strategies" + _condition_title(ctx),
        [
            condition_note(sun["spec"], ctx.condition),
            f"Scene `{sun['spec'].name}` (rendered, 1920×1080, 10 underwater images, corners detected by `uwbench detect`); "
            f"seed {sun['spec'].seed}. Calibrated on all 10 images (train), as the paper; images in capture order, as the "
            "paper (its Table 5: pairs at ~540, ~750, ~720, ~570, ~330 mm, not sorted), `t_z true` is each image's true board depth.",
            "Value: mean ‖e‖ over the 54 corners of each image (px), e = detected − predicted, under Sun's protocol: each "
            "image with its own GA extrinsics and the final refraction parameters (strategies 2, 3: the last image's); "
            "read from sun_ga's `extra.per_image_reprojection_px`.",
            f"Each cell: median [min–max] over GA seeds {', '.join(map(str, SUN_GA_SEEDS))}; Average: the same over the "
            "seeds' ten-image means. GA: " + _sun_ga_settings_note(runs[(3, SUN_GA_SEEDS[0])]) + ".",
            "S1: all images at once, 2000 generations; S2: one image at a time, 500 generations; S3: as S2 from "
            "zhang's underwater extrinsics ×(1 ± 0.5). S1, S2 translation bounds ±"
            f"{bounds.get('limit') or 0:.0f} mm ({bounds.get('source', '?')}; the paper's ±500 mm cannot hold the "
            "farthest boards), `GA t_z` = the GA's board depth per image. Paper columns: its Tables 3, 4, 6 (real photos).",
            "S3 re-fit (ours, not the paper's protocol): every image's extrinsics re-fitted by least squares with the final "
            "refraction parameters fixed (`--opt final_extrinsics=lsq`).",
            "Runtime (s, median over seeds, this machine): " + ", ".join(f"S{k} {t:.1f}" for k, t in times.items())
            + (" (the runs calibrated in lockstep: each its own time plus its share, by individuals × corners, of the "
               "batched fitness calls; strategy 1 scores ten images per individual)"
               if any("lockstep" in c.extra for c in runs.values()) else "") + ".",
            "Runs that did not converge, left out of the spreads ('n/5 seeds'): a corner the flat-port model cannot map "
            "(a board placed inside the glass, which Sun's Eq. 10 still solves, at up to 1e21 px): "
            + (", ".join(map(str, rejected)) or "none") + ".",
        ],
    )
    report.write_text(ctx.out / "sun_tables_3_4_6.md", text + report.markdown_table(df, floatfmt=".4f"))
    report.plot_ga_convergence({f"s{k}": runs[(k, SUN_GA_SEEDS[0])] for k in (1, 2, 3)}, ctx.out / "sun_ga_convergence.png")
    return runs


def _table7(ctx: Context, sc: dict, label: str, paper: bool) -> tuple[pd.DataFrame, dict]:
    obs = sc["obs"]
    jobs = {m: (m, obs, TABLE7_OPTIONS.get(m, {})) for m in MONO_METHODS if m != "sun_ga"}
    jobs |= {("sun_ga", s): j for (k, s), j in sun_ga_jobs(obs, strategies=(3,)).items()}
    runs = ctx.calibrate(jobs, f"table 7 {label}")
    truth = truth_calibration(sc["truth"], obs)
    frames = {m: score(c, obs, sc["truth"], scene=label, method=m, heldout=sc["heldout"])
              for m, c in runs.items() if isinstance(m, str)}
    frames["truth"] = score(truth, obs, sc["truth"], scene=label, method="truth", heldout=sc["heldout"])
    ga_frames = [score(runs[("sun_ga", s)], obs, sc["truth"], scene=label, method="sun_ga", heldout=sc["heldout"])
                 for s in SUN_GA_SEEDS]
    df = pd.concat(list(frames.values()) + ga_frames, ignore_index=True)
    order = [m for m in MONO_METHODS] + ["truth"]
    tab = []
    for m in order:
        per_seed = ga_frames if m == "sun_ga" else [frames[m]]

        def g(metric, split, set_name="water", camera=None, per_seed=per_seed, m=m):
            vals = []
            for f in per_seed:
                v = summary(f, metric, set_name, split, camera)
                vals.append(float(v.iloc[0]) if len(v) else None)
            if m != "sun_ga":
                return vals[0]
            return _spread(vals)

        conv = [float(f.loc[f["metric"] == "converged", "value"].iloc[0]) == 1.0 for f in per_seed]
        row = {"method": "sun_ga (strategy 3)" if m == "sun_ga" else m, "converged": all(conv)}
        for split, tag in (("train", "train"), ("held_out_capture", "held-out")):
            row[f"Average Error {tag}"] = g("average_px", split)
            row[f"RMSE {tag}"] = g("rmse_px", split)
            row[f"Re-projection {tag}"] = g("reprojection_px", split)
            if split == "train":
                row["Re-projection train (poses re-fit)"] = g("reprojection_px", "train_refit")
        if paper:
            p = SUN_TABLE7.get(m)
            row["paper Avg/RMSE/Reproj"] = "/".join(f"{v:.4f}" for v in p) if p else ""
        row["normal err deg"] = g("normal_angle_deg", None, "-")
        row["d0 err mm"] = g("d0_error_mm", None, "-")
        row["fx err px"] = g("fx_error_px", None, "-")
        row["pose t err mm"] = g("translation_error_mm", "train", "water")
        tab.append(row)
    named = {m: c for m, c in runs.items() if isinstance(m, str)}
    named["sun_ga"] = runs[("sun_ga", SUN_GA_SEEDS[0])]
    named["truth"] = truth
    return df, {"table": pd.DataFrame(tab), "runs": named}


def sun_table7(ctx: Context, sun: dict, tilted: dict) -> dict:
    out = {}
    for sc, name, key, paper in ((sun, "sun_table7.md", "sun2024", True), (tilted, "sun_table7_tilted.md", "sun2024-tilted", False)):
        label = sc["spec"].name
        df, res = _table7(ctx, sc, label, paper)
        port = sc["spec"].cameras[0].port
        text = report.header(
            f"Sun et al. 2024, Table 7 format — {label}" + (" (port tilted 3°: what the axial assumption costs)" if not paper else "")
            + _condition_title(ctx),
            [
                condition_note(sc["spec"], ctx.condition),
                f"Scene `{label}`: 1920×1080, 10 underwater + 10 in-air views (rendered, detected), seed {sc['spec'].seed}; "
                f"true port: tilt {sc['spec'].cameras[0].tilt_deg:g}°, d0 {port.d0_mm:g} mm, t {port.t_mm:g} mm, "
                f"n_glass {port.n_glass:g}, n_water {port.n_water:g}. Priors given to the methods: n_glass {sc['spec'].priors.n_glass:g}, "
                f"t {sc['spec'].priors.t_mm} mm.",
                "train: the 10 underwater images every method calibrated on (each with the method's own poses). held-out: 5 "
                f"more underwater images of the same rig (capture `{label}-heldout`, seed {sc['spec'].seed + 1}), poses "
                "re-estimated with each calibrated camera fixed.",
                "Average Error = mean of |e_x| and |e_y|; RMSE = sqrt(mean ‖e‖²); Re-projection = mean ‖e‖; all in px over all "
                "corners, e = detected − predicted.",
                "Truth-based (what the paper could not measure): normal err = angle to the true port normal (deg); d0 err = "
                "estimated − true d0 (mm); fx err = estimated − true fx (px; pinhole methods absorb refraction into fx); "
                "pose t err = mean ‖t_est − t_true‖ over the train views (mm).",
                *([f"The board is bowed {sc['spec'].render.bow_mm:g} mm (tank): every method, and the truth, models it flat, so "
                   "'truth' train (true poses, flat board) shows the bow's own error; with the poses re-fit, and held out, the "
                   "truth is the floor again."] if sc["spec"].render.bow_mm else []),
                "Methods: zhang = OpenCV on the underwater corners; li_efl = in-air K and distortion with refraction at the "
                "optical centre, poses only (its default variant); liu_4d on all 10 (no 12/4 split here); truth = the true "
                "calibration (the floor set by corner detection).",
                f"sun_ga: strategy 3, median [min–max] over GA seeds {', '.join(map(str, SUN_GA_SEEDS))}; "
                + _sun_ga_settings_note(res["runs"]["sun_ga"]) + ".",
            ] + (["Paper column: Sun's Table 7 (real photos, 10 images, train)."] if paper else []),
        )
        report.write_text(ctx.out / name, text + report.markdown_table(res["table"], floatfmt=".4f"))
        df.to_csv(ctx.out / name.replace(".md", "_metrics.csv"), index=False)
        if paper:
            report.plot_corner_errors(res["runs"], load_observations(sc["obs"]), ctx.out / "sun_fig15_corner_errors.png", label)
        out[key] = res
    return out


def _rig_rvec_t(camera_from_ref) -> tuple:
    from scipy.spatial.transform import Rotation

    R, t = (np.asarray(v, float) for v in camera_from_ref)
    return tuple(Rotation.from_matrix(R).as_rotvec()), tuple(t)


def _true_camera_from_left(truth: dict, cam: str):
    """The truth's camera_from_camera (left -> cam), whatever the truth's rig frame."""
    rig = {c["name"]: (np.array(c["rig_from_camera"]["R"]), np.array(c["rig_from_camera"]["t"])) for c in truth["cameras"]}
    (Rl, tl), (Rc, tc) = rig["left"], rig[cam]
    return Rc.T @ Rl, Rc.T @ (tl - tc)


def liu_table1(ctx: Context, liu: dict) -> dict:
    obs = liu["obs"]
    runs = ctx.calibrate({"liu_4d": ("liu_4d", obs, {}), "refractive_ba": ("refractive_ba", obs, {"held_out": "last:4"})},
                         "liu table 1")
    c, rb = runs["liu_4d"], runs["refractive_ba"]
    truth = liu["truth"]
    df = score(c, obs, truth, scene=liu["spec"].name, method="liu_4d")
    df_rb = score(rb, obs, truth, scene=liu["spec"].name, method="refractive_ba")
    tc_all = truth_calibration(truth, obs)
    tc_all.held_out = {"water": list(c.held_out.get("water", []))}
    df_truth = score(tc_all, obs, truth, scene=liu["spec"].name, method="truth")

    def g(frame, metric, split, set_name="water"):
        v = summary(frame, metric, set_name, split)
        return float(v.iloc[0]) if len(v) else None

    fmt = lambda v: "(" + ", ".join(f"{x:.4f}" for x in v) + ")"  # noqa: E731
    f3 = lambda v: "—" if v is None else f"{v:.4f}"  # noqa: E731
    rows = []
    for cam in ("left", "right"):
        tc = next(t for t in truth["cameras"] if t["name"] == cam)
        init = c.extra["initial"][cam]
        est = c.camera(cam).port
        coef = c.extra["glass_equivalent"][cam]["coefficient"]
        d0_equiv = tc["port"]["d0_mm"] + coef * tc["port"]["t_mm"]
        paper3 = LIU_TABLE3[cam]
        rows.append({"camera": cam, "quantity": "normal n", "truth": fmt(tc["port"]["normal"]), "initial": fmt(init["normal"]),
                     "optimized": fmt(est.normal), "refractive_ba": fmt(rb.camera(cam).port.normal),
                     "paper (Table 1 truth / initial / optimized; Table 3)": " / ".join(fmt(LIU_TABLE1["normal"][k]) for k in ("truth", "initial", "optimized"))
                     + f"; {fmt(paper3['normal'])}"})
        rows.append({"camera": cam, "quantity": "d0 (mm)", "truth": f"{tc['port']['d0_mm']:.3f} (glass t {tc['port']['t_mm']:g} mm: "
                     f"equivalent air layer {d0_equiv:.3f})", "initial": f"{init['d0_mm']:.3f}",
                     "optimized": f"{est.d0_mm:.3f}", "refractive_ba": f"{rb.camera(cam).port.d0_mm:.3f}",
                     "paper (Table 1 truth / initial / optimized; Table 3)": " / ".join(str(LIU_TABLE1["d0_mm"][k]) for k in ("truth", "initial", "optimized"))
                     + f"; {paper3['d0_mm']}"})
        rows.append({"camera": cam, "quantity": "initial values from", "truth": "", "initial":
                     f"train view {init['from_view']} ({init['candidates_admissible']} of {init['candidates_tried']} views admissible)",
                     "optimized": "", "refractive_ba": "", "paper (Table 1 truth / initial / optimized; Table 3)": "one image"})
    rv_true, t_true = _rig_rvec_t(_true_camera_from_left(truth, "right"))
    rv_rb, t_rb = _rig_rvec_t(compose_inv(rb.camera("right").rig_from_camera, rb.camera("left").rig_from_camera))
    air, water = c.extra["stereo_air"], c.extra["stereo_water"]
    rows.append({"camera": "right from left", "quantity": "R (rotation vector, rad)", "truth": fmt(rv_true),
                 "initial": f"in air (R_a): {fmt(air['rvec'])}", "optimized": f"under water (R_w): {fmt(water['rvec'])}",
                 "refractive_ba": fmt(rv_rb), "paper (Table 1 truth / initial / optimized; Table 3)":
                 f"R_a {fmt(LIU_TABLE2_RIG['R_a'])}; R_w {fmt(LIU_TABLE3['R_w'])}"})
    rows.append({"camera": "right from left", "quantity": "T (mm)", "truth": fmt(t_true),
                 "initial": f"in air (T_a): {fmt(air['T_mm'])}", "optimized": f"under water (T_w): {fmt(water['T_mm'])}",
                 "refractive_ba": fmt(t_rb), "paper (Table 1 truth / initial / optimized; Table 3)":
                 f"T_a {fmt(LIU_TABLE2_RIG['T_a'])}; T_w {fmt(LIU_TABLE3['T_w'])}"})
    b_true = float(np.linalg.norm(t_true))
    rows.append({"camera": "both", "quantity": "baseline error (mm)", "truth": f"{b_true:.3f} (true baseline)",
                 "initial": f"{np.linalg.norm(air['T_mm']) - b_true:+.4f}", "optimized": f"{g(df, 'baseline_error_mm', '-', '-'):+.4f}",
                 "refractive_ba": f"{g(df_rb, 'baseline_error_mm', '-', '-'):+.4f}", "paper (Table 1 truth / initial / optimized; Table 3)": ""})
    init_px = np.mean([c.extra["initial"][k]["mean_reprojection_px"] for k in ("left", "right")])
    for split, label in (("train", "mean reprojection, train, own poses (px)"),
                         ("train_refit", "mean reprojection, train, poses re-fit (px)"),
                         ("held_out", "mean reprojection, held out (px)")):
        rows.append({"camera": "both", "quantity": label, "truth": f3(g(df_truth, "reprojection_px", split)),
                     "initial": f"{init_px:.4f}" if split == "train" else "",
                     "optimized": f3(g(df, "reprojection_px", split)), "refractive_ba": f3(g(df_rb, "reprojection_px", split)),
                     "paper (Table 1 truth / initial / optimized; Table 3)": "0 / 5.889 / 0.078" if split == "held_out" else ""})
    rows.append({"camera": "both", "quantity": "3D points, held out, mean error (mm)", "truth": f3(g(df_truth, "points3d_mean_mm", "held_out")),
                 "initial": "", "optimized": f3(g(df, "points3d_mean_mm", "held_out")),
                 "refractive_ba": f3(g(df_rb, "points3d_mean_mm", "held_out")), "paper (Table 1 truth / initial / optimized; Table 3)": ""})
    opts = c.options
    text = report.header(
        "Liu et al. 2022, Tables 1 and 3 — simulation: port normal, air thickness d0 and the underwater stereo extrinsics"
        + _condition_title(ctx),
        [
            condition_note(liu["spec"], ctx.condition),
            f"Scene `{liu['spec'].name}` (rendered, 2048×1536 stereo, 16 underwater + 12 in-air views at 1.5–2.5 m, detected), seed {liu['spec'].seed}; "
            "true normal (0, 0, 1), d0 30 mm, no glass, n_water 1.333.",
            f"Protocol: liu_4d with init={opts.get('init')}, rig={opts.get('rig')}, held_out={opts.get('held_out')} (12 train, 4 held out). "
            "initial: the linear coplanarity normal and linear d0 (Eq. 11–19) of the training view whose refinement fitted best "
            "— every train view is a candidate, screened by a short refinement on 4 views, the winner refined on all 12; the paper "
            "takes one image. optimized: after the forward-error refinement (Eq. 25) per camera, then jointly with the "
            "underwater stereo extrinsics (R_w, T_w, started from the in-air R_a, T_a of cv2.stereoCalibrate).",
            "d0 truth: the true air gap; 'equivalent air layer' = the d0 Liu's glass-free model should find, d0 + c·t with c from "
            "the camera's training rays (liu_4d.glass_coefficient; here t = 0, so it is the true d0).",
            "Mean reprojection (mean ‖e‖, px): 'initial' = the 12 train views with the initial values (poses re-estimated); "
            "train own poses = the method's fitted poses; train poses re-fit = poses re-estimated with the cameras fixed and "
            "the rig rigid; held out = views 12–15, poses re-estimated the same way; 'truth' = the true model on the detected "
            "corners (the detection floor). 3D points: held-out corners triangulated, compared in the left camera's frame.",
            "refractive_ba: our joint bundle adjustment on the same 12/4 split (air + water views).",
            "Paper columns: Liu's Table 1 (simulation; it added 'σ = 1 background light'; see liu_fig6: that cannot have been "
            "1 px of corner noise, which gives ~1.5 px here) and its Table 3 (its real rig under water; R_a, T_a from its Table 2). "
            "Rotation vectors in rad, T in mm, right camera from left camera (X_right = R X_left + T).",
        ],
    )
    report.write_text(ctx.out / "liu_table1.md", text + report.markdown_table(pd.DataFrame(rows)))
    df.to_csv(ctx.out / "liu_table1_metrics.csv", index=False)
    return runs


def compose_inv(rig_from_b, rig_from_a):
    """b_from_a from two rig_from_camera poses."""
    Rb, tb = (np.asarray(v, float) for v in rig_from_b)
    Ra, ta = (np.asarray(v, float) for v in rig_from_a)
    return Rb.T @ Ra, Rb.T @ (ta - tb)


# Liu's Fig. 6 is two built-in sweeps (bench/harness/sweeps/); the paper runs them with its one noise seed.
LIU_FIG6_SWEEPS = {"corner_px": ("liu-fig6-corner", "noise.corner_px"), "intensity_gray": ("liu-fig6-image", "noise.image_gray")}
LIU_FIG6_SEEDS = (0,)


def liu_fig6(ctx: Context, liu: dict, seeds=LIU_FIG6_SEEDS) -> pd.DataFrame:
    """Held-out re-projection vs corner noise and vs image noise on liu2022-sim, through the sweep machinery."""
    from uwbench.bench.harness import sweep

    rows = []
    for kind, (name, axis) in LIU_FIG6_SWEEPS.items():
        sw = sweep.load_sweep(name)
        base = liu["spec"].name.removesuffix(f"-{ctx.condition}") if ctx.condition != "clean" else liu["spec"].name
        if sw.scene != base or sw.scale != 1.0:
            raise ValueError(f"built-in sweep {name} runs on {sw.scene}@{sw.scale:g}, the paper's Liu scene is {base}")
        if ctx.condition != "clean":  # the same sweep on the scene's images under this condition
            sw.scene_data = with_condition(sw.scene_data, ctx.condition)
            sw.scene, sw.name = sw.scene_data["name"], f"{name}-{ctx.condition}"
        sw.seeds = list(seeds)
        # The papers' calibrators (and the truth); a peer that cannot model this scene (aquacal) stays out.
        sw.methods = [m for m in sw.methods if m in MONO_METHODS + ["truth"]]
        # Results are a cache here: tasks of another code version are deleted, not kept aside.
        # No sweep figures: this sweep lives in the captures cache, and the paper draws its own Fig. 6.
        # Its rendered tasks calibrate through the paper's cache: at zero noise, four of them are
        # liu_table4's calibrations (zhang, liu_4d, refractive_ba, sun_ga on the left camera).
        r = sweep.run_sweep(sw, ctx.root / "sweeps" / sw.name, captures=ctx.root, workers=ctx.workers, scheduler=ctx.scheduler,
                            progress=ctx.progress, stale="delete", pool=ctx.pool, figures=False, calibrations=ctx.cache)
        df = sweep.read_results(r.out)
        for _task, g in df.groupby("task", sort=False):
            held = g[(g["metric"] == "reprojection_px") & (g["set"] == "water") & (g["split"] == "held_out")]["value"]
            rows.append({"noise": kind, "sigma": float(g[axis].iloc[0]), "method": g["method"].iloc[0], "seed": int(g["seed"].iloc[0]),
                         "converged": bool(g["converged"].iloc[0]),
                         "held_out_reprojection_px": float(held.iloc[0]) if len(held) and g["converged"].iloc[0] else None})
    order = {m: i for i, m in enumerate(STEREO_METHODS + ["sun_ga", "truth"])}
    df = pd.DataFrame(rows).sort_values(["noise", "sigma", "method", "seed"], key=lambda c: c.map(order) if c.name == "method" else c)
    df = df.reset_index(drop=True)
    report.write_text(ctx.out / "liu_fig6.csv", df.to_csv(index=False))
    report.plot_noise_curves(df, ctx.out / "liu_fig6.png")
    return df


def _fig8_spec():
    """Liu's Fig. 7/8 rig: the liu2022-sim cameras and port, parallel, baseline 1200 mm."""
    from uwbench.scenes.spec import load_spec

    spec = load_spec("liu2022-sim")
    left, right = spec.cameras
    right = dataclasses.replace(right, rig_from_camera_R=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
                                rig_from_camera_t=(1200.0, 0.0, 0.0))
    views = dataclasses.replace(spec.views, distance_mm=(2200.0, 3200.0))
    return dataclasses.replace(spec, name="liu2022-fig8", cameras=(left, right), views=views)


def liu_fig8(ctx: Context, sigma_px: float = 1.0, seed: int = 0) -> pd.DataFrame:
    from uwbench.scenes import optics
    from uwbench.scenes.synthetic import synthetic_capture

    spec = _fig8_spec()
    truth, obs = synthetic_capture(spec, 0.0, seed=0)
    p = write_observations(obs, ctx.root / "synthetic" / f"{spec.name}.json")
    jobs = {m: (m, p, {"held_out": "last:4"} | ({"set": "water"} if m == "zhang" else {})) for m in STEREO_METHODS}
    runs = ctx.calibrate(jobs, "liu fig 8 calibrations")
    runs["truth"] = truth_calibration(truth)
    # 11 x 11 points on a 2 m x 2 m plane 3 m away, centred between the cameras.
    g = np.linspace(-1000.0, 1000.0, 11)
    X = np.stack(np.meshgrid(g + 600.0, g), -1).reshape(-1, 2)
    X = np.concatenate([X, np.full((len(X), 1), 3000.0)], axis=1)
    rng = np.random.default_rng(seed)
    uv = {}
    for cam in spec.cameras:
        R, t = cam.camera_from_rig
        uv[cam.name] = optics.project(X @ R.T + t, cam.K, cam.dist, optics.port_for_set(cam.port, "water"))
        uv[cam.name] = uv[cam.name] + rng.normal(0.0, sigma_px, uv[cam.name].shape)
    rows = []
    for m, c in runs.items():
        if not c.converged:
            continue
        E = c.triangulate(uv) - X
        for axis, i in (("X", 0), ("Y", 1), ("Z", 2)):
            rows.append({"method": m, "axis": axis, "max_abs_mm": float(np.abs(E[:, i]).max()), "sd_mm": float(E[:, i].std()),
                         "mean_mm": float(E[:, i].mean())})
    df = pd.DataFrame(rows)
    df.to_csv(ctx.out / "liu_fig8.csv", index=False)
    report.plot_fig8(df, ctx.out / "liu_fig8.png", sigma_px)
    return df


def spherebar_calibrations(ctx: Context, sc: dict, held_out: str, desc: str, methods: list[str] | None = None) -> dict:
    """{method: a rig Calibration} for the sphere bar: stereo methods as calibrated, mono methods composed.

    Mono methods run on each camera's views alone (mono_subset) and are placed in the rig by zhang's
    in-air stereo calibration (bench.rig.spherebar.compose_rig). The options match liu_fig6's, so the
    calibrations it shares with Fig. 6's zero-noise tasks (the sweep calibrates through the same
    cache) and with liu_table1 (refractive_ba) run once.
    """
    from uwbench.bench.rig.spherebar import compose_rig

    methods = methods or SPHERE_STEREO_METHODS + SPHERE_MONO_METHODS
    obs = sc["obs"]
    opts = {"held_out": held_out}
    jobs = {}
    for m in methods:
        if m in SPHERE_MONO_METHODS:
            for cam in [c.name for c in sc["spec"].cameras]:
                p = write_observations(camera_subset(json.loads(Path(obs).read_text()), cam),
                                       ctx.root / "synthetic" / f"{Path(obs).parent.name}_{cam}.json")
                jobs[(m, cam)] = (m, p, opts)
        else:
            jobs[m] = (m, obs, opts | ({"set": "water"} if m == "zhang" else {}))
    if any(m in SPHERE_MONO_METHODS for m in methods):
        jobs["zhang_air"] = ("zhang", obs, {"set": "air"})
    runs = ctx.calibrate(jobs, desc)
    out = {}
    for m in methods:
        if m in SPHERE_MONO_METHODS:
            out[m] = compose_rig({c.name: runs[(m, c.name)] for c in sc["spec"].cameras}, runs["zhang_air"], m)
        else:
            out[m] = runs[m]
    return out


def measure_spherebar(sc: dict, calibs: dict, scene_label: str) -> tuple[dict, pd.DataFrame]:
    """Every calibration (plus the truth oracle) measures the capture's sphere bar: results and tidy rows."""
    from uwbench.bench.harness.metrics import _row, sphere_rows
    from uwbench.bench.rig.spherebar import detect_capture_outlines, measure

    outlines = detect_capture_outlines(sc["dir"])
    calibs = dict(calibs) | {"truth": truth_calibration(sc["truth"])}
    results, frames = {}, []
    for m, c in calibs.items():
        if not c.converged:
            frames.append(pd.DataFrame([_row(m, scene_label, "spherebar", "-", "all", "all", "sphere_postures_measured", 0)]))
            continue
        results[m] = measure(c, outlines, scene=scene_label)
        frames.append(sphere_rows(results[m], scene=scene_label, method=m))
    return results, pd.concat(frames, ignore_index=True)


def liu_table4(ctx: Context, liu: dict) -> dict:
    """Liu's Table 4 regenerated: every method measures the rendered ball bar in its 10 postures."""
    calibs = spherebar_calibrations(ctx, liu, "last:4", "liu table 4 calibrations")
    t0 = time.perf_counter()
    results, df = measure_spherebar(liu, calibs, liu["spec"].name)
    measure_s = time.perf_counter() - t0
    bar = liu["truth"]["spherebar"]
    marks = "①②③④⑤⑥⑦⑧⑨⑩"
    blocks = []
    for m in list(calibs) + ["truth"]:
        if m not in results:
            blocks.append(f"## {m}\n\nnot measured: the calibration did not converge ({calibs[m].reason})\n")
            continue
        rows = []
        for i, p in enumerate(results[m]["postures"]):
            r = {"posture": marks[i] if i < len(marks) else str(i + 1)}
            if p.get("ok"):
                r.update({"d1": p["d1_mm"], "error d1": p["d1_error_mm"], "d2": p["d2_mm"], "error d2": p["d2_error_mm"],
                          "d_is": p["spacing_mm"], "error d_is": p["spacing_error_mm"], "P_F max": max(f["form_mm"] for f in p["fit"])})
            if i < 10:
                r.update({"paper d1/error": f"{LIU_TABLE4['d1'][i]:.2f} / {LIU_TABLE4['d1_error'][i]:+.1f}",
                          "paper d2/error": f"{LIU_TABLE4['d2'][i]:.2f} / {LIU_TABLE4['d2_error'][i]:+.1f}",
                          "paper d_is/error": f"{LIU_TABLE4['d_is'][i]:.2f} / {LIU_TABLE4['d_is_error'][i]:+.1f}"})
            rows.append(r)
        g = df[(df["method"] == m) & (df["view"] == "all")].set_index("metric")["value"]
        ok = [p for p in results[m]["postures"] if p.get("ok")]
        for label, fn in (("SD (RMS, Liu's)", lambda e: float(np.sqrt(np.mean(np.square(e))))),
                          ("SD (sample)", lambda e: float(np.std(e, ddof=1)) if len(e) > 1 else None)):
            rows.append({"posture": label, "error d1": fn([p["d1_error_mm"] for p in ok]) if ok else None,
                         "error d2": fn([p["d2_error_mm"] for p in ok]) if ok else None,
                         "error d_is": fn([p["spacing_error_mm"] for p in ok]) if ok else None,
                         **({"paper d1/error": f"SD {LIU_TABLE4['sd']['d1']}", "paper d2/error": f"SD {LIU_TABLE4['sd']['d2']}",
                             "paper d_is/error": f"SD {LIU_TABLE4['sd']['d_is']}"} if label.startswith("SD (RMS") else {})})
        how = ("composed: its mono calibration of each camera + zhang's in-air stereo extrinsics"
               if m in SPHERE_MONO_METHODS else "the truth oracle: the measurement chain's own floor" if m == "truth"
               else "calibrated as a stereo rig")
        blocks.append(f"## {m} ({how})\n\n" + report.markdown_table(pd.DataFrame(rows), floatfmt=".3f")
                      + f"\nVDI/VDE 2634-2: P_F (max) {g.get('probing_form_mm', float('nan')):.3f} mm, P_S (largest) "
                        f"{g.get('probing_size_mm', float('nan')):+.3f} mm, spacing error SD {g.get('sphere_spacing_error_sd_mm', float('nan')):.3f} mm.\n")
    text = report.header(
        "Liu et al. 2022, Table 4 — the ball bar under water, 10 postures, every method" + _condition_title(ctx),
        [
            condition_note(liu["spec"], ctx.condition),
            f"Scene `{liu['spec'].name}` (rendered): two spheres of {bar['diameters_mm'][0]:g} and {bar['diameters_mm'][1]:g} mm, "
            f"centres {bar['spacing_mm']:g} mm apart, bar centre {liu['spec'].sphere_bar.distance_mm[0]:g}–"
            f"{liu['spec'].sphere_bar.distance_mm[1]:g} mm from the rig, {len(bar['postures'])} seeded postures (seed "
            f"{liu['spec'].seed}, stream 2). The posture layout is this suite's own convention, not Liu's Fig. 14 and not a "
            "VDI/VDE 2634-2 conformance test.",
            "Measurement (bench.rig.spherebar, the same for every method): sub-pixel outline edges (derivative maximum of the image "
            "blurred with σ = 1 px, corrected for the edge's curvature), every edge pixel back-projected with the method's own "
            "`backproject`, sphere centre and radius by a robust fit of dist(C, ray) − R over the rays of both cameras.",
            "Error = measured − true (mm). Liu's 'SD' is the RMS of his printed errors (0.85 / 0.65 / 1.23 → 0.8 / 0.6 / 1.2), "
            "so both the RMS and the sample SD (n − 1) are given. P_F: range of the outline rays' distances from the fitted "
            "sphere; P_S: fitted − true diameter.",
            "Stereo methods (zhang on the underwater views, liu_4d, refractive_ba) measure as calibrated; the mono methods "
            "(li_efl, bashar_linear, sun_ga with its default options) are composed into a rig: each camera's mono calibration plus "
            "zhang's in-air stereo extrinsics, as a user of a mono method would use it on a stereo rig. Every method: 12 train "
            "/ 4 held-out views.",
            f"Paper columns: Liu's Table 4 (a real ball bar, ~3 m, point clouds fitted in Polyworks). Measurement wall time "
            f"(outline detection and every method's fit, calibrations excluded): {measure_s:.1f} s.",
        ],
    )
    report.write_text(ctx.out / "liu_table4.md", text + "\n".join(blocks))
    report.write_text(ctx.out / "liu_table4_metrics.csv", df.to_csv(index=False))
    report.plot_spherebar_spacing(results, ctx.out / "liu_table4_spacing.png")
    return {"results": results, "metrics": df}


def _condition_title(ctx: Context) -> str:
    return "" if ctx.condition == "clean" else f" — {ctx.condition} condition"


# The paper's scenes: (preset, with its held-out capture), in the order the tables need them:
# Sun's Tables 3/4/6 the first, his Table 7 the second too, Liu's tables the third.
PAPER_SCENES = (("sun2024", True), ("sun2024-tilted", True), ("liu2022-sim", False))


def paper_captures(root: Path, condition: str, scenes=PAPER_SCENES) -> None:
    """Render and detect ``scenes`` of the paper under ``condition`` (what paper_condition's scene
    calls then find in the cache), without progress bars: the background work of :func:`paper`."""
    for name, heldout in scenes:
        spec = _spec(name, condition=condition)
        prepare(spec, root, progress=False)
        if heldout:
            prepare(_heldout_spec(spec), root, progress=False)


def paper_condition(ctx: Context) -> dict:
    """Every table and figure of the papers under ``ctx.condition``, into ``ctx.out``.

    Each scene is asked for just before the first table that needs it: if :func:`paper`'s
    background thread is rendering it, scene() waits for that render (scenes.capture's lock) and
    takes it from the cache.
    """
    cond = ctx.condition

    def ask(name, heldout):
        if ctx.before_scenes is not None:
            ctx.before_scenes()
        return scene(ctx, _spec(name, condition=cond), heldout=heldout)

    sun = ask(*PAPER_SCENES[0])
    if ctx.on_scenes_ready is not None:
        ctx.on_scenes_ready()
    sun_tables(ctx, sun)
    t7 = sun_table7(ctx, sun, ask(*PAPER_SCENES[1]))
    liu = ask(*PAPER_SCENES[2])
    t1 = liu_table1(ctx, liu)
    f6 = liu_fig6(ctx, liu)
    # Fig. 8 triangulates synthetic points (no images): the same under every condition, so run once.
    f8 = liu_fig8(ctx) if cond == "clean" else None
    t4 = liu_table4(ctx, liu)
    return {"table7": t7, "table1": t1, "fig6": f6, "fig8": f8, "table4": t4}


def condition_out(out: Path, condition: str) -> Path:
    """Where a condition's files go: clean at the top of the report folder, the others in a subfolder."""
    return out if condition == "clean" else out / condition


def paper(ctx: Context) -> dict:
    """The papers' tables under each of ``ctx.conditions`` (clean and tank by default): {condition: results}.

    Once the first condition's first scene is ready, a background thread renders and detects the
    rest, in the order the tables need them: the first condition's other scenes, then every later
    condition's. It takes the cores the calibrations leave idle (between batches, during
    serial scoring and figures), and a condition never waits for captures it does not need yet.
    Renders never overlap each other (scenes.capture's lock), nor detections of one capture
    (bench.rig.detect's); every result is the same as in sequence. A failure in the thread stops the
    run the next time a condition asks for captures; one the main thread no longer waited for (it
    rendered that capture itself, where the thread had stopped) is logged at the end.
    """
    import threading

    results = {}
    work = [(ctx.conditions[0], PAPER_SCENES[1:])] + [(cond, PAPER_SCENES) for cond in ctx.conditions[1:]]
    background: dict = {}

    def render_ahead():
        try:
            for cond, scenes in work:
                paper_captures(ctx.root, cond, scenes)
        except BaseException as exc:  # noqa: BLE001 - raised in the main thread when it next asks for captures
            background["error"] = exc

    def start_background():
        if "thread" not in background:
            if ctx.progress:
                what = ", ".join(f"{cond} {'+'.join(n for n, _ in scenes)}" for cond, scenes in work)
                print(f"paper: rendering the captures still to come ({what}) in the background while "
                      f"{ctx.conditions[0]} calibrates", file=sys.stderr)
            background["thread"] = threading.Thread(target=render_ahead, name="uwbench-paper-captures", daemon=True)
            background["thread"].start()

    def raise_background_error():
        if "error" in background:
            raise background["error"]

    for i, cond in enumerate(ctx.conditions):
        c = dataclasses.replace(ctx, out=condition_out(ctx.out, cond), condition=cond,
                                on_scenes_ready=start_background if i == 0 else None, before_scenes=raise_background_error)
        c.out.mkdir(parents=True, exist_ok=True)
        results[cond] = paper_condition(c)
    if "thread" in background:
        background["thread"].join()
        if "error" in background:
            exc = background["error"]
            logging.getLogger("uwbench.paper").warning(
                "the background render failed (%s: %s); the main thread rendered what it needed itself", type(exc).__name__, exc)
    return results


# --------------------------------------------------------------------------- the CI gate


CI_METRICS = {  # metric -> (set, split): what the gate compares
    "reprojection_px@train": ("reprojection_px", "water", "train"),
    "reprojection_px@held_out": ("reprojection_px", "water", "held_out"),
    "normal_angle_deg": ("normal_angle_deg", "-", "-"),
    "d0_error_mm": ("d0_error_mm", "-", "-"),
    "fx_error_px": ("fx_error_px", "-", "-"),
    "points3d_mean_mm": ("points3d_mean_mm", "water", "held_out"),
    # The sphere bar (CI_SPHEREBAR_METHODS only): the truth oracle's floor and the measured errors.
    "sphere_spacing_error_mean_abs_mm": ("sphere_spacing_error_mean_abs_mm", "spherebar", "-"),
    "sphere_diameter_error_mean_abs_mm": ("sphere_diameter_error_mean_abs_mm", "spherebar", "-"),
    "sphere_spacing_error_sd_mm": ("sphere_spacing_error_sd_mm", "spherebar", "-"),
}
CI_SPHEREBAR_POSTURES = 3
CI_SPHEREBAR_METHODS = ["refractive_ba"]  # plus the truth oracle
# The peer's row (issue 17): AquaCal needs a shared-plane rig. Half resolution, 4 train + 2 held-out
# underwater views and 4 in-air ones keep it to seconds; the gate compares stability, not accuracy.
CI_PEER_METHODS = ["aquacal", "refractive_ba"]


# sun_ga is seeded but chaotic: one run's residuals are a draw (0.10-0.29 px train over seeds 0-4
# and three render configurations), so the gate scores the median over these GA seeds.
CI_GA_SEEDS = (0, 1, 2, 3, 4)


def _median_over_seeds(frames: list[pd.DataFrame]) -> pd.DataFrame:
    """One method's metric rows from several seeded runs: the median of each row; converged only if all did."""
    conv = [float(f.loc[f["metric"] == "converged", "value"].iloc[0]) for f in frames]
    ok = [f for f, c in zip(frames, conv) if c == 1.0]
    if not ok:
        return frames[0]
    keys = [c for c in frames[0].columns if c != "value"]
    df = pd.concat(ok).groupby(keys, sort=False, dropna=False)["value"].median().reset_index()[list(frames[0].columns)]
    df.loc[df["metric"] == "converged", "value"] = min(conv)
    return df


def _ci_spherebar(spec):
    """The reduced sphere bar of the ci experiment: CI_SPHEREBAR_POSTURES postures."""
    return dataclasses.replace(spec, sphere_bar=dataclasses.replace(spec.sphere_bar, postures=CI_SPHEREBAR_POSTURES))


def ci(ctx: Context) -> pd.DataFrame:
    """Small images, few views, every method: the numbers `uwbench regress` compares (sun_ga: median of CI_GA_SEEDS)."""
    scenes = [
        (scene(ctx, _spec("sun2024-tilted", scale=0.25, water=8, air=6)), MONO_METHODS),
        (scene(ctx, _ci_spherebar(_spec("liu2022-sim", scale=0.5, water=8, air=6))), STEREO_METHODS),
        # Without the optional package its gated values are reported as not checked (bench.harness.regress), not run.
        (scene(ctx, _spec("aquacal-2cam", scale=0.5, water=6, air=4)), [m for m in CI_PEER_METHODS if m in available_methods()]),
    ]
    seeds = {"sun_ga": CI_GA_SEEDS}
    jobs = {}
    for sc, methods in scenes:
        for m in methods:
            opts = {"held_out": "last:2"} | ({"set": "water"} if m == "zhang" else {})
            for seed in seeds.get(m, (None,)):
                jobs[(sc["spec"].name, m, seed)] = (m, sc["obs"], opts | ({} if seed is None else {"seed": seed}))
    runs = ctx.calibrate(jobs, "ci calibrations")
    frames = []
    for sc, methods in scenes:
        name = sc["spec"].name
        for m in methods:
            per_seed = [score(runs[(name, m, seed)], sc["obs"], sc["truth"], scene=name, method=m) for seed in seeds.get(m, (None,))]
            frames.append(per_seed[0] if len(per_seed) == 1 else _median_over_seeds(per_seed))
        tc = truth_calibration(sc["truth"], sc["obs"])
        n = len(sc["truth"]["sets"]["water"])
        tc.held_out = {"water": [n - 2, n - 1]}
        frames.append(score(tc, sc["obs"], sc["truth"], scene=name, method="truth"))
        if sc["spec"].sphere_bar is not None:
            _, rows = measure_spherebar(sc, {m: runs[(name, m, None)] for m in CI_SPHEREBAR_METHODS}, name)
            frames.append(rows)
    df = pd.concat(frames, ignore_index=True)
    ctx.out.mkdir(parents=True, exist_ok=True)
    report.write_text(ctx.out / "metrics.csv", df.to_csv(index=False))
    return df


# (method, gated metric) -> why it is not gated: a parameter the method's model cannot identify
# moves with the last bit of a corner, so gating it would fail on another CPU, not on a regression.
NOT_GATED = {
    ("sun_ga", "d0_error_mm"): "perpendicular-port GA: d0 trades off against t and n_glass (its estimate spans the "
                               "whole search range across seeds)",
    ("sun_ga", "normal_angle_deg"): "perpendicular-port model: the normal is fixed, the angle is the true tilt",
    ("sun_ga", "reprojection_px@train"): "Sun's protocol scores each image with its own GA extrinsics and the last "
                                         "image's refraction: the median over seeds moves by 0.9 px between kernel "
                                         "widths; its held-out error (poses re-fit, cameras fixed) is gated",
}


def gate_values(df: pd.DataFrame) -> list[dict]:
    """The gated numbers: one per (scene, method, metric); signed errors as magnitudes, so lower is better."""
    out = []
    for (scene_name, method), g in df.groupby(["scene", "method"], sort=False):
        conv = g[g["metric"] == "converged"]["value"]
        out.append({"scene": scene_name, "method": method, "metric": "converged", "value": float(conv.iloc[0]) if len(conv) else 0.0})
        for key, (metric, set_name, split) in CI_METRICS.items():
            if (method, key) in NOT_GATED:
                continue
            sel = g[(g["metric"] == metric) & (g["view"] == "all") & (g["set"] == set_name) & (g["split"] == split)]["value"]
            if len(sel) and np.all(np.isfinite(sel)):
                out.append({"scene": scene_name, "method": method, "metric": key, "value": float(np.abs(sel).mean())})
    return out


PAPER_FILES = [  # (files, what, conditions it exists under)
    (["sun_tables_3_4_6.md"], "per-image re-projection of sun_ga strategies 1, 2, 3 on sun2024 (Sun Tables 3, 4, 6)", CONDITIONS),
    (["sun_table7.md"], "every method on sun2024: Average Error, RMSE, Re-projection, train and held-out, beside Sun's Table 7, "
     "plus truth-based errors", CONDITIONS),
    (["sun_table7_tilted.md"], "the same on sun2024-tilted (port tilted 3°): what the axial-port assumption costs", CONDITIONS),
    (["liu_table1.md"], "liu_4d on liu2022-sim: normal and d0, truth / initial / optimized, held-out re-projection (Liu Table 1)",
     CONDITIONS),
    (["liu_fig6.png", "liu_fig6.csv"], "held-out re-projection vs corner noise (px) and vs image noise (grey levels), every "
     "method (Liu Fig. 6)", CONDITIONS),
    (["liu_fig8.png", "liu_fig8.csv"], "3D point X/Y/Z errors, max and SD, σ = 1 px, every stereo method (Liu Fig. 8; "
     "synthetic points, no images: one condition-free run)", ("clean",)),
    (["liu_table4.md", "liu_table4_metrics.csv", "liu_table4_spacing.png"], "the ball bar under water, 10 postures: d1, d2, "
     "d_is and their errors per method, beside Liu's Table 4; VDI/VDE 2634-2 P_F, P_S", CONDITIONS),
    (["sun_fig15_corner_errors.png"], "per-corner error scatter per method (Sun Fig. 15)", CONDITIONS),
    (["sun_ga_convergence.png"], "GA best/mean fitness per generation (Sun Figs. 6, 9, 12)", CONDITIONS),
]
T7_SIDE_BY_SIDE = [("Re-projection train", "train reproj px"), ("Re-projection held-out", "held-out reproj px"),
                   ("normal err deg", "normal err deg"), ("d0 err mm", "d0 err mm")]


def _files_table(conds) -> list[str]:
    lines = ["| what | " + " | ".join(conds) + " |", "| --- |" + " --- |" * len(conds)]
    for files, what, where in PAPER_FILES:
        cells = []
        for c in conds:
            d = "" if c == "clean" else f"{c}/"
            cells.append(", ".join(f"[{f}]({d}{f})" for f in files) if c in where else "—")
        lines.append(f"| {what} | " + " | ".join(cells) + " |")
    return lines


def _table7_side_by_side(result: dict, key: str) -> pd.DataFrame:
    """Sun's Table 7 numbers of every condition in one table (and the paper's, on real photos)."""
    conds = [c for c in CONDITIONS if c in result]
    tabs = {c: result[c]["table7"][key]["table"].set_index("method") for c in conds}
    rows = []
    for m in tabs[conds[0]].index:
        row = {"method": m}
        if "paper Avg/RMSE/Reproj" in tabs[conds[0]].columns:
            row["paper train reproj px (real photos)"] = (tabs[conds[0]].loc[m, "paper Avg/RMSE/Reproj"].split("/")[-1] or "—")
        for col, short in T7_SIDE_BY_SIDE:
            for c in conds:
                row[f"{short} ({c})"] = tabs[c].loc[m, col] if m in tabs[c].index else None
        rows.append(row)
    return pd.DataFrame(rows)


SPHERE_SIDE_BY_SIDE = [("sphere_spacing_error_mean_abs_mm", "spacing mean |error|"), ("sphere_spacing_error_sd_mm", "spacing SD"),
                       ("sphere_diameter_error_mean_abs_mm", "diameter mean |error|")]


def _spherebar_side_by_side(result: dict) -> pd.DataFrame | None:
    conds = [c for c in CONDITIONS if c in result and result[c].get("table4")]
    if not conds:
        return None
    rows = {}
    for c in conds:
        df = result[c]["table4"]["metrics"]
        for metric, short in SPHERE_SIDE_BY_SIDE:
            sel = df[(df["metric"] == metric) & (df["view"] == "all")]
            for m, v in zip(sel["method"], sel["value"]):
                rows.setdefault(m, {"method": m})[f"{short} ({c})"] = float(v)
    return pd.DataFrame(list(rows.values()))


def write_paper_index(ctx: Context, result: dict, prov: dict) -> None:
    """reports/paper/README.md: the index of every condition's files, Table 7 side by side, definitions, setups, provenance."""
    conds = [c for c in CONDITIONS if c in result]
    lines = [
        "# uwbench — the seed papers' tables and figures, regenerated from renders",
        "",
        "Regenerate with `uwbench run paper` (both conditions; `--condition clean` or `--condition tank` for one). Renders "
        "and calibrations are cached; a warm rerun only rescores.",
        "",
        "Conditions: **clean** = noise-free renders of the scenes as their presets define them (the files at the top of this "
        "folder); **tank** = the same scenes, rig, views and seeds imaged under the tank presets' physics (sensor noise, "
        "8-bit JPEG, defocus, forward-scatter PSF, vignetting, a 0.5–1.5 mm board bow, coastal water with lamp "
        "backscatter; files in `tank/`, every table header states the parameters). The papers' numbers are from real "
        "photos; the tank condition is what brings ours to their magnitude.",
        "",
    ] + _files_table(conds) + [
        "",
        "[provenance.json](provenance.json): git SHA, package versions, renderer variant, wall time, every scene's setup and seed.",
        "",
    ]
    for key, label in (("sun2024", "sun2024"), ("sun2024-tilted", "sun2024-tilted (port tilted 3°)")):
        lines += [f"## Sun Table 7 on {label}, every condition (px, deg, mm; train = the 10 calibration images, "
                  "held-out = 5 more; sun_ga: median [min–max] over GA seeds 0–4)", "",
                  report.markdown_table(_table7_side_by_side(result, key), floatfmt=".4f"), ""]
    bar = _spherebar_side_by_side(result)
    if bar is not None:
        lines += ["## Liu Table 4, the ball bar, every condition (mm; measured − true over the 10 postures)", "",
                  report.markdown_table(bar, floatfmt=".3f"), ""]
    lines += [
        "## Metric definitions (e = observed − predicted pixel)",
        "",
        "| metric | unit | definition |",
        "| --- | --- | --- |",
    ]
    lines += [f"| {k} | {u} | {d.replace('|', chr(92) + '|')} |" for k, (u, d) in METRICS.items()]
    lines += ["", "Splits of the pixel metrics:", ""] + [f"- **{k}**: {d}" for k, d in SPLITS.items()]
    lines += ["", "## Setups and seeds", "", "| scene | seed | cameras | views (water/air) | distance (mm) | board |", "| --- | --- | --- | --- | --- | --- |"]
    for name, s in prov["setups"].items():
        cams = ", ".join(f"{c['name']} {c['image_size'][0]}×{c['image_size'][1]} tilt {c['tilt_deg']:g}°" for c in s["cameras"])
        b = s["board"]
        lines.append(f"| {name} | {s['seed']} | {cams} | {s['views']['water']}/{s['views']['air']} | "
                     f"{s['views']['distance_mm'][0]:g}–{s['views']['distance_mm'][1]:g} | {b['cols']}×{b['rows']} × {b['square_mm']:g} mm |")
    lines += [
        "", "Synthetic sweeps (liu_fig6 corner noise, liu_fig8) use the exact corner projections of the same specs plus "
        "seeded Gaussian noise (seed 0); the image-noise sweep adds seeded Gaussian noise (seed 0) to the rendered images "
        "before detection. sun_ga in Sun's tables: median [min–max] over GA seeds 0–4 (the convergence "
        "figure: seed 0); GA seed 0 elsewhere.",
        "", "## Provenance", "", "```json",
        json.dumps({k: prov[k] for k in ("git_sha", "git_dirty", "versions", "machine", "wall_s")}, indent=1), "```", "",
    ]
    report.write_text(ctx.out / "README.md", "\n".join(lines))


def _realism(ctx: Context):
    from uwbench.bench.harness.realism import realism

    return realism(ctx)


def _peers(ctx: Context):
    from uwbench.bench.harness.peers import peers

    return peers(ctx)


def _peers_index(ctx: Context, result: dict, prov: dict) -> None:
    from uwbench.bench.harness.peers import write_peers_index

    write_peers_index(ctx, result, prov)





# name -> (run, default output folder, index writer called with the run's result and provenance, or None)
EXPERIMENTS = {"paper": (paper, Path("reports/paper"), write_paper_index), "ci": (ci, Path("reports/ci"), None),
               "realism": (_realism, Path("reports/realism"), None), "peers": (_peers, Path("reports/peers"), _peers_index)}


def run(experiment: str, out: str | Path | None = None, captures: str | Path = "captures", workers: int | None = None,
        scheduler: str | None = None, progress: bool = True, conditions=None):
    if experiment not in EXPERIMENTS:
        raise DataError(f"unknown experiment {experiment!r}; experiments: {', '.join(EXPERIMENTS)}")
    fn, default_out, write_index = EXPERIMENTS[experiment]
    from uwbench.bench.harness.conditions import check_conditions

    ctx = Context(Path(out) if out else default_out, Path(captures), workers, scheduler, progress)
    if conditions is not None and experiment != "paper":
        raise DataError(f"--condition: only the paper experiment has conditions (got {experiment})")
    ctx.conditions = check_conditions(conditions if conditions is not None else CONDITIONS)
    ctx.out.mkdir(parents=True, exist_ok=True)
    with JobPool(workers, scheduler) as ctx.pool:
        result = fn(ctx)
    ctx.provenance = provenance(experiment, ctx.started, ctx.setups)
    atomic_write_json(ctx.out / "provenance.json", ctx.provenance)
    if write_index is not None:
        write_index(ctx, result, ctx.provenance)
    return ctx, result
