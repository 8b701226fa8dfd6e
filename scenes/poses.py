"""Seeded board poses that every camera of the rig can see whole.

A pose is drawn as: a distance (stratified over the range, or split over the spec's distance
levels), a direction in the reference camera's view, a board tilt (the angle between the board's
normal and the line of sight) with a random azimuth, and an in-plane roll. A candidate is kept
when every inner corner projects, through the set's optics, at least ``margin_px`` inside every
camera's image. Candidates are drawn in batches; an impossible request fails with a message after
a bounded number of tries instead of hanging.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from uwbench.scenes import dispersion, optics
from uwbench.scenes.spec_model import SceneSpec, SpecError, bowed_points

_BATCH = 64
_MAX_TRIES = 4096


class PoseError(SpecError):
    """No board pose satisfies the spec's view constraints."""


@dataclass(frozen=True)
class BoardPose:
    """rig_from_board: X_rig = R X_board + t (the rig frame is the first camera's unless stated)."""

    R: np.ndarray
    t: np.ndarray
    distance_mm: float


def camera_from_board(spec: SceneSpec, cam_index: int, pose: BoardPose) -> tuple[np.ndarray, np.ndarray]:
    R_cr, t_cr = spec.cameras[cam_index].camera_from_rig
    return R_cr @ pose.R, R_cr @ pose.t + t_cr


def true_corners(spec: SceneSpec, cam_index: int, set_name: str, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Exact pixel projections of the inner corners for camera_from_board (R, t), on the real
    (bowed, render.bow_mm) surface of the board."""
    cam = spec.cameras[cam_index]
    pts = spec.board.corners_board
    if spec.render.bow_mm > 0:
        pts = bowed_points(spec.board, spec.render.bow_mm, pts)
    X = pts @ R.T + t
    return optics.project(X, cam.K, cam.dist, optics.port_for_set(cam.port, set_name))


def true_corners_by_band(spec: SceneSpec, cam_index: int, set_name: str, R: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
    """As true_corners, once per band of ``[render] dispersion`` (keys scenes.dispersion.band_key):
    the corners through that band's port indices."""
    out = {}
    for nm, _, band_cam in dispersion.band_cameras(spec.cameras[cam_index], spec.render):
        cams = spec.cameras[:cam_index] + (band_cam,) + spec.cameras[cam_index + 1 :]
        out[dispersion.band_key(nm)] = true_corners(replace(spec, cameras=cams), cam_index, set_name, R, t)
    return out


def _fits(spec: SceneSpec, set_name: str, R: np.ndarray, t: np.ndarray) -> bool:
    poses = [camera_from_board(spec, ci, BoardPose(R, t, 0.0)) for ci in range(len(spec.cameras))]
    # The board faces every camera (its z axis points away) within the tilt limit. Checked first: it
    # costs no projection, and most candidates of a stereo rig fail it (liu2022-sim: 789 of 1288).
    for R_c, t_c in poses:
        centre = R_c @ _board_centre(spec) + t_c
        cos_tilt = (R_c[:, 2] @ centre) / np.linalg.norm(centre)
        if cos_tilt < np.cos(np.radians(spec.views.max_board_tilt_deg)):
            return False
    for ci, (cam, (R_c, t_c)) in enumerate(zip(spec.cameras, poses)):
        try:
            uv = true_corners(spec, ci, set_name, R_c, t_c)
        except optics.OpticsError:
            return False
        w, h = cam.image_size
        m = spec.views.margin_px
        if not (np.all(uv[:, 0] >= m) and np.all(uv[:, 0] <= w - 1 - m) and np.all(uv[:, 1] >= m) and np.all(uv[:, 1] <= h - 1 - m)):
            return False
    return True


def _board_centre(spec: SceneSpec) -> np.ndarray:
    b = spec.board
    return np.array([(b.cols - 1) * b.square_mm / 2, (b.rows - 1) * b.square_mm / 2, 0.0])


def _look_rotation(direction: np.ndarray) -> np.ndarray:
    """A rotation whose z axis is ``direction`` (unit), with x roughly along the camera's x."""
    z = direction / np.linalg.norm(direction)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _distances(spec: SceneSpec, n: int, rng: np.random.Generator) -> np.ndarray:
    v = spec.views
    if v.distance_levels_mm:
        levels = np.array(v.distance_levels_mm)
        base = levels[np.arange(n) * len(levels) // max(n, 1)]
        return base * rng.uniform(0.97, 1.03, n)
    lo, hi = v.distance_mm
    return lo + (hi - lo) * (np.arange(n) + rng.uniform(0.0, 1.0, n)) / max(n, 1)


def sample_poses(spec: SceneSpec, set_name: str, n: int, rng: np.random.Generator | None = None) -> list[BoardPose]:
    """``n`` rig_from_board poses for ``set_name`` ('air' or 'water'), reproducible from the spec's seed."""
    if rng is None:
        rng = np.random.default_rng([spec.seed, 0 if set_name == "water" else 1])
    ref = spec.cameras[0]
    w, h = ref.image_size
    K = ref.K
    centre_b = _board_centre(spec)
    max_tilt = np.radians(spec.views.max_board_tilt_deg)
    max_roll = np.radians(spec.views.max_roll_deg)
    cam_centres = [cam.rig_from_camera[1] for cam in spec.cameras]
    poses = []
    for k, dist_mm in enumerate(_distances(spec, n, rng)):
        found = None
        tries = 0
        while found is None and tries < _MAX_TRIES:
            tries += _BATCH
            px = np.stack([rng.uniform(0, w - 1, _BATCH), rng.uniform(0, h - 1, _BATCH)], axis=1)
            # Pinhole lines of sight of the reference camera: a direction only, not the optics.
            xy = optics.undistort(optics.pixels_to_normalized(px, K), ref.dist)
            sight = np.concatenate([xy, np.ones((_BATCH, 1))], axis=1)
            sight /= np.linalg.norm(sight, axis=1, keepdims=True)
            tilt = max_tilt * np.sqrt(rng.uniform(0, 1, _BATCH))  # area-uniform on the tilt cap
            tilt_az = rng.uniform(-np.pi, np.pi, _BATCH)
            roll = rng.uniform(-max_roll, max_roll, _BATCH)
            for b in range(_BATCH):
                # Tilt is measured from the mean line of sight of the rig's cameras to the board centre.
                centre = dist_mm * sight[b]
                los = sum((centre - c) / np.linalg.norm(centre - c) for c in cam_centres)
                look = _look_rotation(los)
                tilt_R = Rotation.from_rotvec(tilt[b] * np.array([np.cos(tilt_az[b]), np.sin(tilt_az[b]), 0.0]))
                roll_R = Rotation.from_rotvec([0.0, 0.0, roll[b]])
                R = look @ (tilt_R * roll_R).as_matrix()
                t = dist_mm * sight[b] - R @ centre_b
                if _fits(spec, set_name, R, t):
                    found = BoardPose(R, t, float(dist_mm))
                    break
        if found is None:
            raise PoseError(
                f"views: no pose for {set_name} view {k} at {dist_mm:.0f} mm keeps every corner "
                f"{spec.views.margin_px:g} px inside {'every camera' if spec.is_stereo else 'the image'} "
                f"after {tries} tries; the board does not fit there: increase views.distance_mm, reduce "
                "views.max_board_tilt_deg or views.margin_px, or use a smaller board"
            )
        poses.append(found)
    return poses
