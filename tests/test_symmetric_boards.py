"""Symmetric chessboards (cols + rows even, e.g. 8 x 6): one camera takes any reading, a rig's
cameras agree on corner 0 in every view, and a rig that cannot tell says so.

Photos are made from real renders of an 8 x 6 board (tests.test_photos: colours swapped, vignetting,
noise, JPEG); a camera mounted upside down is its images turned by 180 degrees.
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import cv2
import numpy as np
import pytest

from uwbench.bench.cli import main
from uwbench.bench.rig.board_symmetry import canonical_reading, readings
from uwbench.bench.rig.detect import detect_capture, detect_corners, read_linear
from uwbench.bench.rig.importer import import_photos, parse_board, parse_priors
from uwbench.scenes.capture import render_capture
from uwbench.scenes.spec_model import BoardSpec

from .test_photos import photos_from_render, rig_spec

W, H = 320, 240


@pytest.fixture(scope="module")
def symmetric_rig(tmp_path_factory):
    """A rendered 320 x 240 stereo capture of an 8 x 6 board (4 water, 3 air views) as photos; returns (root, truth)."""
    root = tmp_path_factory.mktemp("symmetric_rig")
    spec = rig_spec(root, w=W, h=H, water=4, air=3, spp=16)
    # The spec reader refuses symmetric boards (a render's truth needs one corner order); the
    # renderer draws any board, square (0, 0) black.
    spec = dataclasses.replace(spec, board=BoardSpec(8, 6, 25.0), views=dataclasses.replace(spec.views, margin_px=6))
    render_capture(spec, root / "render", progress=False)
    truth = photos_from_render(root / "render", root / "photos")
    return root, truth


def _reading_of(uv, true_uv) -> tuple[int, float]:
    """Which reading of the true corners the detection is, and its largest corner error (px)."""
    errs = [float(np.abs(np.asarray(uv) - np.asarray(true_uv)[p]).max()) for p in readings(8, 6)]
    return int(np.argmin(errs)), min(errs)


def _upside_down(src, dst, camera="right"):
    """A copy of the photos with one camera's images turned by 180 degrees (a camera mounted upside down)."""
    shutil.copytree(src, dst)
    (dst / "capture.json").unlink(missing_ok=True)
    for f in [*(dst / "water" / camera).glob("*.jpg"), *(dst / "air" / camera).glob("*.jpg")]:
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        assert cv2.imwrite(str(f), np.ascontiguousarray(img[::-1, ::-1]))


def _turned_truth(uv):
    t = np.asarray(uv, float)
    return np.stack([W - 1 - t[:, 0], H - 1 - t[:, 1]], axis=1)


def test_readings_are_the_boards_symmetries():
    for cols, rows, n in [(9, 6, 1), (8, 6, 2), (7, 7, 2), (6, 6, 4)]:
        perms = readings(cols, rows)
        assert len(perms) == n
        gx, gy = np.meshgrid(np.arange(cols), np.arange(rows))
        pts = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(float)
        colour = (gx.ravel() + gy.ravel()) % 2  # the colour of the square diagonally before each corner
        for p in perms:
            assert sorted(p) == list(range(cols * rows))
            # A reading is a rigid in-plane motion of the grid (a rotation, never a mirror) ...
            A, *_ = np.linalg.lstsq(np.c_[pts, np.ones(len(pts))], pts[p], rcond=None)
            assert np.allclose(np.c_[pts, np.ones(len(pts))] @ A, pts[p]) and np.isclose(np.linalg.det(A[:2]), 1.0)
            # ... that keeps the checker pattern: each corner's neighbouring square colours stay alike.
            assert len(set((colour[p] - colour) % 2)) == 1
    corners = np.stack(np.meshgrid(np.arange(8.0), np.arange(6.0)), axis=-1).reshape(-1, 2)[::-1]  # corner 0 bottom-right
    assert np.allclose(canonical_reading(corners, 8, 6)[0], [0, 0])


def test_import_accepts_a_symmetric_board(symmetric_rig, capsys):
    root, _ = symmetric_rig
    assert parse_board("8x6:25") == {"cols": 8, "rows": 6, "square_mm": 25.0}
    assert main(["import", str(root / "photos"), "--board", "8x6:25", "--force", "--quiet"]) == 0


