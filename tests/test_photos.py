"""A user's own photos: `uwbench import`, detection of printed boards (either colour at square (0, 0),
8-bit JPEG, vignetting, boards partly outside the image), `uwbench show` and `compare`.

Photo-like images are made from real renders: the board's squares swapped in colour (the opposite
parity of the renderer's), vignetting, display gamma, 8-bit noise and JPEG compression.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from uwbench.bench.cli import main
from uwbench.bench.harness.oracle import truth_calibration
from uwbench.bench.rig.detect import detect_capture, detect_corners, read_linear, turn_board
from uwbench.bench.rig.importer import DEFAULT_PRIORS, import_photos, parse_board, parse_priors
from uwbench.bench.rig.show import calibration_fields, normal_tilt_azimuth, residual_plot
from uwbench.methods.observations import load_observations
from uwbench.scenes.capture import render_capture
from uwbench.scenes.spec import load_spec
from uwbench.scenes.synthetic import synthetic_capture

from .conftest import slow_reduced

# A stereo rig like a user's: 640 x 480 pairs, a printed 9 x 6 board, tilted ports, glass known.
RIG = """name = "photo-rig"
seed = 11
[board]
cols = 9
rows = 6
square_mm = 25.0
[[cameras]]
name = "left"
image_size = [{w}, {h}]
hfov_deg = 60.0
dist = [-0.05, 0.01, 0, 0, 0]
[cameras.port]
tilt_deg = 2.0
tilt_azimuth_deg = 30.0
d0_mm = 15.0
t_mm = 8.0
[[cameras]]
name = "right"
image_size = [{w}, {h}]
hfov_deg = 60.0
camera_from_rig = {{ rvec = [0.0, -0.05, 0.0], t = [-120.0, 0.0, 0.0] }}
[cameras.port]
tilt_deg = 1.5
tilt_azimuth_deg = 200.0
d0_mm = 15.0
t_mm = 8.0
[views]
water = {water}
air = {air}
distance_mm = [550.0, 900.0]
max_board_tilt_deg = 35.0
margin_px = 10
[priors]
t_mm = 8.0
[render]
edge_spp = {spp}
"""


def rig_spec(folder: Path, *, w=640, h=480, water=10, air=8, spp=32):
    p = folder / "rig.toml"
    p.write_text(RIG.format(w=w, h=h, water=water, air=air, spp=spp))
    return load_spec(str(p))


def photo_jpeg(img_lin, corners, cols, rows, square_mm, *, seed, white=0.85, black_rel=0.05, vignette=0.45,
               noise_gray=2.0, quality=80) -> bytes:
    """A linear render -> JPEG bytes of a photo of the opposite-parity board: square (0, 0) white.

    Inside the squares' outline (the true corners extrapolated by one square) the colours
    are swapped (white + black − v, which keeps every inner corner where it was); then vignetting,
    display gamma, 8-bit Gaussian noise and JPEG compression.
    """
    h, w = img_lin.shape
    g = np.asarray(corners, float).reshape(rows, cols, 2)
    # The squares' outer edges, one square beyond the outer corners, extrapolated along the grid
    # lines (they bend under refraction and distortion, so no homography is exact here).
    out_row = lambda a, b: 2 * a - b
    top, bottom = out_row(g[0], g[1]), out_row(g[-1], g[-2])
    left, right = out_row(g[:, 0], g[:, 1]), out_row(g[:, -1], g[:, -2])
    corner = lambda c, dr, dc: c + (c - dr) + (c - dc)
    poly = np.concatenate([
        [corner(g[0, 0], g[1, 0], g[0, 1])], top, [corner(g[0, -1], g[1, -1], g[0, -2])], right,
        [corner(g[-1, -1], g[-2, -1], g[-1, -2])], bottom[::-1], [corner(g[-1, 0], g[-2, 0], g[-1, 1])], left[::-1]])
    mask = np.zeros((h, w), np.float32)
    cv2.fillPoly(mask, [np.round(poly * 16).astype(np.int32)], 1.0, lineType=cv2.LINE_AA, shift=4)
    out = mask * (white * (1 + black_rel) - img_lin) + (1 - mask) * img_lin
    yy, xx = np.mgrid[0:h, 0:w]
    out = out * (1 - vignette * ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2))
    grey = 230 * np.clip(out / white, 0, 1) ** (1 / 2.2) + np.random.default_rng(seed).normal(0, noise_gray, out.shape)
    ok, buf = cv2.imencode(".jpg", np.clip(np.round(grey), 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def photos_from_render(cap: Path, out: Path, *, colour_right: bool = True) -> dict:
    """The render's images as photos in the import layout: OUT/SET/CAMERA/pairKK.jpg; returns truth.json.

    ``colour_right``: the right camera's photos as 3-channel JPEGs (a colour camera).
    """
    truth = json.loads((cap / "truth.json").read_text())
    b = truth["board"]
    for s, views in truth["sets"].items():
        for k, v in enumerate(views):
            for cam, rel in v["images"].items():
                data = photo_jpeg(read_linear(cap / rel), v["corners"][cam], b["cols"], b["rows"], b["square_mm"], seed=k)
                if colour_right and cam == "right":
                    grey = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
                    data = cv2.imencode(".jpg", cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
                p = out / s / cam / f"pair{k}.jpg"
                p.parent.mkdir(parents=True, exist_ok=True)
                p.write_bytes(data)
    return truth


def corner_errors(obs: dict, truth: dict) -> np.ndarray:
    errs = [np.linalg.norm(np.asarray(uv) - np.asarray(truth["sets"][s][k]["corners"][cam]), axis=1)
            for s, views in obs["sets"].items() for k, v in enumerate(views) for cam, uv in v["corners"].items() if uv is not None]
    return np.concatenate(errs)


# --- import: flags and layout ---------------------------------------------------------------------

def test_board_and_prior_flags():
    assert parse_board("9x6:25") == {"cols": 9, "rows": 6, "square_mm": 25.0}
    assert parse_board(" 7 X 4 : 30.5 ") == {"cols": 7, "rows": 4, "square_mm": 30.5}
    assert parse_board("8x6:25") == {"cols": 8, "rows": 6, "square_mm": 25.0}  # symmetric: tests/test_symmetric_boards.py
    for bad, words in [("9x6", "COLSxROWS:SQUARE_MM"), ("9x6:0", "positive"),
                       ("1x6:25", ">= 2"), ("9x6:abc", "COLSxROWS")]:
        with pytest.raises(ValueError, match=words):
            parse_board(bad)
    assert parse_priors(["t_mm=10", "n_water=1.34"]) == {"n_air": 1.0, "n_glass": 1.5, "n_water": 1.34, "t_mm": 10.0}
    for bad, words in [(["t=10"], "KEY one of"), (["t_mm=x"], "not a number"), (["n_glass=0.9"], "refractive index"),
                       (["t_mm=-1"], "length >= 0"), (["t_mm=1", "t_mm=2"], "twice"), (["n_air=1.4"], "denser"),
                       (["shared_interface=maybe"], "shared_interface must be true or false"),
                       (["shared_interface=1.5"], "shared_interface must be true or false"),
                       (["shared_interface=true", "t_mm=3"], "no glass")]:
        with pytest.raises(ValueError, match=words):
            parse_priors(bad)
    # One air|water plane has no glass: t_mm = 0 follows unless given (and 0 is accepted).
    assert parse_priors(["shared_interface=true"]) == {**DEFAULT_PRIORS, "shared_interface": True, "t_mm": 0.0}
    assert parse_priors(["shared_interface=TRUE", "t_mm=0"])["shared_interface"] is True
    assert parse_priors(["shared_interface=false"]) == {**DEFAULT_PRIORS, "shared_interface": False}


def _write_images(folder: Path, names: list[str], size=(48, 32), colour=False):
    folder.mkdir(parents=True, exist_ok=True)
    img = np.full((size[1], size[0], 3) if colour else (size[1], size[0]), 128, np.uint8)
    for n in names:
        buf = cv2.imencode(Path(n).suffix, img)[1]
        (folder / n).write_bytes(buf.tobytes())


def test_import_layout_views_and_cameras(tmp_path, capsys):
    _write_images(tmp_path / "water" / "left", ["p1.jpg", "p2.jpg", "p10.jpg"])
    _write_images(tmp_path / "water" / "right", ["p1.png", "p10.png"], colour=True)  # p2 missing in right
    _write_images(tmp_path / "air" / "left", ["a1.tif"])
    _write_images(tmp_path / "air" / "right", ["a1.tiff"])
    (tmp_path / "water" / "left" / ".DS_Store").write_bytes(b"junk")  # hidden files are ignored
    assert main(["import", str(tmp_path), "--board", "9x6:25", "--prior", "t_mm=8", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "water view 'p2': no image from right" in out
    cap = json.loads((tmp_path / "capture.json").read_text())
    assert [c["name"] for c in cap["cameras"]] == ["left", "right"]
    assert cap["cameras"][0]["image_size"] == [48, 32]
    # Natural order of the stems; a stem missing in one camera is a view without that camera.
    assert [v["images"] for v in cap["sets"]["water"]] == [
        {"left": "water/left/p1.jpg", "right": "water/right/p1.png"}, {"left": "water/left/p2.jpg"},
        {"left": "water/left/p10.jpg", "right": "water/right/p10.png"}]
    assert cap["board"] == {"cols": 9, "rows": 6, "square_mm": 25.0, "first_square": "auto"}
    assert cap["priors"]["t_mm"] == 8.0 and "rendered" not in cap
    # The same import again changes nothing; another board is refused without --force.
    assert main(["import", str(tmp_path), "--board", "9x6:25", "--prior", "t_mm=8", "--quiet"]) == 0
    assert "unchanged" in capsys.readouterr().out
    assert main(["import", str(tmp_path), "--board", "9x6:30", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "capture.json: exists and differs" in err and "--force" in err
    assert main(["import", str(tmp_path), "--board", "9x6:30", "--force", "--quiet"]) == 0
    assert json.loads((tmp_path / "capture.json").read_text())["board"]["square_mm"] == 30.0


def test_import_single_camera_without_camera_level(tmp_path):
    _write_images(tmp_path / "water", ["w0.png", "w1.png"])
    result = import_photos(tmp_path, parse_board("9x6:25"), parse_priors([]))
    assert result["capture"]["cameras"] == [{"name": "cam0", "image_size": [48, 32]}]
    assert result["capture"]["sets"] == {"water": [{"images": {"cam0": "water/w0.png"}}, {"images": {"cam0": "water/w1.png"}}]}


@pytest.mark.parametrize("case, words", [
    ("no_water", "no water/ folder"),
    ("mixed", "holds both files"),
    ("garbage", "cannot be decoded"),
    ("size", "every image of a camera must have its size"),
    ("raw", "not a supported image"),
    ("cameras", "use the same camera folder names"),
    ("duplicate", "same view name"),
])
def test_import_errors_name_the_file_and_the_fix(tmp_path, capsys, case, words):
    if case == "no_water":
        _write_images(tmp_path / "underwater" / "cam0", ["a.png"])
    elif case == "mixed":
        _write_images(tmp_path / "water", ["a.png"])
        _write_images(tmp_path / "water" / "left", ["a.png"])
    elif case == "garbage":
        _write_images(tmp_path / "water" / "left", ["a.png"])
        (tmp_path / "water" / "left" / "b.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    elif case == "size":
        _write_images(tmp_path / "water" / "left", ["a.png"])
        _write_images(tmp_path / "water" / "left", ["b.png"], size=(32, 48))
    elif case == "raw":
        _write_images(tmp_path / "water" / "left", ["a.png"])
        (tmp_path / "water" / "left" / "b.cr2").write_bytes(b"raw")
    elif case == "cameras":
        _write_images(tmp_path / "water" / "left", ["a.png"])
        _write_images(tmp_path / "air" / "cam1", ["a.png"])
    elif case == "duplicate":
        _write_images(tmp_path / "water" / "left", ["a.png", "a.jpg"])
    assert main(["import", str(tmp_path), "--board", "9x6:25", "--quiet"]) == 1  # bad data: exit 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err, err
    if case in ("garbage", "size", "raw"):
        assert "b." in err  # names the file
    assert not (tmp_path / "capture.json").exists()


def test_import_shared_interface_prior_reaches_the_observations(tmp_path, capsys):
    _write_images(tmp_path / "water" / "left", ["a.png"])
    _write_images(tmp_path / "water" / "right", ["a.png"])
    assert main(["import", str(tmp_path), "--board", "9x6:30", "--prior", "shared_interface=true", "--quiet"]) == 0
    priors = json.loads((tmp_path / "capture.json").read_text())["priors"]
    assert priors["shared_interface"] is True and priors["t_mm"] == 0.0
    # The observations contract takes them as they are (detection copies capture.json's priors).
    obs = {"schema": "uwbench.observations/1", "board": {"cols": 9, "rows": 6, "square_mm": 30.0},
           "cameras": [{"name": "left", "image_size": [48, 32]}], "priors": priors, "sets": {"water": []}}
    assert load_observations(obs).priors["shared_interface"] is True
    # And detection copies them: the grey images have no board, but the file detect writes carries them.
    assert main(["detect", str(tmp_path), "--quiet"]) == 0
    detected = load_observations(tmp_path / "observations.json")
    assert detected.priors["shared_interface"] is True and detected.priors["t_mm"] == 0.0
    capsys.readouterr()
    # One camera never shares a plane with another: refused, naming the prior.
    _write_images(tmp_path / "single" / "water", ["a.png"])
    assert main(["import", str(tmp_path / "single"), "--board", "9x6:30", "--prior", "shared_interface=true", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "shared_interface=true needs two or more cameras" in err and len(err.strip().splitlines()) == 1


def test_import_flag_errors_are_usage_errors(tmp_path, capsys):
    _write_images(tmp_path / "water", ["a.png"])
    assert main(["import", str(tmp_path), "--board", "8x:25"]) == 2
    assert "COLSxROWS" in capsys.readouterr().err
    assert main(["import", str(tmp_path), "--board", "9x6:25", "--prior", "glass=3"]) == 2
    assert main(["import", str(tmp_path / "nope"), "--board", "9x6:25"]) == 2
    assert main(["detect", str(tmp_path), "--detector", "fast"]) == 2


# --- detection of photo-like renders --------------------------------------------------------------

@pytest.fixture(scope="module")
def small_rig(tmp_path_factory):
    """A rendered 320 x 240 stereo capture (3 water views) and its photos in the import layout."""
    root = tmp_path_factory.mktemp("small_rig")
    spec = rig_spec(root, w=320, h=240, water=3, air=0, spp=16)
    spec = dataclasses.replace(spec, views=dataclasses.replace(spec.views, margin_px=6))
    render_capture(spec, root / "render", progress=False)
    truth = photos_from_render(root / "render", root / "photos")
    return root, truth


def test_photos_of_the_opposite_parity_board_detect_in_the_truths_order(small_rig):
    root, truth = small_rig
    photos = root / "photos"
    import_photos(photos, parse_board("9x6:25"), parse_priors([]), first_square="white", force=True)
    obs = detect_capture(photos, progress=False)
    assert not obs["failures"] and obs["board"]["first_square"] == "white"
    assert obs["source"]["detector"] == "auto" and obs["source"]["capture_key"] is None
    err = corner_errors(obs, truth)
    assert len(err) == 6 * 54 and err.mean() < 0.1 and err.max() < 0.5, (err.mean(), err.max())
    # Told the renderer's colour instead, every view is the same board turned by 180 degrees.
    import_photos(photos, parse_board("9x6:25"), parse_priors([]), first_square="black", force=True)
    turned = detect_capture(photos, progress=False)
    for s, views in obs["sets"].items():
        for k, v in enumerate(views):
            for cam, uv in v["corners"].items():
                np.testing.assert_allclose(turn_board(turned["sets"][s][k]["corners"][cam], 9, 6), uv, atol=1e-9)


def test_auto_parity_is_one_choice_for_the_whole_capture(small_rig):
    root, truth = small_rig
    photos = root / "photos"
    import_photos(photos, parse_board("9x6:25"), parse_priors([]), first_square="auto", force=True)
    obs = detect_capture(photos, progress=False)
    chosen = obs["board"]["first_square"]
    assert chosen in ("black", "white")
    # Every view in the same order: all the truth's (white) order, or all turned.
    err = corner_errors(obs, truth)
    assert (err.max() < 0.5) == (chosen == "white")
    # Corner 0 sits nearer the image's top-left than the last corner in most images (the rule).
    near = [np.sum(uv[0]) < np.sum(uv[-1]) for views in obs["sets"].values() for v in views for uv in v["corners"].values()]
    assert 2 * sum(near) >= len(near)


@pytest.mark.parametrize("detector", ["classic", "sb"])
def test_each_detector_finds_the_photos_corners(small_rig, detector):
    root, truth = small_rig
    view = truth["sets"]["water"][0]
    for cam in ("left", "right"):
        img = read_linear(root / "photos" / "water" / cam / "pair0.jpg")
        det = detect_corners(img, 9, 6, detector=detector, first_square="white")
        assert det.corners is not None, det.reason
        assert det.found_by == detector
        err = np.linalg.norm(det.corners - np.asarray(view["corners"][cam]), axis=1)
        assert err.max() < 0.6, (cam, err.max())


def test_a_corner_on_the_wrong_saddle_is_caught(small_rig):
    from uwbench.bench.rig.chessboard import DETECT_BLUR_SIGMA_PX, _off_grid, _refine

    root, truth = small_rig
    for view in truth["sets"]["water"]:
        for uv in view["corners"].values():
            grid = np.asarray(uv).reshape(6, 9, 2)
            assert _off_grid(grid).max() < 0.1  # refraction and distortion bend the true grid lines this little
            for j, i in ((0, 8), (2, 4), (5, 0)):
                bad = grid.copy()
                bad[j, i] += 0.8 * (grid[1, 1] - grid[0, 0])  # ~0.8 of a diagonal: a neighbouring saddle
                off = _off_grid(bad)
                assert off.argmax() == j * 9 + i and off.max() > 0.5
    # Refinement keeps a corner the finder put on the diagonal neighbour's saddle there: the image
    # fails, naming that corner.
    img = read_linear(root / "photos" / "water" / "left" / "pair0.jpg")
    grid = np.asarray(truth["sets"]["water"][0]["corners"]["left"]).reshape(6, 9, 2)
    assert _refine(grid.reshape(-1, 2), img, 9, 6, DETECT_BLUR_SIGMA_PX)[0] is not None
    bad = grid.copy()
    bad[2, 4] = grid[3, 5]
    corners, why = _refine(bad.reshape(-1, 2), img, 9, 6, DETECT_BLUR_SIGMA_PX)
    assert corners is None and why.startswith("corner 22 lies") and "off the grid its neighbours predict" in why, why


def test_board_partly_outside_the_image_fails_with_its_reason(small_rig, tmp_path):
    root, truth = small_rig
    img = read_linear(root / "photos" / "water" / "left" / "pair0.jpg")
    corners = np.asarray(truth["sets"]["water"][0]["corners"]["left"])
    # Shift the image so that the board's rightmost 3 columns of corners leave the frame.
    h, w = img.shape
    shift = w - 1 - np.sort(corners[:, 0])[-3 * 6 - 1] + 3
    moved = cv2.warpAffine(img, np.float32([[1, 0, shift], [0, 1, 0]]), (w, h), borderValue=0)
    for detector in ("auto", "classic", "sb"):
        det = detect_corners(moved, 9, 6, detector=detector)
        assert det.corners is None
        assert "no complete 9 x 6 grid" in det.reason and "partly outside the image" in det.reason, det.reason
    # In a capture: the view is a failure with that reason, the others are detected.
    photos = tmp_path / "p"
    for cam in ("left", "right"):
        (photos / "water" / cam).mkdir(parents=True)
        for k in range(3):
            (photos / "water" / cam / f"pair{k}.jpg").write_bytes((root / "photos" / "water" / cam / f"pair{k}.jpg").read_bytes())
    cv2.imwrite(str(photos / "water" / "left" / "pair0.jpg"), np.round(255 * moved).astype(np.uint8))
    import_photos(photos, parse_board("9x6:25"), parse_priors([]))
    obs = detect_capture(photos, progress=False)
    assert [(f["view"], f["camera"]) for f in obs["failures"]] == [(0, "left")]
    assert "partly outside" in obs["failures"][0]["reason"]
    assert obs["sets"]["water"][0]["corners"]["left"] is None and obs["sets"]["water"][0]["corners"]["right"] is not None


def test_a_reimport_makes_the_observations_stale(small_rig, tmp_path, capsys):
    root, _ = small_rig
    photos = tmp_path / "p"
    for cam in ("left", "right"):
        (photos / "water" / cam).mkdir(parents=True)
        (photos / "water" / cam / "pair0.jpg").write_bytes((root / "photos" / "water" / cam / "pair0.jpg").read_bytes())
    assert main(["import", str(photos), "--board", "9x6:25", "--quiet"]) == 0
    assert main(["detect", str(photos), "--detector", "classic", "--quiet"]) == 0
    obs = json.loads((photos / "observations.json").read_text())
    assert obs["source"]["detector"] == "classic" and obs["sets"]["water"][0]["found_by"] == {"left": "classic", "right": "classic"}
    assert main(["import", str(photos), "--board", "9x6:30", "--force", "--quiet"]) == 0
    capsys.readouterr()
    # One view is too few for zhang: what matters is that the observations were detected again first.
    main(["calibrate", str(photos), "--method", "zhang", "--quiet"])
    assert "detected from an earlier" in capsys.readouterr().err
    assert json.loads((photos / "observations.json").read_text())["board"]["square_mm"] == 30.0


def _one_pair_capture(root, photos):
    for cam in ("left", "right"):
        (photos / "water" / cam).mkdir(parents=True)
        (photos / "water" / cam / "pair0.jpg").write_bytes((root / "photos" / "water" / cam / "pair0.jpg").read_bytes())
    assert main(["import", str(photos), "--board", "9x6:25", "--quiet"]) == 0
    assert main(["detect", str(photos), "--quiet"]) == 0


def test_calibrating_an_observations_file_of_reimported_photos_is_refused(small_rig, tmp_path, capsys):
    """`calibrate OBS.json` after `import --force` with another board: the old corners are not used."""
    root, _ = small_rig
    photos = tmp_path / "p"
    _one_pair_capture(root, photos)
    assert main(["import", str(photos), "--board", "9x6:30", "--force", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["calibrate", str(photos / "observations.json"), "--method", "zhang", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "detected from an earlier" in err and f"uwbench detect {photos}" in err


def test_a_photo_replaced_under_its_name_is_detected_again(small_rig, tmp_path, capsys):
    root, _ = small_rig
    photos = tmp_path / "p"
    _one_pair_capture(root, photos)
    before = json.loads((photos / "observations.json").read_text())
    assert set(before["source"]["images"]) == {"water/left/pair0.jpg", "water/right/pair0.jpg"}
    # The other camera's photo under this name: same size, other corners.
    (photos / "water" / "left" / "pair0.jpg").write_bytes((photos / "water" / "right" / "pair0.jpg").read_bytes())
    capsys.readouterr()
    main(["calibrate", str(photos), "--method", "zhang", "--quiet"])
    assert "the photo water/left/pair0.jpg changed since its corners were detected" in capsys.readouterr().err
    after = json.loads((photos / "observations.json").read_text())
    assert after["sets"]["water"][0]["corners"]["left"] == after["sets"]["water"][0]["corners"]["right"]
    assert after["sets"]["water"][0]["corners"]["left"] != before["sets"]["water"][0]["corners"]["left"]


def test_photos_are_detected_again_by_a_new_detector(small_rig, tmp_path, monkeypatch):
    from uwbench.bench.rig import observations_cache

    root, _ = small_rig
    photos = tmp_path / "p"
    _one_pair_capture(root, photos)
    assert observations_cache.stale_reason(photos, photos / "observations.json") == ""
    monkeypatch.setattr(observations_cache, "detector_revision", lambda: "another")
    assert "made by another detector" in observations_cache.stale_reason(photos, photos / "observations.json")


def test_capture_json_first_square_is_checked(small_rig, tmp_path, capsys):
    root, _ = small_rig
    photos = tmp_path / "p"
    (photos / "water").mkdir(parents=True)
    (photos / "water" / "a.jpg").write_bytes((root / "photos" / "water" / "left" / "pair0.jpg").read_bytes())
    import_photos(photos, parse_board("9x6:25"), parse_priors([]))
    meta = json.loads((photos / "capture.json").read_text())
    meta["board"]["first_square"] = "red"
    (photos / "capture.json").write_text(json.dumps(meta))
    assert main(["detect", str(photos), "--quiet"]) == 1
    assert "board.first_square" in capsys.readouterr().err


# --- show and compare -----------------------------------------------------------------------------

def test_tilt_and_azimuth_of_a_normal():
    t, a = math.radians(3.0), math.radians(250.0)
    tilt, az, tilt_std, az_std = normal_tilt_azimuth([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)],
                                                     [1e-3, 1e-3, 0.0])
    assert tilt == pytest.approx(3.0) and az == pytest.approx(250.0)
    # An isotropic 1e-3 tangent error is 0.0573 deg in tilt, that over sin(tilt) in azimuth.
    assert tilt_std == pytest.approx(math.degrees(1e-3), rel=0.01) and az_std == pytest.approx(math.degrees(1e-3) / math.sin(t), rel=0.01)


def test_show_and_compare_report_the_true_rig(tmp_path, capsys):
    spec = rig_spec(tmp_path, water=4, air=3)
    truth, obs_dict = synthetic_capture(spec, noise_px=0.1, seed=1)
    calib = truth_calibration(truth, obs_dict)
    fields = {f.key: f.value for f in calibration_fields(calib)}
    assert fields["left.tilt_deg"] == pytest.approx(2.0) and fields["left.azimuth_deg"] == pytest.approx(30.0)
    assert fields["right.tilt_deg"] == pytest.approx(1.5) and fields["right.azimuth_deg"] == pytest.approx(200.0)
    t = np.asarray(truth["cameras"][1]["rig_from_camera"]["t"])
    assert fields["left->right.baseline_mm"] == pytest.approx(np.linalg.norm(t))
    assert fields["left->right.baseline_z_mm"] == pytest.approx(t[2])
    assert fields["residual.train.n_corners"] == 7 * 2 * 54
    cal = tmp_path / "truth.json"
    calib.save(cal)
    other = truth_calibration(truth, obs_dict)
    other.cameras[0].port = dataclasses.replace(other.cameras[0].port, d0_mm=other.cameras[0].port.d0_mm + 1.5)
    other.save(tmp_path / "other.json")
    (tmp_path / "observations.json").write_text(json.dumps(obs_dict))
    assert main(["show", str(cal), "--plot", str(tmp_path / "res.png")]) == 0
    out = capsys.readouterr().out
    assert "left port tilt" in out and "2.000 deg" in out and "baseline left->right" in out
    png = cv2.imread(str(tmp_path / "res.png"))
    assert png is not None and png.shape[1] > 600
    assert main(["compare", str(cal), str(tmp_path / "other.json")]) == 0
    out = capsys.readouterr().out
    d0_row = next(line for line in out.splitlines() if line.startswith("left port d0"))
    assert "(Δ +1.500)" in d0_row
    assert "(Δ +0.000)" in next(line for line in out.splitlines() if line.startswith("right port d0"))
    assert main(["compare", str(cal)]) == 2
    assert main(["show", str(tmp_path / "missing.json")]) == 2


def test_residual_plot_draws_every_camera(tmp_path):
    spec = rig_spec(tmp_path, water=3, air=2)
    truth, obs_dict = synthetic_capture(spec, noise_px=0.2, seed=2)
    calib = truth_calibration(truth, obs_dict)
    calib.held_out = {"water": [2]}
    out = residual_plot(calib, load_observations(obs_dict), tmp_path / "r.png")
    img = cv2.imread(str(out))
    # Two image panels side by side: wider than tall; a blank figure would be one colour.
    assert img.shape[1] > img.shape[0] and img.std() > 10


# --- the whole way: render -> photos -> import -> detect -> calibrate -> show -> compare ------------

@pytest.mark.slow
def test_own_photos_end_to_end_recover_port_and_baseline(tmp_path, capsys):
    water, air = (6, 5) if slow_reduced() else (10, 8)
    spec = rig_spec(tmp_path, water=water, air=air)
    render_capture(spec, tmp_path / "render", progress=False)
    rig = tmp_path / "myrig"
    truth = photos_from_render(tmp_path / "render", rig)
    # The README's "Calibrate your own rig" steps, as written there.
    steps = [
        ["import", str(rig), "--board", "9x6:25", "--prior", "t_mm=8"],
        ["detect", str(rig)],
        ["calibrate", str(rig), "--method", "refractive_ba", "--opt", "held_out=last:2"],
        ["calibrate", str(rig), "--method", "zhang", "--set", "water"],
        ["show", str(rig / "calibration_refractive_ba.json"), "--plot", str(rig / "residuals.png")],
        ["compare", str(rig / "calibration_refractive_ba.json"), str(rig / "calibration_zhang.json")],
    ]
    for argv in steps:
        assert main(argv + (["--quiet"] if argv[0] in ("import", "detect", "calibrate") else [])) == 0, argv
    out = capsys.readouterr().out
    assert "0 failed" in out
    from uwbench.methods.calibration import Calibration

    ba = Calibration.load(rig / "calibration_refractive_ba.json")
    pin = Calibration.load(rig / "calibration_zhang.json")
    for cam, true in zip(ba.cameras, truth["cameras"]):
        angle = math.degrees(math.acos(min(1.0, float(np.dot(cam.port.normal, true["port"]["normal"])))))
        assert angle < 0.15, (cam.name, angle)
        assert abs(cam.port.d0_mm - true["port"]["d0_mm"]) < 2.0, (cam.name, cam.port.d0_mm)
    true_b = np.asarray(truth["cameras"][1]["rig_from_camera"]["t"])

    def baseline(c):
        return c.cameras[1].rig_from_camera[1] - c.cameras[0].rig_from_camera[1]

    ba_err, pin_err = np.linalg.norm(baseline(ba) - true_b), np.linalg.norm(baseline(pin) - true_b)
    assert ba_err < 0.3, ba_err
    # The story the commands tell: the pinhole under water is off mostly along the optical axis.
    assert pin_err > 3 * ba_err and abs(baseline(pin)[2] - true_b[2]) > 0.5 * pin_err, (ba_err, pin_err)
    assert "left port tilt" in out and "baseline left->right" in out and "(Δ" in out
    assert cv2.imread(str(rig / "residuals.png")) is not None


def test_the_fast_check_goes_first_and_the_full_search_stays_last(small_rig, monkeypatch):
    """auto: findChessboardCorners with the fast check, then SB, then the full search; each only if
    the ones before found nothing. A grid the fast check lets through is the full search's grid."""
    import uwbench.bench.rig.chessboard as D

    root, truth = small_rig
    img = read_linear(root / "photos" / "water" / "left" / "pair0.jpg")
    # The property the order relies on: the fast check only adds an early "not found".
    fast, full = D._find_classic(img, 9, 6, fast_check=True), D._find_classic(img, 9, 6, fast_check=False)
    assert fast is not None and np.array_equal(fast, full)

    calls = []
    real_classic, real_sb = D._find_classic, D._find_sb

    def classic(img, cols, rows, fast_check=False):
        calls.append("classic-fast" if fast_check else "classic")
        return None if fast_check else real_classic(img, cols, rows, fast_check=False)

    def sb(*args):
        calls.append("sb")
        return found_by_sb[0] and real_sb(*args)

    monkeypatch.setattr(D, "_find_classic", classic)
    monkeypatch.setattr(D, "_find_sb", sb)
    found_by_sb = [True]
    det = detect_corners(img, 9, 6, first_square="white")
    assert calls == ["classic-fast", "sb"] and det.found_by == "sb"
    # Neither the fast check nor SB: the full search still finds the board.
    calls.clear()
    found_by_sb = [None]
    det = detect_corners(img, 9, 6, first_square="white")
    assert calls == ["classic-fast", "sb", "classic"] and det.found_by == "classic", det.reason
    err = np.linalg.norm(det.corners - np.asarray(truth["sets"]["water"][0]["corners"]["left"]), axis=1)
    assert err.max() < 0.6
    # detector="classic": the fast check, then the full search; never SB.
    calls.clear()
    det = detect_corners(img, 9, 6, detector="classic", first_square="white")
    assert calls == ["classic-fast", "classic"] and det.found_by == "classic"
