"""Exact derivatives of the flat-port projection and the Schur-complement bundle adjustment."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from tests.synth import observations, spec_with
from uwbench.methods import flatport, numerics, refractive_ba
from uwbench.methods.base import load_observations


def central_differences(fun, x0: np.ndarray, steps) -> np.ndarray:
    """d fun / d x (..., len(x0)) by central differences, one step per coordinate."""
    cols = []
    for i, h in enumerate(np.broadcast_to(steps, x0.shape)):
        e = np.zeros_like(x0)
        e[i] = h
        cols.append((fun(x0 + e) - fun(x0 - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def assert_derivative(analytic: np.ndarray, numeric: np.ndarray, rtol: float = 1e-6):
    """Each column within rtol of its own largest entry (a column's scale is its parameter's unit)."""
    a = analytic.reshape(-1, analytic.shape[-1])
    n = numeric.reshape(-1, numeric.shape[-1])
    scale = np.abs(n).max(axis=0)
    assert np.all(scale > 0)
    err = np.abs(a - n).max(axis=0) / scale
    assert err.max() < rtol, err


# A tilted thick port, distortion in every term.
NORMAL = np.array([0.08, -0.05, 1.0]) / np.linalg.norm([0.08, -0.05, 1.0])
K = np.array([[1371.0, 0.0, 961.2], [0.0, 1368.0, 538.7], [0.0, 0.0, 1.0]])
DIST = np.array([-0.06, 0.02, 0.0008, -0.0005, 0.001])
POINTS = np.random.default_rng(0).uniform([-250, -140, 350], [250, 140, 900], (40, 3))


@pytest.mark.parametrize("medium", ["water", "air"])
def test_projection_derivatives_match_central_differences(medium):
    port = flatport.Port(tuple(NORMAL), 18.0, 9.0, 1.0, 1.52, 1.34).outside(medium)
    J = flatport.project_with_jacobian(POINTS, K, DIST, port)
    assert np.array_equal(J.uv, flatport.project(POINTS, K, DIST, port))

    point = np.stack([central_differences(lambda x: flatport.project(x[None], K, DIST, port)[0], X, 1e-4) for X in POINTS])
    assert_derivative(J.d_point, point)

    def on_chart(ab):
        n = flatport.unit_normal_from_chart(NORMAL, ab)
        return flatport.project(POINTS, K, DIST, flatport.Port(tuple(n), port.d0_mm, port.t_mm, port.n_air, port.n_glass, port.n_water))

    n, dn_dab = flatport.unit_normal_chart_jacobian(NORMAL, np.zeros(2))
    np.testing.assert_allclose(n, NORMAL, atol=1e-15)
    assert_derivative(J.d_normal @ dn_dab, central_differences(on_chart, np.zeros(2), 1e-6))

    def port_values(q):
        return flatport.project(POINTS, K, DIST, flatport.Port(tuple(NORMAL), q[0], q[1], port.n_air, port.n_glass, q[2]))

    if medium == "water":
        q0 = np.array([port.d0_mm, port.t_mm, port.n_water])
        assert_derivative(J.d_port, central_differences(port_values, q0, 1e-5))
    else:
        # Outside index = n_air = 1 (no index below it to difference towards); and with the same
        # index on both sides of the glass the d0 layer and the outside share one angle: d0 drops out.
        numeric = central_differences(lambda q: port_values(np.r_[q, port.n_water]), np.array([port.d0_mm, port.t_mm]), 1e-5)
        assert np.abs(J.d_port[..., 0]).max() < 1e-9 and np.abs(numeric[..., 0]).max() < 1e-6
        assert_derivative(J.d_port[..., 1:2], numeric[..., 1:])

    def intrinsics(k):
        return flatport.project(POINTS, np.array([[k[0], 0, k[2]], [0, k[1], k[3]], [0, 0, 1]]), DIST, port)

    assert_derivative(J.d_K, central_differences(intrinsics, np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]), 1e-3))
    assert_derivative(J.d_dist, central_differences(lambda d: flatport.project(POINTS, K, d, port), DIST, 1e-6))


def test_pinhole_derivatives_match_central_differences():
    J = flatport.project_with_jacobian(POINTS, K, DIST)
    assert J.d_normal is None and J.d_port is None
    point = np.stack([central_differences(lambda x: flatport.project(x[None], K, DIST)[0], X, 1e-4) for X in POINTS])
    assert_derivative(J.d_point, point)


@pytest.mark.parametrize("angle", [0.0, 1e-7, 3e-3, 0.7, 2.9])
def test_rotvec_left_jacobian(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    w, p = angle * axis, np.array([120.0, -40.0, 15.0])
    analytic = -numerics.skew(Rotation.from_rotvec(w).as_matrix() @ p) @ numerics.rotvec_left_jacobian(w)
    numeric = central_differences(lambda v: Rotation.from_rotvec(v).as_matrix() @ p, w, 1e-6)
    np.testing.assert_allclose(analytic, numeric, atol=1e-7 * np.abs(numeric).max())


def _stereo_problem(free: set[str], noise_px: float = 0.2, water: int = 3, air: int = 3):
    """A tilted thick-port stereo rig's bundle adjustment at its starting point."""
    spec = spec_with("liu2022-sim", tilt_deg=3.0, azimuth_deg=40.0, t_mm=8.0, water=water, air=air)
    obs = load_observations(observations(spec, noise_px, 3)[1])
    cams, views = refractive_ba._initial(obs, free, 5, 0.0)
    layout = refractive_ba._Layout(obs, free, 5, ["air", "water"])
    problem = refractive_ba._Problem(obs, layout, cams, {c.name: c.port.normal_array for c in cams})
    return layout, problem, refractive_ba._pack(layout, cams, views)


