"""The Cramér-Rao bound of a synthetic sweep's tasks: the ``crlb`` and ``reported_std`` columns of its rows.

A synthetic task's corners are the exact projections plus i.i.d. Gaussian noise of a known sigma
(``noise.corner_px``), the setting the bound (bench.harness.crlb) is derived for. Each task's bound
is of the views its method calibrates on: every in-air view (refractive_ba fits them) and the
underwater views its ``held_out`` does not leave out (the held-out set of the method's primary
set: ``air`` for zhang with ``set = "air"``), and of the first camera alone for a monocular method
on a rig (what it is given). The model is refractive_ba's with refractive_ba's ``free`` and
``dist_terms`` at the task's combination of the sweep (its defaults, ``normal,d0`` and 5 terms,
unless the sweep's options or axes set them): the bound refractive_ba could reach, and the one
every method's rows are held against. The bound depends on the variant, the noise and that setup,
not on the seed or the method otherwise, so :func:`attach_bounds` computes each one once, in the
sweep's client before the tasks are dispatched, and hands the sigmas to the tasks.

Without noise (sigma 0) the information is infinite and every bound 0 (the efficiency is then
undefined). A rendered sweep's tasks get no bound: their corners carry a detector's bias and a
spread that is neither i.i.d. Gaussian nor of a known sigma.

The metrics with a bound, and the calibration ``std`` entry that is the method's own sigma of each,
are :data:`BOUNDED`; the worker adds both columns to a task's rows (:func:`bound_columns`).
"""

from __future__ import annotations

import json
import logging
import math

from uwbench.bench.harness.sweep_file import MONOCULAR

log = logging.getLogger("uwbench.sweep")

BOUND_MODEL = "refractive_ba"
# metric -> (the bound's quantity, {cam} the row's camera; the key of a calibration's std[cam], None: none)
BOUNDED: dict[str, tuple[str, str | None]] = {
    "normal_angle_deg": ("{cam}.normal_angle_deg", "normal_angle_deg"),
    "d0_error_mm": ("{cam}.d0_mm", "d0_mm"),
    "t_error_mm": ("{cam}.t_mm", "t_mm"),
    "n_water_error": ("{cam}.n_water", "n_water"),
    "fx_error_px": ("{cam}.fx", "fx"),
    "fy_error_px": ("{cam}.fy", "fy"),
    "cx_error_px": ("{cam}.cx", "cx"),
    "cy_error_px": ("{cam}.cy", "cy"),
    "baseline_error_mm": ("{cam}.baseline_mm", None),
}
# The angle between the estimated and the true normal is unsigned: only its RMS compares with the
# bound's (an RMS itself), and no bias or spread of it is defined.
UNSIGNED = ("normal_angle_deg",)


def bound_setup(method: str, opts: dict, bound_opts: dict, spec) -> dict:
    """What a task's bound is of: refractive_ba's ``free`` and ``dist_terms`` (``bound_opts``), the views
    the method's resolved options ``opts`` hold out ({set: indices}) and the one camera a monocular
    method gets on a rig (None: every camera)."""
    from uwbench.methods.entry import held_out_indices

    s = "air" if opts.get("set") == "air" else "water"
    held = held_out_indices(opts.get("held_out", ""), spec.views.air if s == "air" else spec.views.water)
    camera = spec.cameras[0].name if method in MONOCULAR and len(spec.cameras) > 1 else None
    return {"free": str(bound_opts["free"]), "dist_terms": int(bound_opts["dist_terms"]),
            "held_out": {s: held} if held else {}, "camera": camera}


def bound_sigmas(spec, noise_px: float, setup: dict, views_file: str | None = None) -> dict[tuple[str, str], float]:
    """{(metric, camera): the bound's sigma} of every BOUNDED metric the bound has, for ``spec`` under
    ``noise_px`` of corner noise and ``setup`` (:func:`bound_setup`). Zero noise: every sigma 0.
    ``views_file``: the sweep's cache file of the spec's exact views (read, not sampled again)."""
    from uwbench.bench.harness.crlb import compute_bound

    # sigma scales with the noise (F = J^T J / noise^2): at zero noise, the bound at 1 px times 0.
    b = compute_bound(spec, noise_px if noise_px > 0 else 1.0, setup["free"], setup["dist_terms"],
                      held_out=setup["held_out"], camera=setup["camera"], views_file=views_file)
    scale = 1.0 if noise_px > 0 else 0.0
    out = {}
    for cam in b.cameras:
        for metric, (quantity, _) in BOUNDED.items():
            sigma = b.sigma_of(quantity.format(cam=cam))
            if sigma is not None:
                out[(metric, cam)] = sigma * scale if math.isfinite(sigma) else sigma
    return out


def attach_bounds(tasks: list) -> None:
    """Each synthetic task's ``crlb`` from its bound, computed once per (variant, noise, bound setup), from
    the variant's cached exact views where the task names their file (``views_file``, prepare_inputs).
    A variant the bound cannot be computed for (no underwater view, a camera without a port) is
    logged and gets none: its rows' crlb is NaN."""
    bounds: dict[tuple, dict] = {}
    for t in tasks:
        if t.bound_setup is None:
            continue
        key = (t.spec.content_hash(), float(t.corner_px), json.dumps(t.bound_setup, sort_keys=True))
        if key not in bounds:
            try:
                bounds[key] = bound_sigmas(t.spec, t.corner_px, t.bound_setup, t.views_file)
            except Exception as exc:  # noqa: BLE001 - a variant without a bound still runs; its rows say NaN
                log.warning("%s: no Cramér-Rao bound (%s: %s); its rows' crlb is NaN", t.scene, type(exc).__name__, exc)
                bounds[key] = {}
        t.crlb = bounds[key]


def reported_std(std: dict, metric: str, camera: str) -> float:
    """The method's own sigma of a BOUNDED metric's quantity (its calibration's ``std``); NaN where it reports none."""
    key = BOUNDED.get(metric, (None, None))[1]
    v = (std or {}).get(camera, {}).get(key) if key else None
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else math.nan


def bound_columns(rows: list[dict], crlb: dict | None, std: dict | None) -> list[dict]:
    """``rows`` with ``crlb`` (the bound's sigma of the row's metric and camera) and ``reported_std``
    (the method's own); NaN where there is none."""
    crlb = crlb or {}
    for r in rows:
        r["crlb"] = float(crlb.get((r["metric"], r["camera"]), math.nan))
        r["reported_std"] = reported_std(std, r["metric"], r["camera"])
    return rows
