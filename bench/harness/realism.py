"""``uwbench run realism``: what each imaging effect does to the detected corners, against the truth.

For every effect (distance in turbid water, f-number, exposure, JPEG quality, laminate
glare under the lamps, background clutter, and the whole tank condition) and strength, a few water views of a preset are rendered with the effect
alone, through the spec's sensor, and detected with both OpenCV detectors (``classic``:
findChessboardCorners + cornerSubPix; ``sb``: findChessboardCornersSB). Per condition and detector:
- bias: the mean detected - true offset vector over all corners (its norm must stay <= 0.02 px
  for an effect that only spreads the corners);
- spread: the RMS of the offsets about that mean;
- oracle residual: the truth cameras' held-out residual, i.e. each view's pose re-estimated from
  the detected corners with the true cameras fixed, then the mean reprojection error (px), which
  is what a perfect calibrator would show on these images;
- detection rate: the fraction of images where the detector found the board (clutter can defeat it).

With chromatic dispersion the truth is the reference wavelength's (what the calibrators are told),
so ``bias_px`` is the bias dispersion causes, by design; ``bias_vs_bands_px`` is the same against
the response-weighted per-band corners (scenes.capture.expected_corners), the detectors' own bias,
which the 0.02 px limit holds for.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pandas as pd

DETECTORS = ("classic", "sb")
GLARE_LAMP_INTENSITY = 0.1  # two lamps: a white square 0.55 m away at ~0.5 of the white level (x exposure)
BIAS_LIMIT_PX = 0.02
# sun2024-tank's port is PMMA (n_glass 1.49): Abbe number V_d ~ 57 (n_d 1.491; Sultanova et al.
# 2009, Acta Phys. Pol. A 116, and acrylic datasheets give 57-58).
DISPERSION_GLASS_ABBE = 57.2
# The dispersion sweep's strength: the half-width (nm) of the spectrum the sensor integrates, as
# three bands at 550 -/+ it. 100 is a colour camera's blue / green / red channel peaks (450 / 550 /
# 650 nm, grey by BT.601); 50 a sensor behind a 500-600 nm band-pass; 25 a narrow green filter.
# Not the glass's Abbe number: behind a flat port the ray's direction in the water depends on
# n_air and n_water alone (Snell's invariant n sin(theta) holds across the parallel glass), so the
# glass only shifts it sideways by ~t tan(theta): at sun2024-tank's half resolution the 450 nm
# corners' mean distance from the 550 nm ones is 0.595 px with fused silica (V_d 67.8), 0.597
# with PMMA (57.2) and 0.613 with polycarbonate-like 30 (truth only, scenes.poses): the water's
# dispersion makes the lateral colour, and the spectral width sets how much of it the image holds.
DISPERSION_HALFWIDTHS_NM = (0.0, 25.0, 50.0, 100.0)
DISPERSION_REFERENCE_NM = 550.0


def dispersion_render(halfwidth_nm: float) -> dict:
    """[render] keys for dispersion over 550 -/+ ``halfwidth_nm`` (BT.601 weights, PMMA glass)."""
    from uwbench.scenes.dispersion import DEFAULT_BAND_WEIGHTS

    ref = DISPERSION_REFERENCE_NM
    return {"dispersion": True, "glass_abbe": DISPERSION_GLASS_ABBE, "reference_nm": ref,
            "bands_nm": (ref - halfwidth_nm, ref, ref + halfwidth_nm), "band_weights": DEFAULT_BAND_WEIGHTS}


def _truth_models(spec):
    from uwbench.methods.camera import CameraModel
    from uwbench.scenes.capture import _camera_truth

    return [CameraModel.from_dict(_camera_truth(c), f"{spec.name} camera {c.name}") for c in spec.cameras]


def measure_condition(spec, n_views: int, detectors=DETECTORS, views=None) -> list[dict]:
    """Render ``n_views`` water views of ``spec`` (sensor included), detect, compare with the truth.

    One row per detector: bias (x, y, norm), spread and the oracle's held-out residual, px.
    """
    from uwbench.bench.rig.detect import detect_corners
    from uwbench.methods.residuals import estimate_rig_pose
    from uwbench.scenes import dispersion
    from uwbench.scenes.poses import camera_from_board, sample_poses, true_corners, true_corners_by_band
    from uwbench.scenes.render import Renderer, apply_sensor

    poses = views if views is not None else sample_poses(spec, "water", max(n_views, spec.views.water))[:n_views]
    models = _truth_models(spec)
    board_pts = spec.board.corners_board
    offsets = {d: [] for d in detectors}
    band_offsets = {d: [] for d in detectors}
    weights = {dispersion.band_key(nm): w for nm, w in dispersion.bands(spec.render)}
    residuals = {d: [] for d in detectors}
    failed = dict.fromkeys(detectors, 0)
    renderers = {}
    for k, pose in enumerate(poses):
        found = {d: {} for d in detectors}
        for ci, cam in enumerate(spec.cameras):
            if ci not in renderers:
                renderers[ci] = Renderer.for_spec(spec, cam, "water")
            R, t = camera_from_board(spec, ci, pose)
            seed = [spec.seed, 0, k, ci]  # what render_capture uses for water view k
            img = renderers[ci].render(R, t, seed=int(np.random.SeedSequence(seed).generate_state(1)[0]))
            img = apply_sensor(img, spec.render, np.random.default_rng(seed)).astype(np.float32)
            truth = true_corners(spec, ci, "water", R, t)
            expected = dispersion.combined_corners(true_corners_by_band(spec, ci, "water", R, t), weights)
            for d in detectors:
                det = detect_corners(img, spec.board.cols, spec.board.rows, detector=d)
                found[d][cam.name] = det.corners
                if det.corners is None:
                    failed[d] += 1
                else:
                    offsets[d].append(det.corners - truth)
                    band_offsets[d].append(det.corners - expected)
        for d in detectors:
            if not any(v is not None for v in found[d].values()):
                continue
            est = estimate_rig_pose(models, found[d], board_pts, "water")
            for m in models:
                if found[d][m.name] is not None:
                    Rc, tc = est[m.name]
                    uv = m.project(board_pts @ Rc.T + tc, "water")
                    residuals[d].append(np.linalg.norm(uv - found[d][m.name], axis=1))
    rows = []
    for d in detectors:
        off = np.concatenate(offsets[d]) if offsets[d] else np.full((1, 2), np.nan)
        bias = off.mean(axis=0)
        band_off = np.concatenate(band_offsets[d]) if band_offsets[d] else np.full((1, 2), np.nan)
        res = np.concatenate(residuals[d]) if residuals[d] else np.array([np.nan])
        rows.append({
            "detector": d,
            "bias_x_px": float(bias[0]),
            "bias_y_px": float(bias[1]),
            "bias_px": float(np.linalg.norm(bias)),
            "bias_vs_bands_px": float(np.linalg.norm(band_off.mean(axis=0))),
            # Dispersion's lateral colour is radial: its mean vector partly cancels, its size does not.
            "mean_abs_offset_px": float(np.linalg.norm(off, axis=1).mean()),
            "spread_px": float(np.sqrt(np.mean(np.sum((off - bias) ** 2, axis=1)))),
            "oracle_residual_px": float(res.mean()),
            "failed_images": failed[d],
            "detection_rate": 1.0 - failed[d] / (len(poses) * len(spec.cameras)),
        })
    return rows


def with_effect(spec, render: dict | None = None, water=None, lights=None, **scene):
    """``spec`` with [render] keys replaced and its water / lamps (None: keep) and other scene fields (finish, background) set."""
    out = dataclasses.replace(spec, render=dataclasses.replace(spec.render, **(render or {})), **scene)
    if water is not None:
        out = dataclasses.replace(out, water=water)
    if lights is not None:
        out = dataclasses.replace(out, lights=tuple(lights))
    return out


def clean_of(spec):
    """The preset's geometry with every realism effect off (the clean condition)."""
    from uwbench.scenes.spec import REALISM_RENDER_DEFAULTS, RenderSpec

    d = RenderSpec()
    keep = {k: getattr(d, k) for k in ("noise", "full_well_e", "read_noise_e", "bit_depth", "psf_sigma_px", "edge_spp")}
    return dataclasses.replace(spec, water=None, lights=(), finish=None, background=None,
                               render=dataclasses.replace(spec.render, **REALISM_RENDER_DEFAULTS, **keep))


