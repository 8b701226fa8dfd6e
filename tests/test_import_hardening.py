"""`uwbench import` against careless or hostile input: damaged images, float pixels that are not
numbers, broken links and pipes in the photo folders, and boards and priors outside physical bounds.
Each is refused in one line naming the file or flag and the fix."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from uwbench.bench.cli import main
from uwbench.bench.rig.importer import parse_board, parse_priors
from uwbench.core import contracts
from uwbench.core.errors import DataError


def _smooth(size=(64, 48)) -> np.ndarray:
    """A grey image with texture everywhere, so that damaged entropy-coded data is noticed by the decoder."""
    rng = np.random.default_rng(3)
    noise = (rng.random((size[1], size[0])) * 255).astype(np.uint8)
    return cv2.GaussianBlur(noise, (0, 0), 2)


def _encoded(ext: str, img: np.ndarray | None = None) -> bytes:
    return cv2.imencode(ext, _smooth() if img is None else img)[1].tobytes()


def _garbled(data: bytes) -> bytes:
    """200 random bytes written over the middle third of the file: the header stays readable."""
    rng = np.random.default_rng(5)
    out = bytearray(data)
    start = len(data) // 3
    out[start:start + 200] = rng.integers(0, 256, 200, dtype=np.uint8).tobytes()
    return bytes(out)


def _rig(root: Path, bad_name: str, bad_bytes: bytes) -> Path:
    """water/left with one good image and water/right with a good one and the bad one."""
    for cam in ("left", "right"):
        (root / "water" / cam).mkdir(parents=True)
        (root / "water" / cam / "a.png").write_bytes(_encoded(".png"))
    (root / "water" / "right" / bad_name).write_bytes(bad_bytes)
    return root / "water" / "right" / bad_name


def _import_fails(root: Path, capsys, *words: str, code: int = 1) -> str:
    assert main(["import", str(root), "--board", "9x6:25", "--quiet"]) == code
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, err
    assert not (root / "capture.json").exists()
    return err


# --- every image decoded fully ---------------------------------------------------------------------

@pytest.mark.parametrize("name, make, words", [
    ("b.jpg", lambda: _encoded(".jpg")[: len(_encoded(".jpg")) // 2], "Premature end of JPEG file"),
    ("b.jpg", lambda: _garbled(_encoded(".jpg")), "Corrupt JPEG data"),
    ("b.tif", lambda: _garbled(_encoded(".tif")), "TIFF_Error"),
])
def test_a_damaged_image_that_opencv_still_returns_is_refused(tmp_path, capsys, name, make, words):
    """OpenCV returns these images (the lost part filled in); only the decoder's messages tell."""
    bad = _rig(tmp_path, name, make())
    assert cv2.imread(str(bad), cv2.IMREAD_UNCHANGED) is not None  # what the header-only check let through
    capsys.readouterr()
    _import_fails(tmp_path, capsys, f"{bad}: damaged", words, "copy it again")


def test_a_truncated_png_is_refused(tmp_path, capsys):
    data = _encoded(".png")
    bad = _rig(tmp_path, "b.png", data[: len(data) // 2])
    _import_fails(tmp_path, capsys, f"{bad}: cannot be decoded")


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_a_float_tiff_with_pixels_that_are_not_numbers_is_refused(tmp_path, capsys, value):
    img = np.full((48, 64), 0.5, np.float32)
    img[3, 4] = value
    img[10, 20] = value
    bad = _rig(tmp_path, "b.tif", _encoded(".tif", img))
    _import_fails(tmp_path, capsys, f"{bad}: 2 of 3072 pixel values are NaN or infinite", "export it again")


def test_good_images_of_every_kind_still_import(tmp_path, capsys):
    """The checks refuse damage only: JPEG, PNG (8 and 16 bit) and finite float TIFF pass, decoded once."""
    folder = tmp_path / "water"
    folder.mkdir()
    (folder / "a.jpg").write_bytes(_encoded(".jpg"))
    (folder / "b.png").write_bytes(_encoded(".png", _smooth().astype(np.uint16) * 257))
    (folder / "c.tif").write_bytes(_encoded(".tif", _smooth().astype(np.float32) / 255))
    assert main(["import", str(tmp_path), "--board", "9x6:25", "--quiet"]) == 0
    assert capsys.readouterr().err == ""


# --- the folders: what is neither a file nor a folder -------------------------------------------------

def test_a_camera_folder_that_is_a_broken_link_is_refused(tmp_path, capsys):
    """Skipped, it would make a stereo rig silently mono."""
    (tmp_path / "water" / "left").mkdir(parents=True)
    (tmp_path / "water" / "left" / "a.png").write_bytes(_encoded(".png"))
    (tmp_path / "water" / "right").symlink_to(tmp_path / "gone")
    _import_fails(tmp_path, capsys, f"{tmp_path / 'water' / 'right'}: a symbolic link to", "which does not exist",
                  "fix the link or remove it")


def test_a_set_folder_or_an_image_that_is_a_broken_link_is_refused(tmp_path, capsys):
    (tmp_path / "water").mkdir()
    (tmp_path / "water" / "a.png").write_bytes(_encoded(".png"))
    (tmp_path / "air").symlink_to(tmp_path / "gone")
    _import_fails(tmp_path, capsys, f"{tmp_path / 'air'}: a symbolic link to")
    (tmp_path / "air").unlink()
    (tmp_path / "water" / "b.png").symlink_to(tmp_path / "gone.png")
    _import_fails(tmp_path, capsys, f"{tmp_path / 'water' / 'b.png'}: a symbolic link to")


def test_a_link_to_a_real_camera_folder_still_imports(tmp_path, capsys):
    (tmp_path / "store" / "right").mkdir(parents=True)
    (tmp_path / "store" / "right" / "a.png").write_bytes(_encoded(".png"))
    (tmp_path / "water" / "left").mkdir(parents=True)
    (tmp_path / "water" / "left" / "a.png").write_bytes(_encoded(".png"))
    (tmp_path / "water" / "right").symlink_to(tmp_path / "store" / "right")
    assert main(["import", str(tmp_path), "--board", "9x6:25", "--quiet"]) == 0
    capsys.readouterr()


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="named pipes")
def test_a_named_pipe_is_refused_not_read(tmp_path, capsys):
    """Decoding a pipe would wait for a writer for ever."""
    (tmp_path / "water").mkdir()
    (tmp_path / "water" / "a.png").write_bytes(_encoded(".png"))
    fifo = tmp_path / "water" / "b.jpg"
    os.mkfifo(fifo)
    # A writer that closes at once: were the pipe read, the read ends (and this test fails) rather than hangs.
    writer = threading.Thread(target=lambda: open(fifo, "wb").close(), daemon=True)
    writer.start()
    try:
        _import_fails(tmp_path, capsys, f"{fifo}: neither a file nor a folder")
    finally:
        reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)  # lets the writer's open return
        writer.join(10)
        os.close(reader)