def test_bundle_adjustment_jacobian_matches_central_differences():
    # Every block: intrinsics, distortion, normal chart, d0, t, n_water, the rig and every pose.
    layout, problem, x0 = _stereo_problem({"normal", "d0", "t", "n_water"}, noise_px=0.0)
    x = x0 + np.random.default_rng(1).normal(0, 1e-4, x0.shape) * np.maximum(np.abs(x0), 1e-2)
    steps = 1e-6 * np.maximum(np.abs(x), 1.0)
    numeric = central_differences(problem.residuals, x, steps)
    assert_derivative(problem.dense_jacobian(x), numeric, rtol=2e-6)
    assert any(".rig_" in n for n in layout.names) and any(n.endswith(".n_water") for n in layout.names)


def test_schur_lm_reaches_the_dense_minpack_optimum():
    layout, problem, x0 = _stereo_problem({"normal", "d0"}, water=6, air=4)
    ours = numerics.schur_lm(problem.chunks, x0, problem.n_global, len(layout.view_cols), 6,
                             max_nfev=200, errors=(refractive_ba.ModelError,))
    dense = least_squares(problem.residuals, x0, jac=problem.dense_jacobian, method="lm", x_scale="jac",
                          ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=200)
    assert ours.success and dense.success
    cost = dense.fun @ dense.fun
    assert ours.fun @ ours.fun <= cost * (1 + 1e-12)
    # The two optima agree to 1e-4 of each parameter's standard deviation (from the Gauss-Newton
    # covariance at the optimum): a scale set by the problem's conditioning, not by one CPU's last
    # bits (BLAS kernels differ between CPU models; 1.5e-7 sigma measured here). Another minimum, or
    # a stop short of this one, is off by a sizeable fraction of a sigma.
    J = problem.dense_jacobian(dense.x)
    sigma = np.sqrt(np.diag(np.linalg.inv(J.T @ J)) * cost / (J.shape[0] - J.shape[1]))
    assert np.max(np.abs(ours.x - dense.x) / sigma) < 1e-4