def effect_sweeps(tank_spec) -> dict[str, list[tuple[float, object]]]:
    """{effect: [(strength, spec)]}: each effect alone on the clean scene, at the tank's sensor noise where it needs one."""
    from uwbench.scenes.spec import BackgroundSpec, FinishSpec, LightSpec, WaterSpec

    clean = clean_of(tank_spec)
    r = tank_spec.render
    noisy = {"noise": True, "full_well_e": r.full_well_e, "gain": r.gain, "read_noise_e": r.read_noise_e,
             "dark_signal_e": r.dark_signal_e}
    w = tank_spec.water or WaterSpec(attenuation_per_m=0.4, scattering_per_m=0.22)
    # The glare sweep's lamps: the tank's where its board is lit, else the pair beside the housing
    # at the intensity that puts a white square at mid distance near the white level.
    lamps = tank_spec.lights if tank_spec.finish is not None else tuple(
        LightSpec((x, 0.0, 40.0), GLARE_LAMP_INTENSITY, beam_deg=60.0) for x in (150.0, -150.0))
    v = tank_spec.views
    x0, x1, y0, y1 = tank_spec.board.extent_mm
    background_mm = (tank_spec.background.distance_mm if tank_spec.background is not None
                     else 1.5 * (max(v.distance_levels_mm or v.distance_mm) * 1.03 + math.hypot(x1 - x0, y1 - y0)))
    return {
        # Turbidity: the tank water's coefficients times a factor (distance in the views is fixed by the preset).
        "turbidity_x_tank_water": [
            (f, with_effect(clean, noisy, water=dataclasses.replace(w, attenuation_per_m=w.attenuation_per_m * f,
                                                                    scattering_per_m=w.scattering_per_m * f),
                            lights=tank_spec.lights))
            for f in (0.0, 1.0, 3.0, 6.0)
        ],
        "aperture_mm": [(a, with_effect(clean, {"aperture_mm": a, "focus_mm": r.focus_mm, "edge_spp": 64})) for a in (0.0, 1.0, 2.0, 4.0)],
        "exposure": [(e, with_effect(clean, {**noisy, "exposure": e})) for e in (0.1, 0.3, 1.0, 1.5)],
        "jpeg_quality": [(q, with_effect(clean, {"bit_depth": 8, "jpeg_quality": q})) for q in (30, 60, 90, 100)],
        # Chromatic dispersion against the spectral width the camera integrates: three bands at
        # reference -/+ the half-width, BT.601-weighted, through the port's PMMA glass (0: one band,
        # the clean image). See DISPERSION_HALFWIDTHS_NM for why the width and not the glass.
        "dispersion_band_halfwidth_nm": [
            (h, clean if h == 0 else with_effect(clean, dispersion_render(h))) for h in DISPERSION_HALFWIDTHS_NM
        ],
        # Glare: the laminate's coat reflectance x specular (1: physical; under water only ~0.4 % at
        # normal incidence, the coat's index being close to the water's) under the lamps, in clear
        # water; 0 is the matte board under the same lamps (the shading gradient alone).
        "glare_specular": [(s, with_effect(clean, lights=lamps, finish=FinishSpec(kind="glossy", specular=s)))
                           for s in (0.0, 1.0, 10.0, 30.0)],
        # Clutter: a tiled wall behind an evenly lit board, its texture contrast 0 (plain) .. 1.
        "background_contrast": [(c, with_effect(clean, finish=FinishSpec(kind="diffuse", albedo=1.0, ambient=1.0),
                                                background=BackgroundSpec(kind="wall", distance_mm=background_mm, contrast=c)))
                                for c in (0.0, 0.5, 1.0)],
        "tank": [(0.0, clean), (1.0, tank_spec)],
    }


