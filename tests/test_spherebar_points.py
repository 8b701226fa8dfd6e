"""The ball bar measured from stereo point clouds (bench.rig.spherebar_points): the fit, the matcher and a real render."""

import copy

import numpy as np
import pytest

from uwbench.bench.rig import spherebar_points as sp
from uwbench.bench.rig.spherebar import MeasureError, find_outlines, measure_posture


def _cap_points(C, R, n, half_angle_deg, rng):
    """n points uniform on the cap of a sphere facing -z (towards a camera at the origin)."""
    cos_min = np.cos(np.radians(half_angle_deg))
    z = rng.uniform(cos_min, 1.0, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    s = np.sqrt(1 - z * z)
    return C + R * np.stack([s * np.cos(phi), s * np.sin(phi), -z], axis=1)


def test_algebraic_sphere_is_exact_on_exact_points():
    rng = np.random.default_rng(0)
    C, R = np.array([120.0, -40.0, 3000.0]), 75.065
    X = _cap_points(C, R, 30, 50.0, rng)
    c, r = sp.algebraic_sphere(X)
    assert np.linalg.norm(c - C) < 1e-6 and abs(r - R) < 1e-6


def test_robust_fit_recovers_a_sphere_from_a_noisy_cap_with_mismatches():
    rng = np.random.default_rng(1)
    C, R = np.array([-300.0, 80.0, 2900.0]), 75.065
    X = _cap_points(C, R, 400, 60.0, rng) + rng.normal(0.0, 0.2, (400, 3))
    # 10 % mismatches: points 10-200 mm off the sphere, nearer the cameras or beyond it.
    bad = rng.choice(400, 40, replace=False)
    X[bad] += (X[bad] - C) / R * rng.choice([-1.0, 1.0], (40, 1)) * rng.uniform(10.0, 60.0, (40, 1))
    fit = sp.fit_sphere_points(X)
    # A 60-degree cap couples the radius with the centre's depth: 0.2 mm noise leaves ~0.2 mm of each.
    assert np.linalg.norm(fit["centre"] - C) < 0.5, fit["centre"] - C
    assert abs(fit["radius"] - R) < 0.5, fit["radius"] - R
    assert fit["counts"] == {"points": 400, "inliers": 360}
    # A plain least-squares fit on the same points is pulled far off: the robust steps do the work.
    c_ls, r_ls = sp.algebraic_sphere(X)
    assert abs(r_ls - R) > 1.0
    with pytest.raises(MeasureError, match="matched points"):
        sp.fit_sphere_points(X[:5])


def test_mutual_ratio_matches_keeps_distinct_mutual_pairs_only():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(20, 128))
    perm = rng.permutation(20)
    b = a[perm] + rng.normal(0.0, 0.01, (20, 128))
    b[0] = b[1] + rng.normal(0.0, 0.001, 128)  # b's 0 and 1 nearly alike: the ratio test drops both
    m = sp.mutual_ratio_matches(a, b)
    got = {int(i): int(j) for i, j in m}
    want = {int(perm[j]): j for j in range(20) if j not in (0, 1)}
    assert got == want


def test_quadratic_map_is_recovered_despite_mismatched_seeds():
    rng = np.random.default_rng(3)
    ua = rng.uniform(900, 1000, (60, 2))
    x, y = ua[:, 0] - 950, ua[:, 1] - 950
    ub = np.stack([1010 + 0.93 * x + 0.02 * y + 1e-4 * x * x, 700 + 0.98 * y - 0.03 * x + 2e-4 * x * y], axis=1)
    wrong = ub.copy()
    wrong[:6] += rng.uniform(15, 40, (6, 2))
    model, keep = sp.fit_quadratic_map(ua, wrong)
    assert not keep[:6].any() and keep[6:].all()
    assert np.abs(sp.apply_quadratic_map(model, ua) - ub).max() < 1e-6


@pytest.fixture(scope="module")
def rendered_posture(variant):
    """One liu2022-sim posture rendered (textured spheres) in both cameras, with the truth's calibration."""
    from uwbench.bench.harness.oracle import truth_cameras
    from uwbench.methods.calibration import Calibration
    from uwbench.scenes.capture import _camera_truth
    from uwbench.scenes.render import SphereRenderer
    from uwbench.scenes.spec import load_spec
    from uwbench.scenes.sphere_bar import sample_postures

    spec = load_spec("liu2022-sim")
    p = sample_postures(spec)[0]
    images = {}
    for cam in spec.cameras:
        R, t = cam.camera_from_rig
        images[cam.name] = SphereRenderer.for_spec(spec, cam).render_spheres(p.centres @ R.T + t, p.radii)
    truth = Calibration("truth", {}, truth_cameras({"cameras": [_camera_truth(c) for c in spec.cameras]}), {})
    outlines = {c: find_outlines(img, 2, c) for c, img in images.items()}
    return {"posture": p, "images": images, "outlines": outlines, "truth": truth}


