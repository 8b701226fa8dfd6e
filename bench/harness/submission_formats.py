"""Calibration files of other tools read as the project's Calibration: one small pure function per format.

Every reader takes the parsed file and the bundle's cameras (``[{name, image_size}]``, rig order) and
returns a Calibration of those cameras in the bundle's order, with no poses (`uwbench score`
re-estimates them). The conversions, each to uwbench's conventions (docs/architecture.md#conventions:
mm, OpenCV camera frame, pixel (0, 0)'s centre at 0.0, dist = k1, k2, p1, p2, k3, rig frame at the
first camera, X_rig = R X_cam + t):

- ``uwbench``: calibration.json as it is (its poses dropped).
- ``opencv``: FileStorage nodes. Mono camera_matrix / distortion_coefficients; stereo K1 D1 K2 D2 R T
  (and the cameraMatrix1 distCoeffs1 ... and M1 D1 M2 D2 spellings), R, T mapping camera 1's frame to
  camera 2's (X2 = R X1 + T, as cv2.stereoCalibrate returns them), T in the board's unit (mm). OpenCV
  shares uwbench's pixel convention.
- ``colmap``: Calibmar's calibration.yaml (the camera models colmap-underwater uses) or COLMAP's
  cameras.txt. The FLATPORT parameters are Nx, Ny, Nz, int_dist, int_thick, na, ng, nw, the normal
  in the camera frame pointing away from the camera (colmap-underwater's
  src/colmap/sensor/models_refrac.h, struct FlatPort; Calibmar's src/calibmar/core/camera_models.h),
  the lengths in the unit of Calibmar's target (its ``# target:`` line gives the square's side;
  without one, metres, the unit of Calibmar's documented examples). COLMAP puts the centre of the
  first pixel at (0.5, 0.5) (Calibmar adds 0.5 to OpenCV's corners,
  src/calibmar/extractors/chessboard_extractor.cpp): cx, cy are moved by -0.5. A stereo pair is two
  Calibmar files; the second's cam_to_world_rotation_rowmajor / cam_to_world_translation is
  X_cam1 = R X_cam2 + t, our rig_from_camera.
- ``aquacal``: AquaCal's save_calibration JSON (aquacal/io/serialization.py): per camera K,
  dist_coeffs, image_size, extrinsics R, t (world -> camera, metres) and water_z (metres), the
  interface plane z = water_z with normal (0, 0, -1) from water to air. Each camera's port: normal
  R (0, 0, 1), d0 = water_z - C_z, no glass (t = 0; n_glass from the bundle's priors), n_air and
  n_water from the file.
"""

from __future__ import annotations

import math
import re

import numpy as np

from uwbench.core.errors import DataError
from uwbench.methods.calibration import Calibration
from uwbench.methods.camera import CameraModel, invert
from uwbench.methods.errors import CalibrationFileError
from uwbench.methods.flatport import ModelError, Port

# A normal written with a file's printed digits is unit only to those digits; one further off is refused.
_NORMAL_TOL = 1e-3


class SubmissionError(DataError):
    """A calibration file that cannot be read as a calibration of the bundle's cameras."""


# --------------------------------------------------------------------------- shared checks


def camera_names_for(n_found: int, cameras: list[dict], source: str) -> list[str]:
    """The bundle's camera names for a file that has ``n_found`` unnamed cameras, in rig order."""
    names = [c["name"] for c in cameras]
    if n_found != len(names):
        raise SubmissionError(f"{source}: holds {n_found} camera(s), the bundle has {len(names)} ({', '.join(names)}); "
                              "calibrate every camera of the bundle")
    return names


