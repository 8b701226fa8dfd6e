import math

import numpy as np
import pandas as pd
import pytest

from uwbench.bench.harness import regress
from uwbench.bench.harness.experiments import gate_values
from uwbench.bench.harness.metrics import sphere_rows
from uwbench.bench.rig.spherebar import MeasureError, find_outlines, fit_sphere, measure_posture
from uwbench.methods.flatport import Port, backproject, project
from uwbench.scenes.spec import SpecError, load_spec, parse_spec, scaled
from uwbench.scenes.sphere_bar import fits, sample_postures

from .conftest import slow_reduced


def _cone_rays(origin, C, R, n=90):
    """Exact tangent rays from one point to a sphere (a pinhole camera's outline rays)."""
    axis = C - origin
    dist = np.linalg.norm(axis)
    axis /= dist
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    half = math.asin(R / dist)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    d = math.cos(half) * axis + math.sin(half) * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    return np.repeat(origin[None], n, axis=0), d


def test_fit_recovers_sphere_from_exact_central_tangent_rays():
    C, R = np.array([150.0, -80.0, 3000.0]), 75.065
    o1, d1 = _cone_rays(np.zeros(3), C, R)
    o2, d2 = _cone_rays(np.array([1100.0, 5.0, 250.0]), C, R)
    start = C + np.array([40.0, -25.0, 120.0])  # a start well off, as an ellipse-centre triangulation can be
    fit = fit_sphere(np.concatenate([o1, o2]), np.concatenate([d1, d2]), start)
    np.testing.assert_allclose(fit["centre"], C, atol=1e-7)
    assert abs(fit["radius"] - R) < 1e-8
    assert np.abs(fit["residuals"]).max() < 1e-8


def _refractive_tangent_rays(K, port, cam_from_rig, C_rig, R, n=48):
    """Outline rays through a flat port: per image direction, the pixel whose water ray grazes the sphere."""
    from scipy.optimize import brentq

    Rc, tc = cam_from_rig
    C = Rc @ C_rig + tc
    uv_c = project(C[None], K, np.zeros(5), port)[0]  # the centre's image lies inside the outline
    rig_R, rig_t = Rc.T, -Rc.T @ tc
    origins, dirs = [], []
    for phi in np.linspace(0, 2 * np.pi, n, endpoint=False):
        step = np.array([np.cos(phi), np.sin(phi)])

        def gap(s, step=step):
            o, d = backproject((uv_c + s * step)[None], K, np.zeros(5), port)
            w = C - o[0]
            return np.linalg.norm(w - (w @ d[0]) * d[0]) - R

        s = brentq(gap, 0.0, 400.0, xtol=1e-13)
        o, d = backproject((uv_c + s * step)[None], K, np.zeros(5), port)
        origins.append(o[0] @ rig_R.T + rig_t)
        dirs.append(d[0] @ rig_R.T)
    return np.array(origins), np.array(dirs)


def test_fit_recovers_sphere_from_exact_refractive_tangent_rays():
    from scipy.spatial.transform import Rotation

    K = np.array([[1450.0, 0, 1020.0], [0, 1450.0, 780.0], [0, 0, 1]])
    C, R = np.array([400.0, 120.0, 2900.0]), 75.065
    port_l = Port(normal=(0.0, -0.03, math.sqrt(1 - 0.03**2)), d0_mm=21.6, t_mm=8.0, n_glass=1.49, n_water=1.333)
    port_r = Port(normal=(0.005, 0.0, math.sqrt(1 - 0.005**2)), d0_mm=17.5, t_mm=8.0, n_glass=1.49, n_water=1.333)
    right = (Rotation.from_rotvec([0.0, 0.45, 0.0]).as_matrix(), np.array([-1147.0, 5.0, 258.0]))
    o1, d1 = _refractive_tangent_rays(K, port_l, (np.eye(3), np.zeros(3)), C, R)
    o2, d2 = _refractive_tangent_rays(K, port_r, right, C, R)
    assert np.ptp(np.linalg.norm(np.cross(o1[1:] - o1[0], d1[0]), axis=1)) > 0.1  # non-central: origins spread off the ray
    fit = fit_sphere(np.concatenate([o1, o2]), np.concatenate([d1, d2]), C + np.array([30.0, 20.0, -90.0]))
    np.testing.assert_allclose(fit["centre"], C, atol=1e-6)
    assert abs(fit["radius"] - R) < 1e-7


