"""What a hostile pass over the newer surfaces found, held: one test per kind of failure.

Devices and pipes are never written over; an --out that holds someone else's file is refused; a
render or sweep does not take over a folder of someone else's files; calibration.json, observations,
baselines and sweep files with nonsense in any field are refused naming it; images whose header
claims more pixels than OpenCV decodes are a one-line error; a render's image edited after detection
is not calibrated silently; non-Parquet files in a sweep's results/ are not read.
"""

from __future__ import annotations

import json
import math
import os
import struct
import zlib
from pathlib import Path

import pytest

from uwbench.bench.cli import main
from uwbench.bench.harness import regress
from uwbench.bench.harness import sweep as sw
from uwbench.bench.harness.oracle import truth_calibration
from uwbench.bench.harness.report_compare import compare_folders
from uwbench.core import contracts, files
from uwbench.core.errors import DataError
from uwbench.methods.calibration import Calibration
from uwbench.methods.errors import CalibrationFileError, ObservationsError
from uwbench.methods.observations import load_observations

from .synth import observations, spec_with
from .synth import write_tiny_spec as write_spec

ROOT = Path(__file__).resolve().parents[1]


def _one_line(err: str, command: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines and lines[-1].startswith(f"uwbench {command}: error: "), err
    assert "Traceback" not in err and "internal error" not in err, err
    return lines[-1]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory, variant):
    """A rendered, detected and zhang-calibrated tiny capture (160 x 90, 4 views), and its spec."""
    root = tmp_path_factory.mktemp("hostile")
    spec = write_spec(root, water=4)
    cap = root / "cap"
    assert main(["render", spec, "--out", str(cap), "--quiet"]) == 0
    assert main(["calibrate", str(cap), "--method", "zhang", "--set", "water", "--quiet"]) == 0
    return cap, spec


@pytest.fixture(scope="module")
def stereo():
    truth, obs = observations(spec_with("liu2022-sim", water=3, air=2), noise_px=0.1)
    return obs, json.loads(json.dumps(truth_calibration(truth, obs).to_dict()))


# --------------------------------------------------------------------------- data loss


def test_an_atomic_write_never_replaces_a_pipe_or_device(tmp_path):
    """os.replace over /dev/full (as root) made it a regular file: a target that is not a regular file is refused."""
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(DataError, match="not a regular file"):
        files.atomic_write_json(fifo, {"a": 1})
    assert fifo.is_fifo() and not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())
    (tmp_path / "dir").mkdir()
    with pytest.raises(DataError, match="a folder"):
        files.atomic_write_bytes(tmp_path / "dir", b"x")
    link = tmp_path / "link.json"  # a link is replaced, its target kept: the link is the name asked for
    (tmp_path / "target.json").write_text("keep")
    link.symlink_to(tmp_path / "target.json")
    files.atomic_write_json(link, {"a": 1})
    assert (tmp_path / "target.json").read_text() == "keep" and json.loads(link.read_text()) == {"a": 1}


def test_calibrate_out_writes_over_its_own_calibrations_only(rendered, tmp_path, capsys):
    cap, spec = rendered
    argv = ["calibrate", str(cap), "--method", "zhang", "--set", "water", "--quiet", "--out"]
    spec_copy = tmp_path / "tiny.toml"
    spec_copy.write_text(open(spec).read())
    before = spec_copy.read_bytes()
    assert main(argv + [str(spec_copy)]) == 2  # a spec (or notes, a CSV) the user named by mistake
    assert "is not a uwbench.calibration/1 file uwbench wrote" in _one_line(capsys.readouterr().err, "calibrate")
    assert spec_copy.read_bytes() == before
    link = tmp_path / "t.json"  # a link to a capture's own file, under another name
    link.symlink_to(cap / "truth.json")
    truth = (cap / "truth.json").read_bytes()
    assert main(argv + [str(link)]) == 2
    assert "would overwrite a capture's truth.json" in _one_line(capsys.readouterr().err, "calibrate")
    assert link.is_symlink() and (cap / "truth.json").read_bytes() == truth
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    assert main(argv + [str(fifo)]) == 2
    assert "not a regular file" in _one_line(capsys.readouterr().err, "calibrate") and fifo.is_fifo()
    ours = tmp_path / "mine.json"  # its own calibration is rewritten, as before
    assert main(argv + [str(ours)]) == 0 and main(argv + [str(ours)]) == 0
    assert Calibration.load(ours).converged