def check_against_bundle(calib: Calibration, cameras: list[dict], source: str) -> Calibration:
    """``calib`` with its cameras in the bundle's order; refused, naming the mismatch, when its camera
    names, count or image sizes are not the bundle's."""
    names = [c["name"] for c in cameras]
    got = [c.name for c in calib.cameras]
    if len(got) != len(names):
        raise SubmissionError(f"{source}: holds {len(got)} camera(s) ({', '.join(got)}), the bundle has {len(names)} "
                              f"({', '.join(names)}); calibrate every camera of the bundle")
    if sorted(got) != sorted(names):
        raise SubmissionError(f"{source}: cameras {', '.join(got)} are not the bundle's ({', '.join(names)}); "
                              "name them as in the bundle's capture.json")
    by_name = {c.name: c for c in calib.cameras}
    for c in cameras:
        w, h = by_name[c["name"]].image_size
        if [int(w), int(h)] != list(c["image_size"]):
            raise SubmissionError(f"{source}: camera {c['name']!r} was calibrated on {w} x {h} px images, the bundle's "
                                  f"are {c['image_size'][0]} x {c['image_size'][1]} px; calibrate on this bundle's images")
    calib.cameras = [by_name[n] for n in names]
    return calib


def _dist5(coeffs, source: str, where: str) -> np.ndarray:
    """OpenCV's k1, k2, p1, p2, k3 from 4, 5 or more coefficients (the further ones must be 0)."""
    d = np.asarray(coeffs, dtype=float).reshape(-1)
    if d.size < 4 or not np.all(np.isfinite(d)):
        raise SubmissionError(f"{source}: {where}: expected 4 or 5 finite distortion coefficients (k1, k2, p1, p2[, k3]), "
                              f"got {d.tolist()!r:.80}")
    if d.size > 5 and np.any(d[5:] != 0):
        raise SubmissionError(f"{source}: {where}: {d.size} distortion coefficients with k4 and beyond not zero (OpenCV's "
                              "rational or thin-prism model); uwbench's camera model has k1, k2, p1, p2, k3: calibrate "
                              "with those five")
    return np.pad(d[:5], (0, 5 - min(d.size, 5)))


def _K(K, source: str, where: str) -> np.ndarray:
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 \
            or np.abs(K[2] - (0.0, 0.0, 1.0)).max() > 1e-9 or K[1, 0] != 0:
        raise SubmissionError(f"{source}: {where}: expected a 3x3 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with "
                              f"fx, fy > 0, got {K.tolist()!r:.120}")
    if abs(K[0, 1]) > 1e-9 * K[0, 0]:
        raise SubmissionError(f"{source}: {where}: skew K[0][1] = {K[0, 1]} is not 0; uwbench's camera model has no skew")
    return K


def _rotation(R, source: str, where: str) -> np.ndarray:
    R = np.asarray(R, dtype=float).reshape(3, 3)
    if not np.all(np.isfinite(R)) or abs(np.linalg.det(R) - 1) > 1e-6 or np.abs(R @ R.T - np.eye(3)).max() > 1e-6:
        raise SubmissionError(f"{source}: {where}: not a rotation matrix (orthonormal, det 1)")
    return R


def _unit_normal(n, source: str, where: str) -> tuple[float, float, float]:
    n = np.asarray(n, dtype=float).reshape(-1)
    if n.shape != (3,) or not np.all(np.isfinite(n)) or abs(np.linalg.norm(n) - 1) > _NORMAL_TOL or n[2] <= 0:
        raise SubmissionError(f"{source}: {where}: the port normal must be a unit vector with n_z > 0 (camera -> water), "
                              f"got {n.tolist()!r}")
    n = n / np.linalg.norm(n)
    return float(n[0]), float(n[1]), float(n[2])


def _port(normal, d0_mm: float, t_mm: float, n_air: float, n_glass: float, n_water: float, source: str, where: str) -> Port:
    try:
        return Port(_unit_normal(normal, source, f"{where} normal"), float(d0_mm), float(t_mm), float(n_air), float(n_glass),
                    float(n_water))
    except ModelError as exc:
        raise SubmissionError(f"{source}: {where}: {exc}") from None


def _calibration(method: str, cameras: list[CameraModel], fmt: str, source: str) -> Calibration:
    return Calibration(method, {}, cameras, {}, extra={"submission": {"format": fmt, "file": source}})


# --------------------------------------------------------------------------- uwbench