def run_effects(tank_spec, n_views: int, progress: bool = False) -> pd.DataFrame:
    rows = []
    sweeps = effect_sweeps(tank_spec)
    for effect, points in sweeps.items():
        for strength, spec in points:
            for row in measure_condition(spec, n_views):
                rows.append({"effect": effect, "strength": strength, **row})
            if progress:
                print(f"  {effect} = {strength:g} done", flush=True)
    return pd.DataFrame(rows)


def plot_effects(df: pd.DataFrame, path: Path) -> None:
    from uwbench.bench.harness.report import _plt, save_figure

    plt = _plt()
    effects = list(dict.fromkeys(df["effect"]))
    fig, axes = plt.subplots(3, len(effects), figsize=(3.2 * len(effects), 8.0), squeeze=False)
    for j, eff in enumerate(effects):
        sub = df[df["effect"] == eff]
        for i, (d, marker) in enumerate(zip(DETECTORS, "os")):
            s = sub[sub["detector"] == d].sort_values("strength")
            axes[0, j].plot(s["strength"], s["bias_px"], marker=marker, color=f"C{i}", label=d)
            axes[1, j].plot(s["strength"], s["spread_px"], marker=marker, color=f"C{i}", label=d)
            if not np.allclose(s["bias_vs_bands_px"], s["bias_px"], equal_nan=True):
                axes[0, j].plot(s["strength"], s["bias_vs_bands_px"], marker=marker, color=f"C{i}", ls=":", label=f"{d} vs band truth")
                # Lateral colour is radial, so its mean vector partly cancels: its size is what grows with the width.
                axes[0, j].plot(s["strength"], s["mean_abs_offset_px"], marker=marker, color=f"C{i}", ls="--", label=f"{d} mean |offset|")
            axes[2, j].plot(s["strength"], s["detection_rate"], marker=marker, color=f"C{i}", label=d)
        axes[0, j].axhline(BIAS_LIMIT_PX, color="grey", ls="--", lw=0.8)
        axes[0, j].set_title(eff, fontsize=9)
        axes[2, j].set_ylim(-0.05, 1.05)
        axes[2, j].set_xlabel(eff)
    axes[0, 0].set_ylabel("|mean offset| (bias), px")
    axes[1, 0].set_ylabel("spread (RMS about the mean), px")
    axes[2, 0].set_ylabel("detection rate")
    axes[0, 0].legend(fontsize=8)
    for j, eff in enumerate(effects):
        if eff.startswith("dispersion"):
            axes[0, j].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def dispersion_note(df: pd.DataFrame) -> str:
    """The report's sentence on dispersion: the bias it causes by design, and the detectors' own against the band truth."""
    sweep = df[df["effect"] == "dispersion_band_halfwidth_nm"].sort_values("strength")
    if sweep.empty:
        return ""
    parts = [f"{r.detector} at +-{r.strength:g} nm: mean |offset| {r.mean_abs_offset_px:.4f} px (bias {r.bias_px:.4f} px) "
             f"vs the 550 nm truth, bias {r.bias_vs_bands_px:.4f} px vs the band truth" for r in sweep.itertuples()]
    return ("Dispersion offsets the corners from the reference-wavelength truth the calibrators are told, by design "
            "(the port's lateral colour), growing with the spectral width the sensor integrates: " + "; ".join(parts) + ".")


