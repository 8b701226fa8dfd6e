"""observations.json (``uwbench.observations/1`` and ``/2``) as objects: the board, the cameras, the corners.

:func:`load_observations` reads a path (observations.json or a folder holding one) or a parsed dict
and checks it, naming the field and the fix on any error. Corners are in board order
(k = j * cols + i), ``None`` where detection failed.

Partial views (a ChArUco board partly outside the image): in memory the same (cols*rows, 2)
board-order array with NaN rows for the corners not seen, so k = j * cols + i indexes it as
before; every consumer uses only the finite rows (:func:`seen`). In JSON, schema
``uwbench.observations/2``, such a view is ``{"ids": [k, ...], "corners": [[u, v], ...]}``; a file
without partial views stays ``/1`` (:func:`schema_for`), so a reader that knows only ``/1`` refuses
the partial form by its schema instead of misreading it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from uwbench.core import contracts
from uwbench.methods.errors import MethodError, ObservationsError

OBS_SCHEMA = "uwbench.observations/1"
OBS_SCHEMA_PARTIAL = "uwbench.observations/2"  # /1 plus partial views {"ids", "corners"}
OBS_SCHEMAS = (OBS_SCHEMA, OBS_SCHEMA_PARTIAL)
# A partial view must fix a board pose: at least this many corners, not all on one line.
MIN_PARTIAL_CORNERS = 4
# The sets a capture may hold: underwater views, and in-air views through the same housing.
SETS = contracts.SETS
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

    def partial_views(self, set_name: str | None = None) -> list[tuple[str, int, str, int]]:
        """(set, view, camera, corners seen) of every partial view, of one set or all."""
        out = []
        for s in [set_name] if set_name else list(self.sets):
            for k, v in enumerate(self.views(s)):
                out += [(s, k, c, int(seen(uv).sum())) for c, uv in v.items() if is_partial(uv)]
        return out

    def require_full_views(self, method: str, set_name: str | None = None) -> None:
        """MethodError naming the first partial view, for a method whose model needs every corner of the board."""
        partial = self.partial_views(set_name)
        if partial:
            s, k, c, n = partial[0]
            raise MethodError(
                f"{method} needs every corner of the board in each view; {self.source}: {s} view {k} of camera {c!r} has "
                f"{n} of {self.board.n_corners} ({len(partial)} partial view(s) in all); use refractive_ba, zhang or aquacal, "
                "which use the corners seen, or keep the whole board in the frame"
            )

    def usable(self, set_name: str, cam: str) -> list[int]:
        """Indices of the views of ``set_name`` where ``cam``'s corners were found."""
        return [k for k, v in enumerate(self.views(set_name)) if v.get(cam) is not None]

    def of_camera(self, name: str) -> Observations:
        """The observations of one camera of a rig: what a monocular method calibrates (every view keeps its
        index; the views where this camera saw no board are None, as in the rig's file)."""
        if name not in self.camera_names:
            raise ObservationsError(f"{self.source}: has no camera {name!r} (cameras: {', '.join(self.camera_names)})")
        cameras = [c for c in self.cameras if c["name"] == name]
        sets = {s: [{name: v.get(name)} for v in views] for s, views in self.sets.items()}
        return replace(self, cameras=cameras, sets=sets, source=f"{self.source} (camera {name})")

    def subset(self, set_name: str, keep: list[int]) -> Observations:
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


def seen(uv: np.ndarray) -> np.ndarray:
    """The corners of a view that were seen: a boolean mask over its board-order rows."""
    return np.isfinite(np.asarray(uv)).all(axis=1)


def is_partial(uv: np.ndarray | None) -> bool:
    return uv is not None and not bool(seen(uv).all())


def corners_to_json(uv: np.ndarray | None):
    """A view's corners as observations.json gives them: null, the full list, or {"ids", "corners"} of a partial view."""
    if uv is None:
        return None
    uv = np.asarray(uv, float)
    mask = seen(uv)
    if mask.all():
        return uv.tolist()
    return {"ids": np.flatnonzero(mask).tolist(), "corners": uv[mask].tolist()}


def schema_for(corner_entries) -> str:
    """The schema a file with these JSON corner entries needs: /2 only when one of them is partial."""
    return OBS_SCHEMA_PARTIAL if any(isinstance(c, dict) for c in corner_entries) else OBS_SCHEMA