def from_uwbench(data: dict, cameras: list[dict], source: str) -> Calibration:
    """uwbench's calibration.json (docs/formats.md#calibrationjson), its poses and residuals dropped."""
    try:
        calib = Calibration.from_dict(data, source)
    except CalibrationFileError as exc:
        raise SubmissionError(str(exc)) from None
    if not calib.converged:
        raise SubmissionError(f"{source}: converged is false ({calib.reason or 'no reason given'}): a failed calibration "
                              "has no cameras to score")
    out = _calibration(calib.method, calib.cameras, "uwbench", source)
    return check_against_bundle(out, cameras, source)


# --------------------------------------------------------------------------- OpenCV FileStorage

# (K key, dist key) per camera, per spelling that cv2 scripts write.
_OPENCV_MONO = (("camera_matrix", "distortion_coefficients"), ("cameraMatrix", "distCoeffs"), ("K", "D"),
                ("camera_matrix", "dist_coeffs"), ("K", "dist"))
_OPENCV_STEREO = ((("K1", "D1"), ("K2", "D2")), (("cameraMatrix1", "distCoeffs1"), ("cameraMatrix2", "distCoeffs2")),
                  (("M1", "D1"), ("M2", "D2")))
_OPENCV_SIZE = (("image_width", "image_height"), ("imageWidth", "imageHeight"), ("width", "height"))


def _opencv_size(nodes: dict, suffix: str = "") -> tuple[int, int] | None:
    for kw, kh in _OPENCV_SIZE:
        if kw + suffix in nodes and kh + suffix in nodes:
            return int(nodes[kw + suffix]), int(nodes[kh + suffix])
    for key in ("image_size" + suffix, "imageSize" + suffix):
        if key in nodes:
            v = np.asarray(nodes[key], dtype=float).reshape(-1)
            if v.size == 2:
                return int(v[0]), int(v[1])
    return None


def from_opencv(nodes: dict, cameras: list[dict], source: str) -> Calibration:
    """OpenCV FileStorage nodes ({name: number or array}, one or more files merged): pinhole cameras."""
    keys = ", ".join(sorted(nodes)) or "none"
    for (k1, d1), (k2, d2) in _OPENCV_STEREO:
        if all(k in nodes for k in (k1, d1, k2, d2)):
            if "R" not in nodes or "T" not in nodes:
                raise SubmissionError(f"{source}: a stereo calibration ({k1}, {d1}, {k2}, {d2}) needs R and T (camera 1's "
                                      f"frame to camera 2's) too; keys found: {keys}")
            names = camera_names_for(2, cameras, source)
            R = _rotation(nodes["R"], source, "R")
            T = np.asarray(nodes["T"], dtype=float).reshape(-1)
            if T.shape != (3,) or not np.all(np.isfinite(T)):
                raise SubmissionError(f"{source}: T: expected 3 finite numbers (mm), got {T.tolist()!r:.80}")
            size = _opencv_size(nodes)
            cams = []
            for i, (name, kk, dk) in enumerate(((names[0], k1, d1), (names[1], k2, d2))):
                own = _opencv_size(nodes, str(i + 1)) or size or tuple(cameras[i]["image_size"])
                rig = (np.eye(3), np.zeros(3)) if i == 0 else invert((R, T))
                cams.append(CameraModel(name, own, _K(nodes[kk], source, kk), _dist5(nodes[dk], source, dk), None, rig))
            return check_against_bundle(_calibration("opencv", cams, "opencv", source), cameras, source)
    for kk, dk in _OPENCV_MONO:
        if kk in nodes and dk in nodes:
            (name,) = camera_names_for(1, cameras, source)
            size = _opencv_size(nodes) or tuple(cameras[0]["image_size"])
            cam = CameraModel(name, size, _K(nodes[kk], source, kk), _dist5(nodes[dk], source, dk))
            return check_against_bundle(_calibration("opencv", [cam], "opencv", source), cameras, source)
    raise SubmissionError(f"{source}: no OpenCV calibration keys: expected camera_matrix and distortion_coefficients (one "
                          "camera) or K1, D1, K2, D2, R, T (or cameraMatrix1, distCoeffs1, ... or M1, D1, M2, D2) for a stereo "
                          f"pair; keys found: {keys}")


def _opencv_seq(node) -> list:
    """A FileStorage sequence as nested lists of numbers (a list of rows is a matrix)."""
    out = []
    for i in range(node.size()):
        item = node.at(i)
        out.append(_opencv_seq(item) if item.isSeq() else float(item.real()) if item.isInt() or item.isReal() else math.nan)
    return out


