"""The gate's comparison, tolerance rule and baseline validation: no renders, milliseconds."""

import copy
import json
import math

import pytest

from uwbench.bench.harness import regress

SCENE = "sun2024-tilted-air6-water8@0.25"
PEER_SCENE = "aquacal-2cam-air4-water6@0.5"


def _now():
    return [
        {"scene": SCENE, "method": "refractive_ba", "metric": "converged", "value": 1.0},
        {"scene": SCENE, "method": "refractive_ba", "metric": "reprojection_px@held_out", "value": 0.012},
        {"scene": SCENE, "method": "refractive_ba", "metric": "d0_error_mm", "value": 0.32},
        {"scene": SCENE, "method": "liu_4d", "metric": "normal_angle_deg", "value": 0.054},
    ]


def _baseline():
    return regress.make_baseline(_now(), {"git_sha": "x", "versions": {}, "machine": {}})


def _write(tmp_path, obj, name="b.json"):
    p = tmp_path / name
    p.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return p


def test_tolerance_rule_floor_relative_and_ceiling():
    assert regress.default_tolerance("converged", 1.0) == 0.0
    assert regress.default_tolerance("reprojection_px@train", 0.012) == regress.ABS_TOL["px"]
    assert regress.default_tolerance("d0_error_mm", 43.7) == pytest.approx(regress.REL_TOL * 43.7)
    assert regress.default_tolerance("normal_angle_deg", 0.0) == regress.ABS_TOL["deg"]
    assert regress.default_tolerance("d0_error_mm", 1e6) == regress.MAX_TOL["mm"]
    # A random method's measured spread widens its tolerance beyond 10 % of the value.
    spread = regress.MEASURED_SPREAD["sun_ga/reprojection_px@held_out"]
    assert regress.default_tolerance("reprojection_px@held_out", 0.065, "sun_ga") == pytest.approx(regress.SPREAD_MARGIN * spread)
    assert regress.default_tolerance("reprojection_px@held_out", 0.17, "refractive_ba") == pytest.approx(0.017)


def test_compare_flags_worse_dropped_and_missing_but_not_within_tolerance():
    base = _baseline()
    assert regress.compare(_now(), base) == ([], [])
    now = _now()
    tol = base["values"][1]["tolerance"]
    now[1]["value"] = 0.012 + 0.9 * tol  # inside the tolerance: not a regression
    assert regress.compare(now, base)[0] == []
    now[1]["value"] = 0.012 + 1.1 * tol
    now[0]["value"] = 0.0
    del now[3]
    now.append({"scene": SCENE, "method": "new_method", "metric": "converged", "value": 1.0})
    bad, new = regress.compare(now, base)
    assert {(b["metric"], b["why"]) for b in bad} == {
        ("reprojection_px@held_out", "worse"), ("converged", "no longer converges"), ("normal_angle_deg", "missing")}
    assert [r["method"] for r in new] == ["new_method"]
    code, text = regress.report(bad, new, base, "b.json")
    assert code == 1 and "3 regression(s)" in text and "not in the baseline" in text
    assert regress.report([], [], base, "b.json") == (0, regress.report([], [], base, "b.json")[1])
    assert "no regression" in regress.report([], [], base, "b.json")[1]


def test_a_method_whose_package_is_missing_is_not_checked_rather_than_missing():
    peer = [{"scene": PEER_SCENE, "method": "aquacal", "metric": m, "value": v}
            for m, v in (("converged", 1.0), ("d0_error_mm", 0.73))]
    base = regress.make_baseline(_now() + peer, {"git_sha": "x", "versions": {}, "machine": {}})
    # Run without the package, the peer's values are absent: compared as they are, that is a regression ...
    assert {b["why"] for b in regress.compare(_now(), base)[0]} == {"missing"}
    # ... so the gate leaves them out and says so, and still gates everything else.
    checked, skipped = regress.without_methods(base, {"aquacal": "aquacal"})
    assert skipped == {"aquacal": 2} and len(checked["values"]) == len(_now())
    code, text = regress.report(*regress.compare(_now(), checked), checked, "b.json", skipped)
    assert code == 0 and "NOT CHECKED: 2 gated values of aquacal" in text and "pip install" in text
    worse = _now()
    worse[2]["value"] = 10.0
    assert regress.report(*regress.compare(worse, checked), checked, "b.json", skipped)[0] == 1