def _box_filtered_disc(r, centre, size=(180, 200), ss=16, level=0.85):
    """A uniform disc, box-filtered per pixel (ss x ss stratified samples in the pixels near its edge)."""
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w]
    d = np.hypot(xx - centre[0], yy - centre[1])
    img = (d < r).astype(float)
    ys, xs = np.nonzero(np.abs(d - r) < 1.5)
    off = (np.arange(ss) + 0.5) / ss - 0.5
    cover = np.zeros(len(ys))
    for ox in off:
        for oy in off:
            cover += np.hypot(xs + ox - centre[0], ys + oy - centre[1]) < r
    img[ys, xs] = cover / ss**2
    return img * level


def test_spline_coefficients_once_per_image_sample_as_map_coordinates_does():
    """The outline's profiles use the blurred image's spline coefficients, computed once per image:
    the same samples bit for bit as map_coordinates' own prefilter, inside and past the border."""
    import cv2
    from scipy.ndimage import map_coordinates

    from uwbench.bench.rig.spherebar import _SPLINE_PAD_PX, _spline_coefficients

    rng = np.random.default_rng(3)
    blurred = cv2.GaussianBlur(rng.random((120, 170)), (0, 0), 1.5)
    xy = np.c_[rng.uniform(-6, 176, 4000), rng.uniform(-6, 126, 4000)]
    plain = map_coordinates(blurred, [xy[:, 1], xy[:, 0]], order=3, mode="nearest")
    once = map_coordinates(_spline_coefficients(blurred), [xy[:, 1] + _SPLINE_PAD_PX, xy[:, 0] + _SPLINE_PAD_PX], order=3,
                           mode="nearest", prefilter=False)
    assert np.array_equal(plain, once)


@pytest.mark.parametrize("r", [30.0, 40.0])
def test_edge_detector_bias_is_corrected_on_box_filtered_discs(r):
    c = np.array([96.37, 88.71])
    img = _box_filtered_disc(r, c)
    raw = find_outlines(img, 1, curvature_correction=False)[0]
    fixed = find_outlines(img, 1)[0]
    bias_raw = np.linalg.norm(raw.edges - c, axis=1).mean() - r
    bias = np.linalg.norm(fixed.edges - c, axis=1).mean() - r
    # The blurred curved edge's derivative peak lies inside (~ s^2 / 2r); the correction removes most of it.
    assert bias_raw < -0.008
    assert abs(bias) < min(0.006, abs(bias_raw) / 2)
    assert np.linalg.norm(fixed.centre - c) < 0.02


def test_outline_detection_refuses_a_missing_sphere():
    img = _box_filtered_disc(30.0, (96.0, 88.0))
    with pytest.raises(MeasureError, match="found 1 sphere outline"):
        find_outlines(img, 2, "img.png")


def _spec_with_bar(**bar):
    import tomllib

    from uwbench.scenes.spec import PRESET_DIR

    data = tomllib.loads((PRESET_DIR / "liu2022-sim.toml").read_text())
    data["sphere_bar"].update(bar)
    return parse_spec(data)


def test_bar_that_cannot_fit_is_rejected_at_spec_time():
    # Liu's bar at 1.5 m: each sphere fits an image, but not the whole bar in both views of the toed-in rig.
    with pytest.raises(SpecError, match=r"sphere_bar\.distance_mm: at the near distance 1500 mm the bar .* does not fit"):
        _spec_with_bar(distance_mm=[1500.0, 3200.0])
    with pytest.raises(SpecError, match=r"sphere_bar\.diameters_mm: .* spans only"):
        _spec_with_bar(diameters_mm=[10.0, 10.0])
    with pytest.raises(SpecError, match=r"sphere_bar\.spacing_mm"):
        _spec_with_bar(spacing_mm=100.0)
    with pytest.raises(SpecError, match=r"sphere_bar: unknown key"):
        _spec_with_bar(postures_n=3)


def test_a_posture_whose_sphere_leaves_the_image_does_not_fit():
    spec = load_spec("liu2022-sim")
    p = sample_postures(spec)[0]
    assert fits(spec, p.centres, p.radii)
    # Moved sideways until the first sphere's outline crosses the left camera's image border.
    cam = spec.cameras[0]
    shift = np.array([1.0, 0.0, 0.0]) * (p.centres[0][2] * (cam.image_size[0] / cam.fx) / 1.333)
    assert not fits(spec, p.centres + shift, p.radii)
    # And a spec without a sphere bar keeps its resolved dict (and so its capture cache key) unchanged.
    assert "sphere_bar" not in load_spec("sun2024").to_dict()