def opencv_nodes(path) -> dict:
    """The top-level nodes of an OpenCV FileStorage file (YAML or JSON): matrices and sequences as arrays,
    numbers as floats, strings as strings."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise SubmissionError(f"{path}: OpenCV's FileStorage cannot read it (expected a YAML or JSON file it wrote)")
        out = {}
        root = fs.root()
        for key in root.keys():
            node = root.getNode(key)
            if node.isSeq():
                out[key] = np.array(_opencv_seq(node), dtype=float)
            elif node.isMap():
                m = node.mat()
                if m is not None:
                    out[key] = np.asarray(m, dtype=float)
            elif node.isInt() or node.isReal():
                out[key] = float(node.real())
            elif node.isString():
                out[key] = node.string()
        return out
    except cv2.error as exc:
        raise SubmissionError(f"{path}: OpenCV's FileStorage cannot read it ({exc.err})") from None
    finally:
        fs.release()


# --------------------------------------------------------------------------- COLMAP camera models, Calibmar, cameras.txt

# COLMAP's camera models (colmap/src/colmap/sensor/models.h) as (fx, fy, cx, cy, OpenCV dist) of their params.
_COLMAP_MODELS = {
    "SIMPLE_PINHOLE": (3, lambda p: (p[0], p[0], p[1], p[2], [])),
    "PINHOLE": (4, lambda p: (p[0], p[1], p[2], p[3], [])),
    "SIMPLE_RADIAL": (4, lambda p: (p[0], p[0], p[1], p[2], [p[3]])),
    "RADIAL": (5, lambda p: (p[0], p[0], p[1], p[2], [p[3], p[4]])),
    "OPENCV": (8, lambda p: (p[0], p[1], p[2], p[3], p[4:8])),
    "FULL_OPENCV": (12, lambda p: (p[0], p[1], p[2], p[3], p[4:12])),
}
COLMAP_MODEL_NAMES = tuple(_COLMAP_MODELS)
FLATPORT_PARAMS = ("Nx", "Ny", "Nz", "int_dist", "int_thick", "na", "ng", "nw")
# COLMAP's pixel (0, 0) centre is at (0.5, 0.5), uwbench's at 0.0.
COLMAP_PIXEL_OFFSET = 0.5


def colmap_intrinsics(model: str, params, source: str) -> tuple[np.ndarray, np.ndarray]:
    """(K, dist) in uwbench's pixel convention of a COLMAP camera model and its parameters."""
    if model not in _COLMAP_MODELS:
        raise SubmissionError(f"{source}: camera model {model!r} is not one uwbench can score (no fisheye); use one of "
                              f"{', '.join(COLMAP_MODEL_NAMES)}")
    n, unpack = _COLMAP_MODELS[model]
    p = [float(v) for v in params]
    if len(p) != n or not all(math.isfinite(v) for v in p):
        raise SubmissionError(f"{source}: camera model {model} has {n} parameters, got {len(p)}: {p!r:.100}")
    fx, fy, cx, cy, dist = unpack(p)
    K = np.array([[fx, 0.0, cx - COLMAP_PIXEL_OFFSET], [0.0, fy, cy - COLMAP_PIXEL_OFFSET], [0.0, 0.0, 1.0]])
    return _K(K, source, f"{model} parameters"), _dist5(list(dist) + [0.0] * (5 - len(dist)), source, f"{model} distortion")


def _numbers_in_brackets(text: str, source: str, key: str) -> list[float]:
    inner = text.strip()
    if not (inner.startswith("[") and inner.endswith("]")):
        raise SubmissionError(f"{source}: {key}: expected a list [a, b, ...], got {text!r:.80}")
    body = inner[1:-1].strip()
    try:
        return [float(v) for v in body.split(",")] if body else []
    except ValueError:
        raise SubmissionError(f"{source}: {key}: expected numbers, got {text!r:.80}") from None


