"""calibration.json (``uwbench.calibration/1``) as an object: per camera a pinhole or flat-port
model, the poses of every view, residuals, standard deviations and method extras. ``save`` and
``load`` write atomically and check the schema.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uwbench.core.files import atomic_write_json, jsonable
from uwbench.methods.camera import CameraModel, Pose, pose_from_dict, pose_to_dict
from uwbench.methods.errors import CalibrationFileError, MethodError
from uwbench.methods.numerics import intersect_rays

CALIB_SCHEMA = "uwbench.calibration/1"


@dataclass
class Calibration:
    """calibration.json as an object (docs/formats.md#calibrationjson). ``views[set][k]`` maps camera -> camera_from_board."""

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

    def triangulate(self, uv: dict[str, np.ndarray], medium: str = "water") -> np.ndarray:
        """3D points (N, 3) in this calibration's rig frame from pixel correspondences {camera: (N, 2)}.

        Each camera's own ``backproject`` gives its rays (refractive models: non-central rays from
        the port), moved into the rig frame; the points are the rays' least-squares meeting points.
        """
        origins, dirs = [], []
        for name, pix in uv.items():
            cam = self.camera(name)
            o, d = cam.backproject(np.asarray(pix, float), medium)
            R, t = cam.rig_from_camera
            origins.append(o @ R.T + t)
            dirs.append(d @ R.T)
        if len(origins) < 2:
            raise MethodError("triangulate needs pixels from at least two cameras")
        return intersect_rays(origins, dirs)

    @classmethod
    def failed(cls, method: str, options: dict, reason: str, runtime_s: float = 0.0) -> Calibration:
        return cls(method, options, [], {}, runtime_s, False, reason)

    def to_dict(self) -> dict:
        return {
            "schema": CALIB_SCHEMA,
            "method": self.method,
            "options": jsonable(self.options),
            "runtime_s": float(self.runtime_s),
            "converged": bool(self.converged),
            "reason": self.reason,
            "cameras": [c.to_dict() for c in self.cameras],
            "views": {
                s: [{"camera_from_board": {c: pose_to_dict(*p) for c, p in v.items()}} for v in views]
                for s, views in self.views.items()
            },
            "held_out": {s: [int(k) for k in ks] for s, ks in self.held_out.items()},
            "residuals": jsonable(self.residuals),
            "std": jsonable(self.std),
            "extra": jsonable(self.extra),
        }

    @classmethod
    def from_dict(cls, d: dict, source: str = "calibration") -> Calibration:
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
                out.append({cam: pose_from_dict(p, f"{source}: views.{s}[{k}].camera_from_board.{cam}") for cam, p in cfb.items()})
            views[s] = out
        return cls(
            d["method"], d.get("options", {}), cams, views, float(d.get("runtime_s", 0.0)), bool(d["converged"]),
            d.get("reason", ""), d.get("residuals", {}), d.get("std", {}), d.get("extra", {}),
            {s: list(v) for s, v in d.get("held_out", {}).items()},
        )

    def save(self, path: str | Path) -> None:
        atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise CalibrationFileError(f"{p}: no such file") from None
        except json.JSONDecodeError as exc:
            raise CalibrationFileError(f"{p}: not valid JSON ({exc})") from None
        return cls.from_dict(data, str(p))