def test_block_covariance_and_condition_equal_the_dense_inverse():
    layout, problem, x0 = _stereo_problem({"normal", "d0", "t"})
    chunks = problem.chunks(x0)
    ne = numerics.NormalEquations.assemble(chunks, problem.n_global, len(layout.view_cols), 6)
    J = problem.dense_jacobian(x0)
    A = J.T @ J
    d = np.sqrt(np.diag(A))
    cov = np.linalg.inv(A / np.outer(d, d)) / np.outer(d, d) * 2.0
    cov_g, cov_lg, var_l = numerics.block_covariance(ne, 2.0)
    g = problem.n_global
    np.testing.assert_allclose(cov_g, cov[:g, :g], rtol=1e-6, atol=1e-12 * np.abs(cov[:g, :g]).max())
    np.testing.assert_allclose(cov_lg.reshape(-1, g), cov[g:, :g], rtol=1e-6, atol=1e-9 * np.abs(cov[g:, :g]).max())
    np.testing.assert_allclose(var_l.ravel(), np.diag(cov)[g:], rtol=1e-6)
    assert numerics.condition_number(ne) == pytest.approx(np.linalg.cond(A / np.outer(d, d)), rel=1e-5)


def test_bench_methods_times_several_view_counts(capsys):
    from uwbench.bench.cli import main
    from uwbench.bench.harness.benchmarks import bench_methods

    rows, setup = bench_methods("sun2024", 0.2, 1, ["refractive_ba"], water_views=[3, 5], air_fraction=1.0, board=(5, 4))
    assert [(r["water_views"], r["air_views"]) for r in rows] == [(3, 3), (5, 5)]
    assert setup["board"] == [5, 4] and setup["corners_per_view"] == 20
    assert setup["sun_ga_fitness"] in ("drjit", "numpy")
    assert all(r["converged"] and r["s_per_view"] == pytest.approx(r["s_median"] / (2 * r["water_views"])) for r in rows)
    assert main(["bench", "methods", "--views", "3,zero"]) == 2
    assert "--views: expected comma-separated positive water view counts" in capsys.readouterr().err
    assert main(["bench", "methods", "--board", "9"]) == 2
    assert "--board: expected COLSxROWS" in capsys.readouterr().err


@pytest.mark.parametrize("medium", ["water", "air"])
def test_pose_refit_jacobian_is_exact_and_finds_the_finite_difference_optimum(medium):
    """estimate_rig_pose's exact Jacobian (a two-camera rig, tilted ports) against central differences of
    its residual, and its optimum against the one a finite-difference Jacobian reaches."""
    from uwbench.bench.harness.oracle import truth_cameras
    from uwbench.methods.residuals import estimate_rig_pose, pose_problem, rig_from_board_to_cameras

    truth, obs_dict = observations(spec_with("liu2022-sim", tilt_deg=4.0, azimuth_deg=30.0, water=3, air=3), noise_px=0.3, seed=3)
    obs = load_observations(obs_dict)
    cams = truth_cameras(truth)
    view = obs.views(medium)[1]
    pts = obs.board.points()
    residual, jacobian = pose_problem(cams, view, pts, medium)
    true = truth["sets"][medium][1]["camera_from_board"]["left"]
    x = np.concatenate([Rotation.from_matrix(np.array(true["R"])).as_rotvec() + 0.01, np.array(true["t"]) + 2.0])
    assert_derivative(jacobian(x), central_differences(residual, x, [1e-6] * 3 + [1e-4] * 3), rtol=1e-6)
    exact = estimate_rig_pose(cams, view, pts, medium)
    numeric = least_squares(residual, x, method="lm", xtol=1e-12, ftol=1e-12)
    want = rig_from_board_to_cameras(cams, Rotation.from_rotvec(numeric.x[:3]).as_matrix(), numeric.x[3:])
    for cam in ("left", "right"):
        np.testing.assert_allclose(exact[cam][0], want[cam][0], atol=1e-9)
        np.testing.assert_allclose(exact[cam][1], want[cam][1], atol=1e-7)