def parse_calibmar_yaml(text: str, source: str) -> dict:
    """Calibmar's calibration.yaml (Calibmar's src/calibmar/core/report.cpp writes it): its keys, the lists
    as numbers, and the target's square side from the ``# target: chessboard, C, R, SIDE`` comment."""
    out: dict = {}
    for line in text.splitlines():
        line = line.strip()
        m = re.match(r"#\s*target:\s*chessboard\s*,\s*[^,]+,\s*[^,]+,\s*([-+0-9.eE]+)", line)
        if m:
            out["target_square"] = float(m.group(1))
            continue
        if not line or line.startswith("#") or ":" not in line:
            continue
        key, value = (s.strip() for s in line.split(":", 1))
        if key in ("parameters", "non_svp_parameters", "cam_to_world_rotation_rowmajor", "cam_to_world_translation"):
            out[key] = _numbers_in_brackets(value, source, key)
        elif key in ("width", "height"):
            try:
                out[key] = int(value)
            except ValueError:
                raise SubmissionError(f"{source}: {key}: expected an integer number of pixels, got {value!r}") from None
        elif key in ("model", "non_svp_model"):
            out[key] = value
    for key in ("model", "parameters", "width", "height"):
        if key not in out:
            raise SubmissionError(f"{source}: {key}: missing (a Calibmar calibration.yaml has model, parameters, "
                                  "non_svp_model, non_svp_parameters, width, height)")
    return out


def from_calibmar(docs: list[tuple[dict, str]], cameras: list[dict], square_mm: float, priors: dict) -> Calibration:
    """Calibmar calibration.yaml files (parse_calibmar_yaml, with their names), one per camera in rig order;
    a FLATPORT housing becomes the camera's port, NONE a pinhole camera."""
    source = ", ".join(s for _, s in docs)
    names = camera_names_for(len(docs), cameras, source)
    cams = []
    for i, ((doc, src), name) in enumerate(zip(docs, names)):
        K, dist = colmap_intrinsics(doc["model"], doc["parameters"], src)
        # Lengths are in the target's unit: its square side against the bundle's (mm) gives the scale.
        mm = square_mm / doc["target_square"] if doc.get("target_square") else 1000.0
        housing = doc.get("non_svp_model", "NONE")
        port = None
        if housing == "FLATPORT":
            p = doc.get("non_svp_parameters", [])
            if len(p) != len(FLATPORT_PARAMS):
                raise SubmissionError(f"{src}: non_svp_parameters: FLATPORT has {len(FLATPORT_PARAMS)} "
                                      f"({', '.join(FLATPORT_PARAMS)}), got {len(p)}")
            port = _port(p[0:3], p[3] * mm, p[4] * mm, p[5], p[6], p[7], src, "FLATPORT")
        elif housing != "NONE":
            raise SubmissionError(f"{src}: non_svp_model {housing!r}: uwbench scores flat ports (FLATPORT) and pinhole "
                                  "cameras (NONE), not dome ports")
        rig = (np.eye(3), np.zeros(3))
        if i > 0:
            if "cam_to_world_rotation_rowmajor" not in doc or "cam_to_world_translation" not in doc:
                raise SubmissionError(f"{src}: a further camera's file needs its stereo pose (cam_to_world_rotation_rowmajor, "
                                      "cam_to_world_translation: Calibmar's calibration_stereo.yaml)")
            R = _rotation(doc["cam_to_world_rotation_rowmajor"], src, "cam_to_world_rotation_rowmajor")
            t = np.asarray(doc["cam_to_world_translation"], dtype=float).reshape(-1)
            if t.shape != (3,):
                raise SubmissionError(f"{src}: cam_to_world_translation: expected 3 numbers, got {t.tolist()!r}")
            rig = (R, t * mm)
        cams.append(CameraModel(name, (doc["width"], doc["height"]), K, dist, port, rig))
    return check_against_bundle(_calibration("calibmar", cams, "colmap", source), cameras, source)


