"""Liu et al. 2022's Table 4 regenerated from renders: the ball bar under water, every reading of every method,
measured twice: from the spheres' outlines (bench.rig.spherebar) and from stereo point clouds of their speckled
surfaces (bench.rig.spherebar_points, Liu's own way).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from uwbench.bench.harness import report
from uwbench.bench.harness.conditions import condition_note
from uwbench.bench.harness.experiment_context import Context, condition_title
from uwbench.bench.harness.metrics import _row, sphere_rows, sphere_set
from uwbench.bench.harness.oracle import truth_calibration
from uwbench.bench.harness.paper_readings import STEREO_CALIBRATED, STEREO_READINGS, Reading
from uwbench.bench.harness.pipeline import camera_subset, write_observations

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
HELD_OUT = "last:4"  # every Table 4 calibration: 12 train / 4 held-out views
# sun_ga is not a row: one GA run per camera is a random draw whose millimetres do not reproduce on
# another CPU, and enough GA seeds for a stable median (two cameras, two conditions) would cost minutes
# of the run; Sun's tables show sun_ga over its seeds.
TABLE4_READINGS = STEREO_READINGS
MODES = {"silhouette": "outline fit", "point_cloud": "stereo point cloud"}
# Printed precision per mode: what reproduces on another machine (uwbench reproduce). The point
# cloud's matches move with the renderer's last bits: between LLVM widths 4 and 8 a diameter moved
# by 0.07 mm and a spacing by 0.01 mm (liu2022-sim, truth, 3 postures); the outline fit by 0.001 mm.
# Decimals (mm) each measurement reproduces to on another CPU, by condition (measured under CI's second
# configuration: clean outline fits moved by up to 0.008 mm, point clouds by 0.3 mm; under the tank
# condition the outline fit of the lamp-lit spheres fails or holds by the last bit, and moves by mm).
MODE_DIGITS_BY_CONDITION = {"clean": {"silhouette": 2, "point_cloud": 0}, "tank": {"silhouette": 0, "point_cloud": 0}}
MODE_DIGITS = MODE_DIGITS_BY_CONDITION["clean"]
# P_F, the range of the fit's ray (or point) distances, is its extremes: one digit fewer.


def composed(reading: Reading) -> bool:
    """A mono method's reading: each camera calibrated alone, placed in the rig by zhang's in-air stereo extrinsics."""
    return reading.method not in STEREO_CALIBRATED


def spherebar_calibrations(ctx: Context, sc: dict, held_out: str, desc: str,
                           readings: tuple[Reading, ...] = TABLE4_READINGS) -> dict:
    """{reading label: a rig Calibration} for the sphere bar: stereo methods as calibrated, mono methods composed.

    Every calibration runs with the reading's options and ``held_out`` (sun_ga with ctx.settings' GA
    generations, when they are set). Mono methods run on each
    camera's views alone (camera_subset) and are placed in the rig by zhang's in-air stereo
    calibration (bench.rig.spherebar.compose_rig).
    """
    from uwbench.bench.rig.spherebar import compose_rig

    obs = sc["obs"]
    cams = [c.name for c in sc["spec"].cameras]
    jobs = {}
    generations = ctx.settings.generations  # paper-quick: short GA runs, as its other tables
    for r in readings:
        opts = dict(r.options) | {"held_out": held_out} | ({"generations": generations} if r.method == "sun_ga" and generations else {})
        if composed(r):
            for cam in cams:
                p = write_observations(camera_subset(json.loads(Path(obs).read_text()), cam),
                                       ctx.root / "synthetic" / f"{Path(obs).parent.name}_{cam}.json")
                jobs[(r.label, cam)] = (r.method, p, opts)
        else:
            jobs[r.label] = (r.method, obs, opts)
    if any(composed(r) for r in readings):
        jobs["zhang_air"] = ("zhang", obs, {"set": "air"})
    runs = ctx.calibrate(jobs, desc)
    out = {}
    for r in readings:
        out[r.label] = compose_rig({c: runs[(r.label, c)] for c in cams}, runs["zhang_air"], r.method) if composed(r) else runs[r.label]
    return out


def detect_spherebar(sc: dict, modes=tuple(MODES)) -> tuple[dict, dict]:
    """({mode: the capture's calibration-independent detections}, {mode: wall s}): outlines, and for the point cloud
    the stereo matches on the spheres."""
    from uwbench.bench.rig.spherebar import detect_capture_outlines
    from uwbench.bench.rig.spherebar_points import detect_capture_matches

    t0 = time.perf_counter()
    outlines = detect_capture_outlines(sc["dir"])
    detected, wall = {"silhouette": outlines}, {"silhouette": time.perf_counter() - t0}
    if "point_cloud" in modes:
        t0 = time.perf_counter()
        detected["point_cloud"] = detect_capture_matches(sc["dir"], outlines)
        wall["point_cloud"] = time.perf_counter() - t0
    return {m: detected[m] for m in modes}, wall


def measure_spherebar(sc: dict, calibs: dict, scene_label: str, modes=("silhouette",),
                      detected: dict | None = None) -> tuple[dict, pd.DataFrame]:
    """Every calibration (plus the truth oracle) measures the capture's sphere bar in each mode: ({mode: {label:
    record}}, tidy rows; a point-cloud mode's rows in set "spherebar_points")."""
    from uwbench.bench.rig.spherebar import measure
    from uwbench.bench.rig.spherebar_points import measure_points

    detected = detected or detect_spherebar(sc, modes)[0]
    calibs = dict(calibs) | {"truth": truth_calibration(sc["truth"])}
    measure_fn = {"silhouette": measure, "point_cloud": measure_points}
    results, frames = {}, []
    for mode in modes:
        results[mode] = {}
        for m, c in calibs.items():
            if not c.converged:
                frames.append(pd.DataFrame([_row(m, scene_label, sphere_set(mode), "-", "all", "all", "sphere_postures_measured", 0)]))
                continue
            results[mode][m] = measure_fn[mode](c, detected[mode], scene=scene_label)
            frames.append(sphere_rows(results[mode][m], scene=scene_label, method=m))
    return results, pd.concat(frames, ignore_index=True)


