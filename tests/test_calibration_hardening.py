"""Nonsense calibrations are refused, and fits that are wrong say so.

calibration.json's reader checks types and values field by field; ``show --plot`` writes neither
over a capture's images nor over a file that is not a plot; ``show`` and ``measure`` refuse
observations or a capture of another rig; ``measure`` fails when nothing could be measured; a fit
whose train residuals are far above the detection noise warns, naming its worst views.
"""

from __future__ import annotations

import copy
import json
import math

import pytest

from uwbench import methods
from uwbench.bench.cli import main
from uwbench.bench.harness import regress
from uwbench.bench.harness.oracle import truth_calibration
from uwbench.bench.rig import spherebar
from uwbench.bench.rig.show import show_text
from uwbench.methods.calibration import Calibration
from uwbench.methods.entry import RESIDUAL_WARN_RMSE_PX
from uwbench.methods.errors import CalibrationFileError
from uwbench.methods.observations import load_observations
from uwbench.methods.residuals import compute_residuals

from .synth import observations, spec_with


@pytest.fixture(scope="module")
def stereo():
    """(truth, observations dict, the true calibration) of a small synthetic liu2022-sim rig."""
    truth, obs = observations(spec_with("liu2022-sim", water=3, air=2), noise_px=0.1)
    return truth, obs, truth_calibration(truth, obs)


def _cal_dict(stereo) -> dict:
    return json.loads(json.dumps(stereo[2].to_dict()))


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


# --------------------------------------------------------------------------- the reader


def _set(path: str, value):
    def edit(d):
        *keys, last = path.split(".")
        for k in keys:
            d = d[int(k)] if k.isdigit() else d[k]
        d[int(last) if last.isdigit() else last] = value
    return edit


BAD_FIELDS = [
    (_set("cameras.0.port.normal", [0.0, 0.0, math.inf]), r"cameras\[0\]\.port\.normal"),
    (_set("cameras.0.port.normal", [0.0, math.nan, 1.0]), r"cameras\[0\]\.port\.normal"),
    (_set("cameras.0.port.normal", [0.0, 0.0, 2.0]), r"cameras\[0\]\.port\.normal: .*unit vector"),
    (_set("cameras.0.port.normal", [0.0, 0.0, -1.0]), r"cameras\[0\]\.port\.normal: .*n_z > 0"),
    (_set("cameras.1.port.d0_mm", math.inf), r"cameras\[1\]\.port\.d0_mm"),
    (_set("cameras.0.port.d0_mm", 0.0), r"cameras\[0\]\.port\.d0_mm: must be a finite number > 0"),
    (_set("cameras.0.port.t_mm", -1.0), r"cameras\[0\]\.port\.t_mm"),
    (_set("cameras.0.port.n_glass", math.nan), r"cameras\[0\]\.port\.n_glass"),
    (_set("cameras.0.port.n_water", 0.9), r"cameras\[0\]\.port\.n_water: .*>= 1"),
    (_set("cameras.0.port.n_water", "1.333"), r"cameras\[0\]\.port\.n_water"),
    (_set("cameras.0.port", [1, 2]), r"cameras\[0\]\.port: must be an object"),
    (_set("converged", "false"), r"converged: must be true or false"),
    (_set("converged", 1), r"converged: must be true or false"),
    (_set("cameras.0.image_size", [-2048, 1536]), r"cameras\[0\]\.image_size: .*integers > 0"),
    (_set("cameras.0.image_size", [0, 1536]), r"cameras\[0\]\.image_size"),
    (_set("cameras.0.image_size", [2048.5, 1536]), r"cameras\[0\]\.image_size"),
    (_set("cameras.0.image_size", [2048]), r"cameras\[0\]\.image_size"),
    (lambda d: d["cameras"][0].pop("image_size"), r"cameras\[0\]\.image_size"),
    (_set("cameras", []), r"cameras: a converged calibration needs at least one camera"),
    (_set("cameras.0.K", [[1, 0], [0, 1]]), r"cameras\[0\]\.K"),
    (_set("cameras.0.K", [[math.nan, 0, 1], [0, 1, 1], [0, 0, 1]]), r"cameras\[0\]\.K"),
    (_set("cameras.0.K", [[-1000, 0, 1], [0, 1000, 1], [0, 0, 1]]), r"cameras\[0\]\.K: .*fx, fy > 0"),
    (_set("cameras.0.K", [[1000, 0, 1], [0, 1000, 1], [0, 0, 0]]), r"cameras\[0\]\.K"),
    (_set("cameras.0.K", [["1000", 0, 1], [0, 1000, 1], [0, 0, 1]]), r"cameras\[0\]\.K"),
    (_set("cameras.0.K", [[True, 0, 1], [0, 1000, 1], [0, 0, 1]]), r"cameras\[0\]\.K"),
    (_set("cameras.0.dist", [0, 0, 0, 0, math.inf]), r"cameras\[0\]\.dist"),
    (_set("cameras.0.dist", [0, 0]), r"cameras\[0\]\.dist"),
    (_set("cameras.1.name", "left"), r"cameras: the name 'left' appears twice"),
    (_set("cameras.0.name", ""), r"cameras\[0\]\.name"),
    (_set("runtime_s", math.nan), r"runtime_s"),
    (_set("method", None), r"method"),
    (_set("views", []), r"views: must map each set"),
]


