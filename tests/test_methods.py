"""The method interface and the first calibrators (zhang, li_efl, bashar_linear, refractive_ba), on synthetic corners from scenes.optics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.synth import observations, spec_with
from uwbench import methods
from uwbench.methods import base, bashar_linear, flatport, li_efl, refractive_ba, zhang
from uwbench.scenes import optics

ROOT = Path(__file__).resolve().parents[1]


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)))


# --------------------------------------------------------------------------- the methods' camera model


def test_flatport_model_equals_the_truth_optics():
    n = np.array([0.05, -0.03, 1.0])
    n /= np.linalg.norm(n)
    true_port = optics.FlatPort(tuple(n), 18.0, 9.0, 1.0, 1.52, 1.34)
    model_port = flatport.Port(tuple(n), 18.0, 9.0, 1.0, 1.52, 1.34)
    K = optics.camera_matrix(1371.0, 1368.0, 961.2, 538.7)
    dist = [-0.06, 0.02, 0.0008, -0.0005, 0.001]
    rng = np.random.default_rng(3)
    X = rng.uniform([-250, -140, 350], [250, 140, 900], (3000, 3))
    for medium in ("water", "air"):
        tp = optics.port_for_set(true_port, medium)
        mp = model_port.outside(medium)
        uv_true = optics.project(X, K, dist, tp)
        assert np.abs(flatport.project(X, K, dist, mp) - uv_true).max() < 1e-9
        o, d = flatport.backproject(uv_true, K, dist, mp)
        v = X - o
        assert np.linalg.norm(v - (v * d).sum(1)[:, None] * d, axis=1).max() < 1e-7  # mm off the ray


# --------------------------------------------------------------------------- observations and calibration files


def _small_obs():
    return observations(spec_with("sun2024", water=4, air=4))[1]


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda o: o.pop("board"), "board"),
        (lambda o: o.update(schema="uwbench.truth/1"), "schema"),
        (lambda o: o["sets"]["water"][1]["corners"].update(cam0=[[1.0, 2.0]] * 53), "sets.water[1].corners.cam0"),
        (lambda o: o["sets"]["water"][0]["corners"].update(cam9=None), "sets.water[0].corners.cam9"),
        (lambda o: o["cameras"][0].update(image_size=[1920]), "cameras[0].image_size"),
        (lambda o: o["priors"].update(n_water=0.5), "priors.n_water"),
    ],
)
def test_bad_observations_name_the_field(edit, field):
    obs = _small_obs()
    edit(obs)
    with pytest.raises(base.ObservationsError, match=field.replace("[", r"\[").replace("]", r"\]")):
        base.load_observations(obs)


def test_too_few_views_and_null_cameras_give_reasons_not_tracebacks():
    obs = _small_obs()
    obs["sets"]["air"] = obs["sets"]["air"][:2]
    c = zhang.calibrate(obs, set="air")
    assert not c.converged and "at least 3 air views" in c.reason
    obs = _small_obs()
    for v in obs["sets"]["water"]:
        v["corners"]["cam0"] = None
    for mod in (zhang, li_efl, bashar_linear, refractive_ba):
        c = mod.calibrate(obs)
        assert not c.converged and "water views of camera 'cam0'" in c.reason and "has 0" in c.reason, (mod.NAME, c.reason)


def test_parallel_boards_are_refused():
    spec = spec_with("sun2024", water=6, air=6, t_mm=0.0)
    truth, obs = observations(spec)
    K = np.array(truth["cameras"][0]["K"])
    dist = truth["cameras"][0]["dist"]
    pts = base.Board(9, 6, 25.0).points()
    for k, v in enumerate(obs["sets"]["air"]):  # every board fronto-parallel, only translated
        t = np.array([-100.0 + 15 * k, -60.0 + 8 * k, 400.0 + 60 * k])
        v["corners"]["cam0"] = optics.project(pts + t, K, dist).tolist()
    c = zhang.calibrate(obs, set="air")
    assert not c.converged and "same orientation" in c.reason and "tilt the board" in c.reason


def test_unknown_option_is_an_error_naming_the_valid_ones():
    with pytest.raises(base.OptionError, match="unknown option.*nope.*options are: .*free"):
        refractive_ba.calibrate(_small_obs(), nope=1)
    with pytest.raises(base.OptionError, match="dist_terms: expected an integer"):
        zhang.calibrate(_small_obs(), dist_terms="many")


def test_calibration_round_trips_and_checks_its_schema(tmp_path):
    c = zhang.calibrate(_small_obs(), set="air", held_out="last:1")
    p = tmp_path / "calibration.json"
    c.save(p)
    back = base.Calibration.load(p)
    assert back.method == "zhang" and back.held_out == {"air": [3]}
    np.testing.assert_array_equal(back.cameras[0].K, c.cameras[0].K)
    X = np.array([[10.0, -20.0, 500.0]])
    np.testing.assert_allclose(back.project("cam0", X), c.project("cam0", X), atol=1e-12)
    data = json.loads(p.read_text())
    data["cameras"][0]["K"] = [[1, 0], [0, 1]]
    with pytest.raises(base.CalibrationFileError, match=r"cameras\[0\]\.K"):
        base.Calibration.from_dict(data)
    data = json.loads(p.read_text())
    data["views"]["air"][0]["camera_from_board"]["cam0"]["R"] = np.diag([1, 1, -1]).tolist()
    with pytest.raises(base.CalibrationFileError, match="not a rotation"):
        base.Calibration.from_dict(data)


def test_held_out_pose_refinement_recovers_the_true_pose():
    spec = spec_with("sun2024-tilted", water=3, air=0)
    truth, obs = observations(spec)
    tc = truth["cameras"][0]
    cam = base.CameraModel("cam0", (1920, 1080), np.array(tc["K"]), np.array(tc["dist"]), flatport.Port.from_dict(tc["port"]))
    o = base.load_observations(obs)
    for k, view in enumerate(o.views("water")):
        pose = base.estimate_rig_pose([cam], view, o.board.points(), "water")["cam0"]
        true = truth["sets"]["water"][k]["camera_from_board"]["cam0"]
        assert np.abs(pose[0] - np.array(true["R"])).max() < 1e-9
        assert np.abs(pose[1] - np.array(true["t"])).max() < 1e-6


# --------------------------------------------------------------------------- zhang, li_efl, bashar_linear


def test_zhang_recovers_in_air_intrinsics():
    # t = 0: the in-air views through the housing are then an exact pinhole.
    truth, obs = observations(spec_with("sun2024-tilted", t_mm=0.0))
    c = zhang.calibrate(obs, set="air")
    assert c.converged
    assert np.abs(c.cameras[0].K - np.array(truth["cameras"][0]["K"])).max() < 0.1
    assert c.residuals["rmse_px"] < 1e-3


def test_li_efl_scaled_focal_length_is_about_n_water_times_air():
    truth, obs = observations(spec_with("sun2024"))
    c = li_efl.calibrate(obs)
    fx_air = truth["cameras"][0]["K"][0][0]
    n_w = truth["cameras"][0]["port"]["n_water"]
    assert c.converged and c.cameras[0].port is None
    assert abs(c.cameras[0].K[0, 0] / (n_w * fx_air) - 1) < 0.05


def test_radial_alignment_is_refraction_invariant():
    """Stage 1 of bashar_linear is exact behind a perpendicular port, whatever d0, glass and indices."""
    for d0, t, n_g in ((20.0, 10.0, 1.49), (60.0, 25.0, 1.7), (5.0, 0.0, 1.0)):
        truth, obs = observations(spec_with("sun2024", tilt_deg=0.0, d0_mm=d0, t_mm=t, n_glass=n_g, water=4, air=0))
        tc = truth["cameras"][0]
        cam = base.CameraModel("cam0", (1920, 1080), np.array(tc["K"]), np.array(tc["dist"]))
        pts = base.Board(9, 6, 25.0).points()
        for k, v in enumerate(obs["sets"]["water"]):
            d = cam.backproject(np.array(v["corners"]["cam0"]))[1]
            xy = d[:, :2] / d[:, 2:3]
            true = truth["sets"]["water"][k]["camera_from_board"]["cam0"]
            R_true, t_true = np.array(true["R"]), np.array(true["t"])
            best = min(bashar_linear.radial_alignment_pose(xy, pts), key=lambda c: np.abs(c[0] - R_true).max())
            assert np.abs(best[0] - R_true).max() < 1e-9
            assert np.abs(best[1] - t_true[:2]).max() < 1e-6


def test_bashar_linear_runs_and_keeps_its_perpendicular_port():
    truth, obs = observations(spec_with("sun2024"))
    c = bashar_linear.calibrate(obs)
    assert c.converged
    assert c.cameras[0].port.normal == (0.0, 0.0, 1.0)
    assert c.cameras[0].port.d0_mm > 0
    # Poses in front of the camera and the residual finite: the linear model is approximate, not broken.
    assert all(v["cam0"][1][2] > 0 for v in c.views["water"])
    assert c.residuals["reprojection_px"] < 5.0


# --------------------------------------------------------------------------- refractive_ba


@pytest.mark.parametrize("tilt_deg, azimuth_deg", [(2.0, 30.0), (4.0, -120.0)])
def test_refractive_ba_is_exact_on_noise_free_data(tilt_deg, azimuth_deg):
    truth, obs = observations(spec_with("sun2024-tilted", tilt_deg=tilt_deg, azimuth_deg=azimuth_deg, t_mm=12.0))
    c = refractive_ba.calibrate(obs)
    assert c.converged, c.reason
    cam, tc = c.cameras[0], truth["cameras"][0]
    assert angle_deg(cam.port.normal, tc["port"]["normal"]) < 0.01
    assert abs(cam.port.d0_mm - tc["port"]["d0_mm"]) < 0.05
    assert abs(cam.K[0, 0] - tc["K"][0][0]) < 0.01
    assert c.residuals["rmse_px"] < 1e-3
    assert c.residuals["by_set"]["water"]["train"]["rmse_px"] < 1e-3


def test_refractive_ba_uncertainty_matches_its_errors():
    """Monte Carlo over 30 seeds at sigma = 0.2 px: RMS(error / reported std) must be ~1."""
    spec = spec_with("sun2024-tilted")
    z = {"normal": [], "d0": [], "fx": []}
    for seed in range(30):
        truth, obs = observations(spec, 0.2, seed)
        c = refractive_ba.calibrate(obs)
        assert c.converged
        cam, tc, std = c.cameras[0], truth["cameras"][0], c.std["cam0"]
        z["normal"].append(angle_deg(cam.port.normal, tc["port"]["normal"]) / std["normal_angle_deg"])
        z["d0"].append((cam.port.d0_mm - tc["port"]["d0_mm"]) / std["d0_mm"])
        z["fx"].append((cam.K[0, 0] - tc["K"][0][0]) / std["fx"])
    for key, values in z.items():
        rms = float(np.sqrt(np.mean(np.square(values))))
        assert 0.7 <= rms <= 1.4, (key, rms)


def test_refractive_ba_names_poorly_observed_parameters():
    # Freeing t and n_water with few views: they trade off against d0 and must be flagged, not trusted.
    truth, obs = observations(spec_with("sun2024-tilted", water=4, air=4), 0.3, 1)
    c = refractive_ba.calibrate(obs, free="normal,d0,t,n_water")
    assert c.converged
    flagged = " ".join(c.extra["warnings"])
    assert "poorly observed" in flagged and ("t_mm" in flagged or "n_water" in flagged or "d0_mm" in flagged)
    for w in c.extra["warnings"]:
        name = w.split(" is poorly")[0].split(".", 1)[1]
        assert c.std["cam0"][name] > refractive_ba.POORLY_OBSERVED[name]


def test_refractive_ba_stereo_rig():
    truth, obs = observations(spec_with("liu2022-sim", water=6, air=6))
    c = refractive_ba.calibrate(obs)
    assert c.converged, c.reason
    for cam, tc in zip(c.cameras, truth["cameras"]):
        assert angle_deg(cam.port.normal, tc["port"]["normal"]) < 0.01
        assert abs(cam.port.d0_mm - tc["port"]["d0_mm"]) < 0.05
    t_true = np.array(truth["cameras"][1]["rig_from_camera"]["t"])
    assert np.abs(c.cameras[1].rig_from_camera[1] - t_true).max() < 0.05


# --------------------------------------------------------------------------- CLI


def test_cli_calibrate_and_methods(tmp_path, capsys):
    from uwbench.bench.cli import main

    _, obs = observations(spec_with("sun2024", water=5, air=5))
    p = tmp_path / "observations.json"
    p.write_text(json.dumps(obs))
    out = tmp_path / "zhang_air.json"
    assert main(["calibrate", str(p), "--method", "zhang", "--set", "air", "--out", str(out)]) == 0
    assert base.Calibration.load(out).extra["set"] == "air"
    assert main(["calibrate", str(p), "--method", "refractive_ba", "--opt", "free=normal,d0", "--opt", "held_out=4"]) == 0
    c = base.Calibration.load(tmp_path / "calibration_refractive_ba.json")
    assert c.held_out == {"water": [4]} and c.residuals["held_out"]["n_corners"] == 54
    assert main(["calibrate", str(p), "--method", "nope"]) == 2
    assert "unknown method 'nope'" in capsys.readouterr().err
    assert main(["calibrate", str(p), "--method", "zhang", "--opt", "bogus"]) == 2
    assert main(["methods"]) == 0
    listing = capsys.readouterr().out
    for name in methods.available():
        assert f"{name}:" in listing
    assert "--opt free=normal,d0" in listing