def _rms(e) -> float:
    return float(np.sqrt(np.mean(np.square(e))))


def _posture_rows(result: dict) -> list[dict]:
    marks = "①②③④⑤⑥⑦⑧⑨⑩"
    rows = []
    for i, p in enumerate(result["postures"]):
        r = {"posture": marks[i] if i < len(marks) else str(i + 1)}
        if p.get("ok"):
            r.update({"d1": p["d1_mm"], "error d1": p["d1_error_mm"], "d2": p["d2_mm"], "error d2": p["d2_error_mm"],
                      "d_is": p["spacing_mm"], "error d_is": p["spacing_error_mm"], "P_F max": max(f["form_mm"] for f in p["fit"])})
        else:
            r["d1"] = f"not measured: {p.get('reason', '')}"
        if i < 10:
            r.update({"paper d1/error": f"{LIU_TABLE4['d1'][i]:.2f} / {LIU_TABLE4['d1_error'][i]:+.1f}",
                      "paper d2/error": f"{LIU_TABLE4['d2'][i]:.2f} / {LIU_TABLE4['d2_error'][i]:+.1f}",
                      "paper d_is/error": f"{LIU_TABLE4['d_is'][i]:.2f} / {LIU_TABLE4['d_is_error'][i]:+.1f}"})
        rows.append(r)
    ok = [p for p in result["postures"] if p.get("ok")]
    columns = ["posture", "d1", "error d1", "d2", "error d2", "d_is", "error d_is", "P_F max", "paper d1/error", "paper d2/error",
               "paper d_is/error"]
    for label, fn in (("SD (RMS, Liu's)", _rms), ("sample SD (n − 1)", lambda e: float(np.std(e, ddof=1)) if len(e) > 1 else None)):
        rows.append({"posture": label, "error d1": fn([p["d1_error_mm"] for p in ok]) if ok else None,
                     "error d2": fn([p["d2_error_mm"] for p in ok]) if ok else None,
                     "error d_is": fn([p["spacing_error_mm"] for p in ok]) if ok else None,
                     **({"paper d1/error": f"SD {LIU_TABLE4['sd']['d1']}", "paper d2/error": f"SD {LIU_TABLE4['sd']['d2']}",
                         "paper d_is/error": f"SD {LIU_TABLE4['sd']['d_is']}"} if label.startswith("SD (RMS") else {})})
    # The same columns in the same order whichever postures were measured (a first posture not measured
    # would otherwise put the paper's columns first).
    return [{c: r.get(c) for c in columns} for r in rows]