@pytest.mark.parametrize("edit, field", BAD_FIELDS)
def test_the_reader_refuses_nonsense_naming_the_field(stereo, edit, field):
    d = _cal_dict(stereo)
    edit(d)
    with pytest.raises(CalibrationFileError, match=field):
        Calibration.from_dict(d, "cal.json")


def test_the_reader_takes_what_calibrate_writes(stereo, tmp_path):
    back = Calibration.from_dict(_cal_dict(stereo))
    assert back.converged is True and [c.name for c in back.cameras] == ["left", "right"]
    # A failed run has no cameras (calibrate writes it so that the user sees the reason).
    failed = Calibration.failed("zhang", {}, "MethodError: too few views")
    failed.save(tmp_path / "failed.json")
    assert Calibration.load(tmp_path / "failed.json").reason == "MethodError: too few views"
    # A pinhole camera has port null; n_air may be left out of a port (1.0).
    d = _cal_dict(stereo)
    d["cameras"][0]["port"] = None
    d["cameras"][1]["port"].pop("n_air")
    assert Calibration.from_dict(d).cameras[1].port.n_air == 1.0


@pytest.mark.parametrize("command", ["show", "compare"])
def test_show_and_compare_refuse_an_infinite_port_in_one_line(stereo, tmp_path, capsys, command):
    d = _cal_dict(stereo)
    d["cameras"][0]["port"]["normal"] = [0.0, 0.0, math.inf]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(d))  # Python writes Infinity, which json.loads reads back
    stereo[2].save(tmp_path / "good.json")
    argv = ["show", str(bad)] if command == "show" else ["compare", str(tmp_path / "good.json"), str(bad)]
    assert main(argv) == 1
    captured = capsys.readouterr()
    assert captured.out == ""
    assert f"{bad}: cameras[0].port.normal: must be 3 finite numbers" in _one_line(captured.err)


def test_a_string_converged_is_not_shown_as_yes(stereo, tmp_path, capsys):
    d = _cal_dict(stereo)
    d["converged"] = "false"
    (tmp_path / "c.json").write_text(json.dumps(d))
    assert main(["show", str(tmp_path / "c.json")]) == 1
    captured = capsys.readouterr()
    assert "yes" not in captured.out and "converged: must be true or false (a JSON boolean), got 'false'" in captured.err


# --------------------------------------------------------------------------- show --plot


def _capture_folder(tmp_path, cameras):
    """A capture folder as `uwbench import` leaves one: capture.json and an image per camera and view."""
    cap = tmp_path / "cap"
    sets = {}
    for s in ("water", "air"):
        sets[s] = [{"images": {c: f"{s}/{c}/img_000.png" for c in cameras}}]
        for c in cameras:
            (cap / s / c).mkdir(parents=True)
            (cap / s / c / "img_000.png").write_bytes(b"\x89PNG\r\n\x1a\n a photo of the board")
    meta = {"schema": "uwbench.capture/1", "board": {"cols": 9, "rows": 6, "square_mm": 30.0},
            "cameras": [{"name": c, "image_size": list(size)} for c, size in cameras.items()],
            "priors": {"n_air": 1.0, "n_glass": 1.49, "n_water": 1.333, "t_mm": 10.0}, "sets": sets}
    (cap / "capture.json").write_text(json.dumps(meta))
    return cap