def corners_from_json(pts, n_corners: int) -> np.ndarray | None:
    """The board-order (n_corners, 2) array (NaN rows unseen) of a JSON entry; no checks (load_observations checks)."""
    if pts is None:
        return None
    if isinstance(pts, dict):
        out = np.full((n_corners, 2), np.nan)
        out[np.asarray(pts["ids"], int)] = np.asarray(pts["corners"], float).reshape(-1, 2)
        return out
    return np.asarray(pts, float)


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
            data = json.loads(p.read_bytes().decode("utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ObservationsError(f"{name}: not valid JSON ({exc})") from None
        except RecursionError:
            raise ObservationsError(f"{name}: nested too deeply to be an observations.json") from None
    if not isinstance(data, dict):
        raise _obs_error(name, "top level", "must be a JSON object")
    schema = data.get("schema")
    if schema not in OBS_SCHEMAS:
        raise _obs_error(name, "schema", f"expected one of {list(OBS_SCHEMAS)}, got {schema!r} (is this observations.json?)")
    for key in ("board", "cameras", "sets"):
        if key not in data:
            raise _obs_error(name, key, f"missing (required by {schema})")
    try:  # the fields observations.json shares with capture.json: declared once (uwbench.core.contracts)
        b = contracts.check_board(data["board"])
        cams = contracts.check_cameras(data["cameras"])
        priors = contracts.check_priors(data.get("priors"))
    except contracts.ContractError as exc:
        raise _obs_error(name, exc.field, exc.what) from None
    if not isinstance(data.get("failures", []), list):
        raise _obs_error(name, "failures", f"must be a list of {{image, reason}} (got {type(data['failures']).__name__})")
    board = Board(int(b["cols"]), int(b["rows"]), float(b["square_mm"]))
    cameras = [{"name": c["name"], "image_size": (c["image_size"][0], c["image_size"][1])} for c in cams]
    names = [c["name"] for c in cameras]
    size_of = {c["name"]: c["image_size"] for c in cameras}
    sets = {}
    if not isinstance(data["sets"], dict):
        raise _obs_error(name, "sets", "must map set names ('air', 'water') to lists of views")
    for set_name, views in data["sets"].items():
        if set_name not in SETS:
            raise _obs_error(name, contracts.field_path("sets", set_name), f"unknown set; expected one of {SETS}")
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
                    raise _obs_error(name, contracts.field_path(f"{where}.corners", cam), f"camera not in cameras[] ({names})")
                if pts is None:
                    view[cam] = None
                    continue
                arr = _parse_corners(name, contracts.field_path(f"{where}.corners", cam), pts, board, schema)
                w, h = size_of[cam]
                outside = (arr[:, 0] < -CORNER_SLACK_PX) | (arr[:, 0] > w - 1 + CORNER_SLACK_PX) | \
                          (arr[:, 1] < -CORNER_SLACK_PX) | (arr[:, 1] > h - 1 + CORNER_SLACK_PX)
                if np.any(outside):
                    i = int(np.argmax(outside))
                    raise _obs_error(
                        name, contracts.field_path(f"{where}.corners", cam) + f"[{i}]",
                        f"({arr[i, 0]:.6g}, {arr[i, 1]:.6g}) lies outside the {w}x{h} image; corners are pixel coordinates "
                        "with (0, 0) the centre of the top-left pixel (check image_size, or use null for a failed detection)",
                    )
                if not isinstance(pts, dict) and np.linalg.matrix_rank(arr - arr.mean(axis=0), tol=1e-6) < 2:
                    raise _obs_error(name, contracts.field_path(f"{where}.corners", cam),
                                     f"all {len(arr)} corners lie on one point or line, which no view of a flat board gives; "
                                     "use null for a failed detection")
                if isinstance(pts, dict):
                    full = np.full((board.n_corners, 2), np.nan)
                    full[np.asarray(pts["ids"], int)] = arr
                    arr = full
                view[cam] = arr
            for cam in names:
                view.setdefault(cam, None)
            parsed.append(view)
        sets[set_name] = parsed
    return Observations(board, cameras, priors, sets, name)


def _parse_corners(name: str, where: str, pts, board: Board, schema: str) -> np.ndarray:
    """A JSON corner entry checked: the (N, 2) array of the full list, or of a partial view's seen corners (its ids checked)."""
    ids = None
    if isinstance(pts, dict):
        if schema != OBS_SCHEMA_PARTIAL:
            raise _obs_error(name, where, f"a partial view {{ids, corners}} needs schema {OBS_SCHEMA_PARTIAL!r} (the file says "
                                          f"{schema!r}); set the schema, or give all {board.n_corners} corners as a list")
        if set(pts) != {"ids", "corners"}:
            raise _obs_error(name, where, f"a partial view is {{\"ids\": [k, ...], \"corners\": [[u, v], ...]}} (got keys {sorted(pts)})")
        ids, pts = pts["ids"], pts["corners"]
        if not isinstance(ids, list) or not all(contracts.is_int(k) for k in ids):
            raise _obs_error(name, f"{where}.ids", "must be a list of integer corner indices k = j * cols + i")
        bad = [k for k in ids if not 0 <= k < board.n_corners]
        if bad:
            raise _obs_error(name, f"{where}.ids", f"{bad[0]} is not a corner of the {board.cols}x{board.rows} board (0..{board.n_corners - 1})")
        if len(set(ids)) != len(ids):
            raise _obs_error(name, f"{where}.ids", "a corner index appears twice; each seen corner once")
    n = board.n_corners if ids is None else len(ids)
    try:
        arr = np.asarray(pts, dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros((0,))
    if arr.shape != (n, 2) or (isinstance(pts, list) and any(
            not isinstance(q, list) or not all(contracts.is_number(c, finite=False) for c in q) for q in pts)):
        what = (f"{board.n_corners} corners ({board.cols}x{board.rows})" if ids is None else f"{n} corners, one per id")
        raise _obs_error(name, where, f"expected {what} as [u, v] pairs, got shape {list(arr.shape)}; use null for a failed detection")
    if not np.all(np.isfinite(arr)):
        raise _obs_error(name, where, "non-finite coordinates; use null for a failed detection, or the {ids, corners} form "
                                      f"({OBS_SCHEMA_PARTIAL}) for corners not seen")
    if ids is not None:
        j, i = np.divmod(np.asarray(ids), board.cols)
        if n < MIN_PARTIAL_CORNERS or np.linalg.matrix_rank(np.stack([i, j], 1) - np.mean([i, j], axis=1)) < 2:
            raise _obs_error(name, where, f"a partial view needs at least {MIN_PARTIAL_CORNERS} corners not all on one line of the "
                                          f"board to fix its pose (got {n}); use null for this view")
    return arr
