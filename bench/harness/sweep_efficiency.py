"""A sweep's methods against the Cramér-Rao bound (efficiency) and their reported sigmas against their
errors (coverage): one row per (method, axis values, metric with a bound, camera), from its rows'
``value`` (the error over the seeds), ``crlb`` and ``reported_std`` columns (bench.harness.sweep_crlb).

- efficiency: RMSE over the converged seeds / the bound's sigma, with bias / sigma and SD / sigma
  (bench.harness.efficiency.efficiency); for the unsigned normal angle only the RMS ratio. Undefined
  (NaN) where the bound is 0 (no corner noise) or absent (a rendered sweep).
- coverage, for a method that reports a sigma of the quantity: the fractions of seeds within 1 and
  2 reported sigmas, the NEES and the verdict (efficiency.coverage); for the normal angle the NEES
  only (an angle's fractions within its RMS are not the Gaussian 68 / 95 %). Else "not reported".
The truth pseudo-method is left out: it is handed the answer, it estimates nothing.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from uwbench.bench.harness.efficiency import NOT_REPORTED, coverage, efficiency
from uwbench.bench.harness.sweep_crlb import BOUNDED, UNSIGNED
from uwbench.bench.harness.sweep_file import TRUTH, Sweep

if TYPE_CHECKING:
    import pandas as pd

COLUMNS = ["seeds_used", "crlb", "rmse", "efficiency", "bias", "bias_over_crlb", "sd_over_crlb", "within_1sigma",
           "within_2sigma", "nees", "coverage", "note"]
UNSIGNED_COVERAGE = "NEES only (unsigned angle)"


def group_keys(sweep: Sweep) -> list[str]:
    return ["method"] + [a.key for a in sweep.axes] + ["metric", "unit", "set", "split", "camera"]


def _one(errors: np.ndarray, sigma: float, stds: np.ndarray, signed: bool, source: str) -> dict:
    out = dict.fromkeys(COLUMNS, math.nan) | {"seeds_used": len(errors), "crlb": sigma, "coverage": NOT_REPORTED, "note": ""}
    out["rmse"] = float(np.sqrt(np.mean(errors**2))) if len(errors) else math.nan
    if source == "render":
        out["note"] = "no bound: rendered corners are not i.i.d. Gaussian of a known sigma"
    elif not math.isfinite(sigma):
        out["note"] = "no bound for this quantity" if math.isnan(sigma) else "unobservable: infinite bound"
    elif sigma == 0:
        out["note"] = "no corner noise: the bound is 0, the efficiency undefined"
    elif len(errors) >= 2:
        eff = efficiency(errors, sigma, signed=signed)
        out |= {k: eff[k] for k in ("efficiency", "bias", "bias_over_crlb", "sd_over_crlb") if k in eff}
        if np.all(errors == errors[0]):  # e.g. an axial normal or d0 = 0 that the method assumes
            out["note"] = "the same error in every seed: the method does not estimate it"
    else:
        out["note"] = "fewer than 2 converged seeds"
    if np.isfinite(stds).any():
        if signed:
            cov = coverage(errors, stds)
            out |= {k: cov[k] for k in ("within_1sigma", "within_2sigma", "nees") if k in cov}
            out["coverage"] = cov["verdict"]
        else:
            ok = np.isfinite(stds) & (stds > 0)
            out["nees"] = float(np.mean((errors[ok] / stds[ok]) ** 2))
            out["coverage"] = UNSIGNED_COVERAGE
    return out


def efficiency_table(rows: pd.DataFrame, sweep: Sweep) -> pd.DataFrame:
    """One row per (method, axis values, metric with a bound, unit, set, split, camera): COLUMNS."""
    import pandas as pd

    keys = group_keys(sweep)
    sel = rows[rows["converged"].astype(bool) & rows["metric"].isin(list(BOUNDED)) & (rows["method"] != TRUTH)]
    out = []
    for key, g in sel.groupby(keys, dropna=False, sort=False):
        if g["crlb"].isna().all() and g["reported_std"].isna().all() and sweep.source != "render":
            continue  # a quantity the bound holds fixed (t, n_water unless freed) that the method does not report either
        crlb = g["crlb"].to_numpy(float)
        sigma = float(crlb[0]) if len(crlb) else math.nan  # one bound per variant: the same in every seed's row
        e = g["value"].to_numpy(float)
        ok = np.isfinite(e)
        out.append(dict(zip(keys, key)) | _one(e[ok], sigma, g["reported_std"].to_numpy(float)[ok],
                                               g["metric"].iloc[0] not in UNSIGNED, sweep.source))
    table = pd.DataFrame(out, columns=keys + COLUMNS)
    order = {"method": {m: i for i, m in enumerate(sweep.methods)}, "metric": {m: i for i, m in enumerate(BOUNDED)}}
    by = [a.key for a in sweep.axes] + ["method", "metric", "camera"]
    key = lambda col: col.map(order[col.name]) if col.name in order else col  # noqa: E731 - sweep's and BOUNDED's orders
    return table.sort_values(by, key=key, kind="stable", na_position="first").reset_index(drop=True)


def _f(v, fmt: str = ".3g") -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def efficiency_markdown(table: pd.DataFrame, sweep: Sweep) -> str:
    """The table as markdown, with what its columns are."""
    axes = [a.key for a in sweep.axes if len(a.values) > 1]
    lines = [f"# sweep {sweep.name}: efficiency and coverage", "",
             f"{sweep.scene} ({sweep.source}), {len(sweep.seeds)} seed(s). Efficiency = RMSE over the converged seeds / the "
             "Cramér-Rao bound's sigma (1: efficient; the bound is refractive_ba's model on the views each method "
             "calibrates on, docs/sweeps.md#the-bound-efficiency-and-coverage); bias and SD in bound sigmas; coverage of the method's "
             "own reported std: the share of seeds within 1 and 2 of it (68 % and 95 % when honest), NEES (1 when honest) "
             "and the verdict.", ""]
    if table.empty:
        lines.append("No metric with a bound or a reported std in this sweep's rows.")
        return "\n".join(lines) + "\n"
    head = axes + ["method", "metric", "camera", "seeds", "CRLB σ", "RMSE", "RMSE/σ", "bias/σ", "SD/σ", "within 1σ / 2σ",
                   "NEES", "coverage", "note"]
    lines += ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for _, r in table.iterrows():
        within = "" if math.isnan(r["within_1sigma"]) else f"{100 * r['within_1sigma']:.0f} % / {100 * r['within_2sigma']:.0f} %"
        cells = [str(r[a]) for a in axes] + [
            r["method"], r["metric"], r["camera"], str(int(r["seeds_used"])), _f(r["crlb"]), _f(r["rmse"]), _f(r["efficiency"], ".2f"),
            _f(r["bias_over_crlb"], "+.2f"), _f(r["sd_over_crlb"], ".2f"), within, _f(r["nees"], ".2f"), r["coverage"], r["note"]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
