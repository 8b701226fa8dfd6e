"""liu_4d's linear stage (Liu et al. 2022, Eq. 5-19): 4D rays through the flat port, and the port normal,
rotation and air gap d0 of one image from the coplanarity constraint — the initial values that
methods/liu_4d.py refines.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import lsq_linear

from uwbench.methods import coplanarity
from uwbench.methods.errors import MethodError

NAME = "liu_4d"  # the method whose stage this is: its messages name it



def refraction_frame(n: np.ndarray) -> np.ndarray:
    """cam_R_ref (Eq. 1): columns x = n x z_cam (normalised), y = n x x, z = n."""
    x = np.cross(n, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-12:  # n on the optical axis: any x perpendicular to it
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(n, x), n], axis=1)


def ray4d(dirs_ref: np.ndarray) -> np.ndarray:
    """L_ref (Eq. 5) of rays through the origin: (u, v, s, t) = (0, 0, dx/dz, dy/dz)."""
    d = np.asarray(dirs_ref, float)
    return np.stack([np.zeros(len(d)), np.zeros(len(d)), d[:, 0] / d[:, 2], d[:, 1] / d[:, 2]], axis=1)


def propagate(L: np.ndarray, d) -> np.ndarray:
    """T(d) (Eq. 6): move a distance d along the normal."""
    out = L.copy()
    out[:, 0] += np.asarray(d) * L[:, 2]
    out[:, 1] += np.asarray(d) * L[:, 3]
    return out


def refract4d(L: np.ndarray, mu: float, mu2: float) -> np.ndarray:
    """R(s, t, mu, mu') (Eq. 6): Snell at a plane normal to the frame's z scales (s, t)."""
    tan_in = np.hypot(L[:, 2], L[:, 3])
    sin_in = tan_in / np.sqrt(1 + tan_in**2)
    sin_out = mu / mu2 * sin_in
    if np.any(sin_out >= 1):
        raise MethodError(f"{NAME}: total internal reflection from index {mu} to {mu2}")
    tan_out = sin_out / np.sqrt(1 - sin_out**2)
    scale = np.where(tan_in > 0, tan_out / np.where(tan_in > 0, tan_in, 1.0), mu / mu2)
    out = L.copy()
    out[:, 2:] *= scale[:, None]
    return out


# --------------------------------------------------------------------------- initial values


def _complete_rotations(e1: np.ndarray, e2: np.ndarray, n: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """Rotations R with n x r1 ~ e1, n x r2 ~ e2 (common scale lam): [(R, lam)], all candidates."""
    p1, p2 = np.cross(e1, n), np.cross(e2, n)  # r_perp / lam
    a, b, c = p1 @ p1, p2 @ p2, p1 @ p2
    # (1 - lam^2 a)(1 - lam^2 b) = lam^4 c^2  ->  (ab - c^2) x^2 - (a + b) x + 1 = 0, x = lam^2
    A, Bq = a * b - c * c, -(a + b)
    roots = np.roots([A, Bq, 1.0]) if abs(A) > 1e-15 else np.array([1.0 / (a + b)])
    out = []
    for x in roots:
        if abs(np.imag(x)) > 1e-9 or np.real(x) <= 0:
            continue
        x = float(np.real(x))
        a1sq, a2sq = 1 - x * a, 1 - x * b
        if a1sq < -1e-9 or a2sq < -1e-9:
            continue
        for lam in (np.sqrt(x), -np.sqrt(x)):
            for sgn in (1.0, -1.0):
                al1 = sgn * np.sqrt(max(a1sq, 0.0))
                al2 = -x * c / al1 if abs(al1) > 1e-12 else np.sqrt(max(a2sq, 0.0))
                r1 = lam * p1 + al1 * n
                r2 = lam * p2 + al2 * n
                r1 /= np.linalg.norm(r1)
                r2 -= (r2 @ r1) * r1
                r2 /= np.linalg.norm(r2)
                out.append((np.stack([r1, r2, np.cross(r1, r2)], axis=1), lam))
    return out


D0_MIN_MM = 0.1  # the thinnest air layer a linear start may have: refine() works on log d0, so zero is no start


def linear_d0(R_ref_obj: np.ndarray, t_perp_ref: np.ndarray, L0: np.ndarray, board_pts: np.ndarray,
              n_air: float, n_water: float) -> dict:
    """Eq. 17-19: d0, t_axial and the residual from the rays L0 (4D, at the centre) and the board pose.

    A corner's ray reaches the board at (u, v) = d0 (s0, t0) + d_n (s1, t1), which must equal the
    corner's xy in the refraction frame (ref_R_obj P + t_perp). Written with a free d_n per corner,
    as Eq. 19 is printed, the system is rank-deficient: refraction keeps a ray's azimuth, so each
    corner's two rows are parallel. d_n is the corner's depth beyond the interface,
    d_n = z_ref + t_axial - d0, which leaves two unknowns (d0, t_axial) and an overdetermined
    linear system; t_axial completes the translation along n.

    Paraxially s0 - s1 is parallel to s1 (both scale with the air slope), so d0 and t_axial are told
    apart only by the rays' higher-order terms: a thin air layer seen from afar leaves d0 so poorly
    determined that 0.1 px of corner noise moves it by hundreds of mm, to below zero or past the
    board. The system is therefore solved as the bounded least squares the model allows (ours, a
    numerical guard; the equations are the paper's): d0 >= D0_MIN_MM and every corner beyond the
    interface (d_n >= 0), exact in the unknowns (d0, w = t_axial - d0), where both are bounds.
    Returns d0_mm, t_axial_mm, residual (mm, per row), unbounded_d0_mm (the plain least squares)
    and bounded (whether a bound holds the solution).
    """
    L1 = refract4d(L0, n_air, n_water)
    Pr = board_pts @ R_ref_obj.T
    target = Pr[:, :2] + t_perp_ref[:2]
    s0, s1 = L0[:, 2:], L1[:, 2:]
    # d0 (s0 - s1) + t_axial s1 = xy - z_ref s1, i.e. d0 s0 + w s1 = xy - z_ref s1 with w = t_axial - d0
    A = np.stack([s0.ravel(), s1.ravel()], axis=1)
    b = (target - Pr[:, 2:3] * s1).ravel()
    free, *_ = np.linalg.lstsq(A, b, rcond=None)
    lo = np.array([D0_MIN_MM, -float(Pr[:, 2].min())])  # d_n = z_ref + w >= 0 for every corner
    sol = free if np.all(free >= lo) else lsq_linear(A, b, bounds=(lo, np.inf), method="bvls").x
    return {"d0_mm": float(sol[0]), "t_axial_mm": float(sol[1] + sol[0]), "residual": A @ sol - b,
            "unbounded_d0_mm": float(free[0]), "bounded": bool(np.any(free < lo))}


def initial_values(dirs_cam: np.ndarray, board_pts: np.ndarray, n_air: float, n_water: float) -> dict:
    """Steps (1) and (2) from one image: normal, d0 and the board pose, linear throughout."""
    scale = max(np.abs(board_pts).max(), 1e-12)
    P = board_pts / scale
    A = coplanarity.coplanarity_system(dirs_cam, P)  # Eq. 13 rows, planar board
    h = np.linalg.svd(A, full_matrices=False)[2][-1]
    e1, e2, s = h[0:3] / scale, h[3:6] / scale, h[6:9]  # undo the board scaling
    rows = np.stack([e1, e2, s])
    _, _, vt2 = np.linalg.svd(rows / np.linalg.norm(rows, axis=1, keepdims=True))
    n = vt2[-1]
    n = n if n[2] > 0 else -n
    best = None
    for R, lam in _complete_rotations(e1, e2, n):
        t_perp = lam * np.cross(s, n)  # (n x t) x n = t_perp, with E's scale
        F = refraction_frame(n)
        R_ref = F.T @ R
        L0 = ray4d(dirs_cam @ F)
        try:
            lin = linear_d0(R_ref, F.T @ t_perp, L0, board_pts, n_air, n_water)
        except MethodError:
            continue
        t = t_perp + lin["t_axial_mm"] * n
        if np.any((board_pts @ R.T + t)[:, 2] <= 0) or np.linalg.det(R) < 0:
            continue
        err = float(np.sqrt(np.mean(lin["residual"] ** 2)))
        if best is None or err < best["point_to_ray_mm"]:
            best = {"normal": n, "d0_mm": lin["d0_mm"], "R": R, "t": t, "point_to_ray_mm": err,
                    "unbounded_d0_mm": lin["unbounded_d0_mm"], "d0_bounded": lin["bounded"]}
    if best is None:
        raise MethodError(f"{NAME}: no rotation from the coplanarity solution is a proper rotation with the board in front of the camera")
    return best


# --------------------------------------------------------------------------- refinement (Eq. 20-26)