def test_truth_point_cloud_lies_on_the_true_spheres_of_a_render(rendered_posture):
    """The whole point chain on real renders with the true rays: the points on the true spheres, the bar measured."""
    p, truth = rendered_posture["posture"], rendered_posture["truth"]
    matches = sp.stereo_matches(rendered_posture["images"], rendered_posture["outlines"])
    assert min(matches["seeds"]) >= sp.MIN_SEEDS
    clouds = sp.sphere_points(truth, matches)
    for X in clouds:
        assert len(X) >= 100
        r = np.min([np.abs(np.linalg.norm(X - c, axis=1) - rad) for c, rad in zip(p.centres, p.radii)], axis=0)
        # Bound: half of the points within 0.15 mm of the true sphere, 90 % within 0.5 mm (measured 0.1 / 0.3).
        assert np.median(r) < 0.15 and np.percentile(r, 90) < 0.5, (np.median(r), np.percentile(r, 90))
    m = sp.measure_posture_points(truth, matches, "water", p.centres)
    s_true = float(np.linalg.norm(p.centres[1] - p.centres[0]))
    # The point chain's own floor (measured: spacing -0.08 mm, diameters -0.5 / -0.6 mm; lucas-kanade
    # windows average over the curved surface, see spherebar_points.TRACK_WINDOW_PX).
    assert abs(m["spacing_mm"] - s_true) < 0.3
    for s, rad in zip(m["spheres"], p.radii):
        assert abs(2 * s["radius"] - 2 * rad) < 1.5


def test_a_wrong_calibration_measures_a_wrong_spacing_from_the_points(rendered_posture):
    p, truth = rendered_posture["posture"], rendered_posture["truth"]
    matches = sp.stereo_matches(rendered_posture["images"], rendered_posture["outlines"])
    wrong = copy.deepcopy(truth)
    R, t = wrong.camera("right").rig_from_camera
    wrong.camera("right").rig_from_camera = (R, np.asarray(t) * 1.02)  # a baseline 2 % long
    s_true = float(np.linalg.norm(p.centres[1] - p.centres[0]))
    err_true = sp.measure_posture_points(truth, matches, "water", p.centres)["spacing_mm"] - s_true
    err_wrong = sp.measure_posture_points(wrong, matches, "water", p.centres)["spacing_mm"] - s_true
    assert abs(err_wrong) > 5.0 and abs(err_wrong) > 20 * abs(err_true), (err_true, err_wrong)


def test_the_outline_fit_still_meets_its_floor_on_the_textured_render(rendered_posture):
    """The speckle is inside the outline: the silhouette mode measures the same images."""
    p = rendered_posture["posture"]
    m = measure_posture(rendered_posture["truth"], rendered_posture["outlines"], "water", p.centres)
    assert abs(m["spacing_mm"] - np.linalg.norm(p.centres[1] - p.centres[0])) < 0.1
    for s, rad in zip(m["spheres"], p.radii):
        assert abs(2 * s["radius"] - 2 * rad) < 0.15


def _lit_tank_spec(noise: bool):
    """liu2022-sim under its tank conditions; without noise: clear water, no sensor effects (the shading alone)."""
    import dataclasses

    from uwbench.bench.harness.conditions import condition_spec

    spec = condition_spec("liu2022-sim", "tank")
    if noise:
        return spec
    render = dataclasses.replace(spec.render, noise=False, gamma=1.0, bit_depth=16, jpeg_quality=0, vignetting=0.0,
                                 aperture_mm=0.0, psf_sigma_px=0.0)
    return dataclasses.replace(spec, render=render, water=None, background=None)


