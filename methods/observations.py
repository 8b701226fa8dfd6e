"""observations.json (``uwbench.observations/1``) as objects: the board, the cameras, the corners.

:func:`load_observations` reads a path (observations.json or a folder holding one) or a parsed dict
and checks it, naming the field and the fix on any error. Corners are in board order
(k = j * cols + i), ``None`` where detection failed.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import MethodError, ObservationsError

OBS_SCHEMA = "uwbench.observations/1"
# The sets a capture may hold: underwater views, and in-air views through the same housing.
SETS = ("water", "air")
# A detected corner lies in its image; this much slack (px) beyond the outermost pixel centres
# admits exact projections of corners on the border, nothing that was never seen.
CORNER_SLACK_PX = 1.0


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


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v, finite: bool = True) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and (not finite or math.isfinite(v))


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
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ObservationsError(f"{name}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise _obs_error(name, "top level", "must be a JSON object")
    if data.get("schema") != OBS_SCHEMA:
        raise _obs_error(name, "schema", f"expected {OBS_SCHEMA!r}, got {data.get('schema')!r} (is this observations.json?)")
    for key in ("board", "cameras", "sets"):
        if key not in data:
            raise _obs_error(name, key, "missing (required by uwbench.observations/1)")
    b = data["board"]
    if not (isinstance(b, dict) and _is_int(b.get("cols")) and _is_int(b.get("rows")) and _is_number(b.get("square_mm"))):
        raise _obs_error(name, "board", f"needs integer cols, rows and a finite number square_mm (got {b!r})")
    board = Board(int(b["cols"]), int(b["rows"]), float(b["square_mm"]))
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
        if not (isinstance(size, list) and len(size) == 2 and all(_is_int(v) and v > 0 for v in size)):
            raise _obs_error(name, f"cameras[{i}].image_size", f"must be [width, height] in pixels (got {size!r})")
        cameras.append({"name": c["name"], "image_size": (size[0], size[1])})
    names = [c["name"] for c in cameras]
    size_of = {c["name"]: c["image_size"] for c in cameras}
    if len(set(names)) != len(names):
        raise _obs_error(name, "cameras[].name", "camera names must be unique")
    if not isinstance(data.get("priors") or {}, dict):
        raise _obs_error(name, "priors", "must be an object {n_air, n_glass, n_water[, t_mm, d0_mm]}")
    priors = dict(data.get("priors") or {})
    for key in ("n_air", "n_glass", "n_water"):
        priors.setdefault(key, {"n_air": 1.0, "n_glass": 1.5, "n_water": 1.333}[key])
        if not _is_number(priors[key]) or not priors[key] >= 1.0:
            raise _obs_error(name, f"priors.{key}", f"must be a refractive index >= 1 (got {priors[key]!r})")
    for key in ("t_mm", "d0_mm"):
        if priors.get(key) is not None and not (_is_number(priors[key]) and priors[key] >= 0):
            raise _obs_error(name, f"priors.{key}", f"must be a length >= 0 in mm, or null if unknown (got {priors[key]!r})")
    if not isinstance(priors.get("shared_interface", False), bool):
        raise _obs_error(name, "priors.shared_interface", f"must be true (every camera sees through one air|water plane) or "
                                                          f"false (got {priors['shared_interface']!r})")
    sets = {}
    if not isinstance(data["sets"], dict):
        raise _obs_error(name, "sets", "must map set names ('air', 'water') to lists of views")
    for set_name, views in data["sets"].items():
        if set_name not in SETS:
            raise _obs_error(name, f"sets.{set_name}", f"unknown set; expected one of {SETS}")
        if not isinstance(views, list):
            raise _obs_error(name, f"sets.{set_name}", "must be a list of views")
        parsed = []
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
                try:
                    arr = np.asarray(pts, dtype=float)
                except (TypeError, ValueError):
                    arr = np.zeros((0,))
                if arr.shape != (board.n_corners, 2) or (isinstance(pts, list) and any(
                        not isinstance(q, list) or not all(_is_number(c, finite=False) for c in q) for q in pts)):
                    raise _obs_error(
                        name, f"{where}.corners.{cam}",
                        f"expected {board.n_corners} corners ({board.cols}x{board.rows}) as [u, v] pairs, got shape "
                        f"{list(arr.shape)}; use null for a failed detection",
                    )
                if not np.all(np.isfinite(arr)):
                    raise _obs_error(name, f"{where}.corners.{cam}", "non-finite coordinates; use null for a failed detection")
                w, h = size_of[cam]
                outside = (arr[:, 0] < -CORNER_SLACK_PX) | (arr[:, 0] > w - 1 + CORNER_SLACK_PX) | \
                          (arr[:, 1] < -CORNER_SLACK_PX) | (arr[:, 1] > h - 1 + CORNER_SLACK_PX)
                if np.any(outside):
                    i = int(np.argmax(outside))
                    raise _obs_error(
                        name, f"{where}.corners.{cam}[{i}]",
                        f"({arr[i, 0]:.6g}, {arr[i, 1]:.6g}) lies outside the {w}x{h} image; corners are pixel coordinates "
                        "with (0, 0) the centre of the top-left pixel (check image_size, or use null for a failed detection)",
                    )
                view[cam] = arr
            for cam in names:
                view.setdefault(cam, None)
            parsed.append(view)
        sets[set_name] = parsed
    return Observations(board, cameras, priors, sets, name)
