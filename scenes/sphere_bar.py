"""Seeded ball-bar postures that every camera of the rig sees whole (spec table ``[sphere_bar]``).

A posture is drawn as: a bar-centre distance (stratified over ``sphere_bar.distance_mm``), a
direction in the reference camera's view, and a bar direction uniform on the unit sphere. A
candidate is kept when, in every camera, the bar makes at least ``min_sight_angle_deg`` with the
line of sight to its centre, both spheres' outlines lie ``margin_px`` inside the image, and the two
outlines are ``margin_px`` apart (so each is seen whole, neither hides the other). Outlines are
judged from the exact projections (scenes.optics, through the water set's port) of points spread
over each sphere's surface: the outline is the envelope of those projections.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from uwbench.core.errors import DataError
from uwbench.scenes import optics

if TYPE_CHECKING:  # spec_checks.py calls placeable() while validating: no import back at run time
    from uwbench.scenes.spec_model import SceneSpec

_BATCH = 64
_MAX_TRIES = 8192
_SURFACE_POINTS = 600  # Fibonacci points: their projections' envelope is the outline to ~0.1 % of R


class PostureError(DataError):
    """No bar posture satisfies the spec's sphere_bar constraints."""


@dataclass(frozen=True)
class BarPosture:
    """Sphere centres (2, 3) in the rig frame, mm; radii (2,), mm; the bar centre's distance."""

    centres: np.ndarray
    radii: np.ndarray
    distance_mm: float


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5**0.5) * i
    s = np.sqrt(1 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


_UNIT_SPHERE = _fibonacci_sphere(_SURFACE_POINTS)


def outline_extent(spec: SceneSpec, cam_index: int, centre_rig: np.ndarray, radius: float):
    """(pixel of the sphere's centre, largest pixel distance of its surface's projections from it, those projections)."""
    cam = spec.cameras[cam_index]
    R, t = cam.camera_from_rig
    port = optics.port_for_set(cam.port, "water")
    X = (centre_rig + radius * _UNIT_SPHERE) @ R.T + t
    uv = optics.project(X, cam.K, cam.dist, port)
    c = optics.project((R @ centre_rig + t)[None], cam.K, cam.dist, port)[0]
    return c, float(np.max(np.linalg.norm(uv - c, axis=1))), uv


def fits(spec: SceneSpec, centres: np.ndarray, radii: np.ndarray) -> bool:
    bar = spec.sphere_bar
    m = bar.margin_px
    axis = (centres[1] - centres[0]) / np.linalg.norm(centres[1] - centres[0])
    mid = centres.mean(axis=0)
    cos_min = np.cos(np.radians(bar.min_sight_angle_deg))
    for ci, cam in enumerate(spec.cameras):
        sight = mid - cam.rig_from_camera[1]
        if abs(axis @ sight) / np.linalg.norm(sight) > cos_min:
            return False
        w, h = cam.image_size
        discs = []
        for c, r in zip(centres, radii):
            try:
                cpx, rpx, uv = outline_extent(spec, ci, c, r)
            except optics.OpticsError:
                return False
            if not (uv[:, 0].min() >= m and uv[:, 0].max() <= w - 1 - m and uv[:, 1].min() >= m and uv[:, 1].max() <= h - 1 - m):
                return False
            discs.append((cpx, rpx))
        (c0, r0), (c1, r1) = discs
        if np.linalg.norm(c1 - c0) < r0 + r1 + m:
            return False
    return True


def sample_postures(spec: SceneSpec, rng: np.random.Generator | None = None) -> list[BarPosture]:
    """``sphere_bar.postures`` postures, reproducible from the spec's seed (stream 2; boards use 0, 1)."""
    bar = spec.sphere_bar
    if bar is None:
        return []
    if rng is None:
        rng = np.random.default_rng([spec.seed, 2])
    ref = spec.cameras[0]
    w, h = ref.image_size
    lo, hi = bar.distance_mm
    n = bar.postures
    distances = lo + (hi - lo) * (np.arange(n) + rng.uniform(0.0, 1.0, n)) / n
    radii = np.array(bar.diameters_mm) / 2
    out = []
    for k, dist_mm in enumerate(distances):
        found, tries = None, 0
        while found is None and tries < _MAX_TRIES:
            tries += _BATCH
            px = np.stack([rng.uniform(0, w - 1, _BATCH), rng.uniform(0, h - 1, _BATCH)], axis=1)
            xy = optics.undistort(optics.pixels_to_normalized(px, ref.K), ref.dist)
            sight = np.concatenate([xy, np.ones((_BATCH, 1))], axis=1)
            sight /= np.linalg.norm(sight, axis=1, keepdims=True)
            axes = rng.normal(size=(_BATCH, 3))
            axes /= np.linalg.norm(axes, axis=1, keepdims=True)
            R0, t0 = ref.rig_from_camera
            for b in range(_BATCH):
                mid = R0 @ (dist_mm * sight[b]) + t0
                centres = np.stack([mid - axes[b] * bar.spacing_mm / 2, mid + axes[b] * bar.spacing_mm / 2])
                if fits(spec, centres, radii):
                    found = BarPosture(centres, radii.copy(), float(dist_mm))
                    break
        if found is None:
            raise PostureError(
                f"sphere_bar.distance_mm: no posture {k} at {dist_mm:.0f} mm keeps both spheres "
                f"{bar.margin_px:g} px inside every camera, apart and {bar.min_sight_angle_deg:g} deg off every line of "
                f"sight after {tries} tries; increase distance_mm, reduce sphere_bar.margin_px or min_sight_angle_deg, "
                "or use a shorter bar"
            )
        out.append(found)
    return out


def placeable(spec: SceneSpec, distance_mm: float) -> bool:
    """Whether some bar posture at ``distance_mm`` fits (spec-time check; sample_postures draws the real ones).

    Tried: the bar centre on the bisector of the cameras' optical axes, the bar turned in 12 steps
    about that line of sight, at right angles to it and at the smallest allowed angle. Cheap (it stops
    at the first fit), and a bar that fails every one of these has no room in the views.
    """
    bar = spec.sphere_bar
    axes = [cam.rig_from_camera[0][:, 2] for cam in spec.cameras]
    sight = np.sum(axes, axis=0)
    sight /= np.linalg.norm(sight)
    mid = spec.cameras[0].rig_from_camera[1] + distance_mm * sight
    helper = np.array([1.0, 0.0, 0.0]) if abs(sight[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(sight, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(sight, e1)
    radii = np.array(bar.diameters_mm) / 2
    for off_sight in (90.0, max(bar.min_sight_angle_deg + 5.0, 50.0)):
        a = np.radians(off_sight)
        for phi in np.linspace(0.0, np.pi, 12, endpoint=False):
            axis = np.cos(a) * sight + np.sin(a) * (np.cos(phi) * e1 + np.sin(phi) * e2)
            centres = np.stack([mid - axis * bar.spacing_mm / 2, mid + axis * bar.spacing_mm / 2])
            if fits(spec, centres, radii):
                return True
    return False
