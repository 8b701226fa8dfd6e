"""``uwbench regress``: run the ``ci`` experiment and compare it with the committed baseline.

The baseline (reports/baseline/ci.json) holds, per (scene, method, metric), the value and the
tolerance the gate allows: a metric regresses when now > baseline + tolerance (every gated
number is an error magnitude: lower is better), ``converged`` regresses when it drops, and a
gated number that disappears regresses. ``--update`` rewrites the baseline deliberately; the
tolerance rule (RULE below) is stored in it, so a reviewer sees what the gate allows.

Tolerance (RULE): max(floor of the unit, REL_TOL x |value|, SPREAD_MARGIN x the measured spread
of that method's metric), never more than MAX_TOL of the unit. Spreads are max - min over
  - three render configurations, which change the pixels' last bits the way another CPU does
    (scenes.render): UWBENCH_LLVM_WIDTH=8 (the portable default), =4, and UWBENCH_LLVM_TARGET=native
    at 16 lanes (this AVX-512 machine's default before the target was pinned); and
  - for sun_ga, the only random method, GA seeds 0-4 (ci gates their median, bench.harness.experiments).
Measured on the ci experiment (2 scenes, 11 method runs each, Intel rocketlake, 2 cores):
  - deterministic methods: reprojection <= 2.4e-4 px (floor 0.01), normal <= 0.0017 deg (floor
    0.005 or 10 %), d0 <= 0.013 mm and points3d <= 0.010 mm (floor 0.05), bashar's d0 (a model
    bias, 43.7 / 143.3 mm) 0.01 mm, zhang/li_efl fx 0.0018 px of 112 / 241; in-air fx (the prior of
    bashar, sun_ga, liu_4d on sun2024-tilted) 0.0078 px, refractive_ba fx 0.0043 px.
  - sun_ga single runs: train 0.101-0.286 px, held-out 0.051-0.085 px, d0 error 2.8-42.6 mm
    (15 runs); the median over seeds 0-4: train 0.144-0.179 px (spread 0.034), held-out
    0.058-0.070 px (spread 0.011). Re-measured when sun_ga's default became Sun's own protocol and
    geatpy's operators (median over seeds 0-4, widths 8 / 4 / native 16): train 2.58 / 3.00 /
    3.46 px (spread 0.88: not gated, see NOT_GATED), held-out 0.067 / 0.062 / 0.075 px (0.0134);
    li_efl now keeps the in-air fx, so its fx error spreads like the other in-air priors (0.0078).
    Re-measured after sun_ga's Newton solve of Eq. 10 changed (paraxial start, stop at convergence:
    the GA's float32 trajectories differ in the last bits): held-out 0.0623 / 0.0618 / 0.0752 px
    (spread 0.0134, unchanged); every other gated value bit-identical to the previous baseline.
  - aquacal-2cam at half resolution (the peer's row; 4 train + 2 held-out views): AquaCal is
    deterministic (two runs in one process bit-identical); across widths 8 / 4 / native 16 its d0
    error 0.731 / 0.716 / 0.713 mm (spread 0.018, tolerance 10 % = 0.073), normal 0.0418-0.0420 deg
    (1.5e-4), fx 0.490 px (0.0023), points3d 1.288 mm (0.0061), reprojection <= 1.6e-5 px;
    refractive_ba there: d0 0.0039 mm, fx 0.0020 px, normal 7e-5 deg, points3d 0.0017 mm.
So floor or 10 % covers every other deterministic number by >= 2x; MEASURED_SPREAD lists the rest.
Methods wrapping an optional package (methods.REQUIRES: aquacal) that is not installed are not
checked, and the report says so (NOT CHECKED), rather than counting their values as missing;
``--update`` refuses to run without them, since the new baseline would drop their values.
Not gated (bench.harness.experiments.NOT_GATED): sun_ga's d0, which its perpendicular model cannot
identify (it trades off against t and n_glass), its normal (fixed: the angle is the true tilt) and
its train reprojection under Sun's protocol (chaotic across seeds and kernel widths).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from uwbench.core.errors import DataError

DEFAULT_BASELINE = Path("reports/baseline/ci.json")
SCHEMA = "uwbench.baseline/1"
ABS_TOL = {"px": 0.01, "deg": 0.005, "mm": 0.05}
REL_TOL = 0.10
MAX_TOL = {"px": 0.1, "deg": 0.5, "mm": 10.0}
MAX_REL = 10.0  # a stored tolerance above 10 x a non-zero value gates nothing: refused
# "method/metric" -> measured spread (max - min over the configurations and seeds in the module
# docstring), listed where SPREAD_MARGIN x spread exceeds the floor / relative tolerance.
MEASURED_SPREAD = {
    "sun_ga/reprojection_px@held_out": 0.0134,
    "li_efl/fx_error_px": 0.0078,
    "sun_ga/fx_error_px": 0.0078,
    "bashar_linear/fx_error_px": 0.0078,
    "liu_4d/fx_error_px": 0.0078,
}
SPREAD_MARGIN = 2.0
RULE = {
    "regression": "now > value + tolerance (error magnitudes, lower is better); converged must not drop; "
                  "a gated value that disappears regresses",
    "tolerance": "max(abs_floor[unit], rel x |value|, spread_margin x measured_spread[method/metric]), "
                 "at most max_tolerance[unit]",
    "abs_floor": ABS_TOL,
    "rel": REL_TOL,
    "measured_spread": MEASURED_SPREAD,
    "spread_margin": SPREAD_MARGIN,
    "max_tolerance": MAX_TOL,
}
_KEYS = ("scene", "method", "metric")


class BaselineError(DataError):
    """A baseline file that cannot be used: the message names the file, the field and the fix."""


def unit(metric: str) -> str:
    return "px" if metric.startswith(("reprojection", "fx")) else "deg" if "deg" in metric else "mm"


def default_tolerance(metric: str, value: float, method: str = "", rule: dict = RULE) -> float:
    if metric == "converged":
        return 0.0
    u = unit(metric)
    spread = rule["spread_margin"] * rule["measured_spread"].get(f"{method}/{metric}", 0.0)
    return min(max(rule["abs_floor"][u], rule["rel"] * abs(value), spread), rule["max_tolerance"][u])


def compare(now: list[dict], baseline: dict) -> tuple[list[dict], list[dict]]:
    """(regressions, not gated) of ``now`` against ``baseline``."""
    cur = {tuple(r[k] for k in _KEYS): r["value"] for r in now}
    bad = []
    for b in baseline["values"]:
        v = cur.get(tuple(b[k] for k in _KEYS))
        if v is None or not math.isfinite(v):
            bad.append({**b, "now": v, "why": "missing"})
        elif b["metric"] == "converged":
            if v < b["value"]:
                bad.append({**b, "now": v, "why": "no longer converges"})
        elif v > b["value"] + b["tolerance"]:
            bad.append({**b, "now": v, "why": "worse"})
    known = {tuple(b[k] for k in _KEYS) for b in baseline["values"]}
    new = [r for r in now if tuple(r[k] for k in _KEYS) not in known]
    return bad, new


def not_installed() -> dict[str, str]:
    """{method: its optional package} for the methods whose package is missing here (methods.REQUIRES)."""
    from uwbench import methods

    have = set(methods.available())
    return {m: pkg for m, pkg in methods.REQUIRES.items() if m not in have}


def without_methods(baseline: dict, missing: dict[str, str]) -> tuple[dict, dict[str, int]]:
    """(the baseline without the values of ``missing`` methods, {method: values left out})."""
    skipped = {m: sum(1 for b in baseline["values"] if b["method"] == m) for m in missing}
    kept = [b for b in baseline["values"] if b["method"] not in missing]
    return {**baseline, "values": kept}, {m: n for m, n in skipped.items() if n}


WARNINGS_SHOWN = 3  # per (scene, method): the rest are counted, and are in its calibration files


def gated_warnings(warnings: dict[tuple[str, str], list[str]], baseline: dict) -> dict[tuple[str, str], list[str]]:
    """The calibrations' warnings {(scene, method): [warning]} of the pairs ``baseline`` gates, in its order."""
    gated = dict.fromkeys((b["scene"], b["method"]) for b in baseline["values"])
    return {k: list(dict.fromkeys(warnings[k])) for k in gated if warnings.get(k)}


