"""Experiments: the seed papers' tables and figures (``paper``) and the CI accuracy gate (``ci``).

Each experiment is data (EXPERIMENTS below: scenes, method runs, reports) executed by
:func:`run`: captures are rendered and detected once (verified caches), calibrations run as
cached jobs on Dask (bench.executor), metrics come from bench.metrics, and every report states
its definitions, units, split and seeds, with a provenance record beside it.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from methods.calibration import Calibration
from methods.fileio import atomic_write_json
from methods.observations import load_observations
from methods.residuals import compute_residuals

from . import report
from .executor import map_jobs
from .metrics import METRICS, score, summary
from .oracle import truth_calibration
from .pipeline import calibrate_cached, prepare, write_observations

# The seed papers' own numbers, for the tables beside ours.
SUN_TABLE3 = [4.2749, 6.8761, 7.3536, 6.5965, 9.1818, 9.9528, 1.7927, 8.0620, 12.3986, 20.9183]
SUN_TABLE4 = [2.8960, 1.6936, 1.9811, 3.3712, 5.0023, 2.7538, 4.3243, 3.9146, 0.4683, 0.3065]
SUN_TABLE6 = [0.1776, 0.1513, 0.1737, 0.1772, 0.1939, 0.2168, 0.1965, 0.2381, 0.2184, 0.2146]
SUN_TABLE7 = {"li_efl": (0.1544, 0.4213, 0.2590), "bashar_linear": (0.2047, 0.4166, 0.3276), "sun_ga": (0.1264, 0.2285, 0.1958)}
LIU_TABLE1 = {"normal": {"truth": (0, 0, 1), "initial": (-0.161, -0.109, 0.981), "optimized": (-0.006, -0.013, 0.999)},
              "d0_mm": {"truth": 30, "initial": 38.121, "optimized": 30.191},
              "mean_reprojection_px": {"truth": 0, "initial": 5.889, "optimized": 0.078}}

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
    started: float = field(default_factory=time.perf_counter)
    setups: dict = field(default_factory=dict)

    @property
    def cache(self) -> Path:
        return self.root / ".calibrations"

    def calibrate(self, jobs: dict[str, tuple[str, Path, dict]], desc: str) -> dict[str, Calibration]:
        """{label: (method, observations path, options)} -> {label: Calibration}, as cached Dask jobs."""
        labels = list(jobs)
        args = [(jobs[k][0], str(jobs[k][1]), jobs[k][2], str(self.cache)) for k in labels]
        out = map_jobs(calibrate_cached, args, workers=self.workers, scheduler=self.scheduler, desc=desc, progress=self.progress)
        return {k: Calibration.from_dict(d) for k, d in zip(labels, out)}


# --------------------------------------------------------------------------- scenes


def _spec(preset: str, *, scale: float = 1.0, **views):
    from scenes.spec import load_spec, scaled

    spec = load_spec(preset)
    if views:
        spec = dataclasses.replace(spec, views=dataclasses.replace(spec.views, **views))
        spec = dataclasses.replace(spec, name=f"{spec.name}-" + "-".join(f"{k}{v}" for k, v in sorted(views.items())))
    return scaled(spec, scale)


def _heldout_spec(spec, n_views: int = 5):
    """An independent capture of the same rig for held-out scoring: another seed, water views only."""
    views = dataclasses.replace(spec.views, water=n_views, air=0)
    return dataclasses.replace(spec, name=f"{spec.name}-heldout", seed=spec.seed + 1, views=views)


def scene(ctx: Context, spec, heldout: bool = False) -> dict:
    cap, obs_path = prepare(spec, ctx.root, ctx.progress)
    truth = json.loads((cap / "truth.json").read_text())
    s = {"spec": spec, "dir": cap, "obs": obs_path, "truth": truth}
    ctx.setups[spec.name] = _setup_record(spec, cap)
    if heldout:
        hs = _heldout_spec(spec)
        hcap, hobs = prepare(hs, ctx.root, ctx.progress)
        s["heldout"] = (hobs, json.loads((hcap / "truth.json").read_text()))
        ctx.setups[hs.name] = _setup_record(hs, hcap)
    return s


def _setup_record(spec, cap: Path) -> dict:
    return {
        "scene": spec.name, "capture": str(cap), "seed": spec.seed,
        "cameras": [{"name": c.name, "image_size": list(c.image_size), "tilt_deg": c.tilt_deg,
                     "port": None if c.port is None else c.port.to_dict()} for c in spec.cameras],
        "views": {"water": spec.views.water, "air": spec.views.air, "distance_mm": list(spec.views.distance_mm)},
        "board": {"cols": spec.board.cols, "rows": spec.board.rows, "square_mm": spec.board.square_mm},
        "render": {"mode": spec.render.mode, "noise": spec.render.noise},
    }


def mono_subset(obs_path: Path, cam: str, out: Path) -> Path:
    """The observations of one camera of a rig (for monocular methods on a stereo scene)."""
    obs = json.loads(Path(obs_path).read_text())
    obs["cameras"] = [c for c in obs["cameras"] if c["name"] == cam]
    for views in obs["sets"].values():
        for v in views:
            v["corners"] = {cam: v["corners"][cam]}
            v["images"] = {cam: v.get("images", {}).get(cam)}
    return write_observations(obs, out)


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


def sun_per_image_table(runs: dict, truth: dict | None = None, seeds=SUN_GA_SEEDS) -> pd.DataFrame:
    """Tables 3, 4, 6 from ``runs[(strategy, seed)]`` (and ``runs[('refit', seed)]``): per image the median
    [min–max] over the GA seeds of sun_ga's own per-image error (extra), the GA's t_z, beside the paper's."""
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
        if ("refit", seeds[0]) in runs:
            row["S3 re-fit (ours)"] = _spread(_per_image(runs[("refit", s)]).get(i) for s in seeds)
        rows.append(row)
    avg = {"image": "Average", "t_z true (mm)": None}
    for k, paper in ((1, SUN_TABLE3), (2, SUN_TABLE4), (3, SUN_TABLE6)):
        avg[f"S{k} ours"] = _spread(np.mean(list(_per_image(runs[(k, s)]).values())) if _per_image(runs[(k, s)]) else None
                                    for s in seeds)
        if k != 3:
            avg[f"S{k} GA t_z (mm)"] = None
        avg[f"S{k} paper"] = float(np.mean(paper))
    if ("refit", seeds[0]) in runs:
        avg["S3 re-fit (ours)"] = _spread(np.mean(list(_per_image(runs[("refit", s)]).values())) for s in seeds)
    return pd.DataFrame(rows + [avg])


