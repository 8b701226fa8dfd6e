"""Symmetric chessboards (cols + rows even): which corner is corner 0, per view and across a rig's cameras.

A chessboard whose inner-corner counts add up to an even number looks the same turned by 180
degrees in its plane (square (a, b) and (cols - a, rows - b) have the same colour), and a square one
(cols == rows, even) also turned by 90 degrees. The checker colours then cannot say which corner
is corner 0, and every reading of the grid is a valid board frame of its view:

- one camera: a reading only turns that view's board pose, which a calibrator estimates anyway; the
  reading with corner 0 nearest the image's top-left is taken (canonical_reading), so a board held
  the usual way round gets the same corner 0 in every view;
- a rig: within one view every camera must name the same physical corner 0. The cameras' relative
  pose is one rigid transform for the whole set, so each camera's reading is chosen to agree with
  the relative pose most views agree on (resolve_rig_readings). Board poses come from a pinhole
  fit of each camera to its own views (cv2.calibrateCamera), which refraction bends but does not
  turn: a wrong reading turns the relative pose by 90 or 180 degrees, far beyond that error.
  Where the views do not decide (one common view, or every view the same board pose), the
  camera's corners of those views are reported unresolved rather than guessed.
"""

from __future__ import annotations

import cv2
import numpy as np

# Two relative poses agree within these: a pinhole fit through a flat port moves a board pose by a
# few degrees and percent of its range; a wrong reading moves the relative rotation by >= 90 degrees.
AGREE_DEG = 10.0
AGREE_RANGE_FRACTION = 0.05


def is_symmetric(cols: int, rows: int) -> bool:
    """True when the checker colours do not fix corner 0 (cols + rows even)."""
    return (int(cols) + int(rows)) % 2 == 0


def readings(cols: int, rows: int) -> list[np.ndarray]:
    """Index permutations p such that ``corners[p]`` is the same board read from another corner 0.

    The identity first; the 180-degree turn when cols + rows is even; the 90 and 270-degree turns of
    a square board with an even count per side (an odd one swaps the colours under a quarter turn).
    Every permutation keeps the grid right-handed.
    """
    idx = np.arange(cols * rows).reshape(rows, cols)
    out = [idx.ravel()]
    if is_symmetric(cols, rows):
        out.append(idx[::-1, ::-1].ravel())
        if cols == rows and cols % 2 == 0:
            out += [np.rot90(idx, 1).ravel(), np.rot90(idx, 3).ravel()]
    return out


def canonical_reading(corners: np.ndarray, cols: int, rows: int) -> np.ndarray:
    """The reading of a symmetric board with corner 0 nearest the image's top-left (the first on a tie)."""
    corners = np.asarray(corners)
    options = [corners[p] for p in readings(cols, rows)]
    return options[int(np.argmin([o[0, 0] + o[0, 1] for o in options]))]


def _board_points(cols: int, rows: int, square_mm: float) -> np.ndarray:
    gx, gy = np.meshgrid(np.arange(cols), np.arange(rows))
    return np.stack([gx.ravel() * square_mm, gy.ravel() * square_mm, np.zeros(cols * rows)], axis=1).astype(np.float32)


def _camera_guess(corner_sets: list[np.ndarray], image_size: tuple[int, int], obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A pinhole camera (K, dist) for pose estimates: fitted to the camera's views, or guessed from the image size."""
    w, h = image_size
    K = np.array([[max(w, h), 0, (w - 1) / 2], [0, max(w, h), (h - 1) / 2], [0, 0, 1]], float)
    dist = np.zeros(5)
    if len(corner_sets) >= 3:
        flags = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
        try:
            _, K, dist, _, _ = cv2.calibrateCamera([obj] * len(corner_sets), [c.astype(np.float32) for c in corner_sets],
                                                   (w, h), K, dist, flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS)
        except cv2.error:  # degenerate views: the guess is good enough to tell 90 degrees apart
            pass
    return K, dist


def _pose(obj: np.ndarray, uv: np.ndarray, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    ok, rvec, tvec = cv2.solvePnP(obj, uv.astype(np.float32), K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    return cv2.Rodrigues(rvec)[0], tvec.ravel()


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1.0, 1.0))))


