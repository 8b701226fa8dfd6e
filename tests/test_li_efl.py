"""lavest and li_efl: the in-air camera plus refraction at the optical centre (lavest), and the
fitted equivalent focal length (li_efl); neither is a second Zhang calibration."""

from __future__ import annotations

import numpy as np
import pytest

from tests.synth import observations, spec_with
from uwbench.methods import lavest, li_efl, zhang
from uwbench.methods.errors import OptionError
from uwbench.methods.flatport import pixels_from_directions


@pytest.fixture(scope="module")
def sun():
    return observations(spec_with("sun2024", water=6, air=6), 0.05, 0)


@pytest.fixture(scope="module")
def runs(sun):
    _, obs = sun
    return {"air": zhang.calibrate(obs, set="air"), "water": zhang.calibrate(obs, set="water"),
            "centre": lavest.calibrate(obs), "scaled": li_efl.calibrate(obs)}


def test_default_keeps_the_in_air_camera_and_puts_refraction_at_the_centre(runs, sun):
    air, c = runs["air"].cameras[0], runs["centre"].cameras[0]
    assert runs["centre"].converged, runs["centre"].reason
    assert np.array_equal(c.K, air.K) and np.array_equal(c.dist, air.dist)
    assert c.port.d0_mm == lavest.CENTRE_D0_MM and c.port.t_mm == 0.0 and c.port.n_water == sun[1]["priors"]["n_water"]


def test_centre_model_is_snell_at_the_optical_centre(runs, sun):
    """Pixels of the stored model = in-air lens of the direction with sin(theta_a) = n_w / n_a sin(theta_w)."""
    c = runs["centre"].cameras[0]
    n = sun[1]["priors"]["n_water"] / sun[1]["priors"]["n_air"]
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-150, 150, (200, 2)), rng.uniform(300, 800, 200)]
    r = np.hypot(X[:, 0], X[:, 1])
    sin_w = r / np.linalg.norm(X, axis=1)
    sin_a = n * sin_w
    tan_a = sin_a / np.sqrt(1 - sin_a**2)
    d = np.c_[X[:, :2] / r[:, None] * tan_a[:, None], np.ones(len(X))]
    expected = pixels_from_directions(d, c.K, c.dist)
    assert np.abs(c.project(X, "water") - expected).max() < 1e-7
    # ... and backproject is its inverse: the water ray from (next to) the optical centre through X.
    o, dw = c.backproject(expected, "water")
    assert np.abs(o).max() < 1e-8 and np.abs(dw - X / np.linalg.norm(X, axis=1, keepdims=True)).max() < 1e-9


def test_lavest_is_not_zhang(runs):
    zw, li = runs["water"], runs["centre"]
    # Zhang absorbs refraction into a larger fx; lavest keeps the in-air fx.
    assert zw.cameras[0].K[0, 0] - li.cameras[0].K[0, 0] > 300
    # Different models, different residuals on the same corners: Zhang's free intrinsics fit better.
    assert li.residuals["reprojection_px"] > 2 * zw.residuals["reprojection_px"]
    pv_li = np.array(li.residuals["per_view_px"]["water"])
    pv_z = np.array(zw.residuals["per_view_px"]["water"])
    assert np.abs(pv_li - pv_z).max() > 0.05


def test_li_efl_fits_one_focal_scale_and_keeps_the_principal_point(runs, sun):
    air, s = runs["air"].cameras[0], runs["scaled"]
    assert s.converged, s.reason
    K = s.cameras[0].K
    assert s.cameras[0].port is None
    assert np.array_equal(K[:2, 2], air.K[:2, 2])
    scale = s.extra["scaled"]["cam0"]["focal_scale"]
    assert K[0, 0] == pytest.approx(scale * air.K[0, 0], rel=1e-12) and K[1, 1] == pytest.approx(scale * air.K[1, 1], rel=1e-12)
    assert abs(scale / sun[1]["priors"]["n_water"] - 1) < 0.05
    # Three more parameters than the centre model: a better fit of the calibration corners.
    assert s.residuals["reprojection_px"] < runs["centre"].residuals["reprojection_px"]


@pytest.mark.parametrize("method", [lavest, li_efl])
def test_stereo_rig_keeps_its_in_air_transform(method):
    _, obs = observations(spec_with("liu2022-sim", water=4, air=4))
    c = method.calibrate(obs)
    air = zhang.calibrate(obs, set="air")
    assert c.converged, c.reason
    for a, b in zip(c.cameras, air.cameras):
        assert np.array_equal(a.rig_from_camera[0], b.rig_from_camera[0]) and np.array_equal(a.rig_from_camera[1], b.rig_from_camera[1])


def test_the_old_variant_option_is_refused_with_the_method_that_took_its_place(sun):
    with pytest.raises(OptionError, match="variant"):
        li_efl.calibrate(sun[1], variant="centre")