def _vdi_line(g: pd.Series, digits: int = 3) -> str:
    v = lambda k: g.get(k, float("nan"))  # noqa: E731
    return (f"VDI/VDE 2634-2: P_F (largest) {v('probing_form_mm'):.{max(digits - 1, 0)}f} mm, P_S (largest in magnitude) "
            f"{v('probing_size_mm'):+.{digits}f} mm, SD (sphere-spacing error: largest in magnitude over the postures) "
            f"{v('sphere_spacing_error_mm'):+.{digits}f} mm.")


def _how(label: str, readings: dict) -> str:
    if label == "truth":
        return "the truth oracle: the measurement chain's own floor"
    r = readings[label]
    kind = ("composed: its mono calibration of each camera + zhang's in-air stereo extrinsics" if composed(r)
            else "calibrated as a stereo rig")
    return f"{kind}; {r.what}" if r.what else kind


def liu_table4(ctx: Context, liu: dict, readings: tuple[Reading, ...] = TABLE4_READINGS) -> dict:
    """Liu's Table 4 regenerated: every reading measures the rendered ball bar in each of its postures, in both modes."""
    calibs = spherebar_calibrations(ctx, liu, HELD_OUT, "liu table 4 calibrations", readings)
    detected, detect_s = detect_spherebar(liu)
    measure_s = {}
    results, frames = {}, []
    for mode in MODES:
        t0 = time.perf_counter()
        res, df_mode = measure_spherebar(liu, calibs, liu["spec"].name, (mode,), detected)
        measure_s[mode] = time.perf_counter() - t0
        results.update(res)
        frames.append(df_mode)
    df = pd.concat(frames, ignore_index=True)
    bar = liu["truth"]["spherebar"]
    by_label = {r.label: r for r in readings}
    sections = []
    for mode, title in MODES.items():
        blocks = [f"# {title.capitalize()} ({mode})\n"]
        for m in list(calibs) + ["truth"]:
            if m not in results[mode]:
                blocks.append(f"## {m}\n\nnot measured: the calibration did not converge ({calibs[m].reason})\n")
                continue
            g = df[(df["method"] == m) & (df["view"] == "all") & (df["set"] == sphere_set(mode))].set_index("metric")["value"]
            digits = MODE_DIGITS_BY_CONDITION.get(ctx.condition, MODE_DIGITS_BY_CONDITION["tank"])[mode]
            blocks.append(f"## {m} ({_how(m, by_label)})\n\n"
                          + report.markdown_table(pd.DataFrame(_posture_rows(results[mode][m])), floatfmt=f".{digits}f",
                                                  formats={"P_F": f".{max(digits - 1, 0)}f"})
                          + "\n" + _vdi_line(g, digits) + "\n")
        sections.append("\n".join(blocks))
    from uwbench.bench.rig import spherebar_points as sp

    text = report.header(
        f"Liu et al. 2022, Table 4 — the ball bar under water, {len(bar['postures'])} postures, every method, two measurements"
        + condition_title(ctx),
        [
            condition_note(liu["spec"], ctx.condition),
            f"Scene `{liu['spec'].name}` (rendered): two spheres of {bar['diameters_mm'][0]:g} and {bar['diameters_mm'][1]:g} mm, "
            f"centres {bar['spacing_mm']:g} mm apart, bar centre {liu['spec'].sphere_bar.distance_mm[0]:g}–"
            f"{liu['spec'].sphere_bar.distance_mm[1]:g} mm from the rig, {len(bar['postures'])} seeded postures (seed "
            f"{liu['spec'].seed}, stream 2). The posture layout is this suite's own convention, not Liu's Fig. 14 and not a "
            "VDI/VDE 2634-2 conformance test. The spheres carry a seeded matte speckle (dark dots, albedo 0.55 on 1), the "
            "same images for both measurements (the speckle raises the outline fit's floor a little: docs/rendering.md); "
            "under tank conditions they are lit by the tank's lamps in front of its wall.",
            "Silhouette (bench.rig.spherebar, the same for every method): sub-pixel outline edges (derivative maximum of the "
            "image blurred with σ = 1 px, corrected for the edge's curvature), every edge pixel back-projected with the "
            "method's own `backproject`, sphere centre and radius by a robust fit of dist(C, ray) − R over the rays of both "
            "cameras. P_F: range of the outline rays' distances from the fitted sphere.",
            "Point cloud (bench.rig.spherebar_points, Liu's way; Liu fitted his scanner's clouds in Polyworks): SIFT seed "
            f"matches inside each sphere (mutual, ratio test {sp.RATIO:g}; refraction leaves no epipolar line to search), "
            f"dense Lucas-Kanade matches ({sp.TRACK_WINDOW_PX} px window) guided by them, each triangulated with the "
            f"method's own `triangulate`, the sphere by RANSAC ({sp.RANSAC_INLIER_MM:g} mm) and a soft-L1 fit of |X − C| − R. "
            "P_F: range of the inlier points' distances from the fitted sphere.",
            "Printed precision (mm): silhouette to "
            f"{10.0 ** -MODE_DIGITS_BY_CONDITION.get(ctx.condition, MODE_DIGITS_BY_CONDITION['tank'])['silhouette']:g}, point cloud to "
            f"{10.0 ** -MODE_DIGITS_BY_CONDITION.get(ctx.condition, MODE_DIGITS_BY_CONDITION['tank'])['point_cloud']:g}: what "
            "reproduces on another CPU (the matches and the outline edges move with the images' last bits; under the tank "
            "condition the outline fit of the lamp-lit spheres fails on some postures and not others, and a posture "
            "measured on one machine may be 'not measured' on another).",
            "Error = measured − true (mm). SD (RMS, Liu's): Liu's 'SD' is the RMS of his printed errors (0.85 / 0.65 / 1.23 "
            "→ 0.8 / 0.6 / 1.2), so the RMS is the comparable row; the sample SD (n − 1) is given beside it. VDI/VDE 2634-2's "
            "SD is not a standard deviation: it is the sphere-spacing error (measured − calibrated distance) of each posture "
            "(column error d_is), and its acceptance value the largest in magnitude (the VDI line). P_S: fitted − true diameter.",
            "Rows: the readings of bench.harness.paper_readings (STEREO_READINGS) and the truth oracle; sun_ga is not "
            "measured here: one GA run per camera is a random draw whose millimetres do not reproduce, and enough GA seeds "
            "for a stable median would cost minutes (Sun's tables show it over its seeds). Every calibration runs"
            f" with held_out = {HELD_OUT} (12 train / 4 held-out views). Stereo methods "
            f"({', '.join(STEREO_CALIBRATED)}; zhang on the underwater views) measure as calibrated; the mono methods are "
            "composed into a rig: each camera's mono calibration plus zhang's in-air stereo extrinsics, as a user of a mono "
            "method would use it on a stereo rig.",
            "Paper columns: Liu's Table 4 (a real ball bar, ~3 m). Wall time (every method's fit, calibrations excluded): "
            f"outline detection {detect_s['silhouette']:.1f} s + silhouette fits {measure_s['silhouette']:.1f} s; stereo "
            f"matches {detect_s['point_cloud']:.1f} s + point-cloud fits {measure_s['point_cloud']:.1f} s.",
        ],
    )
    report.write_text(ctx.out / "liu_table4.md", text + "\n".join(sections))
    report.write_text(ctx.out / "liu_table4_metrics.csv", df.to_csv(index=False))
    report.plot_spherebar_spacing(results["silhouette"], ctx.out / "liu_table4_spacing.png", "silhouette")
    report.plot_spherebar_spacing(results["point_cloud"], ctx.out / "liu_table4_spacing_points.png", "point cloud")
    return {"results": results, "metrics": df, "detect_s": detect_s, "measure_s": measure_s}
