"""`uwbench score`: other tools' calibration files read as Calibrations and scored like the built-ins."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pandas as pd
import pytest

from uwbench import methods
from uwbench.bench.cli import main
from uwbench.bench.harness.submission import BundleError, detect_format, read_submission, score_submission
from uwbench.bench.harness.submission_formats import (
    SubmissionError,
    from_aquacal,
    from_calibmar,
    from_colmap_cameras,
    from_opencv,
    parse_calibmar_yaml,
)
from uwbench.methods.calibration import Calibration

STEREO = [{"name": "left", "image_size": [320, 240]}, {"name": "right", "image_size": [320, 240]}]
PRIORS = {"n_air": 1.0, "n_glass": 1.5, "n_water": 1.333}


def _zhang_on(bundle: dict, tmp_path) -> tuple[Calibration, object]:
    """zhang under water on the bundle's train views (its held-out views held out), as calibration.json."""
    meta = json.loads((bundle["path"] / "bundle.json").read_text())
    held = ",".join(str(k) for k in meta["held_out"]["water"])
    calib = methods.get("zhang").calibrate(bundle["path"] / "observations.json", set="water", held_out=held)
    assert calib.converged, calib.reason
    path = tmp_path / "calibration_zhang.json"
    calib.save(path)
    return calib, path


def _write_opencv_yaml(path, calib: Calibration) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    cam = calib.cameras[0]
    fs.write("image_width", cam.image_size[0])
    fs.write("image_height", cam.image_size[1])
    fs.write("camera_matrix", cam.K)
    fs.write("distortion_coefficients", cam.dist.reshape(1, 5))
    fs.release()


def test_zhang_as_opencv_yaml_scores_identically_to_its_calibration_json(mono_bundle, tmp_path):
    calib, json_path = _zhang_on(mono_bundle, tmp_path)
    yaml_path = tmp_path / "zhang.yaml"
    _write_opencv_yaml(yaml_path, calib)
    assert yaml_path.read_text().startswith("%YAML") and detect_format(yaml_path) == "opencv"
    kw = {"captures": mono_bundle["captures"], "label": "zhang"}
    a = pd.DataFrame(score_submission(mono_bundle["path"], json_path, **kw))
    b = pd.DataFrame(score_submission(mono_bundle["path"], yaml_path, **kw))
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    # The rows are the built-ins': the held-out views' error is the one the calibration reported itself
    # (poses re-estimated with the camera fixed), and the truth-based rows are there.
    held = a[(a["metric"] == "reprojection_px") & (a["split"] == "held_out") & (a["view"] == "all")]["value"].item()
    assert held == calib.residuals["held_out"]["reprojection_px"]
    assert {"fx_error_px", "rotation_error_deg", "reprojection_px"} <= set(a["metric"])
    assert "normal_angle_deg" not in set(a["metric"])  # a pinhole model: no port rows