def _agree(a, b, range_mm: float) -> bool:
    return _angle_deg(a[0], b[0]) < AGREE_DEG and float(np.linalg.norm(a[1] - b[1])) < AGREE_RANGE_FRACTION * range_mm


def resolve_rig_readings(views: list[dict], cameras: list[str], image_sizes: dict, cols: int, rows: int,
                         square_mm: float) -> tuple[list[dict], list[tuple[int, str, str]]]:
    """Each view's corners {camera: (n, 2) or None} re-read so that every camera names the same corner 0.

    ``views``: one set's views, each {camera: corners or None}, every camera's corners a reading
    of the symmetric board (canonical_reading). The first camera present in a view keeps its
    reading; each other camera takes the reading whose relative pose to it agrees with the relative
    pose most of their common views agree on. Returns the re-read views and the unresolved
    (view index, camera, reason): their corners are None in the result.
    """
    perms = readings(cols, rows)
    obj = _board_points(cols, rows, square_mm)
    intrinsics = {cam: _camera_guess([v[cam] for v in views if v.get(cam) is not None], image_sizes[cam], obj) for cam in cameras}
    # poses[k][cam][s]: the board pose of view k in camera cam under reading s (None where PnP failed)
    poses = [{cam: [_pose(obj, v[cam][p], *intrinsics[cam]) for p in perms] for cam in cameras if v.get(cam) is not None}
             for v in views]
    consensus: dict[tuple[str, str], tuple | None] = {}
    out = [dict(v) for v in views]
    unresolved: list[tuple[int, str, str]] = []
    for k, v in enumerate(views):
        present = [c for c in cameras if v.get(c) is not None]
        if len(present) < 2:
            continue
        anchor = present[0]
        for cam in present[1:]:
            pair = (anchor, cam)
            if pair not in consensus:
                consensus[pair] = _pair_consensus(poses, anchor, cam)
            agreed = consensus[pair]
            if agreed is None:
                why = (f"camera {cam}: which corner of the symmetric {cols} x {rows} board is corner 0 (as in camera {anchor}) "
                       f"cannot be told from these views: the board must appear at two or more different poses in both cameras; "
                       f"or use a board with cols + rows odd, or a ChArUco board")
            else:
                rel, range_mm = agreed
                cands = _relative(poses[k][anchor][0], poses[k][cam])
                fits = [s for s, c in enumerate(cands) if c is not None and _agree(c, rel, range_mm)]
                if len(fits) == 1:
                    out[k][cam] = v[cam][perms[fits[0]]]
                    continue
                why = (f"camera {cam}: its board pose in this view agrees with camera {anchor}'s under "
                       f"{'no' if not fits else 'more than one'} reading of the symmetric {cols} x {rows} board (the rig's "
                       f"relative pose from the other views): a misdetected or moving board")
            out[k][cam] = None
            unresolved.append((k, cam, why))
    return out, unresolved


def _relative(anchor_pose, cam_poses) -> list:
    """The relative pose (R, t) from the anchor camera to a camera, under each of the camera's readings."""
    if anchor_pose is None:
        return [None] * len(cam_poses)
    Ra, ta = anchor_pose
    out = []
    for pose in cam_poses:
        if pose is None:
            out.append(None)
            continue
        R = pose[0] @ Ra.T
        out.append((R, pose[1] - R @ ta))
    return out


def _pair_consensus(poses: list[dict], anchor: str, cam: str):
    """The relative pose (R, t) most common views agree on, with the board range it is judged at; None on a tie."""
    cands, ranges = [], []
    for view in poses:
        if anchor in view and cam in view and view[anchor][0] is not None:
            cands.append([c for c in _relative(view[anchor][0], view[cam]) if c is not None])
            ranges.append(float(np.linalg.norm(view[anchor][0][1])))
    if len(cands) < 2:
        return None
    range_mm = float(np.median(ranges))
    flat = [c for view in cands for c in view]
    votes = [sum(any(_agree(c, o, range_mm) for o in view) for view in cands) for c in flat]
    best = int(np.argmax(votes))
    # A rival with as many votes that disagrees with the best: the views cannot tell the readings apart.
    if any(votes[j] == votes[best] and not _agree(flat[j], flat[best], range_mm) for j in range(len(flat))):
        return None
    if votes[best] < 2:
        return None
    return flat[best], range_mm
