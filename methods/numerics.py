"""Numerics shared by several methods and the harness (no camera model here)."""

from __future__ import annotations

from typing import Callable

import numpy as np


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


def skew(a: np.ndarray) -> np.ndarray:
    """[a]x for every row of a: (N, 3, 3)."""
    z = np.zeros(len(a))
    return np.stack([np.stack([z, -a[:, 2], a[:, 1]], 1), np.stack([a[:, 2], z, -a[:, 0]], 1),
                     np.stack([-a[:, 1], a[:, 0], z], 1)], axis=1)


def intersect_rays(origins: list[np.ndarray], dirs: list[np.ndarray]) -> np.ndarray:
    """The least-squares meeting point of k rays per point: stack [a]x P = [a]x q (a: direction, q: origin), solve by SVD.

    origins, dirs: lists (one per camera) of (N, 3) arrays; returns (N, 3).
    """
    A = np.concatenate([skew(d) for d in dirs], axis=1)  # (N, 3k, 3)
    b = np.concatenate([np.einsum("nij,nj->ni", skew(d), q) for q, d in zip(origins, dirs)], axis=1)
    return np.einsum("nij,nj->ni", np.linalg.pinv(A), b)  # batched SVD least squares
