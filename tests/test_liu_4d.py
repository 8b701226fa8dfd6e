"""liu_4d: 4D rays, the robust initial values, the refinement, the underwater rig, the glass equivalent."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.conftest import slow_reduced
from tests.synth import observations, spec_with
from uwbench.methods import base, flatport, liu_4d, liu_4d_linear


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)))


def test_4d_operators_equal_vector_snell():
    n = np.array([0.03, -0.02, 1.0])
    n /= np.linalg.norm(n)
    F = liu_4d_linear.refraction_frame(n)
    assert np.allclose(F.T @ F, np.eye(3)) and np.isclose(np.linalg.det(F), 1) and np.allclose(F[:, 2], n)
    rng = np.random.default_rng(0)
    d = rng.normal([0, 0, 1], [0.4, 0.3, 0], (200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    port = flatport.Port(tuple(n), 30.0, 0.0, 1.0, 1.5, 1.333)
    origin, water = flatport.rays_outside(d, port)
    L = liu_4d_linear.refract4d(liu_4d_linear.propagate(liu_4d_linear.ray4d(d @ F), 30.0), 1.0, 1.333)
    o_ref, w_ref = origin @ F, water @ F
    np.testing.assert_allclose(L[:, :2], o_ref[:, :2], atol=1e-9)  # position on the interface (z_ref = d0)
    np.testing.assert_allclose(L[:, 2:], w_ref[:, :2] / w_ref[:, 2:3], atol=1e-12)  # direction per unit along n


@pytest.fixture(scope="module", params=[(1.0, 40.0), (3.0, -100.0)])
def tilted(request):
    tilt, az = request.param
    truth, obs = observations(spec_with("liu2022-sim", tilt_deg=tilt, azimuth_deg=az))
    return truth, obs, liu_4d.calibrate(obs)


def test_noise_free_stereo_calibration(tilted):
    truth, obs, c = tilted
    assert c.converged, c.reason
    assert c.held_out == {"water": [12, 13, 14, 15]}  # Liu's protocol by default
    for cam, tc in zip(c.cameras, truth["cameras"]):
        init = c.extra["initial"][cam.name]
        assert angle_deg(init["normal"], tc["port"]["normal"]) < 1.0
        assert angle_deg(cam.port.normal, tc["port"]["normal"]) < 0.01
        assert abs(cam.port.d0_mm - tc["port"]["d0_mm"]) < 0.1
    baseline_true = np.linalg.norm(np.array(truth["cameras"][1]["rig_from_camera"]["t"]))
    assert abs(c.extra["baseline_mm"] - baseline_true) < 0.1
    assert c.residuals["held_out"]["reprojection_px"] < 0.01 and c.residuals["held_out"]["n_corners"] == 4 * 2 * 154


def test_triangulated_points_match_the_truth(tilted):
    truth, obs, c = tilted
    errs = []
    for k in (12, 13, 14, 15):  # held-out views
        v = truth["sets"]["water"][k]
        R, t = (np.array(v["camera_from_board"]["left"][key]) for key in ("R", "t"))
        X_true = base.Board(14, 11, 60.0).points() @ R.T + t  # rig frame = left camera
        X = c.triangulate({name: np.array(v["corners"][name]) for name in ("left", "right")})
        errs.append(np.linalg.norm(X - X_true, axis=1))
    assert np.concatenate(errs).max() < 0.01


def test_glass_is_absorbed_into_d0(record_property, capsys):
    truth, obs = observations(spec_with("liu2022-sim", tilt_deg=2.0, t_mm=8.0))
    c = liu_4d.calibrate(obs)
    assert c.converged, c.reason
    bias = [cam.port.d0_mm - tc["port"]["d0_mm"] for cam, tc in zip(c.cameras, truth["cameras"])]
    record_property("d0_bias_mm_with_8mm_glass", bias)
    with capsys.disabled():
        print(f"\nliu_4d with 8 mm glass (misspecified): d0 bias {bias[0]:+.2f} / {bias[1]:+.2f} mm (left/right), "
              f"held-out reprojection {c.residuals['held_out']['reprojection_px']:.4f} px")
    assert all(abs(b) > 0.5 for b in bias)
    for cam in c.cameras:  # the prior says t = 8 mm: the inner face the air layer implies is reported
        g = c.extra["glass_equivalent"][cam.name]
        assert g["t_mm"] == 8.0 and np.isclose(g["inner_face_d0_mm"], cam.port.d0_mm - g["coefficient"] * 8.0)


def _exact_air_rays(truth: dict, cam: str = "left"):
    """Every water view's air rays through the TRUE intrinsics, with the true poses: Eq. 25's data without calibration error."""
    tc = next(c for c in truth["cameras"] if c["name"] == cam)
    model = base.CameraModel(cam, tuple(tc["image_size"]), np.array(tc["K"]), np.array(tc["dist"]))
    return tc, [(model.backproject(np.array(v["corners"][cam]), "air")[1], np.array(v["camera_from_board"][cam]["R"]),
                 np.array(v["camera_from_board"][cam]["t"])) for v in truth["sets"]["water"]]


def test_glass_equivalent_air_layer_is_what_the_refinement_finds():
    # With exact intrinsics, Liu's glass-free refinement must land on d0 + c t, c from the rays alone.
    truth, _ = observations(spec_with("liu2022-sim", tilt_deg=1.0, azimuth_deg=40.0, d0_mm=5.0, t_mm=8.0, water=12))
    tc, views = _exact_air_rays(truth)
    n_true = np.array(tc["port"]["normal"])
    n, d0, _, sol = liu_4d.refine(views, base.Board(14, 11, 60.0).points(), n_true, 5.0, 1.0, 1.333)
    sin_air = np.sqrt(1 - np.concatenate([d @ n_true for d, _, _ in views]) ** 2)
    c = liu_4d.glass_coefficient(sin_air, 1.0, 1.49, 1.333)
    assert -0.3 < c < 0 and sol.status > 0
    assert abs(d0 - (5.0 + c * 8.0)) < 0.05  # a 1-mm error in the derivation's d0 shows; the paraxial rule (+5.4 mm) fails
    assert angle_deg(n, n_true) < 0.01


def test_refined_air_layer_stays_positive():
    # 0.5 mm of air and 10 mm of glass: the equivalent air layer is negative (0.5 + c 10 < 0), an unbounded d0 goes there.
    truth, _ = observations(spec_with("liu2022-sim", tilt_deg=1.0, d0_mm=0.5, t_mm=10.0, water=6))
    tc, views = _exact_air_rays(truth)
    n_true = np.array(tc["port"]["normal"])
    sin_air = np.sqrt(1 - np.concatenate([d @ n_true for d, _, _ in views]) ** 2)
    assert 0.5 + 10.0 * liu_4d.glass_coefficient(sin_air, 1.0, 1.49, 1.333) < 0
    _, d0, _, sol = liu_4d.refine(views, base.Board(14, 11, 60.0).points(), n_true, 30.0, 1.0, 1.333)
    assert 0 < d0 < 0.5 and np.all(np.isfinite(sol.fun))
    with pytest.raises(base.MethodError, match="d0 > 0"):
        liu_4d.refine(views, base.Board(14, 11, 60.0).points(), n_true, -1.0, 1.0, 1.333)


# --------------------------------------------------------------------------- noisy data, tilted ports

# Liu's hidden case: ports tilted 2°, sigma = 0.1 px corner noise, boards at 1.3-2.3 m. Liu's 60 mm board
# does not fit both views of this converging rig at 1.3 m; 40 mm squares do.
NOISY_SEEDS = (0, 1, 2, 3, 4)
SPLITS = ("last:4", "0,1,2,3", "4,5,6,7", "8,9,10,11")  # every view is in some training set, and held out once


def noisy_case(seed: int, water: int = 16):
    spec = spec_with("liu2022-sim", tilt_deg=2.0, azimuth_deg=70.0 * seed, seed=seed, water=water)
    spec = dataclasses.replace(spec, views=dataclasses.replace(spec.views, distance_mm=(1300.0, 2300.0)),
                               board=dataclasses.replace(spec.board, square_mm=40.0))
    return observations(spec, noise_px=0.1, seed=seed)


def check_noisy(truth, c):
    assert c.converged, c.reason
    for cam, tc in zip(c.cameras, truth["cameras"]):
        assert angle_deg(cam.port.normal, tc["port"]["normal"]) <= 0.2, cam.name
        assert cam.port.d0_mm > 0
    baseline_true = np.linalg.norm(np.array(truth["cameras"][1]["rig_from_camera"]["t"]))
    assert abs(c.extra["baseline_mm"] - baseline_true) <= 2.0


@pytest.fixture(scope="module")
def noisy0():
    truth, obs = noisy_case(0)
    return truth, obs, liu_4d.calibrate(obs)


def test_noisy_tilted_stereo_converges(noisy0):
    truth, obs, c = noisy0
    check_noisy(truth, c)
    assert c.extra["init"] == "one_view" and c.extra["initial"]["left"]["from_view"] == 0  # the paper's, by default
    assert c.extra["rig"] == "water" and c.extra["rig_solver"]["status"] > 0
    held = c.residuals["held_out"]["reprojection_px"]
    assert held < 0.14  # sigma 0.1 px: the held-out floor is 0.125 px (mean norm of the noise)


def test_one_image_with_an_infeasible_linear_d0_starts_from_the_bound(noisy0):
    # Views whose plain Eq. 17-19 solution has d0 <= 0 (the old code rejected them: "no rotation ...
    # with d0 > 0") are bounded to D0_MIN_MM, and the paper's one-image start from such a view
    # refines to the screened variant's result.
    truth, obs, c = noisy0
    screened = liu_4d.calibrate(obs, init="every_view")
    check_noisy(truth, screened)
    bounded = [cd for cd in screened.extra["candidates"]["left"] if cd["d0_bounded"]]
    assert bounded, "this case must contain views whose plain linear d0 is infeasible"
    assert all(cd["unbounded_d0_mm"] <= 0 and cd["d0_mm"] == liu_4d.D0_MIN_MM for cd in bounded)
    one = liu_4d.calibrate(obs, init="one_view", init_view=bounded[0]["view"])
    check_noisy(truth, one)
    assert one.extra["initial"]["left"]["d0_bounded"] and one.residuals["held_out"]["reprojection_px"] < 0.14
    for a, b in zip(one.cameras, screened.cameras):
        assert angle_deg(a.port.normal, b.port.normal) < 1e-3 and abs(a.port.d0_mm - b.port.d0_mm) < 1e-2


def test_the_screen_keeps_the_earliest_of_candidates_that_tie(noisy0):
    """Screen errors within SCREEN_TIE of the smallest are ties, so the choice does not hang on a last bit."""
    _, obs, _ = noisy0
    screened = liu_4d.calibrate(obs, init="every_view")
    for cam in ("left", "right"):
        cands = [cd for cd in screened.extra["candidates"][cam] if np.isfinite(cd["screen_reprojection_px"])]
        lowest = min(cd["screen_reprojection_px"] for cd in cands)
        ties = [cd["view"] for cd in cands if cd["screen_reprojection_px"] <= lowest * (1 + liu_4d.SCREEN_TIE)]
        argmin = min(cands, key=lambda cd: cd["screen_reprojection_px"])["view"]
        assert len(ties) > 1 and argmin != min(ties)  # this case has ties, and a bare argmin would pick another view
        assert screened.extra["initial"][cam]["from_view"] == min(ties)


@pytest.mark.slow
@pytest.mark.parametrize("seed", NOISY_SEEDS)
def test_noisy_tilted_stereo_converges_for_every_training_split(seed):
    truth, obs = noisy_case(seed)
    for split in SPLITS[:1] if slow_reduced() else SPLITS:
        check_noisy(truth, liu_4d.calibrate(obs, held_out=split))


def test_corner_noise_of_1px(record_property, capsys):
    truth, obs = observations(spec_with("liu2022-sim"), noise_px=1.0, seed=0)
    c = liu_4d.calibrate(obs)
    assert c.converged, c.reason
    held = c.residuals["held_out"]["reprojection_px"]
    record_property("held_out_mean_reprojection_px_sigma1px", held)
    with capsys.disabled():
        print(f"\nliu_4d, sigma = 1 px corner noise: held-out mean reprojection {held:.3f} px (Liu Table 1: 0.078)")
    # 2-D Gaussian corner noise of 1 px has mean norm sqrt(pi/2) = 1.25 px; a fit cannot undo held-out noise.
    assert 1.0 < held < 1.6


def test_too_few_views_for_the_protocol_is_a_clear_error():
    _, obs = observations(spec_with("liu2022-sim", water=4, air=4))
    with pytest.raises(base.OptionError, match="cannot hold out 4 of 4"):
        liu_4d.calibrate(obs)
    c = liu_4d.calibrate(obs, held_out="3")
    assert c.converged and c.held_out == {"water": [3]}


# --------------------------------------------------------------------------- a compact stereo housing

# housing-stereo-640: two 640x480 cameras 72 mm apart behind one window 5 mm (left) / 3.91 mm
# (right) in front of the lenses, 6 mm of glass, boards at 0.3-1 m. With sigma = 0.1 px of corner
# noise (seed 640) the plain linear d0 of view 0 is -1.0 mm (left) / -2.3 mm (right), and of other
# views down to -620 mm or up to +928 mm; liu_4d used to stop with "a point is not beyond the port's
# outer face" when a start that far off reached the boards.


def housing_case(noise_px: float, seed: int):
    from uwbench.scenes.spec import load_spec
    spec = dataclasses.replace(load_spec("housing-stereo-640"), seed=640 + seed)
    return observations(spec, noise_px=noise_px, seed=seed)


def test_thin_air_layer_housing_converges():
    truth, obs = housing_case(0.1, 0)
    c = liu_4d.calibrate(obs)  # the paper's one-image start
    assert c.converged, c.reason
    init = c.extra["initial"]
    assert all(init[cam]["unbounded_d0_mm"] < 0 and init[cam]["d0_mm"] == liu_4d.D0_MIN_MM for cam in ("left", "right"))
    # Measured (seeded): normal off by 1.26 / 0.66 deg, d0 5.22 / 0 mm (true 5 / 3.91, equivalent air
    # layers ~4.1 / 3.0 with the glass), held-out 0.235 px; refractive_ba: 0.06 / 0.05 deg, 0.118 px.
    for cam, tc in zip(c.cameras, truth["cameras"]):
        assert angle_deg(cam.port.normal, tc["port"]["normal"]) < 1.5, cam.name
    assert abs(c.cameras[0].port.d0_mm - 5.0) < 1.0
    assert c.cameras[1].port.d0_mm < liu_4d.D0_MIN_MM  # the right layer collapses: said, not hidden
    assert any("collapsed to zero (right" in w for w in c.extra["warnings"])
    assert c.residuals["held_out"]["reprojection_px"] < 0.25
    baseline_true = np.linalg.norm(np.array(truth["cameras"][1]["rig_from_camera"]["t"]))
    assert abs(c.extra["baseline_mm"] - baseline_true) < 1.0  # measured +0.40 mm
    screened = liu_4d.calibrate(obs, init="every_view")  # every start ends in the same minimum
    assert screened.converged, screened.reason
    for a, b in zip(c.cameras, screened.cameras):
        assert angle_deg(a.port.normal, b.port.normal) < 1e-3 and abs(a.port.d0_mm - b.port.d0_mm) < 1e-2


def test_a_start_that_reaches_the_board_is_handled():
    # An initial air layer deeper than the board: the start pose falls back to the pinhole PnP, the
    # initial reprojection is "cannot image" (None), and a refined layer there is an actionable error.
    truth, obs = housing_case(0.0, 0)
    tc = truth["cameras"][0]
    pts = base.Board(9, 6, 20.0).points()
    model = base.CameraModel("left", tuple(tc["image_size"]), np.array(tc["K"]), np.array(tc["dist"]),
                             flatport.Port(tuple(tc["port"]["normal"]), 2000.0, 0.0, 1.0, 1.5, 1.333))
    uv = np.array(truth["sets"]["water"][0]["corners"]["left"])
    R, t = liu_4d._start_pose(model, uv, pts)
    R_true, t_true = (np.array(truth["sets"]["water"][0]["camera_from_board"]["left"][k]) for k in ("R", "t"))
    # the air rays' pinhole PnP: measured 0.11 deg and 0.4 % of the distance off the truth
    assert angle_deg(R[:, 2], R_true[:, 2]) < 0.5 and np.linalg.norm(t - t_true) < 0.02 * np.linalg.norm(t_true)
    assert liu_4d._initial_reprojection(model, {0: uv}, [0], pts) is None
    with pytest.raises(base.MethodError, match=r"d0 = 2000.0 mm that reaches the board of view 0 .* try init=every_view"):
        liu_4d._check_feasible("left", model.port.normal_array, 2000.0, {0: (R_true, t_true)}, pts, 0, [0])


@pytest.mark.slow
@pytest.mark.parametrize("condition", ["clean", "tank"])
def test_rendered_housing_stereo_640(condition, tmp_path):
    # The rendered rig, detected: measured (one_view and every_view alike) clean: normal 0.104 /
    # 0.062 deg, d0 6.78 / 5.29 mm (true 5 / 3.91: the glass and the in-air intrinsics' bias,
    # docs/methods.md#liu_4d), baseline +0.01 mm, held-out 0.019 px; tank: 0.034 / 0.077 deg,
    # 7.68 / 8.49 mm, +0.07 mm, 0.096 px. refractive_ba: 0.002 / 0.004 deg, 0.015 px clean; 0.099 /
    # 0.059 deg, 0.090 px tank.
    from uwbench.bench.harness.conditions import condition_spec
    from uwbench.bench.rig.detect import detect_capture
    from uwbench.methods.observations import load_observations
    from uwbench.scenes.capture import render_capture

    if slow_reduced() and condition == "tank":
        pytest.skip("reduced: the clean rig only")
    spec = condition_spec("housing-stereo-640", condition)
    render_capture(spec, tmp_path, progress=False)
    detect_capture(tmp_path, progress=False)
    truth = __import__("json").loads((tmp_path / "truth.json").read_text())
    c = liu_4d.calibrate(load_observations(tmp_path / "observations.json"))
    assert c.converged, c.reason
    normal_max, d0_max, held_max = {"clean": (0.2, 2.5, 0.03), "tank": (0.2, 6.0, 0.12)}[condition]
    for cam, tc in zip(c.cameras, truth["cameras"]):
        assert angle_deg(cam.port.normal, tc["port"]["normal"]) < normal_max, cam.name
        assert 0 < cam.port.d0_mm - tc["port"]["d0_mm"] < d0_max, cam.name
    baseline_true = np.linalg.norm(np.array(truth["cameras"][1]["rig_from_camera"]["t"]))
    assert abs(c.extra["baseline_mm"] - baseline_true) < 0.2
    assert c.residuals["held_out"]["reprojection_px"] < held_max