def test_lamp_lit_spheres_are_lambertian_in_clear_water(variant):
    """A tank's spheres are lit by its lamps, not emitters: the rendered radiance is albedo / pi x the lamps' irradiance.

    Expected per pixel from the truth's own ray (port refraction included) hitting the true sphere:
    sum over lamps of intensity pi 1e6 / r^2 x cos(incidence), in white-radiance units. The ratio of
    image to expected is the albedo there: 1 on the sphere's white, 0.55 in its dots.
    """
    from uwbench.bench.harness.oracle import truth_cameras
    from uwbench.scenes.capture import _camera_truth
    from uwbench.scenes.render import SphereRenderer
    from uwbench.scenes.render_textures import _SPHERE_DOT_ALBEDO
    from uwbench.scenes.sphere_bar import sample_postures

    spec = _lit_tank_spec(noise=False)
    p = sample_postures(spec)[0]
    cam = spec.cameras[0]  # the rig frame is the left camera's
    renderer = SphereRenderer.for_spec(spec, cam)
    img = renderer.render_spheres(p.centres, p.radii).astype(np.float64)
    truth_cam = truth_cameras({"cameras": [_camera_truth(cam)]})[0]
    v, u = np.nonzero(img > 0)
    o, d = truth_cam.backproject(np.stack([u, v], 1).astype(float), "water")
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    expected = np.zeros(len(u))
    hit = np.zeros(len(u), bool)
    for C, R in zip(p.centres, p.radii):
        w = o - C
        b = np.einsum("ij,ij->i", w, d)
        disc = b * b - (np.einsum("ij,ij->i", w, w) - R * R)
        ok = (disc > 0) & ~hit
        s = -b - np.sqrt(np.where(ok, disc, 0.0))
        X = o + s[:, None] * d
        n = (X - C) / R
        E = np.zeros(len(u))
        for lamp in spec.lights:
            to_lamp = np.asarray(lamp.position_mm) - X
            r = np.linalg.norm(to_lamp, axis=1)
            E += lamp.intensity * np.pi * 1e6 / r**2 * np.maximum(np.einsum("ij,ij->i", n, to_lamp / r[:, None]), 0.0)
        expected = np.where(ok, E / np.pi * spec.render.white_level, expected)
        hit |= ok
    # Pixels well inside a sphere, away from the outline (mixed pixels) and the lamps' terminator.
    flat = hit & (expected > 0.2 * expected.max())
    ratio = img[v, u][flat] / expected[flat]
    near_white, near_dot = np.abs(ratio - 1.0) < 0.03, np.abs(ratio - _SPHERE_DOT_ALBEDO) < 0.03
    assert near_white.mean() > 0.5 and near_dot.mean() > 0.1, (near_white.mean(), near_dot.mean())
    # The rest are the dots' edges, mixed pixels between the two albedos (measured: 17 %).
    assert (near_white | near_dot).mean() > 0.75
    assert abs(np.median(ratio[near_white]) - 1.0) < 0.005 and abs(np.median(ratio[near_dot]) - _SPHERE_DOT_ALBEDO) < 0.005


@pytest.mark.slow  # ~12 s: two full-size tank renders
def test_truth_point_cloud_measures_the_bar_under_tank_conditions(variant, tmp_path):
    """The tank's images (noise, JPEG, defocus, water, lamps, the wall), posture 2: the outline fit refuses it (one
    sphere's edges run off to the wall's tiles where its limb fades), the point chain with the true rays measures it
    (measured on postures 1-3: spacing -1.6, +0.8, +0.8 mm)."""
    from uwbench.bench.harness.oracle import truth_cameras
    from uwbench.bench.rig.capture_files import read_linear
    from uwbench.methods.calibration import Calibration
    from uwbench.scenes.capture import _camera_truth, _encode_png
    from uwbench.scenes.render import SphereRenderer
    from uwbench.scenes.render_sensor import apply_sensor
    from uwbench.scenes.sphere_bar import sample_postures

    spec = _lit_tank_spec(noise=True)
    p = sample_postures(spec)[1]
    images = {}
    for cam in spec.cameras:
        R, t = cam.camera_from_rig
        img = SphereRenderer.for_spec(spec, cam).render_spheres(p.centres @ R.T + t, p.radii)
        img = apply_sensor(img, spec.render, np.random.default_rng([1, 7]))
        (tmp_path / f"{cam.name}.png").write_bytes(_encode_png(img, spec.render.bit_depth))
        images[cam.name] = read_linear(tmp_path / f"{cam.name}.png")
    truth = Calibration("truth", {}, truth_cameras({"cameras": [_camera_truth(c) for c in spec.cameras]}), {})
    outlines = {c: find_outlines(img, 2, c) for c, img in images.items()}
    with pytest.raises(MeasureError, match="left the blob"):
        measure_posture(truth, outlines, "water", p.centres)
    matches = sp.stereo_matches(images, outlines)
    m = sp.measure_posture_points(truth, matches, "water", p.centres)
    assert abs(m["spacing_mm"] - np.linalg.norm(p.centres[1] - p.centres[0])) < 2.5
    for X in sp.sphere_points(truth, matches):
        r = np.min([np.abs(np.linalg.norm(X - c, axis=1) - rad) for c, rad in zip(p.centres, p.radii)], axis=0)
        assert np.median(r) < 1.5, np.median(r)  # 8-bit noise at ~0.3 of full scale (measured: up to 1.06 mm)