# --- the board and the priors: physical bounds ----------------------------------------------------------

@pytest.mark.parametrize("text, words", [
    ("9x6:1e-300", "from 0.5 to 1000"),
    ("9x6:0.4", "from 0.5 to 1000"),
    ("9x6:1001", "from 0.5 to 1000"),
    ("9x6:0", "positive"),
    ("99999999999x2:25", "at most 200 per side"),
    ("201x6:25", "at most 200 per side"),
    ("9" * 5000 + "x2:25", "at most 200 per side"),  # too long for int(): still the bound's error
    ("charuco:9x6:0.1:DICT_4X4_50:0.7", "from 0.5 to 1000"),
    ("charuco:999x6:30:DICT_4X4_50:0.7", "at most 200 per side"),
])
def test_the_board_is_bounded_physically(tmp_path, capsys, text, words):
    with pytest.raises(DataError, match=words):
        parse_board(text)
    (tmp_path / "water").mkdir()
    (tmp_path / "water" / "a.png").write_bytes(_encoded(".png"))
    assert main(["import", str(tmp_path), "--board", text, "--quiet"]) == 2  # a bad flag: usage error
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("uwbench import: error: --board") and words in err, err


def test_the_board_bounds_themselves_are_accepted():
    assert parse_board("200x3:0.5")["cols"] == 200
    assert parse_board("9x6:1000")["square_mm"] == 1000.0


@pytest.mark.parametrize("pair, words", [
    ("n_water=1000", "n_water must be a refractive index from 1 to 3"),
    ("n_glass=3.5", "n_glass must be a refractive index from 1 to 3"),
    ("n_air=nan", "n_air must be a refractive index"),
    ("t_mm=1e300", "t_mm must be a length >= 0 and <= 500 in mm"),
    ("t_mm=inf", "t_mm must be a length >= 0 and <= 500 in mm"),
    ("d0_mm=6000", "d0_mm must be a length >= 0 and <= 5000 in mm"),
])
def test_every_prior_is_bounded_physically(tmp_path, capsys, pair, words):
    with pytest.raises(DataError, match=words):
        parse_priors([pair])
    (tmp_path / "water").mkdir()
    (tmp_path / "water" / "a.png").write_bytes(_encoded(".png"))
    assert main(["import", str(tmp_path), "--board", "9x6:25", "--prior", pair, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--prior {pair!r}" in err and words in err and "; give" in err, err


def test_the_prior_bounds_themselves_are_accepted():
    """Oils and dense port materials are real: the index range is the spec's, not water's."""
    got = parse_priors(["n_water=1.47", "n_glass=3", "t_mm=500", "d0_mm=5000"])
    assert (got["n_water"], got["n_glass"], got["t_mm"], got["d0_mm"]) == (1.47, 3.0, 500.0, 5000.0)


def test_every_preset_passes_the_bounds():
    """The bounds are no narrower than a spec's own checks: a render's capture record passes its reader."""
    from uwbench.scenes.spec import load_spec, preset_names

    for name in preset_names():
        d = load_spec(name).to_dict()
        contracts.check_board(d["board"])
        contracts.check_priors({k: v for k, v in d["priors"].items() if v is not None})
