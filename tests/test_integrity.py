"""The ground truth is proven against the pixels: corners detected in every rendered image must
sit on the analytic projections of the true optics. If this fails, the renderer or the optics is
wrong; the thresholds were set before measuring, not tuned to pass."""

import dataclasses
import json

import numpy as np
import pytest

from uwbench.bench.rig.detect import detect_capture, detect_charuco, detect_corners, read_linear
from uwbench.methods.observations import corners_from_json
from uwbench.scenes.capture import expected_corners, render_capture
from uwbench.scenes.poses import camera_from_board, sample_poses, true_corners
from uwbench.scenes.render import Renderer
from uwbench.scenes.spec import load_spec, preset_names, scaled

from .conftest import REDUCED_SCALE, slow_reduced

MEAN_PX, MAX_PX = 0.02, 0.1
MIN_WIDTH_PX = 640  # the default run's reduced renders are at least this wide (aquacal-2cam's half resolution)


def optics_only(spec):
    """The spec with every imaging effect off but the board's bow: the truth (corners on the real
    surface) is held to the thresholds on these images; the effects' own check is their bias
    (tests/test_realism.py), since noise and blur spread corners by design."""
    from uwbench.bench.harness.realism import clean_of

    return dataclasses.replace(clean_of(spec), render=dataclasses.replace(clean_of(spec).render, bow_mm=spec.render.bow_mm))


def corner_errors(capture_dir):
    truth = json.loads((capture_dir / "truth.json").read_text())
    obs = json.loads((capture_dir / "observations.json").read_text())
    errors, missing = [], []
    for set_name, views in truth["sets"].items():
        for k, view in enumerate(views):
            for cam, corners in view["corners"].items():
                found = corners_from_json(obs["sets"][set_name][k]["corners"][cam], len(corners))
                if found is None:
                    missing.append(view["images"][cam])
                    continue
                # Like with like: under dispersion the image holds every band, weighted; a partial
                # (ChArUco) view: its ids against their true corners.
                seen = np.isfinite(found[:, 0])
                errors.append(np.linalg.norm(found[seen] - expected_corners(truth, view, cam)[seen], axis=1))
    return np.concatenate(errors) if errors else np.array([]), missing


# liu2022-tank is liu2022's rig with a bowed board: sun2024-tank covers the bowed-board truth here,
# and the full-resolution slow test below checks liu2022-tank itself (CI runs it reduced).
DEFAULT_RUN_PRESETS = [p for p in preset_names() if p != "liu2022-tank"]


@pytest.mark.parametrize("preset", DEFAULT_RUN_PRESETS)
def test_every_preset_matches_the_optics(preset, tmp_path, variant):
    """Half resolution (at least MIN_WIDTH_PX wide), two views per set: every preset (liu2022-tank: see above) against the optics, in every run.

    The full-resolution check of more views is the slow test below (CI runs it with one view per
    set and camera of every preset).
    """
    spec = load_spec(preset)
    # Halving saves time on the large presets; a small one is rendered no smaller than MIN_WIDTH_PX
    # (housing-stereo-640 at 320x240 would put a 20 mm square at ~7 px, below what the check is for).
    spec = optics_only(scaled(spec, max(REDUCED_SCALE, min(1.0, MIN_WIDTH_PX / min(c.image_size[0] for c in spec.cameras)))))
    spec = dataclasses.replace(spec, views=dataclasses.replace(spec.views, water=2, air=min(2, spec.views.air)))
    render_capture(spec, tmp_path, progress=False)
    detect_capture(tmp_path, progress=False)
    err, missing = corner_errors(tmp_path)
    assert not missing, f"detection failed on {missing}"
    n_images = (spec.views.water + spec.views.air) * len(spec.cameras)
    if spec.board.is_charuco:  # markers too small to decode lose a few corners; >= 95 % must be found
        assert err.size >= 0.95 * n_images * spec.board.cols * spec.board.rows
    else:
        assert err.size == n_images * spec.board.cols * spec.board.rows
    # A wrongly ordered view would put corners a square or more away: max catches it.
    assert err.mean() <= MEAN_PX, f"mean corner error {err.mean():.4f} px"
    assert err.max() <= MAX_PX, f"max corner error {err.max():.4f} px"


@pytest.mark.slow
@pytest.mark.parametrize("preset", preset_names())
def test_full_resolution_matches_the_optics(preset, variant):
    spec = optics_only(load_spec(preset))
    n_views = 1 if slow_reduced() else 3
    seen_fractions = []
    for set_name in ("water", "air"):
        poses = sample_poses(spec, set_name, getattr(spec.views, set_name))[:n_views]
        for ci, cam in enumerate(spec.cameras):
            r = Renderer(cam, set_name, spec.board, spec.render)
            for p in poses:
                R, t = camera_from_board(spec, ci, p)
                img = r.render(R, t)
                det = detect_charuco(img, spec.board) if spec.board.is_charuco else detect_corners(img, spec.board.cols, spec.board.rows)
                assert det.corners is not None, det.reason
                seen = np.isfinite(det.corners[:, 0])
                seen_fractions.append(seen.mean())
                e = np.linalg.norm(det.corners[seen] - true_corners(spec, ci, set_name, R, t)[seen], axis=1)
                assert e.mean() <= MEAN_PX and e.max() <= MAX_PX, (set_name, cam.name, e.mean(), e.max())
    # The >= 95 % is the capture's: in-air view 2 of left keeps 49 of 54 (0.907), its last
    # column's markers lie outside the frame and ChArUco corners are found through their markers.
    assert np.mean(seen_fractions) >= 0.95 and min(seen_fractions) >= 0.9, seen_fractions


def test_images_are_16_bit_linear(tmp_path, variant):
    spec = scaled(load_spec("sun2024"), 0.25)
    spec = spec.__class__(**{**spec.__dict__, "views": spec.views.__class__(**{**spec.views.__dict__, "water": 1, "air": 0})})
    render_capture(spec, tmp_path, progress=False)
    import cv2

    raw = cv2.imread(str(tmp_path / "water" / "cam0_000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.ndim == 2
    img = read_linear(tmp_path / "water" / "cam0_000.png")
    # White squares sit at the configured white level, black ones at black_level of it.
    assert np.percentile(img, 99.5) == pytest.approx(spec.render.white_level, abs=0.03)