def report(bad: list[dict], new: list[dict], baseline: dict, path: str | Path,
           skipped: dict[str, int] | None = None, warnings: dict[tuple[str, str], list[str]] | None = None) -> tuple[int, str]:
    """(exit code, text) of a comparison: 0 with "no regression", else 1 with one line per regression.

    ``skipped``: {method: gated values not checked} for methods whose optional package is not
    installed: said first and loudly, but not a regression of the code under test. ``warnings``:
    {(scene, method): the calibrations' warnings} (gated_warnings): shown, since a fit that warns
    may pass the gate for the wrong reason, but not a regression either (the exit code ignores them).
    """
    lines = [f"uwbench regress: {len(baseline['values'])} gated values from {path}; rule: {baseline['rule']['regression']}"]
    for m, n in (skipped or {}).items():
        lines.append(f"  NOT CHECKED: {n} gated values of {m}: its package is not installed "
                     "(pip install -e '.[peers]'; CI installs it)")
    for (scene_name, method), ws in (warnings or {}).items():
        for w in ws[:WARNINGS_SHOWN]:
            lines.append(f"  WARNING {scene_name}/{method}: {w}")
        if len(ws) > WARNINGS_SHOWN:
            lines.append(f"  WARNING {scene_name}/{method}: {len(ws) - WARNINGS_SHOWN} more in its calibration files")
    if new:
        lines.append(f"  {len(new)} values not in the baseline (not gated): "
                     + ", ".join(f"{r['scene']}/{r['method']}/{r['metric']}" for r in new[:8]))
    if not bad:
        lines.append("  no regression")
        return 0, "\n".join(lines)
    lines.append(f"  {len(bad)} regression(s):")
    lines.append(f"  {'scene':26s} {'method':14s} {'metric':26s} {'baseline':>10s} {'now':>10s} {'tolerance':>10s}  why")
    for b in bad:
        now_s = "—" if b["now"] is None else f"{b['now']:.4g}"
        lines.append(f"  {b['scene']:26s} {b['method']:14s} {b['metric']:26s} {b['value']:10.4g} {now_s:>10s} "
                     f"{b['tolerance']:10.3g}  {b['why']}")
    return 1, "\n".join(lines)