REALISM_SCALE = 0.5  # the effects' figure: half resolution keeps `uwbench run realism` to minutes on 2 cores
REALISM_VIEWS = 3


def realism(ctx) -> pd.DataFrame:
    """``uwbench run realism``: the per-effect table and figure (sun2024-tank's effects, one at a time)."""
    from uwbench.bench.harness.report import header, markdown_table, write_text
    from uwbench.scenes.spec import load_spec, scaled

    tank = scaled(load_spec("sun2024-tank"), REALISM_SCALE)
    df = run_effects(tank, REALISM_VIEWS, progress=ctx.progress)
    df.to_csv(ctx.out / "realism.csv", index=False)
    plot_effects(df, ctx.out / "realism_effects.png")
    biased = df[df["bias_px"] > BIAS_LIMIT_PX]
    notes = [
        (f"sun2024-tank at scale {REALISM_SCALE:g}, {REALISM_VIEWS} water views per condition; each effect alone on the "
         "clean scene (turbidity and exposure with the tank's sensor noise)."),
        ("bias = |mean detected - true offset| over all corners (limit 0.02 px); spread = RMS about that mean; "
         "oracle = the true cameras' held-out residual (poses re-estimated from the detections, planar board model)."),
        ("glare_specular: a laminated board under the two lamps, x the coat's physical reflectance (0: the matte board "
         "under the same lamps, i.e. the lamps' shading gradient alone); background_contrast: a tiled wall behind an "
         "evenly lit board. Detection rate = images found / images."),
        "Conditions over the bias limit: " + (", ".join(f"{r.effect}={r.strength:g} ({r.detector}: {r.bias_px:.4f} px)"
                                                   for r in biased.itertuples()) or "none") + ".",
        dispersion_note(df),
    ]
    write_text(ctx.out / "realism.md", header("Imaging effects vs detected corners", notes) + markdown_table(df) + "\n")
    return df
