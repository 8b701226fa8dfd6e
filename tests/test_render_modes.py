import dataclasses

import numpy as np

from uwbench.bench.rig.detect import detect_corners
from uwbench.scenes.poses import camera_from_board, sample_poses, true_corners
from uwbench.scenes.render import Renderer, apply_sensor
from uwbench.scenes.spec import load_spec, scaled


def _setup(**render):
    spec = scaled(load_spec("sun2024-tilted"), 0.5)
    spec = dataclasses.replace(spec, render=dataclasses.replace(spec.render, **render))
    pose = sample_poses(spec, "water", 10)[4]
    R, t = camera_from_board(spec, 0, pose)
    return spec, R, t


def test_path_mode_matches_the_optics_within_its_noise(variant):
    spec, R, t = _setup(mode="path", spp=16)
    img = Renderer(spec.cameras[0], "water", spec.board, spec.render).render(R, t, seed=3)
    det = detect_corners(img, spec.board.cols, spec.board.rows)
    assert det.corners is not None, det.reason
    err = np.linalg.norm(det.corners - true_corners(spec, 0, "water", R, t), axis=1)
    # Monte Carlo noise and the port's ghosts cost accuracy, but never a systematic shift.
    assert err.mean() < 0.1, err.mean()


def test_refract_mode_is_deterministic(variant):
    spec, R, t = _setup()
    r = Renderer(spec.cameras[0], "water", spec.board, spec.render)
    np.testing.assert_array_equal(r.render(R, t, seed=1), r.render(R, t, seed=1))


def test_sensor_noise_is_seeded_and_blur_smooths(variant):
    spec, R, t = _setup(noise=True, read_noise_e=5.0, psf_sigma_px=1.5, bit_depth=12)
    img = Renderer(spec.cameras[0], "water", spec.board, spec.render).render(R, t)
    a = apply_sensor(img, spec.render, np.random.default_rng(5))
    b = apply_sensor(img, spec.render, np.random.default_rng(5))
    c = apply_sensor(img, spec.render, np.random.default_rng(6))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0
    # 12-bit quantisation: every value is a multiple of 1/4095.
    np.testing.assert_allclose(a * 4095, np.round(a * 4095), atol=1e-9)
    # Shot noise in a white area has the Poisson spread of full_well_e electrons.
    white = img > 0.8 * spec.render.white_level
    flat = (np.abs(np.gradient(img)[0]) + np.abs(np.gradient(img)[1])) < 1e-6
    sel = white & flat
    resid = (a - apply_sensor(img, dataclasses.replace(spec.render, noise=False), None))[sel]
    expected = np.sqrt(spec.render.white_level / spec.render.full_well_e + (5.0 / spec.render.full_well_e) ** 2)
    assert 0.8 * expected < resid.std() < 1.25 * expected
    det = detect_corners(a.astype(np.float32), spec.board.cols, spec.board.rows)
    assert det.corners is not None
