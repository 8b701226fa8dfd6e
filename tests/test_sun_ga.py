"""sun_ga (issue 4): Sun's model against the truth optics, the GA, and the three strategies."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from methods import sun_ga
from scenes import optics
from tests.synth import observations, spec_with


def test_euler_matrix_is_the_zyx_product():
    rng = np.random.default_rng(0)
    for psi, theta, phi in rng.uniform(-np.pi, np.pi, (20, 3)):
        R = sun_ga.euler_zyx_matrix(psi, theta, phi)
        ref = Rotation.from_euler("ZYX", [psi, theta, phi]).as_matrix()
        assert np.abs(R - ref).max() < 1e-14
        np.testing.assert_allclose(sun_ga.matrix_to_euler_zyx(R), Rotation.from_matrix(ref).as_euler("ZYX"), atol=1e-12)


@pytest.mark.parametrize("h, t, n_g, n_w", [(20.0, 10.0, 1.49, 1.333), (5.0, 0.0, 1.5, 1.34), (60.0, 25.0, 1.8, 1.39)])
def test_sun_newton_projection_equals_the_truth_optics(h, t, n_g, n_w):
    K = optics.camera_matrix(1371.0, 1371.0, 959.5, 539.5)
    dist = np.array([-0.06, 0.02, 0.0005, -0.0003, 0.0])
    port = optics.FlatPort((0.0, 0.0, 1.0), h, t, 1.0, n_g, n_w)
    rng = np.random.default_rng(1)
    # Points over the whole image at 0.3-1.2 m: backproject a pixel grid and walk along the rays.
    u, v = np.meshgrid(np.linspace(0, 1919, 40), np.linspace(0, 1079, 25))
    o, d = optics.backproject(np.stack([u.ravel(), v.ravel()], 1), K, dist, port)
    X = o + d * rng.uniform(300, 1200, (len(d), 1))
    uv_true = optics.project(X, K, dist, port)
    uv_sun = sun_ga.sun_project(X, h, t, n_g, n_w, K, dist)
    assert np.abs(uv_sun - uv_true).max() < 1e-9


def test_ga_finds_the_rastrigin_optimum_and_repeats_exactly():
    def rastrigin(p):
        return 10 * p.shape[1] + (p * p - 10 * np.cos(2 * np.pi * p)).sum(1)

    def run(seed):
        ga = sun_ga.GA([-5.12] * 3, [5.12] * 3, population=100, generations=500, rng=np.random.default_rng(seed),
                       tournament_k=8, crossover_prob=0.9, blx_alpha=0.5, mutation_prob=0.2, mutation_scale=0.1,
                       mutation_scale_end=1e-4)
        return ga.run(rastrigin, np.random.default_rng(seed + 1).uniform(-5.12, 5.12, (100, 3)))

    best, f, hist = run(3)
    assert f < 1e-6 and np.abs(best).max() < 1e-4  # global minimum 0 at the origin, among ~10^3 local minima
    assert len(hist["best"]) == 500 and all(a >= b for a, b in zip(hist["best"], hist["best"][1:]))  # elitism
    best2, f2, hist2 = run(3)
    assert np.array_equal(best, best2) and f == f2 and hist == hist2


@pytest.fixture(scope="module")
def perpendicular():
    return observations(spec_with("sun2024"))


def test_strategy_3_fits_noise_free_data(perpendicular, record_property):
    truth, obs = perpendicular
    c = sun_ga.calibrate(obs, strategy=3)
    assert c.converged, c.reason
    mean = c.residuals["reprojection_px"]
    record_property("strategy3_mean_reprojection_px", mean)
    assert mean < 0.3
    per_image = c.extra["per_image_reprojection_px"]
    assert len(per_image) == 10 and abs(np.mean(list(per_image.values())) - mean) < 1e-9
    hist = c.extra["fitness_history"]
    assert len(hist) == 20 and len(hist[0]["best"]) == 500 and len(hist[0]["mean"]) == 500
    # Same seed, same result; another seed, another run.
    again = sun_ga.calibrate(obs, strategy=3)
    assert again.extra["sun_parameters"] == c.extra["sun_parameters"]
    assert sun_ga.calibrate(obs, strategy=3, seed=5).extra["sun_parameters"] != c.extra["sun_parameters"]


def test_strategies_1_and_2_do_worse_and_the_test_says_by_how_much(perpendicular, record_property, capsys):
    truth, obs = perpendicular
    s3 = sun_ga.calibrate(obs, strategy=3).residuals["reprojection_px"]
    s2 = sun_ga.calibrate(obs, strategy=2).residuals["reprojection_px"]
    s1 = sun_ga.calibrate(obs, strategy=1, generations=500).residuals["reprojection_px"]
    record_property("strategy1_500gen_mean_reprojection_px", s1)
    record_property("strategy2_mean_reprojection_px", s2)
    with capsys.disabled():
        print(f"\nsun_ga noise-free sun2024 mean reprojection: strategy 1 (500 gen) {s1:.3f} px, "
              f"strategy 2 {s2:.3f} px, strategy 3 {s3:.3f} px")
    # The paper's point (Tables 3, 4, 6): without zhang's extrinsics the GA does not find the poses.
    assert s1 > 10 * s3 and s2 > 10 * s3


def test_tilted_port_runs_and_reports_its_worse_result(record_property):
    truth, obs = observations(spec_with("sun2024-tilted"))
    c = sun_ga.calibrate(obs)
    assert c.converged and c.cameras[0].port.normal == (0.0, 0.0, 1.0)  # misspecified by design: no tilt
    record_property("tilted3deg_strategy3_mean_reprojection_px", c.residuals["reprojection_px"])
    assert np.isfinite(c.residuals["reprojection_px"])


def test_bad_options_are_errors_and_bad_data_are_reasons():
    from methods.errors import OptionError

    _, obs = observations(spec_with("sun2024", water=2, air=4))
    with pytest.raises(OptionError, match="strategy: 4 is not one of 1, 2, 3"):
        sun_ga.calibrate(obs, strategy=4)
    with pytest.raises(OptionError, match="n_glass_range"):
        sun_ga.calibrate(obs, n_glass_range="1.5")
    _, stereo = observations(spec_with("liu2022-sim", water=2, air=3))
    assert "one camera" in sun_ga.calibrate(stereo).reason
