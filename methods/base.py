"""The interface every calibrator shares: observations in, a ``Calibration`` out.

- :func:`load_observations` reads observations.json (or a capture folder holding one, or a dict)
  and checks it, naming the field and the fix on any error.
- :class:`Calibration` is the calibration.json contract (DESIGN.md) as an object: per camera a
  pinhole or flat-port model that can ``project`` camera-frame points and ``backproject`` pixels,
  the poses of every view, residuals, standard deviations and method extras. ``save``/``load``
  write atomically and check the schema.
- :func:`method_entry` wraps a method's solver into its public ``calibrate(obs, **options)``: it
  checks the options, holds views out (``held_out``), times the run, re-estimates the held-out
  poses with the calibrated cameras fixed (:func:`estimate_rig_pose`), computes the residuals,
  and turns data problems (:class:`MethodError`, too few views, divergence) into
  ``converged=False`` with a reason instead of a traceback.

Methods import nothing from ``scenes`` or ``bench``: they see what a user of a real rig has.
"""

from __future__ import annotations

import functools
import json
import math
import os
import platform
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .flatport import ModelError, Port, backproject, project

OBS_SCHEMA = "uwbench.observations/1"
CALIB_SCHEMA = "uwbench.calibration/1"
SETS = ("water", "air")


class ObservationsError(ValueError):
    """observations.json is malformed; the message names the field and the fix."""


class CalibrationFileError(ValueError):
    """calibration.json is malformed; the message names the field."""


class OptionError(ValueError):
    """An unknown or ill-typed method option."""


class MethodError(RuntimeError):
    """The data cannot support the method (too few views, degenerate geometry, divergence)."""


# --------------------------------------------------------------------------- file helpers


def atomic_write_json(path: str | Path, obj) -> None:
    """Write JSON to a temp file in the same folder, fsync, then rename: no half-written files."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=1)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def versions() -> dict:
    import scipy

    return {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__, "opencv": cv2.__version__}


# --------------------------------------------------------------------------- observations


@dataclass(frozen=True)
class Board:
    cols: int
    rows: int
    square_mm: float

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    def points(self) -> np.ndarray:
        """Board-frame corners (N, 3) in board order: k = j * cols + i -> (i, j, 0) * square."""
        j, i = np.divmod(np.arange(self.n_corners), self.cols)
        return np.stack([i * self.square_mm, j * self.square_mm, np.zeros(self.n_corners)], axis=1).astype(float)


@dataclass
class Observations:
    board: Board
    cameras: list[dict]  # {"name", "image_size": (w, h)}
    priors: dict
    sets: dict[str, list[dict[str, np.ndarray | None]]]  # set -> views -> camera -> (N, 2) or None
    images: dict[str, list[dict[str, str]]] = field(default_factory=dict)
    source: str = "<observations>"

    @property
    def camera_names(self) -> list[str]:
        return [c["name"] for c in self.cameras]

    def image_size(self, cam: str) -> tuple[int, int]:
        return next(tuple(c["image_size"]) for c in self.cameras if c["name"] == cam)

    def views(self, set_name: str) -> list[dict[str, np.ndarray | None]]:
        return self.sets.get(set_name, [])

    def usable(self, set_name: str, cam: str) -> list[int]:
        """Indices of the views of ``set_name`` where ``cam``'s corners were found."""
        return [k for k, v in enumerate(self.views(set_name)) if v.get(cam) is not None]

    def subset(self, set_name: str, keep: list[int]) -> "Observations":
        sets = dict(self.sets)
        sets[set_name] = [self.sets[set_name][k] for k in keep]
        return replace(self, sets=sets)

    def require_views(self, set_name: str, cam: str, n: int, method: str) -> list[int]:
        idx = self.usable(set_name, cam)
        if len(idx) < n:
            raise MethodError(
                f"{method} needs at least {n} {set_name} views of camera {cam!r} with detected corners; "
                f"{self.source} has {len(idx)} (of {len(self.views(set_name))}); capture more {set_name} views"
            )
        return idx


def _obs_error(src: str, where: str, msg: str) -> ObservationsError:
    return ObservationsError(f"{src}: {where}: {msg}")