@pytest.mark.slow
def test_measurement_on_a_render_with_the_truth_oracle_meets_the_floor(variant):
    """The whole chain (render, outlines, back-projection, fit) with the true cameras: the floor."""
    from uwbench.bench.harness.oracle import truth_cameras
    from uwbench.methods.calibration import Calibration
    from uwbench.scenes.capture import _camera_truth
    from uwbench.scenes.render import SphereRenderer

    scale, n = (0.5, 2) if slow_reduced() else (1.0, 4)
    spec = scaled(load_spec("liu2022-sim"), scale)
    postures = sample_postures(spec)[:n]
    truth_cams = truth_cameras({"cameras": [_camera_truth(c) for c in spec.cameras]})
    calib = Calibration("truth", {}, truth_cams, {})
    spacing, diam = [], []
    for p in postures:
        outlines = {}
        for cam in spec.cameras:
            R, t = cam.camera_from_rig
            img = SphereRenderer.for_spec(spec, cam).render_spheres(p.centres @ R.T + t, p.radii)
            outlines[cam.name] = find_outlines(img, 2, cam.name)
        m = measure_posture(calib, outlines, "water", p.centres)
        spacing.append(m["spacing_mm"] - np.linalg.norm(p.centres[1] - p.centres[0]))
        diam += [2 * s["radius"] - 2 * r for s, r in zip(m["spheres"], p.radii)]
    assert np.mean(np.abs(spacing)) <= 0.05, spacing
    assert np.mean(np.abs(diam)) <= 0.1, diam


def _result(spacing_errors, diameter_errors=0.01):
    """A spherebar result as bench.rig.spherebar.measure writes it, with the given errors."""
    posts = []
    for k, e in enumerate(spacing_errors):
        posts.append({"posture": k + 1, "ok": True, "d1_mm": 150.13 + diameter_errors, "d2_mm": 150.13 - diameter_errors,
                      "spacing_mm": 497.72 + e, "d1_error_mm": diameter_errors, "d2_error_mm": -diameter_errors,
                      "spacing_error_mm": e, "fit": [{"form_mm": 0.1}, {"form_mm": 0.2}]})
    return {"method": "refractive_ba", "postures": posts}


def test_sphere_metrics_and_the_gate_fails_if_the_spacing_error_regresses():
    good = sphere_rows(_result([0.02, -0.05, 0.03]), scene="liu", method="refractive_ba")
    g = good[good["view"] == "all"].set_index("metric")["value"]
    assert g["sphere_spacing_error_sd_mm"] == pytest.approx(np.std([0.02, -0.05, 0.03], ddof=1))
    assert g["sphere_spacing_error_rms_mm"] == pytest.approx(np.sqrt(np.mean(np.square([0.02, -0.05, 0.03]))))
    assert g["probing_form_mm"] == pytest.approx(0.2)
    # VDI/VDE 2634-2's SD is the spacing error per posture; its acceptance value the largest in magnitude.
    assert g["sphere_spacing_error_mm"] == pytest.approx(-0.05) and g["sphere_spacing_error_max_mm"] == pytest.approx(0.05)
    per_posture = good[(good["metric"] == "sphere_spacing_error_mm") & (good["view"] != "all")]["value"]
    assert per_posture.tolist() == pytest.approx([0.02, -0.05, 0.03])
    assert set(good["set"]) == {"spherebar"}
    points = sphere_rows(_result([0.02, -0.05, 0.03]) | {"measurement": {"mode": "point_cloud"}}, scene="liu")
    assert set(points["set"]) == {"spherebar_points"}
    conv = pd.DataFrame([{"method": "refractive_ba", "scene": "liu", "set": "-", "split": "-", "view": "all", "camera": "all",
                          "metric": "converged", "value": 1.0, "unit": "bool"}])
    base = regress.make_baseline(gate_values(pd.concat([conv, good])), {})
    gated = {b["metric"] for b in base["values"]}
    assert {"sphere_spacing_error_sd_mm", "sphere_spacing_error_mean_abs_mm"} <= gated
    bad_now = gate_values(pd.concat([conv, sphere_rows(_result([0.4, -0.5, 0.3]), scene="liu")]))
    bad, _ = regress.compare(bad_now, base)
    assert {b["metric"] for b in bad} >= {"sphere_spacing_error_sd_mm", "sphere_spacing_error_mean_abs_mm"}
    same, _ = regress.compare(gate_values(pd.concat([conv, good])), base)
    assert same == []


