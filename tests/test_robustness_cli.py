"""Hostile use of the CLI on tiny real renders (160 x 90): exit codes, one-line messages, no data loss."""

import json
import os
import shutil
import tempfile

import cv2
import numpy as np
import pytest

from uwbench.bench.cli import main
from uwbench.core import files
from uwbench.core.errors import DataError, UsageError
from uwbench.scenes.capture import CACHE_FILE

from .synth import write_tiny_spec as write_spec


def one_line_error(err, command):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines and lines[-1].startswith(f"uwbench {command}: error: "), err
    assert "Traceback" not in err, err
    return lines[-1]


@pytest.fixture
def capture(tmp_path, variant, capsys):
    """A rendered and detected 3-view capture, plus its spec path."""
    spec = write_spec(tmp_path)
    cap = tmp_path / "cap"
    assert main(["render", spec, "--out", str(cap), "--quiet"]) == 0
    assert main(["detect", str(cap), "--quiet"]) == 0
    capsys.readouterr()
    return cap, spec


def truth_error_px(cap):
    truth = json.loads((cap / "truth.json").read_text())
    obs = json.loads((cap / "observations.json").read_text())
    errs = [np.linalg.norm(np.array(o["corners"]["cam0"]) - np.array(t["corners"]["cam0"]), axis=1)
            for o, t in zip(obs["sets"]["water"], truth["sets"]["water"]) if o["corners"]["cam0"] is not None]
    assert len(errs) >= 2, "too few views detected to compare"
    return float(np.median(np.concatenate(errs)))  # median: at 160 x 90 a corner or two may be poor


# --------------------------------------------------------------------------- data loss


def test_calibrate_redetects_observations_of_an_older_render(capture, tmp_path, capsys):
    cap, _ = capture
    assert main(["render", write_spec(tmp_path, seed=4), "--out", str(cap), "--quiet"]) == 0
    assert truth_error_px(cap) > 5  # the old corners no longer fit the new images
    capsys.readouterr()
    rc = main(["calibrate", str(cap), "--method", "zhang", "--set", "water", "--quiet"])
    err = capsys.readouterr().err
    assert rc in (0, 1) and "detected from another render" in err and "detecting corners again" in err, err
    manifest = json.loads((cap / CACHE_FILE).read_text())
    assert json.loads((cap / "observations.json").read_text())["source"]["capture_key"] == manifest["key"]
    assert truth_error_px(cap) < 0.5


