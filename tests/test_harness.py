"""The truth oracle, the metrics, and the CI gate (proven able to fail)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.synth import observations, spec_with
from uwbench.bench.harness import regress
from uwbench.bench.harness.metrics import METRICS, score, summary
from uwbench.bench.harness.oracle import truth_calibration
from uwbench.methods.flatport import Port
from uwbench.methods.residuals import residual_stats


def _value(df, metric, **where):
    q = (df["metric"] == metric) & (df["view"] == "all")
    for k, v in where.items():
        q &= df[k] == v
    return df[q]["value"].to_numpy()


@pytest.mark.parametrize("preset", ["sun2024-tilted", "liu2022-sim"])
def test_truth_oracle_is_the_floor_on_noise_free_data(preset):
    truth, obs = observations(spec_with(preset, water=6, air=4))
    held_truth, held_obs = observations(spec_with(preset, water=3, air=0, seed=99))
    calib = truth_calibration(truth, obs)
    calib.held_out = {"water": [5]}
    df = score(calib, obs, truth, scene=preset, heldout=(held_obs, held_truth))
    for m in ("average_px", "reprojection_px", "rmse_px", "max_px"):
        vals = df[df["metric"] == m]["value"].to_numpy()
        assert len(vals) and np.all(vals < 1e-6), m
    assert set(df["split"]) >= {"train", "held_out", "held_out_capture"}
    for m in ("normal_angle_deg", "d0_error_mm", "t_error_mm", "n_glass_error", "n_water_error", "fx_error_px",
              "fy_error_px", "cx_error_px", "cy_error_px", "rotation_error_deg", "translation_error_mm"):
        vals = _value(df, m)
        assert len(vals) and np.all(vals == 0), m
    if preset == "liu2022-sim":
        assert _value(df, "baseline_error_mm")[0] == 0
        assert _value(df, "points3d_max_mm")[0] < 1e-6  # triangulation with the true model is exact
    assert set(df["unit"]) <= {u for u, _ in METRICS.values()}


def test_metrics_measure_what_they_say():
    truth, obs = observations(spec_with("sun2024-tilted", water=4, air=4))
    calib = truth_calibration(truth, obs)
    cam = calib.cameras[0]
    n = cam.port.normal_array
    axis = np.cross(n, [1.0, 0.0, 0.0])
    axis /= np.linalg.norm(axis)
    from scipy.spatial.transform import Rotation

    n2 = Rotation.from_rotvec(np.radians(0.5) * axis).apply(n)
    cam.port = Port(tuple(n2), cam.port.d0_mm + 1.25, cam.port.t_mm - 0.5, cam.port.n_air, cam.port.n_glass, cam.port.n_water)
    cam.K = cam.K + np.array([[2.0, 0, -1.0], [0, -3.0, 0.5], [0, 0, 0]])
    df = score(calib, obs, truth, scene="x")
    assert _value(df, "normal_angle_deg")[0] == pytest.approx(0.5, abs=1e-9)
    assert _value(df, "d0_error_mm")[0] == pytest.approx(1.25)
    assert _value(df, "t_error_mm")[0] == pytest.approx(-0.5)
    assert [_value(df, f"{p}_error_px")[0] for p in ("fx", "fy", "cx", "cy")] == pytest.approx([2.0, -3.0, -1.0, 0.5])
    # The pixel metrics on hand-made errors: e = (3, 4) everywhere -> avg 3.5, reprojection 5, rmse 5.
    e = np.tile([3.0, 4.0], (10, 1))
    st = residual_stats(e)
    assert (st["average_px"], st["reprojection_px"], st["rmse_px"]) == (3.5, 5.0, 5.0)
    # A worse model scores worse than the truth on the same views.
    assert summary(df, "reprojection_px", "water", "train").iloc[0] > 0.1


def test_failed_calibrations_are_scored_as_not_converged():
    truth, obs = observations(spec_with("sun2024", water=4, air=2))
    from uwbench.methods import zhang

    c = zhang.calibrate(obs, set="air")
    df = score(c, obs, truth, scene="x")
    assert list(df["metric"]) == ["converged"] and df["value"].iloc[0] == 0


# --------------------------------------------------------------------------- the gate


@pytest.fixture(scope="module")
def gate(tmp_path_factory):
    """The only ci run of these tests: `uwbench regress --update` into a temporary baseline."""
    import pandas as pd

    from uwbench.bench.cli import main
    from uwbench.bench.harness.experiments import gate_values

    root = tmp_path_factory.mktemp("gate")
    captures, out = root / "captures", root / "ci"
    baseline = root / "baseline.json"
    args = ["--captures", str(captures), "--out", str(out), "--quiet", "--workers", "1"]
    assert main(["regress", "--update", "--baseline", str(baseline), *args]) == 0
    now = gate_values(pd.read_csv(out / "metrics.csv"))
    return now, root, baseline


def _check(now, path):
    from uwbench.bench.harness import regress

    baseline = regress.load_baseline(path)
    return regress.report(*regress.compare(now, baseline), baseline, path)


def test_gate_passes_against_its_own_baseline(gate):
    now, root, baseline = gate
    code, text = _check(now, baseline)
    assert code == 0 and "no regression" in text
    data = json.loads(baseline.read_text())
    methods_in = {v["method"] for v in data["values"]}
    assert methods_in >= {"zhang", "li_efl", "bashar_linear", "sun_ga", "liu_4d", "refractive_ba", "truth"}
    gated = {(v["method"], v["metric"]) for v in data["values"]}
    assert ("sun_ga", "d0_error_mm") not in gated and ("sun_ga", "reprojection_px@held_out") in gated
    assert data["provenance"]["versions"]["isa"]["vector_width"] > 0


def test_gate_fails_when_the_baseline_claims_better_accuracy(gate):
    now, root, baseline = gate
    data = json.loads(baseline.read_text())
    better = next(v for v in data["values"] if v["method"] == "refractive_ba" and v["metric"] == "reprojection_px@held_out")
    better["value"] = better["value"] - better["tolerance"] - 1e-6  # claims more accuracy than the tolerance allows
    better["tolerance"] = regress.default_tolerance(better["metric"], better["value"], better["method"])  # as the rule records it
    assert better["value"] > 0
    copy = root / "better.json"
    copy.write_text(json.dumps(data))
    code, text = _check(now, copy)
    assert code == 1
    assert "1 regression" in text and "refractive_ba" in text and "reprojection_px@held_out" in text and "worse" in text


def test_gate_fails_when_a_method_stops_converging_or_a_value_disappears(gate):
    now, root, baseline = gate
    # A gated value this run no longer produces (zhang's train reprojection), and a method that stops converging.
    gone = ("zhang", "reprojection_px@train")
    assert any((r["method"], r["metric"]) == gone for r in now)
    dropped = [dict(r, value=0.0) if (r["method"], r["metric"]) == ("liu_4d", "converged") else r for r in now
               if (r["method"], r["metric"]) != gone]
    code, text = _check(dropped, baseline)
    assert code == 1 and "missing" in text and "no longer converges" in text


def test_committed_baseline_is_well_formed():
    from uwbench.bench.harness.regress import DEFAULT_BASELINE, load_baseline

    path = Path(__file__).resolve().parents[1] / DEFAULT_BASELINE
    data = load_baseline(path)
    assert {v["metric"] for v in data["values"]} >= {"converged", "reprojection_px@held_out", "normal_angle_deg"}