def test_show_plot_never_writes_over_a_capture_image_or_a_file_that_is_not_a_plot(stereo, tmp_path, capsys):
    _, obs, calib = stereo
    cap = _capture_folder(tmp_path, {"left": (2048, 1536), "right": (2048, 1536)})
    cal = cap / "calibration_truth.json"
    calib.save(cal)
    (cap / "observations.json").write_text(json.dumps(obs))
    image = cap / "water" / "left" / "img_000.png"
    before = image.read_bytes()
    assert main(["show", str(cal), "--plot", str(image)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert f"--plot {image}: is inside the image folders of the capture {cap.resolve()}" in _one_line(captured.err)
    assert image.read_bytes() == before
    # A new file in such a folder would be taken for a capture image (`detect` reads every one).
    assert main(["show", str(cal), "--plot", str(cap / "water" / "left" / "new.png")]) == 2
    assert not (cap / "water" / "left" / "new.png").exists()
    capsys.readouterr()
    # Someone's photo outside a capture: not a plot, so not overwritten.
    photo = tmp_path / "holiday.png"
    photo.write_bytes(b"\x89PNG\r\n\x1a\n someone's photo")
    assert main(["show", str(cal), "--plot", str(photo)]) == 2
    assert "exists and is not a plot written by uwbench" in _one_line(capsys.readouterr().err)
    assert photo.read_bytes() == b"\x89PNG\r\n\x1a\n someone's photo"
    # Beside the capture's files, and again over its own plot: written.
    assert main(["show", str(cal), "--plot", str(cap / "residuals.png")]) == 0
    assert main(["show", str(cal), "--plot", str(cap / "residuals.png")]) == 0
    assert "residual plot written" in capsys.readouterr().out


def test_show_plot_refuses_observations_of_another_rig(stereo, tmp_path, capsys):
    _, obs, calib = stereo
    cal = tmp_path / "cal.json"
    calib.save(cal)
    other = copy.deepcopy(obs)
    for c in other["cameras"]:
        c["image_size"] = [4096, 3072]  # every corner still inside: observations.json's own check passes
    (tmp_path / "other.json").write_text(json.dumps(other))
    out = tmp_path / "res.png"
    assert main(["show", str(cal), "--plot", str(out), "--observations", str(tmp_path / "other.json")]) == 1
    err = _one_line(capsys.readouterr().err)
    assert f"{tmp_path / 'other.json'}: camera 'left' has 4096 x 3072 px images, the calibration was made for 2048 x 1536 px" in err
    assert "pass its own with --observations" in err and not out.exists()
    renamed = json.loads(json.dumps(obs).replace('"right"', '"cam1"'))
    (tmp_path / "renamed.json").write_text(json.dumps(renamed))
    assert main(["show", str(cal), "--plot", str(out), "--observations", str(tmp_path / "renamed.json")]) == 1
    assert "has no camera 'right' of the calibration (it has 'left', 'cam1')" in _one_line(capsys.readouterr().err)
    (tmp_path / "own.json").write_text(json.dumps(obs))
    assert main(["show", str(cal), "--plot", str(out), "--observations", str(tmp_path / "own.json")]) == 0
    assert out.is_file()


# --------------------------------------------------------------------------- measure


def _sphere_capture(tmp_path, size=(2048, 1536), names=("left", "right")):
    cap = _capture_folder(tmp_path, {c: size for c in names})
    meta = json.loads((cap / "capture.json").read_text())
    meta["spherebar"] = {"postures": [{"images": {c: f"water/{c}/img_000.png" for c in names}}] * 3}
    (cap / "capture.json").write_text(json.dumps(meta))
    return cap


@pytest.mark.parametrize("size, names, words", [
    ((1024, 768), ("left", "right"), "camera 'left' has 1024 x 768 px images, the calibration was made for 2048 x 1536 px"),
    ((2048, 1536), ("cam0", "cam1"), "has no camera 'left' of the calibration (it has 'cam0', 'cam1')"),
])
def test_measure_refuses_a_calibration_of_another_rig(stereo, tmp_path, capsys, monkeypatch, size, names, words):
    cal = tmp_path / "cal.json"
    stereo[2].save(cal)
    cap = _sphere_capture(tmp_path, size, names)
    monkeypatch.setattr(spherebar, "detect_capture_outlines", lambda c: pytest.fail("measured with a foreign calibration"))
    assert main(["measure", str(cap), "--calibration", str(cal)]) == 1
    err = _one_line(capsys.readouterr().err)
    assert f"{cal}: not a calibration of this rig: {cap / 'capture.json'} {words}" in err
    assert not list(cap.glob("spherebar_*.json"))


def test_measure_fails_when_no_posture_could_be_measured(stereo, tmp_path, capsys, monkeypatch):
    cal = tmp_path / "cal.json"
    stereo[2].save(cal)
    cap = _sphere_capture(tmp_path)
    monkeypatch.setattr(spherebar, "detect_capture_outlines",
                        lambda c: {"postures": [{}, {}, {}], "truth": None, "capture": str(c)})
    assert main(["measure", str(cap), "--calibration", str(cal)]) == 1
    err = _one_line(capsys.readouterr().err)
    assert f"{cap}: none of its 3 sphere-bar postures could be measured with {cal} (posture 1: " in err
    assert not list(cap.glob("spherebar_*.json"))
    # One measured posture of three is a result (the table says why the others were not).
    ok = {"posture": 2, "ok": True}
    assert spherebar.measured_or_raise({"postures": [{"posture": 1, "ok": False, "reason": "x"}, ok]}, "c") is None


# --------------------------------------------------------------------------- residuals far above the noise


def _reversed_views(obs: dict, set_name: str, camera: str, views: list[int]) -> dict:
    """Observations with the corner order of some views of one camera reversed (a detector's 180-degree flip)."""
    bad = copy.deepcopy(obs)
    for k in views:
        bad["sets"][set_name][k]["corners"][camera] = bad["sets"][set_name][k]["corners"][camera][::-1]
    return bad


def test_a_fit_far_above_the_detection_noise_warns_naming_its_worst_views():
    # In a rig the board's pose is shared, so one camera's flipped view cannot be fitted away.
    obs = observations(spec_with("liu2022-sim", water=4, air=3), noise_px=0.1)[1]
    ba = methods.get("refractive_ba")
    ok = ba.calibrate(obs, held_out="")
    assert ok.converged and ok.residuals["rmse_px"] < RESIDUAL_WARN_RMSE_PX
    assert not any("train residual rmse" in w for w in ok.extra.get("warnings", []))
    bad_obs = _reversed_views(obs, "water", "right", [1])
    bad = ba.calibrate(bad_obs, held_out="")
    rmse = bad.residuals["rmse_px"]
    assert bad.converged and rmse > RESIDUAL_WARN_RMSE_PX
    w = bad.extra["warnings"][0]  # first, before the method's own
    assert w.startswith(f"train residual rmse {rmse:.3g} px is far above corner detection noise (under 0.5 px; warned "
                        f"above {RESIDUAL_WARN_RMSE_PX:g} px)"), w
    worst = w.split("worst views: ")[1].split(", ")
    assert len(worst) == 3 and worst[0].startswith("water[1] "), w
    assert all(v.endswith(" px") and v.split(" ")[1] in ("left", "right") for v in worst)
    # Words only: the residuals are those compute_residuals gives, and the metrics with them.
    assert bad.residuals == compute_residuals(bad, load_observations(bad_obs))


def test_show_puts_warnings_first_and_regress_reports_those_of_gated_methods(stereo):
    calib = copy.deepcopy(stereo[2])
    calib.extra["warnings"] = ["train residual rmse 31.2 px is far above corner detection noise"]
    lines = show_text(calib, "cal.json:").splitlines()
    assert lines[1] == "  WARNING: train residual rmse 31.2 px is far above corner detection noise"
    baseline = {"values": [{"scene": "s", "method": "zhang", "metric": "converged", "value": 1.0, "tolerance": 0.0}],
                "rule": {"regression": "now > value + tolerance"}}
    warnings = {("s", "zhang"): ["w1", "w1", "w2", "w3", "w4"], ("s", "not_gated"): ["x"]}
    shown = regress.gated_warnings(warnings, baseline)
    assert shown == {("s", "zhang"): ["w1", "w2", "w3", "w4"]}
    code, text = regress.report([], [], baseline, "ci.json", warnings=shown)
    assert code == 0 and "no regression" in text
    assert "  WARNING s/zhang: w1" in text and "  WARNING s/zhang: w3" in text and "w4" not in text
    assert "  WARNING s/zhang: 1 more in its calibration files" in text and "not_gated" not in text