def test_measure_cli_refuses_bad_arguments(tmp_path, capsys):
    from uwbench.bench.cli import main

    assert main(["measure", str(tmp_path / "none"), "--calibration", "truth"]) == 2
    assert main(["measure", str(tmp_path), "--calibration", str(tmp_path / "missing.json")]) == 2
    assert main(["measure", str(tmp_path), "--calibration", "truth", "--mode", "surface"]) == 2
    capsys.readouterr()
    # A folder that is not a rendered capture (no truth.json for --calibration truth) is a data error
    # (exit 1), named.
    assert main(["measure", str(tmp_path), "--calibration", "truth"]) == 1
    err = capsys.readouterr().err
    assert f"{tmp_path}: no truth.json" in err and len(err.strip().splitlines()) == 1, err


def test_table4_side_by_side_names_each_statistic_per_measurement():
    from uwbench.bench.harness.paper_index import _spherebar_side_by_side

    sil = sphere_rows(_result([0.02, -0.05, 0.03]), scene="liu", method="zhang")
    pts = sphere_rows(_result([0.4, -1.0, 0.3]) | {"measurement": {"mode": "point_cloud"}}, scene="liu", method="zhang")
    bar = _spherebar_side_by_side({"clean": {"table4": {"metrics": pd.concat([sil, pts], ignore_index=True)}}})
    rows = bar.set_index("measurement")
    assert list(rows.index) == ["silhouette", "point_cloud"]
    assert rows.loc["silhouette", "spacing largest |error| (VDI/VDE 2634-2 SD) (clean)"] == pytest.approx(0.05)
    assert rows.loc["point_cloud", "spacing largest |error| (VDI/VDE 2634-2 SD) (clean)"] == pytest.approx(1.0)
    assert rows.loc["point_cloud", "spacing RMS (Liu's SD) (clean)"] == pytest.approx(np.sqrt(np.mean(np.square([0.4, -1.0, 0.3]))))
    assert rows.loc["point_cloud", "spacing sample SD (n − 1) (clean)"] == pytest.approx(np.std([0.4, -1.0, 0.3], ddof=1))


def test_table4_rows_give_liu_rms_and_the_sample_sd_apart():
    from uwbench.bench.harness.paper_liu_table4 import LIU_TABLE4, _posture_rows

    errors = [0.4, -1.0, 0.3]
    rows = {r["posture"]: r for r in _posture_rows(_result(errors))}
    assert rows["SD (RMS, Liu's)"]["error d_is"] == pytest.approx(np.sqrt(np.mean(np.square(errors))))
    assert rows["sample SD (n − 1)"]["error d_is"] == pytest.approx(np.std(errors, ddof=1))
    assert rows["①"]["error d_is"] == pytest.approx(0.4) and rows["③"]["error d_is"] == pytest.approx(0.3)
    # Liu's printed SD is the RMS of his printed errors, not their sample SD.
    assert round(np.sqrt(np.mean(np.square(LIU_TABLE4["d_is_error"]))), 1) == LIU_TABLE4["sd"]["d_is"]
    assert round(float(np.std(LIU_TABLE4["d_is_error"], ddof=1)), 1) != LIU_TABLE4["sd"]["d_is"]


def test_an_outline_whose_edges_failed_leaves_its_posture_unmeasured():
    """find_outlines keeps a failed outline's blob ellipse (the point cloud's region) and the reason, and the outline
    fit of its posture refuses it (tests/test_spherebar_points.py: a real tank render where the edges run off)."""
    img = _box_filtered_disc(40.0, (100.0, 90.0))
    ok = find_outlines(img, 1, "img")[0]
    assert ok.failure == "" and abs(np.mean(ok.axes) - 40.0) < 0.05
    failed = type(ok)(np.zeros((0, 2)), ok.centre, ok.axes, ok.angle_rad, failure="img: the outline's edges left the blob")
    with pytest.raises(MeasureError, match="img: the outline's edges left the blob"):
        measure_posture(None, {"left": [failed, ok], "right": [ok, ok]}, "water")
    with pytest.raises(MeasureError, match="no bright sphere"):
        measure_posture(None, {"left": "left.png: no bright sphere", "right": [ok, ok]}, "water")
