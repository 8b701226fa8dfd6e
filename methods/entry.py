"""The method entry point: options, held-out views, timing, residuals and failure handling.

:func:`method_entry` wraps a method's solver into its public ``calibrate(obs, **options)``: it
checks the options (an unknown option is an error that lists the valid ones), holds views out
(``held_out``), times the run, re-estimates the held-out poses with the calibrated cameras fixed,
computes the residuals, and turns data problems (:class:`MethodError`, too few views, divergence)
into ``converged=False`` with a reason instead of a traceback.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from typing import Any, Callable

import cv2
import numpy as np

from .calibration import Calibration
from .camera import Pose
from .errors import MethodError, ModelError, OptionError
from .fileio import versions
from .observations import load_observations
from .residuals import compute_residuals, estimate_rig_pose


@dataclass(frozen=True)
class Option:
    default: Any
    help: str


COMMON_OPTIONS = {
    "held_out": Option("", "views of the calibrated set kept out of the fit and scored with the camera fixed: "
                           "comma-separated indices or 'last:N'"),
}


def _parse_option(name: str, value, default):
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        if str(value).lower() in ("1", "true", "yes", "on"):
            return True
        if str(value).lower() in ("0", "false", "no", "off"):
            return False
        raise OptionError(f"option {name}: expected true/false, got {value!r}")
    if isinstance(default, int):
        try:
            return int(value)
        except (TypeError, ValueError):
            raise OptionError(f"option {name}: expected an integer, got {value!r}") from None
    if isinstance(default, float):
        try:
            return float(value)
        except (TypeError, ValueError):
            raise OptionError(f"option {name}: expected a number, got {value!r}") from None
    return str(value)


def resolve_options(method: str, declared: dict[str, Option], given: dict) -> dict:
    allowed = {**COMMON_OPTIONS, **declared}
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise OptionError(f"{method}: unknown option(s) {', '.join(unknown)}; options are: {', '.join(sorted(allowed))}")
    return {k: _parse_option(k, given[k], o.default) if k in given else o.default for k, o in allowed.items()}


def held_out_indices(spec: str, n_views: int) -> list[int]:
    spec = str(spec).strip()
    if not spec:
        return []
    if spec.startswith("last:"):
        n = int(spec[5:])
        if not 0 <= n < n_views:
            raise OptionError(f"held_out={spec}: cannot hold out {n} of {n_views} views")
        return list(range(n_views - n, n_views))
    try:
        idx = sorted({int(v) for v in spec.split(",")})
    except ValueError:
        raise OptionError(f"held_out={spec!r}: expected comma-separated view indices or 'last:N'") from None
    if idx and (idx[0] < 0 or idx[-1] >= n_views):
        raise OptionError(f"held_out={spec}: indices must be in 0..{n_views - 1}")
    return idx


def method_entry(name: str, options: dict[str, Option], primary_set: Callable[[dict], str] = lambda o: "water"):
    """Turn ``solve(obs, **options) -> Calibration`` (train views only) into the public ``calibrate``."""

    def deco(solve):
        @functools.wraps(solve)
        def calibrate(obs, **given) -> Calibration:
            opts = resolve_options(name, options, given)
            obs = load_observations(obs)
            t0 = time.perf_counter()
            s = primary_set(opts)
            try:
                held = held_out_indices(opts["held_out"], len(obs.views(s)))
                train = [k for k in range(len(obs.views(s))) if k not in held]
                solve_opts = {k: v for k, v in opts.items() if k != "held_out"}
                with np.errstate(all="ignore"):
                    calib = solve(obs.subset(s, train) if held else obs, **solve_opts)
                calib.options = opts
                if held:
                    fitted = calib.views.get(s, [{} for _ in train])
                    merged: list[dict[str, Pose]] = [{} for _ in obs.views(s)]
                    for k, pose in zip(train, fitted):
                        merged[k] = pose
                    pts = obs.board.points()
                    for k in held:
                        if any(v is not None for v in obs.views(s)[k].values()):
                            try:
                                merged[k] = estimate_rig_pose(calib.cameras, obs.views(s)[k], pts, s)
                            except (MethodError, ModelError, cv2.error) as exc:
                                calib.extra.setdefault("warnings", []).append(f"held-out view {k}: no pose ({exc})")
                    calib.views[s] = merged
                    calib.held_out = {s: held}
                calib.residuals = {**compute_residuals(calib, obs), **calib.residuals}
                if not calib.converged and not calib.reason:
                    calib.reason = "the solver did not converge"
            except (MethodError, ModelError, np.linalg.LinAlgError, cv2.error) as exc:
                msg = str(exc).strip().splitlines()[-1] if isinstance(exc, cv2.error) else str(exc)
                calib = Calibration.failed(name, opts, f"{type(exc).__name__}: {msg}")
            calib.runtime_s = time.perf_counter() - t0
            calib.extra.setdefault("versions", versions())
            return calib

        calibrate.OPTIONS = {**COMMON_OPTIONS, **options}
        return calibrate

    return deco
