"""The ``ci`` experiment: small images, few views, every method; the numbers `uwbench regress` gates."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from uwbench.bench.harness import report
from uwbench.bench.harness.experiment_context import MONO_METHODS, STEREO_METHODS, Context
from uwbench.bench.harness.metrics import score
from uwbench.bench.harness.oracle import truth_calibration
from uwbench.bench.harness.paper_liu_table4 import measure_spherebar
from uwbench.bench.harness.pipeline import preset_spec as _spec
from uwbench.bench.harness.pipeline import (
    scene,
)
from uwbench.methods import available as available_methods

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
# The peer's row: AquaCal needs a shared-plane rig. Half resolution, 4 train + 2 held-out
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
    """The reduced sphere bar of the ci experiment: CI_SPHEREBAR_POSTURES postures of plain spheres.

    The gate measures the outline fit, whose floor the speckle raises (the truth at half scale: spacing
    mean |error| 0.027 -> 0.090 mm over these postures), and the gate is for the fit's regressions.
    """
    return dataclasses.replace(spec, sphere_bar=dataclasses.replace(spec.sphere_bar, postures=CI_SPHEREBAR_POSTURES,
                                                                    speckle=False))


def ci_specs() -> list:
    """The ci experiment's scenes: a tilted mono port at quarter size, Liu's stereo rig with its sphere
    bar and the shared-plane rig AquaCal needs, both at half size; few views each."""
    return [_spec("sun2024-tilted", scale=0.25, water=8, air=6),
            _ci_spherebar(_spec("liu2022-sim", scale=0.5, water=8, air=6)),
            _spec("aquacal-2cam", scale=0.5, water=6, air=4)]


def ci_scene_specs() -> list[tuple]:
    """(spec, methods) of every scene the ci experiment scores; the spec names are the baseline's scenes."""
    mono, stereo, peer = ci_specs()
    # Without the optional package its gated values are reported as not checked (bench.harness.regress), not run.
    return [(mono, MONO_METHODS), (stereo, STEREO_METHODS), (peer, [m for m in CI_PEER_METHODS if m in available_methods()])]


def ci(ctx: Context) -> pd.DataFrame:
    """Small images, few views, every method: the numbers `uwbench regress` compares (sun_ga: median of CI_GA_SEEDS)."""
    scenes = [(scene(ctx, spec), methods) for spec, methods in ci_scene_specs()]
    seeds = {"sun_ga": CI_GA_SEEDS}
    jobs = {}
    for sc, methods in scenes:
        for m in methods:
            opts = {"held_out": "last:2"} | ({"set": "water"} if m == "zhang" else {})
            for seed in seeds.get(m, (None,)):
                jobs[(sc["spec"].name, m, seed)] = (m, sc["obs"], opts | ({} if seed is None else {"seed": seed}))
    runs = ctx.calibrate(jobs, "ci calibrations")
    for (scene_name, m, seed), c in runs.items():
        for w in c.extra.get("warnings", []) or []:
            ctx.warnings.setdefault((scene_name, m), []).append(w if seed is None else f"seed {seed}: {w}")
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