def from_colmap_cameras(text: str, cameras: list[dict], source: str) -> Calibration:
    """COLMAP's cameras.txt (CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]) of a one-camera bundle: a pinhole camera."""
    rows = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 4:
            raise SubmissionError(f"{source}: line {line!r:.60}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
        try:
            rows.append((int(parts[0]), parts[1], int(parts[2]), int(parts[3]), parts[4:]))
        except ValueError:
            raise SubmissionError(f"{source}: line {line!r:.60}: CAMERA_ID, WIDTH and HEIGHT must be integers") from None
    rows.sort()
    names = camera_names_for(len(rows), cameras, source)
    if len(rows) > 1:
        raise SubmissionError(f"{source}: cameras.txt holds no rig (its cameras' places are in images.txt, per image); for "
                              f"{len(rows)} cameras give their rig as Calibmar files or an OpenCV stereo file")
    cams = []
    for (cid, model, w, h, params), name in zip(rows, names):
        K, dist = colmap_intrinsics(model, params, f"{source}: camera {cid}")
        cams.append(CameraModel(name, (w, h), K, dist))
    return check_against_bundle(_calibration("colmap", cams, "colmap", source), cameras, source)


# --------------------------------------------------------------------------- AquaCal


def from_aquacal(data: dict, cameras: list[dict], priors: dict, source: str) -> Calibration:
    """AquaCal's calibration JSON (its save_calibration): cameras in air above one air|water plane."""
    try:
        iface = data["interface"]
        normal_up = np.asarray(iface["normal"], dtype=float).reshape(3)
        n_air, n_water = float(iface["n_air"]), float(iface["n_water"])
        recs = data["cameras"]
        if not isinstance(recs, dict):
            raise TypeError
    except (KeyError, TypeError, ValueError):
        raise SubmissionError(f"{source}: not an AquaCal calibration (needs cameras {{name: {{intrinsics, extrinsics, "
                              "water_z}}}} and interface {normal, n_air, n_water})") from None
    if np.abs(normal_up / np.linalg.norm(normal_up) - (0.0, 0.0, -1.0)).max() > 1e-6:
        raise SubmissionError(f"{source}: interface.normal {normal_up.tolist()}: AquaCal's plane is z = water_z with normal "
                              "(0, 0, -1) (water to air); another normal is not a file AquaCal writes")
    world = {}
    for name, rec in recs.items():
        where = f"cameras.{name}"
        try:
            intr, ext = rec["intrinsics"], rec["extrinsics"]
            R = _rotation(ext["R"], source, f"{where}.extrinsics.R")
            t = np.asarray(ext["t"], dtype=float).reshape(3) * 1000.0
            water_z = float(rec["water_z"]) * 1000.0
            size = tuple(int(v) for v in intr["image_size"])
            K, dist = _K(intr["K"], source, f"{where}.intrinsics.K"), _dist5(intr["dist_coeffs"], source,
                                                                             f"{where}.intrinsics.dist_coeffs")
        except (KeyError, TypeError, ValueError):
            raise SubmissionError(f"{source}: {where}: needs intrinsics {{K, dist_coeffs, image_size}}, extrinsics {{R, t}} "
                                  "and water_z") from None
        if intr.get("is_fisheye"):
            raise SubmissionError(f"{source}: {where}: a fisheye camera; uwbench's camera model is OpenCV's pinhole")
        world[name] = (R, t, water_z, size, K, dist)
    ref = cameras[0]["name"]
    if ref not in world:
        raise SubmissionError(f"{source}: has cameras {', '.join(world)}, not the bundle's reference camera {ref!r}; name "
                              "the cameras as in the bundle's capture.json")
    ref_from_world = (world[ref][0], world[ref][1])
    cams = []
    for name, (R, t, water_z, size, K, dist) in world.items():
        centre_z = (-R.T @ t)[2]
        port = _port(R @ np.array([0.0, 0.0, 1.0]), water_z - centre_z, 0.0, n_air, priors.get("n_glass", 1.5), n_water,
                     source, f"cameras.{name}")
        world_from_cam = invert((R, t))
        ref_from_cam = (np.eye(3), np.zeros(3)) if name == ref else \
            (ref_from_world[0] @ world_from_cam[0], ref_from_world[0] @ world_from_cam[1] + ref_from_world[1])
        cams.append(CameraModel(name, size, K, dist, port, ref_from_cam))
    return check_against_bundle(_calibration("aquacal", cams, "aquacal", source), cameras, source)
