"""The flat-refraction coplanarity constraint (Agrawal et al. 2012), linear for a planar board.

Every ray through a flat port stays in the plane spanned by the port normal n (through the
optical centre) and its own air direction v0; the board point it reaches, X = R P + t, lies in
that plane too:  v0 . (n x X) = 0,  i.e.  v0^T E P + v0^T s = 0  with E = [n]x R and s = n x t.
For a planar board (P_z = 0) each corner gives one homogeneous linear row in the 9 unknowns
(E's first two columns and s). n is orthogonal to all three recovered vectors, so it is their
common null vector. This holds exactly for any glass thickness and indices: the refraction
happens inside the plane.
"""

from __future__ import annotations

import numpy as np

from uwbench.methods.errors import MethodError


def coplanarity_system(dirs_air: np.ndarray, board_pts: np.ndarray) -> np.ndarray:
    """The (N, 9) matrix of rows [v0 X, v0 Y, v0] for one view."""
    v = np.asarray(dirs_air, float)
    X, Y = board_pts[:, 0:1], board_pts[:, 1:2]
    return np.concatenate([v * X, v * Y, v], axis=1)


def solve_view(dirs_air: np.ndarray, board_pts: np.ndarray) -> np.ndarray:
    """(e1, e2, s) of one view, stacked (3, 3), up to a common scale and sign (unit Frobenius norm)."""
    A = coplanarity_system(dirs_air, board_pts / max(np.abs(board_pts).max(), 1e-12))
    _, sv, vt = np.linalg.svd(A, full_matrices=False)
    if sv[-2] < 1e-9 * sv[0]:
        raise MethodError("coplanarity: the board's corners leave the linear system rank-deficient (collinear points?)")
    return vt[-1].reshape(3, 3)


def normal_from_views(views: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """The port normal (n_z > 0) from many views' (air directions, board points): one joint null vector."""
    if not views:
        raise MethodError("coplanarity: no underwater view to estimate the port normal from")
    rows = np.concatenate([solve_view(d, p) for d, p in views], axis=0)
    _, sv, vt = np.linalg.svd(rows)
    if sv[1] < 1e-6 * sv[0]:
        raise MethodError("coplanarity: the port normal is unobservable from these views (rank < 2)")
    n = vt[-1]
    return n if n[2] > 0 else -n