def make_baseline(now: list[dict], provenance: dict) -> dict:
    return {
        "schema": SCHEMA,
        "experiment": "ci",
        "rule": RULE,
        "provenance": {k: provenance.get(k) for k in ("git_sha", "versions", "machine")},
        "values": [{**r, "tolerance": default_tolerance(r["metric"], r["value"], r["method"])} for r in now],
    }


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _check_rule(p: Path, rule) -> None:
    fix = "regenerate the baseline with `uwbench regress --update`"
    if not isinstance(rule, dict):
        raise BaselineError(f"{p}: rule: must be an object with the tolerance rule (got {type(rule).__name__}); {fix}")
    for key in ("regression", "abs_floor", "rel", "measured_spread", "spread_margin", "max_tolerance"):
        if key not in rule:
            raise BaselineError(f"{p}: rule.{key}: missing; {fix}")
    if not _number(rule["rel"]) or not 0 <= rule["rel"] <= 1:
        raise BaselineError(f"{p}: rule.rel: must be a number in [0, 1] (got {rule['rel']!r}); {fix}")
    spreads = rule["measured_spread"]
    if not isinstance(spreads, dict) or not all(isinstance(k, str) and _number(v) and v >= 0 for k, v in spreads.items()):
        raise BaselineError(f"{p}: rule.measured_spread: must map 'method/metric' to a number >= 0; {fix}")
    if not _number(rule["spread_margin"]) or not 1 <= rule["spread_margin"] <= 10:
        raise BaselineError(f"{p}: rule.spread_margin: must be a number in [1, 10] (got {rule['spread_margin']!r}); {fix}")
    for key in ("abs_floor", "max_tolerance"):
        d = rule[key]
        if not isinstance(d, dict) or set(d) != set(ABS_TOL) or not all(_number(v) and v >= 0 for v in d.values()):
            raise BaselineError(f"{p}: rule.{key}: must map each of {sorted(ABS_TOL)} to a number >= 0 (got {d!r}); {fix}")


def gateable() -> tuple[set[str], set[str], set[str]]:
    """(the metrics the ci gate produces, the methods it may gate: every registered one, installed or not,
    and truth, the scenes it scores)."""
    from uwbench import methods
    from uwbench.bench.harness.ci_gate import CI_METRICS, ci_scene_specs

    return ({"converged", *CI_METRICS}, {*methods.available(), *methods.REQUIRES, "truth"},
            {spec.name for spec, _ in ci_scene_specs()})