def load_observations(src: str | Path | dict | Observations) -> Observations:
    """Observations from a path (observations.json or a folder holding one) or an already-parsed dict."""
    if isinstance(src, Observations):
        return src
    if isinstance(src, dict):
        data, name = src, "<observations>"
    else:
        p = Path(src)
        if p.is_dir():
            p = p / "observations.json"
        name = str(p)
        if not p.is_file():
            hint = " (run `uwbench detect` on the capture first)" if p.name == "observations.json" else ""
            raise ObservationsError(f"{name}: no such file{hint}")
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise ObservationsError(f"{name}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise _obs_error(name, "top level", "must be a JSON object")
    if data.get("schema") != OBS_SCHEMA:
        raise _obs_error(name, "schema", f"expected {OBS_SCHEMA!r}, got {data.get('schema')!r} (is this observations.json?)")
    for key in ("board", "cameras", "sets"):
        if key not in data:
            raise _obs_error(name, key, "missing (required by uwbench.observations/1)")
    b = data["board"]
    try:
        board = Board(int(b["cols"]), int(b["rows"]), float(b["square_mm"]))
    except (KeyError, TypeError, ValueError):
        raise _obs_error(name, "board", "needs integer cols, rows and a number square_mm") from None
    if board.cols < 2 or board.rows < 2 or not board.square_mm > 0:
        raise _obs_error(name, "board", f"cols, rows >= 2 and square_mm > 0 required (got {b})")
    cams = data["cameras"]
    if not isinstance(cams, list) or not cams:
        raise _obs_error(name, "cameras", "must be a non-empty list of {name, image_size}")
    cameras = []
    for i, c in enumerate(cams):
        if not isinstance(c, dict) or not isinstance(c.get("name"), str):
            raise _obs_error(name, f"cameras[{i}].name", "missing or not a string")
        size = c.get("image_size")
        if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
            raise _obs_error(name, f"cameras[{i}].image_size", f"must be [width, height] in pixels (got {size!r})")
        cameras.append({"name": c["name"], "image_size": (size[0], size[1])})
    names = [c["name"] for c in cameras]
    if len(set(names)) != len(names):
        raise _obs_error(name, "cameras[].name", "camera names must be unique")
    priors = dict(data.get("priors") or {})
    for key in ("n_air", "n_glass", "n_water"):
        priors.setdefault(key, {"n_air": 1.0, "n_glass": 1.5, "n_water": 1.333}[key])
        if not isinstance(priors[key], (int, float)) or not priors[key] >= 1.0:
            raise _obs_error(name, f"priors.{key}", f"must be a refractive index >= 1 (got {priors[key]!r})")
    sets, images = {}, {}
    if not isinstance(data["sets"], dict):
        raise _obs_error(name, "sets", "must map set names ('air', 'water') to lists of views")
    for set_name, views in data["sets"].items():
        if set_name not in SETS:
            raise _obs_error(name, f"sets.{set_name}", f"unknown set; expected one of {SETS}")
        if not isinstance(views, list):
            raise _obs_error(name, f"sets.{set_name}", "must be a list of views")
        parsed, imgs = [], []
        for k, v in enumerate(views):
            where = f"sets.{set_name}[{k}]"
            if not isinstance(v, dict) or not isinstance(v.get("corners"), dict):
                raise _obs_error(name, f"{where}.corners", "missing: each view needs {camera name: [[u, v], ...] | null}")
            view = {}
            for cam, pts in v["corners"].items():
                if cam not in names:
                    raise _obs_error(name, f"{where}.corners.{cam}", f"camera not in cameras[] ({names})")
                if pts is None:
                    view[cam] = None
                    continue
                arr = np.asarray(pts, dtype=float)
                if arr.shape != (board.n_corners, 2):
                    raise _obs_error(
                        name, f"{where}.corners.{cam}",
                        f"expected {board.n_corners} corners ({board.cols}x{board.rows}) as [u, v] pairs, got shape "
                        f"{list(arr.shape)}; use null for a failed detection",
                    )
                if not np.all(np.isfinite(arr)):
                    raise _obs_error(name, f"{where}.corners.{cam}", "non-finite coordinates; use null for a failed detection")
                view[cam] = arr
            for cam in names:
                view.setdefault(cam, None)
            parsed.append(view)
            imgs.append(dict(v.get("images") or {}))
        sets[set_name] = parsed
        images[set_name] = imgs
    return Observations(board, cameras, priors, sets, images, name)


# --------------------------------------------------------------------------- camera models


def _rt(obj, where: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        R = np.asarray(obj["R"], dtype=float)
        t = np.asarray(obj["t"], dtype=float).reshape(-1)
    except (KeyError, TypeError, ValueError):
        raise CalibrationFileError(f"{where}: needs R (3x3) and t (3)") from None
    if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise CalibrationFileError(f"{where}: needs finite R (3x3) and t (3)")
    if abs(np.linalg.det(R) - 1) > 1e-6 or np.abs(R @ R.T - np.eye(3)).max() > 1e-6:
        raise CalibrationFileError(f"{where}.R: not a rotation matrix")
    return R, t


def _rt_dict(R, t) -> dict:
    return {"R": np.asarray(R, float).tolist(), "t": np.asarray(t, float).reshape(3).tolist()}


@dataclass
class CameraModel:
    """One calibrated camera: OpenCV K and dist, an optional flat port, its place in the rig."""

    name: str
    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    port: Port | None = None
    rig_from_camera: tuple[np.ndarray, np.ndarray] = field(default_factory=lambda: (np.eye(3), np.zeros(3)))

    @property
    def camera_from_rig(self) -> tuple[np.ndarray, np.ndarray]:
        R, t = self.rig_from_camera
        return R.T, -R.T @ t

    def port_in(self, medium: str) -> Port | None:
        return None if self.port is None else self.port.outside(medium)

    def project(self, X_cam: np.ndarray, medium: str = "water") -> np.ndarray:
        return project(X_cam, self.K, self.dist, self.port_in(medium))

    def backproject(self, uv: np.ndarray, medium: str = "water") -> tuple[np.ndarray, np.ndarray]:
        return backproject(uv, self.K, self.dist, self.port_in(medium))

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "image_size": [int(v) for v in self.image_size],
            "K": np.asarray(self.K, float).tolist(),
            "dist": np.asarray(self.dist, float).tolist(),
            "port": None if self.port is None else self.port.to_dict(),
            "rig_from_camera": _rt_dict(*self.rig_from_camera),
        }

    @classmethod
    def from_dict(cls, d: dict, where: str) -> "CameraModel":
        if not isinstance(d, dict) or not isinstance(d.get("name"), str):
            raise CalibrationFileError(f"{where}.name: missing")
        K = np.asarray(d.get("K"), dtype=float) if d.get("K") is not None else None
        if K is None or K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CalibrationFileError(f"{where}.K: needs a 3x3 camera matrix with fx, fy > 0")
        dist = np.asarray(d.get("dist", [0] * 5), dtype=float).reshape(-1)
        if dist.size not in (4, 5) or not np.all(np.isfinite(dist)):
            raise CalibrationFileError(f"{where}.dist: needs 5 finite numbers (k1, k2, p1, p2, k3)")
        port = None
        if d.get("port") is not None:
            try:
                port = Port.from_dict(d["port"])
            except (KeyError, TypeError, ModelError) as exc:
                raise CalibrationFileError(f"{where}.port: {exc} (keys: normal, d0_mm, t_mm, n_air, n_glass, n_water)") from None
        size = d.get("image_size", [0, 0])
        rig = _rt(d["rig_from_camera"], f"{where}.rig_from_camera") if "rig_from_camera" in d else (np.eye(3), np.zeros(3))
        return cls(d["name"], (int(size[0]), int(size[1])), K, np.pad(dist, (0, 5 - dist.size)), port, rig)


Pose = tuple[np.ndarray, np.ndarray]


@dataclass
class Calibration:
    """calibration.json as an object (DESIGN.md). ``views[set][k]`` maps camera -> camera_from_board."""

    method: str
    options: dict
    cameras: list[CameraModel]
    views: dict[str, list[dict[str, Pose]]] = field(default_factory=dict)
    runtime_s: float = 0.0
    converged: bool = True
    reason: str = ""
    residuals: dict = field(default_factory=dict)
    std: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    held_out: dict[str, list[int]] = field(default_factory=dict)

    def camera(self, name: str | int) -> CameraModel:
        if isinstance(name, int):
            return self.cameras[name]
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera {name!r} in this calibration (cameras: {[c.name for c in self.cameras]})")

    def project(self, camera: str | int, X_cam: np.ndarray, medium: str = "water") -> np.ndarray:
        return self.camera(camera).project(X_cam, medium)

    def backproject(self, camera: str | int, uv: np.ndarray, medium: str = "water") -> tuple[np.ndarray, np.ndarray]:
        return self.camera(camera).backproject(uv, medium)

    @classmethod
    def failed(cls, method: str, options: dict, reason: str, runtime_s: float = 0.0) -> "Calibration":
        return cls(method, options, [], {}, runtime_s, False, reason)

    def to_dict(self) -> dict:
        return {
            "schema": CALIB_SCHEMA,
            "method": self.method,
            "options": _jsonable(self.options),
            "runtime_s": float(self.runtime_s),
            "converged": bool(self.converged),
            "reason": self.reason,
            "cameras": [c.to_dict() for c in self.cameras],
            "views": {
                s: [{"camera_from_board": {c: _rt_dict(*p) for c, p in v.items()}} for v in views]
                for s, views in self.views.items()
            },
            "held_out": {s: [int(k) for k in ks] for s, ks in self.held_out.items()},
            "residuals": _jsonable(self.residuals),
            "std": _jsonable(self.std),
            "extra": _jsonable(self.extra),
        }

    @classmethod
    def from_dict(cls, d: dict, source: str = "calibration") -> "Calibration":
        if not isinstance(d, dict):
            raise CalibrationFileError(f"{source}: must be a JSON object")
        if d.get("schema") != CALIB_SCHEMA:
            raise CalibrationFileError(f"{source}: schema: expected {CALIB_SCHEMA!r}, got {d.get('schema')!r}")
        for key in ("method", "converged", "cameras", "views"):
            if key not in d:
                raise CalibrationFileError(f"{source}: {key}: missing (required by {CALIB_SCHEMA})")
        if not isinstance(d["cameras"], list):
            raise CalibrationFileError(f"{source}: cameras: must be a list")
        cams = [CameraModel.from_dict(c, f"{source}: cameras[{i}]") for i, c in enumerate(d["cameras"])]
        names = {c.name for c in cams}
        views = {}
        for s, vs in d["views"].items():
            out = []
            for k, v in enumerate(vs):
                cfb = v.get("camera_from_board", {}) if isinstance(v, dict) else None
                if not isinstance(cfb, dict):
                    raise CalibrationFileError(f"{source}: views.{s}[{k}].camera_from_board: must be an object")
                for cam in cfb:
                    if cam not in names:
                        raise CalibrationFileError(f"{source}: views.{s}[{k}].camera_from_board.{cam}: unknown camera")
                out.append({cam: _rt(p, f"{source}: views.{s}[{k}].camera_from_board.{cam}") for cam, p in cfb.items()})
            views[s] = out
        return cls(
            d["method"], d.get("options", {}), cams, views, float(d.get("runtime_s", 0.0)), bool(d["converged"]),
            d.get("reason", ""), d.get("residuals", {}), d.get("std", {}), d.get("extra", {}),
            {s: list(v) for s, v in d.get("held_out", {}).items()},
        )

    def save(self, path: str | Path) -> None:
        atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise CalibrationFileError(f"{p}: no such file") from None
        except json.JSONDecodeError as exc:
            raise CalibrationFileError(f"{p}: not valid JSON ({exc})") from None
        return cls.from_dict(data, str(p))


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


# --------------------------------------------------------------------------- poses and residuals


def rig_from_board_to_cameras(cameras: list[CameraModel], R: np.ndarray, t: np.ndarray) -> dict[str, Pose]:
    out = {}
    for c in cameras:
        Rc, tc = c.camera_from_rig
        out[c.name] = (Rc @ R, Rc @ t + tc)
    return out


def initial_pose(cam: CameraModel, uv: np.ndarray, board_pts: np.ndarray, medium: str) -> Pose:
    """camera_from_board from PnP on the rays' outside directions (their origins on the port ignored).

    The rays leave the port within a few mm of the optical centre, so this pinhole PnP is a good
    start for the exact refinement.
    """
    d = cam.backproject(uv, medium)[1]
    xy = d[:, :2] / d[:, 2:3]
    ok, rvec, tvec = cv2.solvePnP(board_pts, xy.reshape(-1, 1, 2), np.eye(3), None, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise MethodError(f"camera {cam.name}: PnP failed to find an initial board pose")
    return Rotation.from_rotvec(rvec.ravel()).as_matrix(), tvec.ravel()


def estimate_rig_pose(
    cameras: list[CameraModel], corners: dict[str, np.ndarray | None], board_pts: np.ndarray, medium: str,
    init: Pose | None = None, tol: float = 1e-12,
) -> dict[str, Pose]:
    """Pose-only refinement: the board's pose with every camera fixed, from all cameras that saw it.

    Returns camera_from_board for every camera of the rig. Used for held-out views.
    """
    seen = [c for c in cameras if corners.get(c.name) is not None]
    if not seen:
        raise MethodError("no camera saw the board in this view")
    if init is None:
        c0 = seen[0]
        Rc, tc = initial_pose(c0, corners[c0.name], board_pts, medium)
        Rr, tr = c0.rig_from_camera
        init = (Rr @ Rc, Rr @ tc + tr)

    def residual(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        res = []
        for c, (Rc, tc) in rig_from_board_to_cameras(seen, R, x[3:]).items():
            cam = next(m for m in seen if m.name == c)
            try:
                uv = cam.project(board_pts @ Rc.T + tc, medium)
            except ModelError:
                return np.full(sum(2 * len(board_pts) for _ in seen), 1e6)
            res.append((uv - corners[c]).ravel())
        return np.concatenate(res)

    x0 = np.concatenate([Rotation.from_matrix(init[0]).as_rotvec(), init[1]])
    sol = least_squares(residual, x0, method="lm", xtol=tol, ftol=tol)
    R = Rotation.from_rotvec(sol.x[:3]).as_matrix()
    return rig_from_board_to_cameras(cameras, R, sol.x[3:])


def grouped_jacobian(fun: Callable[[np.ndarray], np.ndarray], x: np.ndarray, f0: np.ndarray,
                     groups: list[list[int]], rows_of: list[np.ndarray], rel_step: float = 1e-7) -> np.ndarray:
    """Dense forward-difference Jacobian with one evaluation per column group (Curtis-Powell-Reid).

    Columns in one group must never share a residual row; ``rows_of[col]`` are the rows column col
    touches. A bundle adjustment's 6-column pose blocks all fit in 6 groups, so a Jacobian costs
    (global parameters + 6) evaluations instead of one per parameter.
    """
    J = np.zeros((len(f0), len(x)))
    for group in groups:
        h = rel_step * np.maximum(1.0, np.abs(x[group]))
        xp = x.copy()
        xp[group] += h
        df = fun(xp) - f0
        for col, hc in zip(group, h):
            rows = rows_of[col]
            J[rows, col] = df[rows] / hc
    return J


def residual_stats(errors: np.ndarray) -> dict:
    """The DESIGN.md numbers for observed - predicted pixel errors (N, 2)."""
    e = np.asarray(errors, float).reshape(-1, 2)
    if not len(e):
        return {"average_px": None, "reprojection_px": None, "rmse_px": None, "max_px": None, "n_corners": 0}
    norm = np.linalg.norm(e, axis=1)
    return {
        "average_px": float(np.mean(np.abs(e))),
        "reprojection_px": float(norm.mean()),
        "rmse_px": float(np.sqrt(np.mean(norm**2))),
        "max_px": float(norm.max()),
        "n_corners": int(len(e)),
    }


def pose_errors(calib: Calibration, board_pts: np.ndarray, set_name: str, corners: dict, poses: dict[str, Pose]) -> dict[str, np.ndarray]:
    """observed - predicted per camera of one view, for the given camera_from_board poses (NaN where unmappable)."""
    out = {}
    for cam, uv in corners.items():
        if uv is None or cam not in poses:
            continue
        R, t = poses[cam]
        try:
            out[cam] = uv - calib.project(cam, board_pts @ R.T + t, set_name)
        except ModelError:
            out[cam] = np.full_like(uv, np.nan)
    return out


def view_errors(calib: Calibration, obs: Observations, set_name: str, k: int) -> dict[str, np.ndarray]:
    """observed - predicted per camera for view k of a set, using the calibration's own pose."""
    poses = calib.views.get(set_name, [])
    if k >= len(poses):
        return {}
    return pose_errors(calib, obs.board.points(), set_name, obs.views(set_name)[k], poses[k])


def compute_residuals(calib: Calibration, obs: Observations) -> dict:
    """Train and held-out residuals over every set the calibration has poses for, plus per view."""
    out: dict[str, Any] = {"by_set": {}, "per_view_px": {}}
    train_all, held_all = [], []
    for s in calib.views:
        held = set(calib.held_out.get(s, []))
        tr, ho, per_view = [], [], []
        for k in range(len(calib.views[s])):
            errs = view_errors(calib, obs, s, k)
            e = np.concatenate(list(errs.values())) if errs else np.zeros((0, 2))
            per_view.append(float(np.linalg.norm(e, axis=1).mean()) if len(e) else None)
            (ho if k in held else tr).append(e)
        tr = np.concatenate(tr) if tr else np.zeros((0, 2))
        ho = np.concatenate(ho) if ho else np.zeros((0, 2))
        out["by_set"][s] = {"train": residual_stats(tr), "held_out": residual_stats(ho)}
        out["per_view_px"][s] = per_view
        train_all.append(tr)
        held_all.append(ho)
    train = residual_stats(np.concatenate(train_all) if train_all else np.zeros((0, 2)))
    out.update(train)
    out["held_out"] = residual_stats(np.concatenate(held_all) if held_all else np.zeros((0, 2)))
    return out


# --------------------------------------------------------------------------- options and the entry point


@dataclass(frozen=True)
class Option:
    default: Any
    help: str


COMMON_OPTIONS = {
    "held_out": Option("", "views of the calibrated set kept out of the fit and scored with the camera fixed: "
                           "comma-separated indices or 'last:N'"),
}


def _parse_option(name: str, value, default):
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        if str(value).lower() in ("1", "true", "yes", "on"):
            return True
        if str(value).lower() in ("0", "false", "no", "off"):
            return False
        raise OptionError(f"option {name}: expected true/false, got {value!r}")
    if isinstance(default, int):
        try:
            return int(value)
        except (TypeError, ValueError):
            raise OptionError(f"option {name}: expected an integer, got {value!r}") from None
    if isinstance(default, float):
        try:
            return float(value)
        except (TypeError, ValueError):
            raise OptionError(f"option {name}: expected a number, got {value!r}") from None
    return str(value)


def resolve_options(method: str, declared: dict[str, Option], given: dict) -> dict:
    allowed = {**COMMON_OPTIONS, **declared}
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise OptionError(f"{method}: unknown option(s) {', '.join(unknown)}; options are: {', '.join(sorted(allowed))}")
    return {k: _parse_option(k, given[k], o.default) if k in given else o.default for k, o in allowed.items()}


def held_out_indices(spec: str, n_views: int) -> list[int]:
    spec = str(spec).strip()
    if not spec:
        return []
    if spec.startswith("last:"):
        n = int(spec[5:])
        if not 0 <= n < n_views:
            raise OptionError(f"held_out={spec}: cannot hold out {n} of {n_views} views")
        return list(range(n_views - n, n_views))
    try:
        idx = sorted({int(v) for v in spec.split(",")})
    except ValueError:
        raise OptionError(f"held_out={spec!r}: expected comma-separated view indices or 'last:N'") from None
    if idx and (idx[0] < 0 or idx[-1] >= n_views):
        raise OptionError(f"held_out={spec}: indices must be in 0..{n_views - 1}")
    return idx


def method_entry(name: str, options: dict[str, Option], primary_set: Callable[[dict], str] = lambda o: "water"):
    """Turn ``solve(obs, **options) -> Calibration`` (train views only) into the public ``calibrate``."""

    def deco(solve):
        @functools.wraps(solve)
        def calibrate(obs, **given) -> Calibration:
            opts = resolve_options(name, options, given)
            obs = load_observations(obs)
            t0 = time.perf_counter()
            s = primary_set(opts)
            try:
                held = held_out_indices(opts["held_out"], len(obs.views(s)))
                train = [k for k in range(len(obs.views(s))) if k not in held]
                solve_opts = {k: v for k, v in opts.items() if k != "held_out"}
                with np.errstate(all="ignore"):
                    calib = solve(obs.subset(s, train) if held else obs, **solve_opts)
                calib.options = opts
                if held:
                    fitted = calib.views.get(s, [{} for _ in train])
                    merged: list[dict[str, Pose]] = [{} for _ in obs.views(s)]
                    for k, pose in zip(train, fitted):
                        merged[k] = pose
                    pts = obs.board.points()
                    for k in held:
                        if any(v is not None for v in obs.views(s)[k].values()):
                            try:
                                merged[k] = estimate_rig_pose(calib.cameras, obs.views(s)[k], pts, s)
                            except (MethodError, ModelError, cv2.error) as exc:
                                calib.extra.setdefault("warnings", []).append(f"held-out view {k}: no pose ({exc})")
                    calib.views[s] = merged
                    calib.held_out = {s: held}
                calib.residuals = {**compute_residuals(calib, obs), **calib.residuals}
                if not calib.converged and not calib.reason:
                    calib.reason = "the solver did not converge"
            except (MethodError, ModelError, np.linalg.LinAlgError, cv2.error) as exc:
                msg = str(exc).strip().splitlines()[-1] if isinstance(exc, cv2.error) else str(exc)
                calib = Calibration.failed(name, opts, f"{type(exc).__name__}: {msg}")
            calib.runtime_s = time.perf_counter() - t0
            calib.extra.setdefault("versions", versions())
            return calib

        calibrate.OPTIONS = {**COMMON_OPTIONS, **options}
        return calibrate

    return deco
