"""Sun et al. 2024's camera model: the double refraction of a port perpendicular to the optical axis.

The model (paper Section 2), for a port perpendicular to the optical axis:
- world -> camera, Eq. 1-3: X_cam = R(psi, theta, phi) X_board + T. The printed Eq. 2 has typos
  (e.g. "sin(theta) sin(theta) sin(phi)"); the matrix it means is the standard Z-Y-X product
  R = Rz(psi) Ry(theta) Rx(phi), used here (its third row, -sin(theta), cos(theta) sin(phi),
  cos(theta) cos(phi), matches the paper's).
- refraction, Eq. 4-9 with n_a = 1: r_w = r_a + t r_a / sqrt(n_g^2 h^2 + (n_g^2 - 1) r_a^2)
  + (z - t - h) r_a / sqrt(n_w^2 h^2 + (n_w^2 - 1) r_a^2), solved for r_a by Newton (Eq. 10-11)
  started at the paraxial root r_a = r_w / (1 + t / (n_g h) + (z - t - h) / (n_w h)) (the square
  roots at their r_a = 0 values; solve_r_a). g'(r_a) = 1 + t n_g^2 h^2 / (.)^1.5 + (z - t - h) n_w^2 h^2 / (.)^1.5
  (Eq. 12 as printed has typos; this is its correct form). A1 = (x_w, y_w) r_a / r_w at depth h.
- pinhole Eq. 13 (x = x_a / h), distortion Eq. 14 (OpenCV's k1, k2, p1, p2, k3), pixels Eq. 15.
  Intrinsics and distortion come from in-air zhang and stay fixed (the paper's Section 4).
- h is the port's d0_mm (docs/architecture.md#conventions) with normal (0, 0, 1); t, n_g, n_w are estimated with h.

Used by sun_ga (its calibrator, and its fitness, Eq. 23) and by sun_ga_kernel (the same arithmetic
in drjit: :func:`newton_step` and :func:`distorted_pixels` are plain arithmetic on numpy or drjit
arrays alike).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from uwbench.methods.errors import ModelError

METHOD = "sun_ga"  # the calibrator this model belongs to: named in its errors
NEWTON_ITERS = 30


def euler_zyx_matrix(psi, theta, phi) -> np.ndarray:
    """R = Rz(psi) Ry(theta) Rx(phi), broadcast over leading dims: (..., 3, 3)."""
    trig = _sines_cosines(psi, theta, phi)
    cps, sps, cth, sth, cph, sph = trig
    R = np.empty(np.shape(psi) + (3, 3), dtype=np.result_type(psi, np.float32))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 0], R[..., 2, 1] = _first_two_columns(trig, R.dtype)
    R[..., 0, 2] = cps * sth * cph + sps * sph
    R[..., 1, 2] = sps * sth * cph - cps * sph
    R[..., 2, 2] = cth * cph
    return R


def euler_zyx_rows(psi, theta, phi) -> np.ndarray:
    """(R00, R01, R10, R11, R20, R21) of euler_zyx_matrix, stacked first: (6, ...), the same numbers
    (the same expressions), without the third column, which a planar board (z = 0) never needs."""
    return _first_two_columns(_sines_cosines(psi, theta, phi), np.result_type(psi, np.float32))


def _sines_cosines(psi, theta, phi) -> tuple:
    return np.cos(psi), np.sin(psi), np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)


def _first_two_columns(trig, dtype) -> np.ndarray:
    cps, sps, cth, sth, cph, sph = trig
    out = np.empty((6,) + np.shape(cps), dtype=dtype)
    out[0] = cps * cth
    out[1] = cps * sth * sph - sps * cph
    out[2] = sps * cth
    out[3] = sps * sth * sph + cps * cph
    out[4] = -sth
    out[5] = cth * sph
    return out


def matrix_to_euler_zyx(R: np.ndarray) -> np.ndarray:
    """(psi, theta, phi) of R = Rz(psi) Ry(theta) Rx(phi)."""
    return Rotation.from_matrix(R).as_euler("ZYX")


def newton_step(r_a, r_w, water, t, ng2h2, nw2h2, cg, cw, sqrt=np.sqrt):
    """(r_a, step) after one Newton step on Eq. 10, g(r_a) = r_a (1 + t / sg + water / sw) - r_w.

    Plain arithmetic on numpy or drjit arrays alike: sun_ga_kernel takes the same steps in drjit
    (``sqrt=drjit.sqrt``), so the two fitnesses agree bit for bit by construction.
    """
    r2 = r_a * r_a
    qg = ng2h2 + cg * r2
    qw = nw2h2 + cw * r2
    sg, sw = sqrt(qg), sqrt(qw)
    g = r_a * (1 + t / sg + water / sw) - r_w
    dg = 1 + t * ng2h2 / (qg * sg) + water * nw2h2 / (qw * sw)
    step = g / dg
    return r_a - step, step


def solve_r_a(r_w, z, h, t, n_g, n_w, iters: int = NEWTON_ITERS, tol_mm: float = 1e-9, strict: bool = True):
    """Newton on Sun's Eq. 10 from its paraxial root (all arguments broadcast).

    Entries that have not converged after ``iters`` steps (non-finite or unimageable inputs) raise
    ModelError when ``strict``; else they come back NaN, which the GA's fitness scores as a corner
    the individual cannot image.
    """
    ng2h2, nw2h2 = n_g * n_g * h * h, n_w * n_w * h * h
    cg, cw = n_g * n_g - 1, n_w * n_w - 1
    water = z - t - h
    # The paraxial root (Eq. 10 with sg = n_g h, sw = n_w h): within a few per cent of the true one
    # at the fields a camera sees, so Newton needs a handful of steps instead of a dozen.
    r_a = r_w / (1 + t / (n_g * h) + water / (n_w * h))
    # The float32 population cannot resolve 1e-9 mm on a 500 mm radius: a few ulps of it is converged.
    tol = tol_mm + 8 * np.finfo(np.result_type(r_a, np.float32)).eps * np.abs(r_w)
    for _ in range(iters):
        r_a, step = newton_step(r_a, r_w, water, t, ng2h2, nw2h2, cg, cw)
        # Done when every finite entry has converged (NaN compares False). Without ``strict`` (the GA's
        # population) entries whose board lies inside the housing (water <= 0) do not count: the
        # fitness scores them invalid whatever r_a is, and Newton on them is what took 30 steps.
        pending = np.abs(step) > tol
        if not strict:
            pending &= water > 0
        if not np.any(pending):
            break
    bad = ~(np.abs(step) <= tol)
    if not strict:
        bad |= ~(water > 0)
    if not np.any(bad):
        return r_a
    if strict:
        raise ModelError(f"{METHOD}: Sun's Eq. 10 did not converge in {iters} Newton steps for {int(bad.sum())} corner(s)")
    return np.where(bad, np.nan, r_a)


def sun_pixels_xyz(x_w, y_w, z, h, t, n_g, n_w, K: np.ndarray, dist, tol_mm: float = 1e-9,
                   strict: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) of camera-frame coordinates by Sun's Eq. 4-15 (everything broadcasts)."""
    r_w = np.sqrt(x_w * x_w + y_w * y_w)
    r_a = solve_r_a(r_w, z, h, t, n_g, n_w, tol_mm=tol_mm, strict=strict)
    # x = x_a / h with x_a = x_w r_a / r_w (Eq. 4: A1 on the ray's azimuth); on the axis r_a / r_w -> h / z.
    on_axis = r_w == 0
    ratio = np.where(on_axis, 1.0 / z, r_a / (np.where(on_axis, 1.0, r_w) * h))
    return distorted_pixels(x_w * ratio, y_w * ratio, (K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2], *dist))