def test_render_never_takes_over_a_folder_of_someone_elses_files(tmp_path, capsys, variant):
    spec = write_spec(tmp_path)
    photos = tmp_path / "photos"
    (photos / "water").mkdir(parents=True)
    mine = {photos / "capture.json": b'{"mine": 1}', photos / "truth.json": b'{"mine": 2}', photos / "water" / "a.png": b"png"}
    for p, data in mine.items():
        p.write_bytes(data)
    assert main(["render", spec, "--out", str(photos), "--quiet"]) == 1
    line = _one_line(capsys.readouterr().err, "render")
    assert "holds files that are not a render's (capture.json, truth.json, water)" in line and "new or empty folder" in line
    assert all(p.read_bytes() == data for p, data in mine.items())
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["render", spec, "--out", str(empty), "--quiet"]) == 0
    assert main(["render", spec, "--out", str(empty), "--quiet"]) == 0 and "cache hit" in capsys.readouterr().out


def test_a_sweep_never_writes_into_a_folder_of_someone_elses_files(tmp_path, capsys):
    body = ('scene = "sun2024"\nsource = "synthetic"\nmethods = ["truth"]\nseeds = 1\n'
            '[axes]\n"noise.corner_px" = [0.0]\n"views.water" = [4]\n"views.air" = [3]\n')
    path = tmp_path / "s.toml"
    path.write_text(body)
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.csv").write_text("mine")
    with pytest.raises(sw.SweepError, match=r"holds files that are not a sweep's \(summary.csv\) and no sweep.json"):
        sw.run_sweep(path, out, workers=1, progress=False, figures=False)
    assert (out / "summary.csv").read_text() == "mine"
    (out / "summary.csv").unlink()
    sw.run_sweep(path, out, workers=1, progress=False, figures=False)
    # A user's notes in results/ are neither deleted nor read as rows.
    (out / "results" / "notes.txt").write_text("mine")
    again = sw.run_sweep(path, out, workers=1, progress=False, figures=False, resume=True)
    assert again.ran == 0 and (out / "results" / "notes.txt").read_text() == "mine"
    assert set(sw.read_results(out)["method"]) == {"truth"}


# --------------------------------------------------------------------------- silent acceptances


def _edit(d: dict, path: str, value):
    *keys, last = path.split(".")
    for k in keys:
        d = d[int(k)] if k.isdigit() else d[k]
    d[int(last) if last.isdigit() else last] = value


@pytest.mark.parametrize("path, value, field", [
    ("residuals.reprojection_px", math.nan, r"residuals\.reprojection_px"),
    ("residuals.rmse_px", math.inf, r"residuals\.rmse_px"),
    ("residuals.reprojection_px", -0.5, r"residuals\.reprojection_px: must be a residual"),
    ("residuals.reprojection_px", "0.07", r"residuals\.reprojection_px"),
    ("residuals.n_corners", -4, r"residuals\.n_corners"),
    ("residuals", "good", r"residuals: must be an object"),
    ("std", [1], r"std: must be an object"),
    ("extra", [1], r"extra: must be an object"),
    ("extra.warnings", "oops", r"extra\.warnings: must be a list of strings"),
    ("extra.anything", math.nan, r"extra\.anything: NaN or infinite"),
    ("held_out", "all", r"held_out: must be an object"),
    ("held_out", {"water": [0, 0]}, r"held_out\.water: must be a list of distinct view indices"),
    ("held_out", {"water": [99]}, r"held_out\.water"),
    ("reason", 3, r"reason: must be a string"),
    ("cameras.0.image_size", [10**12, 10**12], r"cameras\[0\]\.image_size: .*<= 100000"),
    ("cameras.0.K.0.0", 1e308, r"cameras\[0\]\.K: .*<= 10000 x the image's longer side"),
    ("cameras.0.K.1.0", 3.0, r"cameras\[0\]\.K"),
    ("cameras.1.port.n_water", 1e6, r"cameras\[1\]\.port\.n_water: .*<= 3"),
    ("cameras.1.port.t_mm", 1e4, r"cameras\[1\]\.port\.t_mm: .*<= 500"),
    ("cameras.1.rig_from_camera.t", [1e300, 0.0, 0.0], r"cameras\[1\]\.rig_from_camera\.t: .* is no pose"),
    ("views.water.0.camera_from_board.left.t", [0.0, 0.0, 1e9], r"views\.water\[0\]\.camera_from_board\.left\.t"),
])
def test_every_field_of_a_calibration_is_checked(stereo, path, value, field):
    d = json.loads(json.dumps(stereo[1]))
    d.setdefault("extra", {})
    _edit(d, path, value)
    with pytest.raises(CalibrationFileError, match=field):
        Calibration.from_dict(d, "cal.json")
    assert Calibration.from_dict(json.loads(json.dumps(stereo[1]))).converged  # the file as written passes


