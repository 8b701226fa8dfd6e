"""``uwbench regress``: run the ``ci`` experiment and compare it with the committed baseline.

The baseline (reports/baseline/ci.json) holds, per (scene, method, metric), the value and the
tolerance the gate allows: a metric regresses when now > baseline + tolerance (every gated
number is an error magnitude: lower is better), ``converged`` regresses when it drops, and a
gated number that disappears regresses. Tolerances are stored beside the values so a reviewer
sees what the gate allows; they are max(absolute floor of the unit, 10 % of the baseline) by
default (renders, detection and every method are deterministic on one machine; the slack covers
other CPUs and library builds), 50 % for sun_ga: its GA is seeded but chaotic, so a last-digit
change in one detected corner can move it to another point of its degenerate optimum.
``--update`` rewrites the baseline deliberately.
"""

from __future__ import annotations

import json
from pathlib import Path

DEFAULT_BASELINE = Path("reports/baseline/ci.json")
ABS_TOL = {"px": 0.01, "deg": 0.005, "mm": 0.05}
REL_TOL = 0.10
REL_TOL_BY_METHOD = {"sun_ga": 0.5}


def _unit(metric: str) -> str:
    return "px" if metric.startswith(("reprojection", "fx")) else "deg" if "deg" in metric else "mm"


def default_tolerance(metric: str, value: float, method: str = "") -> float:
    if metric == "converged":
        return 0.0
    return max(ABS_TOL[_unit(metric)], REL_TOL_BY_METHOD.get(method, REL_TOL) * abs(value))


def compare(now: list[dict], baseline: dict) -> tuple[list[dict], list[dict]]:
    """(regressions, not gated) of ``now`` against ``baseline``."""
    cur = {(r["scene"], r["method"], r["metric"]): r["value"] for r in now}
    bad = []
    for b in baseline["values"]:
        key = (b["scene"], b["method"], b["metric"])
        v = cur.get(key)
        if v is None:
            bad.append({**b, "now": None, "why": "missing"})
        elif b["metric"] == "converged":
            if v < b["value"]:
                bad.append({**b, "now": v, "why": "no longer converges"})
        elif v > b["value"] + b["tolerance"]:
            bad.append({**b, "now": v, "why": "worse"})
    known = {(b["scene"], b["method"], b["metric"]) for b in baseline["values"]}
    new = [r for r in now if (r["scene"], r["method"], r["metric"]) not in known]
    return bad, new


def make_baseline(now: list[dict], provenance: dict) -> dict:
    return {
        "schema": "uwbench.baseline/1",
        "experiment": "ci",
        "rule": "regression when now > value + tolerance (error magnitudes, lower is better); converged must not drop",
        "provenance": {k: provenance.get(k) for k in ("git_sha", "versions", "machine")},
        "values": [{**r, "tolerance": default_tolerance(r["metric"], r["value"], r["method"])} for r in now],
    }


def load_baseline(path: str | Path) -> dict:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no baseline; create one deliberately with `uwbench regress --update`")
    data = json.loads(p.read_text())
    if data.get("schema") != "uwbench.baseline/1" or not isinstance(data.get("values"), list):
        raise ValueError(f"{p}: not a uwbench.baseline/1 file")
    for i, v in enumerate(data["values"]):
        missing = {"scene", "method", "metric", "value", "tolerance"} - set(v)
        if missing:
            raise ValueError(f"{p}: values[{i}] lacks {sorted(missing)}")
    return data
