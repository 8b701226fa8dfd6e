"""Rigs of N cameras: specs, the calibration contract, refractive_ba and zhang, metrics.

Synthetic observations (exact corner projections, scenes.synthetic): fast, and what detection
cannot isolate. The renders of the 4-camera preset are checked against the optics with every
preset (tests/test_integrity.py).
"""

from __future__ import annotations

import dataclasses
import tomllib

import numpy as np
import pytest

from uwbench.bench.harness.metrics import score
from uwbench.bench.harness.oracle import truth_calibration
from uwbench.methods import refractive_ba, zhang
from uwbench.scenes.spec import MAX_CAMERAS, PRESET_DIR, SpecError, load_spec, parse_spec
from uwbench.scenes.synthetic import synthetic_capture


def _rig(n_cameras: int, water: int = 6, air: int = 5):
    """The aquacal-4cam preset (one shared plane) cut to its first n cameras and fewer views."""
    spec = load_spec("aquacal-4cam")
    return dataclasses.replace(spec, cameras=spec.cameras[:n_cameras],
                               views=dataclasses.replace(spec.views, water=water, air=air))


def _preset_data(name: str) -> dict:
    return tomllib.loads((PRESET_DIR / f"{name}.toml").read_text())


def _rows(df, metric):
    q = (df["metric"] == metric) & (df["view"] == "all")
    return df[q].set_index("camera")["value"]


def test_specs_take_up_to_max_cameras_and_refuse_more():
    data = _preset_data("aquacal-4cam")
    assert len(parse_spec(data).cameras) == 4
    too_many = dict(data, cameras=[dict(data["cameras"][0], name=f"c{i}") for i in range(MAX_CAMERAS + 1)])
    with pytest.raises(SpecError, match=rf"cameras: .*up to {MAX_CAMERAS}.*got {MAX_CAMERAS + 1}"):
        parse_spec(too_many)


@pytest.mark.parametrize("n_cameras", [3, 4])
def test_refractive_ba_calibrates_a_rig_of_n_cameras(n_cameras):
    truth, obs = synthetic_capture(_rig(n_cameras))
    calib = refractive_ba.calibrate(obs, held_out="last:1")
    assert calib.converged, calib.reason
    assert [c.name for c in calib.cameras] == [c["name"] for c in truth["cameras"]]
    df = score(calib, obs, truth, scene="rig")
    assert np.all(_rows(df, "normal_angle_deg") < 1e-3)
    assert np.all(np.abs(_rows(df, "d0_error_mm")) < 1e-3)
    baseline = _rows(df, "baseline_error_mm")
    # One row per camera after the reference, each against the reference camera.
    assert list(baseline.index) == [c["name"] for c in truth["cameras"][1:]]
    assert np.all(np.abs(baseline) < 1e-3)
    assert _rows(df, "points3d_max_mm").iloc[0] < 1e-3


@pytest.mark.parametrize("n_cameras", [3, 4])
def test_zhang_calibrates_an_in_air_rig_of_n_cameras(n_cameras):
    # Through a port with no glass and air outside, the in-air views are exactly pinhole: the rig is exact.
    truth, obs = synthetic_capture(_rig(n_cameras))
    calib = zhang.calibrate(obs, set="air")
    assert calib.converged, calib.reason
    for cam, tc in zip(calib.cameras[1:], truth["cameras"][1:]):
        assert np.abs(cam.rig_from_camera[1] - np.array(tc["rig_from_camera"]["t"])).max() < 1e-3, cam.name
    assert np.all(np.abs(_rows(score(calib, obs, truth, scene="rig"), "baseline_error_mm")) < 1e-3)


def test_baselines_are_per_camera_against_the_reference():
    truth, obs = synthetic_capture(_rig(4, water=3, air=0))
    calib = truth_calibration(truth, obs)
    moved = calib.camera("c11")
    R, t = moved.rig_from_camera
    moved.rig_from_camera = (R, t * (1 + 2.0 / np.linalg.norm(t)))  # 2 mm further from the reference
    baseline = _rows(score(calib, obs, truth, scene="rig"), "baseline_error_mm")
    assert baseline["c11"] == pytest.approx(2.0, abs=1e-9)
    assert np.all(np.abs(baseline.drop("c11")) < 1e-9)