def distorted_pixels(x, y, intrinsics):
    """(u, v) of pinhole coordinates x = X/Z, y = Y/Z: Eq. 14 (OpenCV's k1, k2, p1, p2, k3) and Eq. 15.

    ``intrinsics`` = (fx, skew, cx, fy, cy, k1, k2, p1, p2, k3). Plain arithmetic on numpy or drjit
    arrays alike (sun_ga_kernel runs it in drjit).
    """
    fx, skew, cx, fy, cy, k1, k2, p1, p2, k3 = intrinsics
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy2 = 2 * x * y
    xc = x * radial + p1 * xy2 + p2 * (r2 + 2 * x * x)
    yc = y * radial + p1 * (r2 + 2 * y * y) + p2 * xy2
    return fx * xc + skew * yc + cx, fy * yc + cy


def sun_pixels(X_cam: np.ndarray, h, t, n_g, n_w, K: np.ndarray, dist) -> tuple[np.ndarray, np.ndarray]:
    return sun_pixels_xyz(X_cam[..., 0], X_cam[..., 1], X_cam[..., 2], h, t, n_g, n_w, K, dist)


def sun_project(X_cam: np.ndarray, h, t, n_g, n_w, K: np.ndarray, dist) -> np.ndarray:
    """Pixels (..., 2) of camera-frame points (..., 3) by Sun's model."""
    return np.stack(sun_pixels(X_cam, h, t, n_g, n_w, K, dist), axis=-1)
