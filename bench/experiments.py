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
from .metrics import METRICS, SPLITS, score, summary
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
# Liu's real rig: in-air stereo extrinsics (Table 2) and the underwater calibration (Table 3); rotation vectors (rad), T (mm).
LIU_TABLE2_RIG = {"R_a": (-0.046, 0.451, -0.017), "T_a": (-1147.532, 5.206, 257.982)}
LIU_TABLE3 = {"left": {"normal": (-0.0035, -0.0301, 0.9995), "d0_mm": 21.636},
              "right": {"normal": (0.0049, -0.0292, 0.9996), "d0_mm": 17.505},
              "R_w": (-0.045, 0.442, -0.030), "T_w": (-1148.776, 12.644, 252.121)}

MONO_METHODS = ["zhang", "li_efl", "bashar_linear", "sun_ga", "liu_4d", "refractive_ba"]
STEREO_METHODS = ["zhang", "li_efl", "bashar_linear", "liu_4d", "refractive_ba"]  # sun_ga is monocular
TABLE7_OPTIONS = {"zhang": {"set": "water"}, "liu_4d": {"held_out": ""}, "sun_ga": {"strategy": 3}}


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


def sun_tables(ctx: Context, sun: dict) -> dict[str, Calibration]:
    jobs = {f"s{k}": ("sun_ga", sun["obs"], {"strategy": k}) for k in (1, 2, 3)}
    runs = ctx.calibrate(jobs, "sun_ga strategies")
    rows = []
    for i in range(10):
        row = {"image": i + 1}
        for k, paper in ((1, SUN_TABLE3), (2, SUN_TABLE4), (3, SUN_TABLE6)):
            pv = runs[f"s{k}"].residuals["per_view_px"]["water"]
            row[f"S{k} ours"] = pv[i] if i < len(pv) else None
            row[f"S{k} paper"] = paper[i]
        rows.append(row)
    df = pd.DataFrame(rows)
    avg = {"image": "Average", **{c: df[c].mean() for c in df.columns if c != "image"}}
    df = pd.concat([df, pd.DataFrame([avg])], ignore_index=True)
    times = {k: runs[f"s{k}"].runtime_s for k in (1, 2, 3)}
    text = report.header(
        "Sun et al. 2024, Tables 3, 4 and 6 — per-image re-projection error of the GA strategies",
        [
            "Scene `sun2024` (rendered, 1920×1080, 10 underwater images, corners detected by `uwbench detect`); "
            f"seed {sun['spec'].seed}. Calibrated on all 10 images (train), as the paper.",
            "Value: mean ‖e‖ over the 54 corners of each image (px), e = detected − predicted, using each "
            "image's own GA extrinsics and the final refraction parameters (strategies 2, 3: the last image's).",
            "S1: all images at once, 2000 generations; S2: one image at a time, 500 generations; S3: as S2 from "
            "zhang's underwater extrinsics ×(1 ± 0.5). Population 100, GA seed 0. Paper columns: its Tables 3, 4, 6 (real photos).",
            "Runtime (s, this machine): " + ", ".join(f"S{k} {t:.1f}" for k, t in times.items()) + ".",
        ],
    )
    report.write_text(ctx.out / "sun_tables_3_4_6.md", text + report.markdown_table(df, floatfmt=".4f"))
    report.plot_ga_convergence(runs, ctx.out / "sun_ga_convergence.png")
    return runs


def _table7(ctx: Context, sc: dict, label: str, paper: bool) -> tuple[pd.DataFrame, dict]:
    obs = sc["obs"]
    jobs = {m: (m, obs, TABLE7_OPTIONS.get(m, {})) for m in MONO_METHODS}
    runs = ctx.calibrate(jobs, f"table 7 {label}")
    runs["truth"] = truth_calibration(sc["truth"], obs)
    frames = [score(c, obs, sc["truth"], scene=label, method=m, heldout=sc["heldout"]) for m, c in runs.items()]
    df = pd.concat(frames, ignore_index=True)
    tab = []
    for m in list(jobs) + ["truth"]:
        def g(metric, split, set_name="water", camera=None):
            v = summary(df[df["method"] == m], metric, set_name, split, camera)
            return float(v.iloc[0]) if len(v) else None
        row = {"method": m, "converged": runs[m].converged}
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
    return df, {"table": pd.DataFrame(tab), "runs": runs}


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
                "train: the 10 underwater images every method calibrated on. held-out: 5 more underwater images of the same "
                f"rig (capture `{label}-heldout`, seed {sc['spec'].seed + 1}), poses re-estimated with each calibrated camera fixed.",
                "Average Error = mean of |e_x| and |e_y|; RMSE = sqrt(mean ‖e‖²); Re-projection = mean ‖e‖; all in px over all "
                "corners, e = detected − predicted.",
                "Truth-based (what the paper could not measure): normal err = angle to the true port normal (deg); d0 err = "
                "estimated − true d0 (mm); fx err = estimated − true fx (px; pinhole methods absorb refraction into fx); "
                "pose t err = mean ‖t_est − t_true‖ over the train views (mm).",
                "Methods: zhang = OpenCV on the underwater corners; liu_4d on all 10 (no 12/4 split here); sun_ga strategy 3, "
                "GA seed 0; truth = the true calibration (the floor set by corner detection).",
            ] + (["Paper column: Sun's Table 7 (real photos, 10 images, train)."] if paper else []),
        )
        report.write_text(ctx.out / name, text + report.markdown_table(res["table"], floatfmt=".4f"))
        df.to_csv(ctx.out / name.replace(".md", "_metrics.csv"), index=False)
        if paper:
            report.plot_corner_errors(res["runs"], load_observations(sc["obs"]), ctx.out / "sun_fig15_corner_errors.png", label)
        out[label] = res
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
        "Liu et al. 2022, Tables 1 and 3 — simulation: port normal, air thickness d0 and the underwater stereo extrinsics",
        [
            f"Scene `liu2022-sim` (rendered, 2048×1536 stereo, 16 underwater + 12 in-air views at 1.5–2.5 m, detected), seed {liu['spec'].seed}; "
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
        "split_definitions": SPLITS,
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