def sun_ga_jobs(obs, strategies=(1, 2, 3), seeds=SUN_GA_SEEDS, refit: bool = True) -> dict:
    """The sun_ga runs of Tables 3/4/6/7: SUN_GA_OPTIONS per strategy and seed, plus our S3 re-fit."""
    jobs = {(k, s): ("sun_ga", obs, {"strategy": k, "seed": s, **SUN_GA_OPTIONS}) for k in strategies for s in seeds}
    if refit:
        jobs |= {("refit", s): ("sun_ga", obs, {"strategy": 3, "seed": s, **SUN_GA_OPTIONS, "final_extrinsics": "lsq"})
                 for s in seeds}
    return jobs


def _sun_ga_settings_note(c: Calibration) -> str:
    ga = c.extra.get("ga", {})
    return (f"protocol {c.extra.get('protocol', '?')}; operators '{ga.get('operators')}' (tournament {ga.get('tournament_k')}, "
            f"crossover p {ga.get('crossover_prob')}, mutation p {ga.get('mutation_prob')}), population {ga.get('population')}")


def sun_tables(ctx: Context, sun: dict) -> dict:
    runs = ctx.calibrate(sun_ga_jobs(sun["obs"]), "sun_ga strategies x GA seeds")
    df = sun_per_image_table(runs, sun["truth"])
    times = {k: float(np.median([runs[(k, s)].runtime_s for s in SUN_GA_SEEDS])) for k in (1, 2, 3)}
    rejected = [f"S{k} seed {s}" for (k, s), c in runs.items() if not c.converged]
    bounds = runs[(1, SUN_GA_SEEDS[0])].extra.get("translation_bounds_mm", {})
    text = report.header(
        "Sun et al. 2024, Tables 3, 4 and 6 — per-image re-projection error of the GA strategies",
        [
            "Scene `sun2024` (rendered, 1920×1080, 10 underwater images, corners detected by `uwbench detect`); "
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
            "Runtime (s, median over seeds, this machine): " + ", ".join(f"S{k} {t:.1f}" for k, t in times.items()) + ".",
            "Runs that did not converge, left out of the spreads ('n/5 seeds'): a corner the flat-port model cannot map "
            "(a board placed inside the glass, which Sun's Eq. 10 still solves, at up to 1e21 px): "
            + (", ".join(map(str, rejected)) or "none") + ".",
        ],
    )
    report.write_text(ctx.out / "sun_tables_3_4_6.md", text + report.markdown_table(df, floatfmt=".4f"))
    report.plot_ga_convergence({f"s{k}": runs[(k, SUN_GA_SEEDS[0])] for k in (1, 2, 3)}, ctx.out / "sun_ga_convergence.png")
    return runs