def test_update_refuses_to_drop_the_values_of_a_method_not_installed(tmp_path, monkeypatch, capsys):
    """A baseline that gates aquacal is not rewritten where aquacal is missing (the gate would lose it)."""
    from uwbench.bench.cli import main

    peer = [{"scene": PEER_SCENE, "method": "aquacal", "metric": "converged", "value": 1.0}]
    path = tmp_path / "b.json"
    path.write_text(json.dumps(regress.make_baseline(_now() + peer, {"git_sha": "x", "versions": {}, "machine": {}})))
    before = path.read_bytes()
    monkeypatch.setattr(regress, "not_installed", lambda: {"aquacal": "aquacal"})
    assert main(["regress", "--update", "--baseline", str(path), "--captures", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "--update needs every method it gates installed; aquacal" in err and path.read_bytes() == before


def test_compare_treats_nan_now_as_missing():
    now = _now()
    now[2]["value"] = math.nan
    bad, _ = regress.compare(now, _baseline())
    assert [(b["metric"], b["why"]) for b in bad] == [("d0_error_mm", "missing")]


def test_load_baseline_accepts_what_make_baseline_writes(tmp_path):
    data = regress.load_baseline(_write(tmp_path, _baseline()))
    assert len(data["values"]) == 4 and data["rule"]["rel"] == regress.REL_TOL


def _mutated(fn):
    b = copy.deepcopy(_baseline())
    fn(b)
    return b


BAD = {
    "value as a string": (_mutated(lambda b: b["values"][1].update(value="0.012")), "values[1].value"),
    "no rule": (_mutated(lambda b: b.pop("rule")), "rule: missing"),
    "rule as text": (_mutated(lambda b: b.update(rule="lower is better")), "rule: must be an object"),
    "values of numbers": (_mutated(lambda b: b.update(values=[1, 2])), "values[0]: must be an object"),
    "top-level list": ([1, 2], "top level: must be an object"),
    "empty values": (_mutated(lambda b: b.update(values=[])), "values: must be a non-empty list"),
    "NaN value": (json.dumps(_baseline()).replace('"value": 0.32', '"value": NaN'), "values[2].value"),
    "negative tolerance": (_mutated(lambda b: b["values"][2].update(tolerance=-0.1)), "values[2].tolerance"),
    "tolerance > 10x value": (_mutated(lambda b: b["values"][2].update(tolerance=5.0)), "more than 10 x the value"),
    "tolerance > rule maximum": (_mutated(lambda b: b["values"][2].update(value=500.0, tolerance=50.0)),
                                 "exceeds the rule's maximum"),
    "converged tolerance": (_mutated(lambda b: b["values"][0].update(tolerance=1.0)), "converged: value must be 0 or 1"),
    "duplicate key": (_mutated(lambda b: b["values"].append(dict(b["values"][1]))), "appears twice"),
    "missing field": (_mutated(lambda b: b["values"][1].pop("tolerance")), "lacks ['tolerance']"),
    "wrong schema": (_mutated(lambda b: b.update(schema="uwbench.baseline/0")), "schema: must be"),
    "not JSON": ("{ this is not json", "not a JSON file"),
    "tolerance edited": (_mutated(lambda b: b["values"][2].update(tolerance=b["values"][2]["tolerance"] * 3)), "is not what the rule gives"),
    "rule edited": (_mutated(lambda b: b["rule"].update(rel=0.9)), "rule.rel: differs from this uwbench's tolerance rule"),
    "rule ceiling edited": (_mutated(lambda b: b["rule"]["max_tolerance"].update(mm=1e8)), "rule.max_tolerance"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_load_baseline_refuses_with_a_one_line_reason(tmp_path, case):
    obj, fragment = BAD[case]
    p = _write(tmp_path, obj)
    with pytest.raises(regress.BaselineError) as exc:
        regress.load_baseline(p)
    msg = str(exc.value)
    assert "\n" not in msg and str(p) in msg and fragment in msg and "--update" in msg


def test_load_baseline_refuses_binary_garbage_and_a_missing_file(tmp_path):
    p = tmp_path / "garbage.json"
    p.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(regress.BaselineError, match="not a JSON file"):
        regress.load_baseline(p)
    with pytest.raises(FileNotFoundError, match="--update"):
        regress.load_baseline(tmp_path / "absent.json")


def test_regress_reports_a_bad_baseline_before_running_anything(tmp_path, capsys):
    from uwbench.bench.cli import main

    bad = _write(tmp_path, [1, 2])
    captures = tmp_path / "captures"
    # A malformed baseline is bad data: exit 1, like any bad input file.
    assert main(["regress", "--baseline", str(bad), "--captures", str(captures), "--out", str(tmp_path / "ci"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "top level: must be an object" in err and not captures.exists()