@pytest.mark.parametrize("data, words", [
    (b"\x89PNG\r\n\x1a\n\x00", "not a UTF-8 text file"),
    ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ("\ufeff{}".encode("utf-16"), "not a UTF-8 text file"),
])
def test_a_garbled_calibration_file_is_a_one_line_error(tmp_path, capsys, data, words):
    p = tmp_path / "c.json"
    p.write_bytes(data if isinstance(data, bytes) else data.encode())
    assert main(["show", str(p)]) == 1
    assert words in _one_line(capsys.readouterr().err, "show")
    (tmp_path / "d").mkdir()
    assert main(["show", str(tmp_path / "d")]) in (1, 2)
    _one_line(capsys.readouterr().err, "show")


def test_observations_refuse_unknown_priors_odd_failures_and_degenerate_corners(stereo):
    obs = stereo[0]
    for edit, field in [
        (lambda o: o["priors"].__setitem__("t_m", 8.0), r"priors\.t_m: is not a prior; the priors are n_air"),
        (lambda o: o.__setitem__("failures", "none"), r"failures: must be a list"),
        (lambda o: o["sets"]["water"][0]["corners"].__setitem__("left", [[10.0, 10.0]] * len(o["sets"]["water"][0]["corners"]["left"])),
         r"sets\.water\[0\]\.corners\.left: all \d+ corners lie on one point or line"),
    ]:
        o = json.loads(json.dumps(obs, default=lambda a: a.tolist()))
        edit(o)
        with pytest.raises(ObservationsError, match=field):
            load_observations(o)
    with pytest.raises(contracts.ContractError, match="is not a prior"):
        contracts.check_priors({"n_water": 1.33, "colour": 3})


def test_show_plot_refuses_observations_with_other_views(rendered, tmp_path, capsys):
    cap, _ = rendered
    obs = json.loads((cap / "observations.json").read_text())
    obs["sets"]["water"] = obs["sets"]["water"][:2]
    (tmp_path / "o.json").write_text(json.dumps(obs))
    argv = ["show", str(cap / "calibration_zhang.json"), "--plot", str(tmp_path / "p.png"), "--observations", str(tmp_path / "o.json")]
    assert main(argv) == 1
    assert "has 2 water views, the calibration 4" in _one_line(capsys.readouterr().err, "show")
    assert not (tmp_path / "p.png").exists()