def _table7(ctx: Context, sc: dict, label: str, paper: bool) -> tuple[pd.DataFrame, dict]:
    # TODO(liu/metrics): when bench.metrics gains the "train, poses re-fit" split, add its three columns here.
    obs = sc["obs"]
    jobs = {m: (m, obs, TABLE7_OPTIONS.get(m, {})) for m in MONO_METHODS if m != "sun_ga"}
    jobs |= {("sun_ga", s): j for (k, s), j in sun_ga_jobs(obs, strategies=(3,), refit=False).items()}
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

        def g(metric, split, set_name="water", camera=None):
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
    for sc, name, label, paper in ((sun, "sun_table7.md", "sun2024", True), (tilted, "sun_table7_tilted.md", "sun2024-tilted", False)):
        df, res = _table7(ctx, sc, label, paper)
        port = sc["spec"].cameras[0].port
        text = report.header(
            f"Sun et al. 2024, Table 7 format — {label}" + (" (port tilted 3°: what the axial assumption costs)" if not paper else ""),
            [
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
        out[label] = res
    return out


def liu_table1(ctx: Context, liu: dict) -> dict:
    obs = liu["obs"]
    runs = ctx.calibrate({"liu_4d": ("liu_4d", obs, {}), "refractive_ba": ("refractive_ba", obs, {"held_out": "last:4"})},
                         "liu table 1")
    c = runs["liu_4d"]
    truth = liu["truth"]
    rows = []
    for cam in ("left", "right"):
        tc = next(t for t in truth["cameras"] if t["name"] == cam)
        init = c.extra["initial"][cam]
        est = c.camera(cam).port
        rb = runs["refractive_ba"].camera(cam).port
        fmt = lambda v: "(" + ", ".join(f"{x:.4f}" for x in v) + ")"  # noqa: E731
        rows.append({"camera": cam, "quantity": "normal n", "truth": fmt(tc["port"]["normal"]), "initial": fmt(init["normal"]),
                     "optimized": fmt(est.normal), "refractive_ba": fmt(rb.normal),
                     "paper truth/initial/optimized": " / ".join(fmt(LIU_TABLE1["normal"][k]) for k in ("truth", "initial", "optimized"))})
        rows.append({"camera": cam, "quantity": "d0 (mm)", "truth": f"{tc['port']['d0_mm']:.3f}", "initial": f"{init['d0_mm']:.3f}",
                     "optimized": f"{est.d0_mm:.3f}", "refractive_ba": f"{rb.d0_mm:.3f}",
                     "paper truth/initial/optimized": " / ".join(str(LIU_TABLE1["d0_mm"][k]) for k in ("truth", "initial", "optimized"))})
    held = c.residuals["held_out"]["reprojection_px"]
    rows.append({"camera": "both", "quantity": "mean reprojection (px)", "truth": f"{truth_calibration(truth, obs).residuals['reprojection_px']:.4f}",
                 "initial": f"{np.mean([c.extra['initial'][k]['mean_reprojection_px'] for k in ('left', 'right')]):.4f}",
                 "optimized": f"{held:.4f}", "refractive_ba": f"{runs['refractive_ba'].residuals['held_out']['reprojection_px']:.4f}",
                 "paper truth/initial/optimized": "0 / 5.889 / 0.078"})
    text = report.header(
        "Liu et al. 2022, Table 1 — simulation: port normal and air thickness d0, truth / initial / optimized",
        [
            f"Scene `liu2022-sim` (rendered, 2048×1536 stereo, 16 underwater + 12 in-air views at 1.5–2.5 m, detected), seed {liu['spec'].seed}; "
            "true normal (0, 0, 1), d0 30 mm, no glass, n_water 1.333.",
            "initial: liu_4d's linear coplanarity normal and linear d0 from one image (view 0), as the paper; optimized: after the "
            "forward-error refinement on 12 views. Mean reprojection: 'initial' = mean ‖e‖ (px) on the 12 train views with the "
            "initial values (poses re-estimated); 'optimized' = mean ‖e‖ on the 4 held-out views (12–15), poses re-estimated "
            "with the cameras fixed; 'truth' = the true model on the detected corners (the detection floor).",
            "refractive_ba: our joint bundle adjustment on the same 12/4 split (air + water views).",
            "Paper column: Liu's Table 1 (its simulation added 'σ = 1 background light'; see liu_fig6: that cannot have been "
            "1 px of corner noise, which gives ~1.5 px here).",
        ],
    )
    report.write_text(ctx.out / "liu_table1.md", text + report.markdown_table(pd.DataFrame(rows)))
    return runs


def liu_fig6(ctx: Context, liu: dict, levels=(0.0, 0.25, 0.5, 0.75, 1.0)) -> pd.DataFrame:
    from scenes.synthetic import synthetic_capture

    spec = liu["spec"]
    jobs, where = {}, {}
    syn = ctx.root / "synthetic"
    for kind in ("corner_px", "intensity_gray"):
        for s in levels:
            if kind == "corner_px":
                _, obs = synthetic_capture(spec, s, seed=0)
                p = write_observations(obs, syn / f"{spec.name}_corner{s:g}px.json")
            else:
                p = prepare(spec, ctx.root, ctx.progress, intensity_noise_gray=s, noise_seed=0)[1] if s > 0 else liu["obs"]
            for m in STEREO_METHODS:
                jobs[(kind, s, m)] = (m, p, {"held_out": "last:4"} | ({"set": "water"} if m == "zhang" else {}))
            jobs[(kind, s, "sun_ga")] = ("sun_ga", mono_subset(p, "left", syn / f"{p.stem}_{kind}{s:g}_left.json"),
                                         {"held_out": "last:4"})
            where[(kind, s)] = p
    runs = ctx.calibrate(jobs, "liu fig 6 sweeps")
    rows = []
    for (kind, s, m), c in runs.items():
        rows.append({"noise": kind, "sigma": s, "method": m, "converged": c.converged,
                     "held_out_reprojection_px": c.residuals.get("held_out", {}).get("reprojection_px") if c.converged else None})
    for (kind, s), p in where.items():
        tc = truth_calibration(liu["truth"], p)
        tc.held_out = {"water": [12, 13, 14, 15]}
        r = compute_residuals(tc, load_observations(p))
        rows.append({"noise": kind, "sigma": s, "method": "truth", "converged": True,
                     "held_out_reprojection_px": r["held_out"]["reprojection_px"]})
    df = pd.DataFrame(rows)
    df.to_csv(ctx.out / "liu_fig6.csv", index=False)
    report.plot_noise_curves(df, ctx.out / "liu_fig6.png")
    return df


def _fig8_spec():
    """Liu's Fig. 7/8 rig: the liu2022-sim cameras and port, parallel, baseline 1200 mm."""
    from scenes.spec import load_spec

    spec = load_spec("liu2022-sim")
    left, right = spec.cameras
    right = dataclasses.replace(right, rig_from_camera_R=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
                                rig_from_camera_t=(1200.0, 0.0, 0.0))
    views = dataclasses.replace(spec.views, distance_mm=(2200.0, 3200.0))
    return dataclasses.replace(spec, name="liu2022-fig8", cameras=(left, right), views=views)


def liu_fig8(ctx: Context, sigma_px: float = 1.0, seed: int = 0) -> pd.DataFrame:
    from scenes import optics
    from scenes.synthetic import synthetic_capture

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


def paper(ctx: Context) -> dict:
    sun = scene(ctx, _spec("sun2024"), heldout=True)
    tilted = scene(ctx, _spec("sun2024-tilted"), heldout=True)
    liu = scene(ctx, _spec("liu2022-sim"))
    sun_tables(ctx, sun)
    t7 = sun_table7(ctx, sun, tilted)
    liu_table1(ctx, liu)
    f6 = liu_fig6(ctx, liu)
    f8 = liu_fig8(ctx)
    report.write_paper_index(ctx, t7, f6, f8)
    return {"table7": t7, "fig6": f6, "fig8": f8}


# --------------------------------------------------------------------------- the CI gate


CI_METRICS = {  # metric -> (set, split): what the gate compares
    "reprojection_px@train": ("reprojection_px", "water", "train"),
    "reprojection_px@held_out": ("reprojection_px", "water", "held_out"),
    "normal_angle_deg": ("normal_angle_deg", "-", "-"),
    "d0_error_mm": ("d0_error_mm", "-", "-"),
    "fx_error_px": ("fx_error_px", "-", "-"),
    "points3d_mean_mm": ("points3d_mean_mm", "water", "held_out"),
}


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


def ci(ctx: Context) -> pd.DataFrame:
    """Small images, few views, every method: the numbers `uwbench regress` compares (sun_ga: median of CI_GA_SEEDS)."""
    scenes = [
        (scene(ctx, _spec("sun2024-tilted", scale=0.25, water=8, air=6)), MONO_METHODS),
        (scene(ctx, _spec("liu2022-sim", scale=0.5, water=8, air=6)), STEREO_METHODS),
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


EXPERIMENTS = {"paper": (paper, Path("reports/paper")), "ci": (ci, Path("reports/ci"))}


def provenance(ctx: Context, experiment: str) -> dict:
    import cv2
    import scipy

    from scenes.render import mitsuba_versions

    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                             cwd=Path(__file__).resolve().parent).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True,
                                    cwd=Path(__file__).resolve().parent).stdout.strip())
    except (subprocess.CalledProcessError, FileNotFoundError):
        sha, dirty = "unknown (not a git checkout)", None
    return {
        "schema": "uwbench.provenance/1", "experiment": experiment, "git_sha": sha, "git_dirty": dirty,
        "versions": {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
                     "opencv": cv2.__version__, "pandas": pd.__version__, **mitsuba_versions()},
        "machine": {"platform": platform.platform(), "cpus": __import__("os").cpu_count()},
        "wall_s": time.perf_counter() - ctx.started, "setups": ctx.setups,
        "metric_definitions": {k: {"unit": u, "definition": d} for k, (u, d) in METRICS.items()},
    }


def run(experiment: str, out: str | Path | None = None, captures: str | Path = "captures", workers: int | None = None,
        scheduler: str | None = None, progress: bool = True):
    if experiment not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {experiment!r}; experiments: {', '.join(EXPERIMENTS)}")
    fn, default_out = EXPERIMENTS[experiment]
    ctx = Context(Path(out) if out else default_out, Path(captures), workers, scheduler, progress)
    ctx.out.mkdir(parents=True, exist_ok=True)
    result = fn(ctx)
    atomic_write_json(ctx.out / "provenance.json", provenance(ctx, experiment))
    return ctx, result
