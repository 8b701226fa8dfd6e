"""liu_4d (issue 5): 4D rays, the linear initial values, the refinement, stereo triangulation."""

from __future__ import annotations

import numpy as np
import pytest

from methods import base, flatport, liu_4d
from tests.synth import observations, spec_with


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)))


def test_4d_operators_equal_vector_snell():
    n = np.array([0.03, -0.02, 1.0])
    n /= np.linalg.norm(n)
    F = liu_4d.refraction_frame(n)
    assert np.allclose(F.T @ F, np.eye(3)) and np.isclose(np.linalg.det(F), 1) and np.allclose(F[:, 2], n)
    rng = np.random.default_rng(0)
    d = rng.normal([0, 0, 1], [0.4, 0.3, 0], (200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    port = flatport.Port(tuple(n), 30.0, 0.0, 1.0, 1.5, 1.333)
    origin, water = flatport.rays_outside(d, port)
    L = liu_4d.refract4d(liu_4d.propagate(liu_4d.ray4d(d @ F), 30.0), 1.0, 1.333)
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
    # Glass of index 1.49 acts paraxially like 8 (1 - 1/1.49) ~ 2.6 mm less air; the estimate must move.
    assert all(abs(b) > 0.5 for b in bias)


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
