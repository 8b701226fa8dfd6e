"""Liu et al. 2022's tables and figures regenerated from renders: Table 1 (with Table 3's layout), Fig. 6
(held-out re-projection vs noise, through the sweeps), Fig. 8 (3D point errors) and Table 4 (the ball bar).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from uwbench.bench.harness import report
from uwbench.bench.harness.conditions import condition_note, with_condition
from uwbench.bench.harness.experiment_context import MONO_METHODS, STEREO_METHODS, Context, condition_title
from uwbench.bench.harness.metrics import score, summary
from uwbench.bench.harness.oracle import truth_calibration
from uwbench.bench.harness.pipeline import (
    camera_subset,
    write_observations,
)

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
    # None: that camera's initial model cannot image the board (its air layer reaches a corner).
    init_px = [c.extra["initial"][k]["mean_reprojection_px"] for k in ("left", "right")]
    init_px = float(np.mean([v for v in init_px if v is not None])) if any(v is not None for v in init_px) else float("nan")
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
        + condition_title(ctx),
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
        "Liu et al. 2022, Table 4 — the ball bar under water, 10 postures, every method" + condition_title(ctx),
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