def test_one_camera_takes_any_reading(symmetric_rig):
    root, truth = symmetric_rig
    found = set()
    for k, v in enumerate(truth["sets"]["water"]):
        img = read_linear(root / "photos" / "water" / "left" / f"pair{k}.jpg")
        det = detect_corners(img, 8, 6)
        s, err = _reading_of(det.corners, v["corners"]["left"])
        assert err < 0.5 and det.square00 == "white", (k, err, det.square00)  # the photos' square (0, 0) is white
        assert np.sum(det.corners[0]) <= np.sum(det.corners[-1])  # corner 0 is the one nearer the top-left
        found.add(s)
    assert found == {0, 1}  # the views are not all read alike: the test's rig shows both


def test_a_rigs_cameras_agree_on_corner_zero(symmetric_rig, tmp_path):
    root, truth = symmetric_rig
    photos = tmp_path / "upside_down"
    _upside_down(root / "photos", photos)
    import_photos(photos, parse_board("8x6:25"), parse_priors(["t_mm=8"]), force=True)
    obs = detect_capture(photos, progress=False)
    assert not obs["failures"] and obs["board"]["symmetric"] is True
    disagreed_alone = 0
    views = [(s, k, v) for s in ("water", "air") for k, v in enumerate(obs["sets"][s])]
    for s, k, v in views:
        true_left = truth["sets"][s][k]["corners"]["left"]
        true_right = _turned_truth(truth["sets"][s][k]["corners"]["right"])
        s_left, e_left = _reading_of(v["corners"]["left"], true_left)
        s_right, e_right = _reading_of(v["corners"]["right"], true_right)
        assert max(e_left, e_right) < 0.5 and s_left == s_right, (s, k, s_left, s_right, e_left, e_right)
        # Each image on its own (corner 0 at the top-left) would have named another corner 0 in the turned camera.
        alone = detect_corners(read_linear(photos / v["images"]["right"]), 8, 6)
        disagreed_alone += _reading_of(alone.corners, true_right)[0] != s_left
    assert disagreed_alone == len(views)
    # A rig method then finds the rig: refractive_ba's baseline against the render's 120 mm.
    assert main(["calibrate", str(photos), "--method", "refractive_ba", "--out", str(tmp_path / "ba.json"), "--quiet"]) == 0
    cal = json.loads((tmp_path / "ba.json").read_text())
    right = next(c for c in cal["cameras"] if c["name"] == "right")
    baseline_mm = float(np.linalg.norm(right["rig_from_camera"]["t"]))
    assert cal["converged"] is True and abs(baseline_mm - 120.0) < 2.0, baseline_mm


def test_a_rig_that_cannot_tell_says_so(symmetric_rig, tmp_path):
    root, _ = symmetric_rig
    photos = tmp_path / "one_view"
    for cam in ("left", "right"):
        (photos / "water" / cam).mkdir(parents=True)
        shutil.copy(root / "photos" / "water" / cam / "pair0.jpg", photos / "water" / cam / "pair0.jpg")
    import_photos(photos, parse_board("8x6:25"), parse_priors([]), force=True)
    obs = detect_capture(photos, progress=False)
    assert [(f["camera"], f["view"]) for f in obs["failures"]] == [("right", 0)]
    assert "cannot be told from these views" in obs["failures"][0]["reason"]
    assert obs["sets"]["water"][0]["corners"]["right"] is None and obs["sets"]["water"][0]["corners"]["left"] is not None


def test_one_camera_of_a_symmetric_rig_calibrates(symmetric_rig, tmp_path, capsys):
    root, _ = symmetric_rig
    photos = tmp_path / "rig"
    shutil.copytree(root / "photos", photos)
    assert main(["import", str(photos), "--board", "8x6:25", "--force", "--quiet"]) == 0
    out = tmp_path / "zhang_right.json"
    assert main(["calibrate", str(photos), "--method", "zhang", "--set", "water", "--camera", "right", "--out", str(out), "--quiet"]) == 0
    cal = json.loads(out.read_text())
    assert cal["converged"] is True and [c["name"] for c in cal["cameras"]] == ["right"]
    assert cal["residuals"]["rmse_px"] < 0.5
