"""Readers of a spec table's values: unknown keys refused, numbers, integers, vectors and rigid
transforms checked against their ranges, every message naming the field (``cameras[1].fx``)."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from uwbench.scenes.spec_model import SpecError


def _check_keys(table: dict, allowed: set[str], where: str):
    if not isinstance(table, dict):
        raise SpecError(f"{where}: must be a table (got {type(table).__name__} {table!r:.60})")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise SpecError(f"{where}: unknown key(s) {unknown}; allowed keys are {sorted(allowed)}")


def _num(table: dict, key: str, where: str, default=None, *, lo=None, hi=None, lo_open=False, why=""):
    if key not in table:
        if default is None:
            raise SpecError(f"{where}.{key}: required, missing")
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SpecError(f"{where}.{key}: must be a finite number (got {v!r})")
    v = float(v)
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise SpecError(f"{where}.{key}: must be {'>' if lo_open else '>='} {lo} (got {v}){why}")
    if hi is not None and v > hi:
        raise SpecError(f"{where}.{key}: must be <= {hi} (got {v}){why}")
    return v


def _int(table: dict, key: str, where: str, default=None, *, lo=None, hi=None):
    if key not in table:
        if default is None:
            raise SpecError(f"{where}.{key}: required, missing")
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, int):
        raise SpecError(f"{where}.{key}: must be an integer (got {v!r})")
    if lo is not None and v < lo:
        raise SpecError(f"{where}.{key}: must be >= {lo} (got {v})")
    if hi is not None and v > hi:
        raise SpecError(f"{where}.{key}: must be <= {hi} (got {v})")
    return v


def _vec(table: dict, key: str, where: str, n: int, default=None):
    if key not in table:
        if default is None:
            raise SpecError(f"{where}.{key}: required, missing")
        return tuple(default)
    v = table[key]
    if not isinstance(v, (list, tuple)) or len(v) != n or not all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v
    ):
        raise SpecError(f"{where}.{key}: must be a list of {n} finite numbers (got {v!r})")
    return tuple(float(x) for x in v)


def _transform(table, where: str) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(table, dict):
        raise SpecError(f"{where}: must be a table {{R = [[...]] or rvec = [...], t = [...]}}")
    _check_keys(table, {"R", "rvec", "t"}, where)
    if ("R" in table) == ("rvec" in table):
        raise SpecError(f"{where}: give exactly one of R (3x3 matrix) or rvec (rotation vector, radians)")
    t = np.array(_vec(table, "t", where, 3, default=(0.0, 0.0, 0.0)))
    if "rvec" in table:
        R = Rotation.from_rotvec(_vec(table, "rvec", where, 3)).as_matrix()
    else:
        try:
            R = np.asarray(table["R"], dtype=float)
        except (TypeError, ValueError):
            raise SpecError(f"{where}.R: must be a 3x3 matrix of finite numbers (got {table['R']!r:.80})") from None
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise SpecError(f"{where}.R: must be a 3x3 matrix of finite numbers")
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise SpecError(f"{where}.R: must be a rotation matrix (orthonormal, det = +1)")
        # Re-orthonormalise so six printed decimals do not leak into the optics.
        R = Rotation.from_matrix(R).as_matrix()
    return R, t