def test_baseline_direction_is_its_angle_in_the_reference_frame():
    from scipy.spatial.transform import Rotation

    truth, obs = synthetic_capture(_rig(4, water=3, air=0))
    calib = truth_calibration(truth, obs)
    assert np.all(_rows(score(calib, obs, truth, scene="rig"), "baseline_angle_deg") < 1e-9)
    # c11 swung 1.5 deg about the reference camera's centre, at the same distance: a direction error only.
    ref, moved = calib.camera("c00"), calib.camera("c11")
    R, t = moved.rig_from_camera
    axis = np.cross(t - ref.rig_from_camera[1], [0.0, 0.0, 1.0])
    swing = Rotation.from_rotvec(np.radians(1.5) * axis / np.linalg.norm(axis)).as_matrix()
    moved.rig_from_camera = (R, ref.rig_from_camera[1] + swing @ (t - ref.rig_from_camera[1]))
    df = score(calib, obs, truth, scene="rig")
    angle = _rows(df, "baseline_angle_deg")
    assert angle["c11"] == pytest.approx(1.5, abs=1e-9)
    assert np.all(angle.drop("c11") < 1e-9)
    assert abs(_rows(df, "baseline_error_mm")["c11"]) < 1e-9


def test_points3d_use_every_camera_that_saw_a_corner():
    truth, obs = synthetic_capture(_rig(4, water=3, air=0))
    calib = truth_calibration(truth, obs)
    calib.held_out = {"water": [0, 1, 2]}
    assert _rows(score(calib, obs, truth, scene="rig"), "points3d_max_mm").iloc[0] < 1e-6
    # A wrong last camera moves the triangulated points: it is part of the triangulation.
    last = calib.cameras[-1]
    R, t = last.rig_from_camera
    last.rig_from_camera = (R, t + np.array([0.0, 0.0, 5.0]))
    assert _rows(score(calib, obs, truth, scene="rig"), "points3d_mean_mm").iloc[0] > 0.1


# --------------------------------------------------------------------------- [rig] shared_interface


def test_shared_interface_presets_are_one_plane_and_tell_the_capture():
    for name in ("aquacal-2cam", "aquacal-4cam"):
        spec = load_spec(name)
        assert spec.shared_interface and all(c.port.t_mm == 0 for c in spec.cameras)
        truth, obs = synthetic_capture(dataclasses.replace(spec, views=dataclasses.replace(spec.views, water=1, air=0)))
        assert obs["priors"]["shared_interface"] is True
        assert truth["spec"]["shared_interface"] is True


def test_a_port_copied_from_the_reference_camera_is_not_the_shared_plane():
    data = _preset_data("aquacal-2cam")
    right_port = data["cameras"][1]["port"]
    data["cameras"][1]["port"] = dict(data["cameras"][0]["port"])
    # The message gives the port that would be in the plane: the preset's own.
    with pytest.raises(SpecError, match=rf"cameras\[1\]\.port: rig.shared_interface = true.*d0_mm = {right_port['d0_mm']:.6f}"):
        parse_spec(data)
    del data["rig"]
    assert not parse_spec(data).shared_interface  # without the flag, per-camera ports are the user's choice


@pytest.mark.parametrize("edit, fragment", [
    (lambda d: d["cameras"][1]["port"].update(t_mm=2.0), r"cameras\[1\]\.port\.t_mm: .*no glass"),
    (lambda d: d["cameras"][1]["port"].update(d0_mm=d["cameras"][1]["port"]["d0_mm"] + 0.5), r"cameras\[1\]\.port: .*\+0\.5 mm off"),
    (lambda d: d.update(rig={"shared_interface": "yes"}), r"rig.shared_interface: must be true or false"),
    (lambda d: d.update(rig={"shared": True}), r"rig: unknown key"),
    (lambda d: d.update(cameras=d["cameras"][:1]), r"rig.shared_interface: needs at least two cameras"),
])
def test_shared_interface_mistakes_are_named(edit, fragment):
    data = _preset_data("aquacal-2cam")
    edit(data)
    with pytest.raises(SpecError, match=fragment):
        parse_spec(data)