def test_calibrate_refuses_a_stale_observations_file(capture, tmp_path, capsys):
    cap, _ = capture
    stale = (cap / "observations.json").read_bytes()
    assert main(["render", write_spec(tmp_path, seed=4), "--out", str(cap), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["calibrate", str(cap / "observations.json"), "--method", "zhang", "--set", "water"]) == 1
    line = one_line_error(capsys.readouterr().err, "calibrate")
    assert "another render" in line and f"uwbench detect {cap}" in line
    assert (cap / "observations.json").read_bytes() == stale  # refused, not silently rewritten


def test_interrupted_render_of_a_changed_spec_is_refused_then_resumes(capture, tmp_path, capsys, monkeypatch):
    cap, _ = capture
    from uwbench.scenes.render import Renderer

    real, calls = Renderer.render, []

    def render_then_interrupt(self, *a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    new_spec = write_spec(tmp_path, seed=4)
    monkeypatch.setattr(Renderer, "render", render_then_interrupt)
    assert main(["render", new_spec, "--out", str(cap), "--quiet"]) == 130
    assert "interrupted; rerun to resume" in capsys.readouterr().err
    monkeypatch.setattr(Renderer, "render", real)
    # One new image beside two old ones under the old capture.json: detection must refuse it.
    assert main(["detect", str(cap), "--quiet"]) == 1
    line = one_line_error(capsys.readouterr().err, "detect")
    assert "did not finish" in line and "uwbench render" in line
    assert main(["render", new_spec, "--out", str(cap), "--quiet"]) == 0
    assert "rendered 2 images" in capsys.readouterr().out  # the finished one was kept
    assert main(["detect", str(cap), "--quiet"]) == 0
    assert truth_error_px(cap) < 0.5


def test_detect_refuses_images_that_do_not_match_the_render(capture, capsys):
    cap, _ = capture
    shutil.copy(cap / "water" / "cam0_001.png", cap / "water" / "cam0_000.png")
    assert main(["detect", str(cap), "--quiet"]) == 1
    line = one_line_error(capsys.readouterr().err, "detect")
    assert "cam0_000.png" in line and "changed since it was rendered" in line


def test_detect_refuses_a_rendered_capture_without_manifest_but_takes_own_photos(capture, capsys):
    cap, _ = capture
    (cap / CACHE_FILE).unlink()
    assert main(["detect", str(cap), "--quiet"]) == 1
    assert CACHE_FILE in one_line_error(capsys.readouterr().err, "detect")
    # A user's own photos: capture.json without the rendered flag, no truth.json, no manifest.
    meta = json.loads((cap / "capture.json").read_text())
    del meta["rendered"]
    (cap / "capture.json").write_text(json.dumps(meta))
    (cap / "truth.json").unlink()
    assert main(["detect", str(cap), "--quiet"]) == 0
    assert "3 images detected" in capsys.readouterr().out


@pytest.mark.parametrize("name", ["observations.json", "observations_noise1gray_seed0.json", "truth.json", "capture.json",
                                  CACHE_FILE, "water/cam0_000.png", "photo.JPG"])
def test_calibrate_never_writes_over_capture_files(capture, capsys, name):
    cap, _ = capture
    target = cap / name
    before = target.read_bytes() if target.exists() else None
    assert main(["calibrate", str(cap / "observations.json"), "--method", "zhang", "--set", "water", "--out", str(target)]) == 2
    assert "--out" in one_line_error(capsys.readouterr().err, "calibrate")
    assert (target.read_bytes() if target.exists() else None) == before


def test_calibrate_out_that_is_the_input_or_a_folder(capture, tmp_path, capsys):
    cap, _ = capture
    obs = tmp_path / "obs.json"
    shutil.copy(cap / "observations.json", obs)
    before = obs.read_bytes()
    assert main(["calibrate", str(obs), "--method", "zhang", "--set", "water", "--out", str(obs)]) == 2
    assert "is the input" in one_line_error(capsys.readouterr().err, "calibrate")
    assert obs.read_bytes() == before
    assert main(["calibrate", str(obs), "--method", "zhang", "--set", "water", "--out", str(tmp_path)]) == 2
    assert "is a folder" in one_line_error(capsys.readouterr().err, "calibrate")


# --------------------------------------------------------------------------- tracebacks


@pytest.mark.parametrize("scale, words", [("inf", "positive finite"), ("100", "megapixels"), ("0", "positive finite"),
                                          ("-1", "positive finite"), ("nan", "positive finite"), ("0.001", "usable minimum")])
def test_render_refuses_bad_scales(tmp_path, capsys, scale, words):
    assert main(["render", "sun2024", "--scale", scale, "--out", str(tmp_path / "c")]) == 2
    assert words in one_line_error(capsys.readouterr().err, "render")
    assert not (tmp_path / "c").exists()


def test_render_out_an_existing_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("keep me")
    assert main(["render", write_spec(tmp_path), "--out", str(f)]) == 2
    assert "existing file" in one_line_error(capsys.readouterr().err, "render")
    assert f.read_text() == "keep me"


def test_unwritable_folder_is_a_one_line_error(capture, tmp_path, capsys, monkeypatch):
    # Tests run as root here, where chmod cannot make a folder unwritable: refuse the temp file instead.
    cap, spec = capture

    def denied(*a, dir=None, **k):
        raise PermissionError(13, "Permission denied", str(dir))

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    for argv, cmd in ((["render", spec, "--out", str(tmp_path / "new"), "--quiet"], "render"),
                      (["detect", str(cap), "--quiet"], "detect"),
                      (["calibrate", str(cap), "--method", "zhang", "--set", "water", "--quiet"], "calibrate")):
        assert main(argv) == 1
        line = one_line_error(capsys.readouterr().err, cmd)
        assert "Permission denied" in line and "permissions" in line and str(tmp_path) in line


def test_wrong_sized_image_in_own_photo_capture_names_the_file(capture, capsys):
    cap, _ = capture
    (cap / CACHE_FILE).unlink()
    (cap / "truth.json").unlink()
    meta = json.loads((cap / "capture.json").read_text())
    del meta["rendered"]
    (cap / "capture.json").write_text(json.dumps(meta))
    cv2.imwrite(str(cap / "water" / "cam0_001.png"), np.full((10, 10), 128, np.uint8))
    assert main(["detect", str(cap), "--quiet"]) == 1
    line = one_line_error(capsys.readouterr().err, "detect")
    assert "cam0_001.png" in line and "10 x 10" in line and "160 x 90" in line


def test_opt_given_twice_names_the_key(capture, capsys):
    cap, _ = capture
    assert main(["calibrate", str(cap), "--method", "zhang", "--opt", "held_out=last:1", "--opt", "held_out=0"]) == 2
    assert "--opt held_out: given twice" in one_line_error(capsys.readouterr().err, "calibrate")


@pytest.mark.parametrize("argv", [["calibrate", "CAP", "--method", "nosuch"], ["detect", "/nonexistent/capture"],
                                  ["render", "nosuch-preset"], ["calibrate", "CAP", "--method", "zhang", "--opt", "noequals"]])
def test_usage_errors_exit_2(capture, capsys, argv):
    cap, _ = capture
    assert main([str(cap) if a == "CAP" else a for a in argv]) == 2
    one_line_error(capsys.readouterr().err, argv[0])


# --------------------------------------------------------------------------- corrupt files


def test_garbage_cache_manifest_is_rebuilt_by_render_and_reported_by_detect(capture, capsys):
    cap, spec = capture
    garbage = bytes(range(256)) * 4
    (cap / CACHE_FILE).write_bytes(garbage)
    assert main(["detect", str(cap), "--quiet"]) == 1
    line = one_line_error(capsys.readouterr().err, "detect")
    assert CACHE_FILE in line and "UTF-8" in line
    assert main(["render", spec, "--out", str(cap), "--quiet"]) == 0
    assert "corrupt" in capsys.readouterr().out
    (cap / CACHE_FILE).write_bytes(garbage)
    assert main(["render", spec, "--out", str(cap), "--force", "--quiet"]) == 0
    assert main(["detect", str(cap), "--quiet"]) == 0


def test_garbage_inputs_name_the_file(capture, tmp_path, capsys):
    cap, _ = capture
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe\x00garbage")
    assert main(["render", str(bad)]) == 1
    assert str(bad) in one_line_error(capsys.readouterr().err, "render")
    obs = tmp_path / "obs.json"
    obs.write_bytes(b"\xff\xfe\x00garbage")
    assert main(["calibrate", str(obs), "--method", "zhang", "--set", "water"]) == 1
    assert str(obs) in one_line_error(capsys.readouterr().err, "calibrate")
    (cap / "capture.json").write_bytes(b"\x89PNG garbage")
    assert main(["detect", str(cap), "--quiet"]) == 1
    assert "capture.json" in one_line_error(capsys.readouterr().err, "detect")


# --------------------------------------------------------------------------- modes


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_atomic_writes_respect_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        files.atomic_write_bytes(tmp_path / "f.bin", b"x")
    finally:
        os.umask(old)
    assert (tmp_path / "f.bin").stat().st_mode & 0o777 == 0o666 & ~umask


def _raising(exc):
    def command(args):
        raise exc
    return command


@pytest.mark.parametrize("exc, code, shown_as_bug", [
    (DataError("x.json: board: bad"), 1, False),
    (UsageError("--flag: bad"), 2, False),
    (ValueError("math domain error"), 1, True),
    (KeyError("cam0"), 1, True),
])
def test_an_unexpected_exception_is_shown_as_a_bug_and_an_expected_one_as_itself(monkeypatch, capsys, exc, code, shown_as_bug):
    """Only uwbench's own errors (uwbench.core.errors) are reported as bad input; anything else is a bug
    in uwbench, said so, in one line, with how to get the traceback."""
    from uwbench.bench.cli import rig_commands

    monkeypatch.setattr(rig_commands, "cmd_presets", _raising(exc))
    assert main(["presets"]) == code
    line = one_line_error(capsys.readouterr().err, "presets")
    assert ("internal error (a bug in uwbench" in line and "rerun with -v for the traceback" in line) == shown_as_bug


def test_a_reader_that_closes_the_pipe_gets_no_error_message():
    """`uwbench methods | head -1`: the pipe closes early; that is not an error to print."""
    import subprocess
    import sys

    done = subprocess.run(f"{sys.executable} -m uwbench.bench.cli methods | head -c 10", shell=True, capture_output=True, text=True)
    assert done.stdout and done.stderr == ""


@pytest.mark.parametrize("argv, command, has_out", [(["detect", "somewhere"], "cmd_detect", False),
                                                    (["render", "sun2024"], "cmd_render", True)])
def test_a_file_system_error_suggests_out_only_to_a_command_that_has_it(monkeypatch, capsys, argv, command, has_out):
    from uwbench.bench.cli import rig_commands

    monkeypatch.setattr(rig_commands, command, _raising(PermissionError(13, "Permission denied", "somewhere/x.json")))
    assert main(argv) == 1
    line = one_line_error(capsys.readouterr().err, argv[0])
    assert "somewhere/x.json: Permission denied (check the folder's permissions" in line
    assert ("--out" in line) == has_out


def test_an_unknown_method_name_is_a_usage_error_everywhere(capsys):
    assert main(["bench", "methods", "--methods", "nope"]) == 2
    line = one_line_error(capsys.readouterr().err, "bench")
    assert "unknown method 'nope'; methods: zhang" in line


def test_a_monocular_method_calibrates_one_camera_of_a_rig(tmp_path, capsys):
    """sun_ga refuses a stereo capture with the way out; --camera NAME calibrates that camera alone."""
    from tests.synth import observations, spec_with
    from uwbench.bench.harness.pipeline import write_observations

    obs = write_observations(observations(spec_with("liu2022-sim", water=4, air=4))[1], tmp_path / "observations.json")
    fast = ["--opt", "generations=20", "--opt", "population=20", "--quiet"]  # strategy 3, a short GA: converges, coarsely
    assert main(["calibrate", str(obs), "--method", "sun_ga", *fast]) == 1
    assert "calibrate one of them (uwbench calibrate --camera NAME)" in capsys.readouterr().err
    assert main(["calibrate", str(obs), "--method", "sun_ga", "--camera", "right", *fast]) == 0
    calib = json.loads((tmp_path / "calibration_sun_ga_right.json").read_text())
    assert [c["name"] for c in calib["cameras"]] == ["right"]
    assert main(["calibrate", str(obs), "--method", "sun_ga", "--camera", "middle", *fast]) == 2
    assert "--camera middle: not a camera of" in one_line_error(capsys.readouterr().err, "calibrate")