def load_baseline(path: str | Path) -> dict:
    """The baseline, validated: every refusal is one line naming the file and the field."""
    p = Path(path)
    fix = "regenerate it with `uwbench regress --update` and review the diff"
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no baseline; create one deliberately with `uwbench regress --update`")
    try:
        data = json.loads(p.read_bytes().decode("utf-8"), parse_constant=lambda c: float("nan"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BaselineError(f"{p}: not a JSON file ({str(exc).splitlines()[0]}); {fix}") from None
    if not isinstance(data, dict):
        raise BaselineError(f"{p}: top level: must be an object (got {type(data).__name__}); {fix}")
    if data.get("schema") != SCHEMA:
        raise BaselineError(f"{p}: schema: must be {SCHEMA!r} (got {data.get('schema')!r}); {fix}")
    if "rule" not in data:
        raise BaselineError(f"{p}: rule: missing (the tolerance rule the values were made with); {fix}")
    _check_rule(p, data["rule"])
    rule = data["rule"]
    code_rule = json.loads(json.dumps(RULE))
    if rule != code_rule:
        changed = next(k for k in sorted(set(rule) | set(code_rule)) if rule.get(k) != code_rule.get(k))
        raise BaselineError(f"{p}: rule.{changed}: differs from this uwbench's tolerance rule ({code_rule.get(changed)!r}); the "
                            f"file records the rule the gate applies, it does not set it; {fix}")
    values = data.get("values")
    if not isinstance(values, list) or not values:
        raise BaselineError(f"{p}: values: must be a non-empty list of {{scene, method, metric, value, tolerance}} "
                            f"(got {values!r:.40}); {fix}")
    seen = set()
    metrics, known_methods, scenes = gateable()
    gate = data.get("gate")
    if isinstance(gate, dict) and isinstance(gate.get("scenes"), list) and isinstance(gate.get("method"), str):
        # One method's baseline (`uwbench regress --method`): its own method and scenes, which bench.harness.method_gate checks
        scenes, known_methods = {str(s) for s in gate["scenes"]}, known_methods | {gate["method"]}
    for i, v in enumerate(values):
        where = f"{p}: values[{i}]"
        if not isinstance(v, dict):
            raise BaselineError(f"{where}: must be an object (got {v!r:.40}); {fix}")
        missing = {*_KEYS, "value", "tolerance"} - set(v)
        if missing:
            raise BaselineError(f"{where}: lacks {sorted(missing)}; {fix}")
        extra = sorted(set(v) - {*_KEYS, "value", "tolerance"})
        if extra:  # the gate reads only these: a unit or a note written here would change nothing
            raise BaselineError(f"{where}.{extra[0]}: not a baseline field (each value is scene, method, metric, value, "
                                f"tolerance); {fix}")
        for k in _KEYS:
            if not isinstance(v[k], str) or not v[k]:
                raise BaselineError(f"{where}.{k}: must be a non-empty string (got {v[k]!r}); {fix}")
        # A name the gate never produces would only show, after the whole ci run, as a value that disappeared.
        if v["metric"] not in metrics:
            raise BaselineError(f"{where}.metric: {v['metric']!r} is not a gated metric ({', '.join(sorted(metrics))}); {fix}")
        if v["method"] not in known_methods:
            raise BaselineError(f"{where}.method: {v['method']!r} is not a method ({', '.join(sorted(known_methods))}); {fix}")
        if v["scene"] not in scenes:
            raise BaselineError(f"{where}.scene: {v['scene']!r} is not a scene {'the gate records' if gate else 'of the ci experiment'} "
                                f"({', '.join(sorted(scenes))}); {fix}")
        key = tuple(v[k] for k in _KEYS)
        if key in seen:
            raise BaselineError(f"{where}: {'/'.join(key)} appears twice; {fix}")
        seen.add(key)
        for k in ("value", "tolerance"):
            if not _number(v[k]) or v[k] < 0:
                raise BaselineError(f"{where}.{k}: must be a finite number >= 0 (got {v[k]!r}); {fix}")
        value, tol = v["value"], v["tolerance"]
        if v["metric"] == "converged":
            if value not in (0, 1) or tol != 0:
                raise BaselineError(f"{where}: converged: value must be 0 or 1 and tolerance 0 (got {value!r}, {tol!r}); {fix}")
            continue
        u = unit(v["metric"])
        if tol > rule["max_tolerance"][u] + 1e-12:
            raise BaselineError(f"{where}.tolerance: {tol:g} {u} exceeds the rule's maximum {rule['max_tolerance'][u]:g} {u} "
                                f"for {'/'.join(key)}; {fix}")
        if value > 0 and tol > MAX_REL * value and tol > rule["abs_floor"][u] + 1e-12:
            raise BaselineError(f"{where}.tolerance: {tol:g} is more than {MAX_REL:g} x the value {value:g} "
                                f"for {'/'.join(key)}: it would gate nothing; {fix}")
        want = default_tolerance(v["metric"], value, v["method"])
        if not math.isclose(tol, want, rel_tol=1e-9, abs_tol=1e-12):
            raise BaselineError(f"{where}.tolerance: {tol:g} is not what the rule gives for {'/'.join(key)} = {value:g} "
                                f"({want:g}): the tolerances are this uwbench's rule, recorded in the file, not set by it; {fix}")
    return data