def test_calibrate_refuses_a_render_whose_image_changed_after_detection(rendered, tmp_path, capsys):
    import shutil

    cap = tmp_path / "cap"
    shutil.copytree(rendered[0], cap)
    img = sorted((cap / "water").glob("*.png"))[1]
    img.write_bytes(img.read_bytes()[: len(img.read_bytes()) // 2])  # truncated in copying
    assert main(["calibrate", str(cap), "--method", "zhang", "--set", "water", "--out", str(tmp_path / "c.json"), "--quiet"]) == 1
    line = _one_line(capsys.readouterr().err, "calibrate")
    assert f"{img}: missing or changed since it was rendered" in line and "uwbench render" in line
    assert not (tmp_path / "c.json").exists()


def test_a_spec_square_side_is_the_capture_records_range(tmp_path, capsys):
    spec = write_spec(tmp_path)
    text = open(spec).read()
    for bad in ("1e-300", "0.1", "5000.0"):
        p = tmp_path / "s.toml"
        p.write_text(text.replace("square_mm = 25.0", f"square_mm = {bad}"))
        assert main(["render", str(p), "--out", str(tmp_path / "r"), "--quiet"]) == 1
        assert "board.square_mm: must be" in _one_line(capsys.readouterr().err, "render")


def test_a_sweep_noise_level_has_an_upper_bound(tmp_path):
    p = tmp_path / "s.toml"
    for key, bad in (("noise.corner_px", "1e300"), ("noise.corner_px", "101"), ("noise.image_gray", "256")):
        source = "render" if "image" in key else "synthetic"
        p.write_text(f'scene = "sun2024"\nsource = "{source}"\n[axes]\n"{key}" = [{bad}]\n')
        with pytest.raises(sw.SweepError, match=rf"{key}.*is not a noise level; give finite numbers from 0 to"):
            sw.plan(sw.load_sweep(p))


@pytest.mark.parametrize("edit, field", [
    (lambda v: v.__setitem__("method", "nope"), r"values\[0\]\.method: 'nope' is not a method"),
    (lambda v: v.__setitem__("scene", "nowhere"), r"values\[0\]\.scene: 'nowhere' is not a scene of the ci experiment"),
    (lambda v: v.__setitem__("metric", "happiness"), r"values\[0\]\.metric: 'happiness' is not a gated metric"),
    (lambda v: v.__setitem__("unit", "parsec"), r"values\[0\]\.unit: not a baseline field"),
])
def test_a_baseline_naming_what_the_gate_never_produces_is_refused_before_the_run(tmp_path, edit, field):
    data = json.loads((ROOT / regress.DEFAULT_BASELINE).read_text())
    edit(data["values"][0])
    p = tmp_path / "b.json"
    p.write_text(json.dumps(data))
    with pytest.raises(regress.BaselineError, match=field):
        regress.load_baseline(p)


# --------------------------------------------------------------------------- tracebacks


def _png_header(width: int, height: int) -> bytes:
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 100)) + chunk(b"IEND", b"")


def test_an_image_claiming_billions_of_pixels_is_a_one_line_error(rendered, tmp_path, capsys):
    import shutil

    cam = tmp_path / "rig" / "water" / "cam0"
    cam.mkdir(parents=True)
    for p in sorted((rendered[0] / "water").glob("*.png")):
        shutil.copy(p, cam / p.name)
    bomb = cam / "zz.png"
    bomb.write_bytes(_png_header(60000, 60000))
    assert main(["import", str(tmp_path / "rig"), "--board", "9x6:25", "--quiet"]) == 1
    assert f"{bomb}: OpenCV refuses to decode it" in _one_line(capsys.readouterr().err, "import")


def test_reproduce_names_a_report_table_that_is_not_text(tmp_path, capsys):
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "t.md").write_text("| x |\n|---|\n| 1.0 |\n")
    (tmp_path / "b" / "t.md").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(DataError, match=r"b/t.md: not a UTF-8 text file"):
        compare_folders(tmp_path / "a", tmp_path / "b")
    assert main(["reproduce", str(tmp_path / "a"), str(tmp_path / "b")]) == 1
    _one_line(capsys.readouterr().err, "reproduce")


def test_docs_refuse_a_broken_or_binary_doc_instead_of_skipping_it(tmp_path, capsys):
    (tmp_path / "reports").mkdir()
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").symlink_to(tmp_path / "nowhere.md")
    assert main(["docs", "--check", "--root", str(tmp_path)]) == 1
    assert "README.md: not a readable file (a broken link or a folder)" in _one_line(capsys.readouterr().err, "docs")
    (tmp_path / "README.md").unlink()
    (tmp_path / "README.md").write_bytes(b"\xff\xfe<!-- generated: x -->")
    assert main(["docs", "--check", "--root", str(tmp_path)]) == 1
    assert "README.md: not a UTF-8 text file" in _one_line(capsys.readouterr().err, "docs")


@pytest.mark.parametrize("flag, value", [("--views", "10,x"), ("--views", "10x30"), ("--board", "9x6x2"), ("--board", "9,6")])
def test_bench_methods_list_flags_refuse_stray_text(capsys, flag, value):
    assert main(["bench", "methods", flag, value, "--repeats", "1"]) == 2
    assert flag in _one_line(capsys.readouterr().err, "bench")