def test_score_command_prints_and_writes_the_rows(mono_bundle, tmp_path, capsys):
    calib, json_path = _zhang_on(mono_bundle, tmp_path)
    out = tmp_path / "rows.csv"
    assert main(["score", str(mono_bundle["path"]), str(json_path), "--captures", str(mono_bundle["captures"]),
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "zhang on task mono-task" in text and "held_out" in text
    rows = pd.read_csv(out)
    direct = pd.DataFrame(score_submission(mono_bundle["path"], json_path, captures=mono_bundle["captures"]))
    np.testing.assert_allclose(rows["value"], direct["value"], rtol=1e-15)


def test_a_changed_bundle_or_a_missing_truth_is_refused(mono_bundle, tmp_path):
    calib, json_path = _zhang_on(mono_bundle, tmp_path)
    bundle = tmp_path / "copy"
    shutil.copytree(mono_bundle["path"], bundle)
    image = bundle / "water" / "cam0" / "003.png"
    data = bytearray(image.read_bytes())
    data[-20] ^= 1
    image.write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"water/cam0/003\.png: changed since the bundle was exported"):
        score_submission(bundle, json_path, captures=mono_bundle["captures"])
    (bundle / "observations.json").unlink()
    with pytest.raises(BundleError, match=r"observations\.json: missing from the bundle"):
        score_submission(bundle, json_path, captures=mono_bundle["captures"])
    # A whole bundle scored against a captures folder that does not hold its truth: the fix is named.
    with pytest.raises(BundleError, match=r"its truth is not in .*; run `uwbench export"):
        score_submission(mono_bundle["path"], json_path, captures=tmp_path / "other-captures")
    assert main(["score", str(mono_bundle["path"]), str(json_path), "--captures", str(tmp_path / "none")]) == 1


def test_files_of_another_rig_are_refused_naming_the_mismatch(mono_bundle, stereo_bundle, tmp_path):
    calib, json_path = _zhang_on(mono_bundle, tmp_path)
    yaml_path = tmp_path / "zhang.yaml"
    _write_opencv_yaml(yaml_path, calib)
    with pytest.raises(SubmissionError, match=r"holds 1 camera\(s\), the bundle has 2 \(left, right\)"):
        score_submission(stereo_bundle["path"], yaml_path, captures=stereo_bundle["captures"])
    renamed = json.loads(json_path.read_text())
    renamed["cameras"][0]["name"] = "left"
    renamed["views"] = {}  # its poses named the camera too
    (tmp_path / "renamed.json").write_text(json.dumps(renamed))
    with pytest.raises(SubmissionError, match=r"cameras left are not the bundle's \(cam0\)"):
        score_submission(mono_bundle["path"], tmp_path / "renamed.json", captures=mono_bundle["captures"])
    resized = json.loads(json_path.read_text())
    resized["cameras"][0]["image_size"] = [640, 480]
    (tmp_path / "resized.json").write_text(json.dumps(resized))
    with pytest.raises(SubmissionError, match=r"camera 'cam0' was calibrated on 640 x 480 px images, the bundle's are 320 x 240"):
        score_submission(mono_bundle["path"], tmp_path / "resized.json", captures=mono_bundle["captures"])


# --------------------------------------------------------------------------- readers on hand-written files

CALIBMAR_LEFT = """model: OPENCV
# fx, fy, cx, cy, k1, k2, p1, p2
parameters: [500, 501, 160.5, 120.5, -0.1, 0.01, 0.001, 0.002]
non_svp_model: FLATPORT
# Nx, Ny, Nz, int_dist, int_thick, na, ng, nw (Note that [Nx, Ny, Nz] must be unit vector)
non_svp_parameters: [0.6, 0, 0.8, 0.025, 0.006, 1, 1.49, 1.333]
width: 320
height: 240
# overall_rms: 0.1
# target: chessboard, 10, 7, 0.025000
"""
CALIBMAR_RIGHT = CALIBMAR_LEFT.replace("[0.6, 0, 0.8,", "[0, 0, 1,") + """

# stereo pose (camera to world ...)
cam_to_world_rotation_rowmajor: [0, 0, 1, 0, 1, 0, -1, 0, 0]
cam_to_world_translation: [0.1, 0, 0.02]
"""


def test_calibmar_stereo_pair(tmp_path):
    docs = [(parse_calibmar_yaml(CALIBMAR_LEFT, "l.yaml"), "l.yaml"), (parse_calibmar_yaml(CALIBMAR_RIGHT, "r.yaml"), "r.yaml")]
    c = from_calibmar(docs, STEREO, 25.0, PRIORS)
    left, right = c.cameras
    # COLMAP's first pixel centre is (0.5, 0.5): cx 160.5 is uwbench's 160.
    np.testing.assert_array_equal(left.K, [[500, 0, 160], [0, 501, 120], [0, 0, 1]])
    np.testing.assert_array_equal(left.dist, [-0.1, 0.01, 0.001, 0.002, 0.0])
    # The target's square is 0.025 (metres) against the bundle's 25 mm: lengths x 1000.
    assert left.port.normal == (0.6, 0.0, 0.8) and left.port.d0_mm == 25.0 and left.port.t_mm == 6.0
    assert (left.port.n_air, left.port.n_glass, left.port.n_water) == (1.0, 1.49, 1.333)
    np.testing.assert_array_equal(left.rig_from_camera[0], np.eye(3))
    np.testing.assert_array_equal(right.rig_from_camera[0], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    np.testing.assert_allclose(right.rig_from_camera[1], [100.0, 0.0, 20.0], rtol=1e-15)
    # The same files with the target in millimetres: lengths as they are.
    mm = [(parse_calibmar_yaml(t.replace("0.025000", "25").replace("0.025, 0.006", "25, 6"), s), s)
          for t, s in ((CALIBMAR_LEFT, "l"), (CALIBMAR_RIGHT, "r"))]
    assert from_calibmar(mm, STEREO, 25.0, PRIORS).cameras[0].port.d0_mm == 25.0
    (tmp_path / "calibration.yaml").write_text(CALIBMAR_LEFT)
    (tmp_path / "calibration_stereo.yaml").write_text(CALIBMAR_RIGHT)
    assert detect_format(tmp_path / "calibration.yaml") == "colmap"
    bundle = {"cameras": STEREO, "board": {"square_mm": 25.0}, "priors": PRIORS}
    read = read_submission([tmp_path / "calibration.yaml", tmp_path / "calibration_stereo.yaml"], bundle)
    assert read.cameras[1].rig_from_camera[1][2] == pytest.approx(20.0)
    with pytest.raises(SubmissionError, match="needs its stereo pose"):
        from_calibmar([docs[0], docs[0]], STEREO, 25.0, PRIORS)
    dome = CALIBMAR_LEFT.replace("FLATPORT", "DOMEPORT")
    with pytest.raises(SubmissionError, match="not dome ports"):
        from_calibmar([(parse_calibmar_yaml(dome, "d"), "d")], STEREO[:1], 25.0, PRIORS)


def test_colmap_cameras_txt(tmp_path):
    text = """# Camera list with one line of data per camera:
#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]
1 OPENCV 320 240 500 502 160.5 120.5 -0.05 0.01 0.001 0.002
"""
    c = from_colmap_cameras(text, STEREO[:1], "cameras.txt")
    np.testing.assert_array_equal(c.cameras[0].K, [[500, 0, 160], [0, 502, 120], [0, 0, 1]])
    np.testing.assert_array_equal(c.cameras[0].dist, [-0.05, 0.01, 0.001, 0.002, 0])
    assert c.cameras[0].port is None and c.cameras[0].name == "left"
    radial = from_colmap_cameras("7 SIMPLE_RADIAL 320 240 490 161 121 -0.05", STEREO[:1], "r.txt").cameras[0]
    np.testing.assert_array_equal(radial.K, [[490, 0, 160.5], [0, 490, 120.5], [0, 0, 1]])
    np.testing.assert_array_equal(radial.dist, [-0.05, 0, 0, 0, 0])
    (tmp_path / "cameras.txt").write_text(text)
    assert detect_format(tmp_path / "cameras.txt") == "colmap"
    with pytest.raises(SubmissionError, match="OPENCV_FISHEYE.*not one uwbench can score"):
        from_colmap_cameras("1 OPENCV_FISHEYE 320 240 500 500 160 120 0 0 0 0", STEREO[:1], "f.txt")
    with pytest.raises(SubmissionError, match="holds no rig"):
        from_colmap_cameras(text + "2 PINHOLE 320 240 500 500 160 120\n", STEREO, "two.txt")


def test_opencv_stereo_and_its_refusals(tmp_path):
    K1 = np.array([[500.0, 0, 160], [0, 500, 120], [0, 0, 1]])
    c = 0.5 ** 0.5
    R = np.array([[c, 0, c], [0, 1, 0], [-c, 0, c]])  # X2 = R X1 + T
    T = np.array([-50.0, 1.0, 2.0])
    fs = cv2.FileStorage(str(tmp_path / "stereo.json"), cv2.FILE_STORAGE_WRITE)
    for key, value in (("cameraMatrix1", K1), ("distCoeffs1", np.zeros((1, 5))), ("cameraMatrix2", K1),
                       ("distCoeffs2", np.array([[0.1, 0, 0, 0, 0, 0, 0, 0]])), ("R", R), ("T", T.reshape(3, 1))):
        fs.write(key, value)
    fs.release()
    assert detect_format(tmp_path / "stereo.json") == "opencv"
    bundle = {"cameras": STEREO, "board": {"square_mm": 25.0}, "priors": PRIORS}
    calib = read_submission([tmp_path / "stereo.json"], bundle)
    right = calib.cameras[1]
    # rig_from_camera of camera 2 is the inverse of (R, T): (R^T, -R^T T).
    np.testing.assert_array_equal(right.rig_from_camera[0], R.T)
    np.testing.assert_allclose(right.rig_from_camera[1], -R.T @ T, rtol=1e-15)
    np.testing.assert_array_equal(right.dist, [0.1, 0, 0, 0, 0])  # 8 coefficients, the rational ones zero
    # A YAML written by hand (no %YAML header, plain nested lists) reads the same.
    (tmp_path / "hand.yaml").write_text("camera_matrix: [[500, 0, 160], [0, 500, 120], [0, 0, 1]]\n"
                                        "distortion_coefficients: [0.1, 0, 0, 0, 0]\n")
    hand = read_submission([tmp_path / "hand.yaml"], {**bundle, "cameras": STEREO[:1]}).cameras[0]
    np.testing.assert_array_equal(hand.K, K1)
    np.testing.assert_array_equal(hand.dist, [0.1, 0, 0, 0, 0])
    with pytest.raises(SubmissionError, match=r"keys found: camera, dist"):
        from_opencv({"camera": K1, "dist": np.zeros(5)}, STEREO[:1], "x.yaml")
    with pytest.raises(SubmissionError, match="rational or thin-prism"):
        from_opencv({"camera_matrix": K1, "distortion_coefficients": np.array([0, 0, 0, 0, 0, 0.2, 0, 0])}, STEREO[:1], "x")
    with pytest.raises(SubmissionError, match="needs R and T"):
        from_opencv({"K1": K1, "D1": np.zeros(5), "K2": K1, "D2": np.zeros(5)}, STEREO, "x")


def test_aquacal_output():
    """Two cameras 160 mm apart above water 60 mm below the reference camera; the second turned about y."""
    a = 0.08
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])  # world -> camera 2
    C2 = np.array([0.16, 0.0, 0.01])  # metres, world = the reference camera's frame
    K = [[1000.0, 0, 640], [0, 1000, 480], [0, 0, 1]]

    def cam(name, R, t):
        return {"name": name, "intrinsics": {"K": K, "dist_coeffs": [-0.05, 0.02, 0, 0, 0], "image_size": [1280, 960]},
                "extrinsics": {"R": np.asarray(R).tolist(), "t": np.asarray(t).tolist()}, "water_z": 0.06}

    data = {"version": "1.0", "cameras": {"left": cam("left", np.eye(3), [0, 0, 0]), "right": cam("right", Ry, -Ry @ C2)},
            "interface": {"normal": [0.0, 0.0, -1.0], "n_air": 1.0, "n_water": 1.334}, "board": {}, "diagnostics": {},
            "metadata": {}}
    cams = [{"name": "left", "image_size": [1280, 960]}, {"name": "right", "image_size": [1280, 960]}]
    c = from_aquacal(data, cams, PRIORS, "aquacal.json")
    left, right = c.cameras
    assert left.port.normal == (0.0, 0.0, 1.0) and left.port.d0_mm == pytest.approx(60.0) and left.port.t_mm == 0.0
    assert (left.port.n_water, left.port.n_glass) == (1.334, 1.5)
    np.testing.assert_allclose(right.port.normal, Ry @ [0, 0, 1], atol=1e-15)  # world z seen from camera 2
    assert right.port.d0_mm == pytest.approx(50.0)  # water_z 60 mm - the centre's z 10 mm
    np.testing.assert_allclose(right.rig_from_camera[0], Ry.T, atol=1e-15)
    np.testing.assert_allclose(right.rig_from_camera[1], [160.0, 0.0, 10.0], atol=1e-12)
    tilted = {**data, "interface": {**data["interface"], "normal": [0.0, 0.1, -1.0]}}
    with pytest.raises(SubmissionError, match="AquaCal's plane is z = water_z"):
        from_aquacal(tilted, cams, PRIORS, "aquacal.json")
