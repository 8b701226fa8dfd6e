"""``uwbench run peers``: the shared-plane comparison's tables, files and the missing-package path."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from uwbench import methods
from uwbench.bench.harness.experiments import EXPERIMENTS, Context
from uwbench.bench.harness.peers import NOT_INSTALLED, PEER, PeersSetup, peers, write_peers_index
from uwbench.bench.harness.provenance import provenance

# Exact corners as the "noise" condition (0 px): every estimate of a correct model must be exact there.
TINY = PeersSetup(presets=("aquacal-2cam",), scale=0.25, water=3, air=3, noise_px=0.0, seeds=(0,))


def _run(tmp_path, setup):
    ctx = Context(tmp_path / "report", tmp_path / "captures", workers=1, progress=False)
    result = peers(ctx, setup)
    write_peers_index(ctx, result, provenance("peers", ctx.started, ctx.setups))
    return ctx, result


def _value(runs, method, condition, column):
    r = runs[(runs["method"] == method) & (runs["condition"] == condition)]
    assert len(r) == 1, (method, condition)
    return float(r[column].iloc[0])


def test_peers_is_an_experiment():
    assert "peers" in EXPERIMENTS and EXPERIMENTS["peers"][2] is not None  # writes its README index


def test_tables_take_each_column_from_its_rows_and_spread_over_seeds():
    from tests.test_aquacal import _spec
    from uwbench.bench.harness.experiments import _heldout_spec
    from uwbench.bench.harness.metrics import score
    from uwbench.bench.harness.oracle import truth_calibration
    from uwbench.bench.harness.peers import _condition, run_values, summary_tables
    from uwbench.methods import zhang
    from uwbench.scenes.synthetic import synthetic_capture

    setup = PeersSetup(presets=("aquacal-2cam",), noise_px=0.5, seeds=(0, 1, 2))
    rows = []
    for seed in (None, *setup.seeds):
        noise = 0.0 if seed is None else setup.noise_px
        truth, obs = synthetic_capture(_spec(water=3, air=0), noise, seed=seed or 0)
        heldout = synthetic_capture(_heldout_spec(_spec(water=3, air=0), 2), noise, seed=seed or 0)[::-1]
        for m, c in (("zhang", zhang.calibrate(obs, set="water")), ("truth", truth_calibration(truth, obs))):
            v = run_values(score(c, obs, truth, scene="s", method=m, heldout=heldout))
            rows.append({"scene_preset": "s", "condition": _condition(None if seed is None else setup.noise_px), "seed": seed,
                         "method": m, "converged": True, "reason": "", **v, "runtime": c.runtime_s})
    runs = pd.DataFrame(rows)
    tables = summary_tables(runs, setup, installed=False)
    assert list(tables) == ["rendered", "corner noise 0.5 px"]
    for tab in tables.values():
        assert (tab.loc[tab["method"] == PEER].drop(columns=["scene", "method"]) == NOT_INSTALLED).all(axis=None)
        assert "refractive_ba" not in set(tab["method"])  # not run: no row, not an empty one
    noisy = tables["corner noise 0.5 px"].set_index("method")
    z = runs[(runs["method"] == "zhang") & (runs["condition"] == "corner noise 0.5 px")]["held-out reproj"]
    lo, med, hi = np.percentile(z, [10, 50, 90])
    assert noisy.loc["zhang", "held-out reproj"] == f"{med:.3g} [{lo:.3g}–{hi:.3g}]"
    assert noisy.loc["zhang", "normal err"] == "—"  # a pinhole rig has no port
    assert noisy.loc["truth", "baseline err"] == "0 [0–0]" and noisy.loc["truth", "runtime"] == "—"
    # The truth's held-out residual is the noise itself: ~1.25 sigma for 2D Gaussian corners.
    t = runs[(runs["method"] == "truth") & (runs["condition"] == "corner noise 0.5 px")]["held-out reproj"]
    assert np.all((t > 0.4) & (t < 0.9))


# Renders a reduced aquacal-2cam (~20 s): slow; CI's reduced slow run is this same test.
@pytest.mark.slow
def test_peers_without_aquacal_runs_the_others_and_says_so(tmp_path, monkeypatch):
    monkeypatch.setattr(methods, "available", lambda: [m for m in methods.REGISTRY if m != PEER])
    ctx, result = _run(tmp_path, TINY)
    runs = result["runs"]
    assert PEER not in set(runs["method"])
    exact = "corner noise 0 px"
    for table in result["tables"].values():
        row = table[table["method"] == PEER].iloc[0]
        assert all(row[c] == NOT_INSTALLED for c in table.columns if c not in ("scene", "method"))
    # The table's columns come from the right rows: exact corners give refractive_ba the true rig ...
    assert _value(runs, "refractive_ba", exact, "normal err") < 1e-3
    assert _value(runs, "refractive_ba", exact, "d0 err") < 1e-2
    assert _value(runs, "refractive_ba", exact, "held-out reproj") < 1e-3
    # ... the truth is exact, and the pinhole rig has no port and misses the baseline.
    assert _value(runs, "truth", exact, "baseline err") == 0 and _value(runs, "truth", exact, "3D err") < 1e-6
    assert np.isnan(_value(runs, "zhang", exact, "normal err"))
    assert _value(runs, "zhang", exact, "baseline err") > 0.1 and _value(runs, "zhang", exact, "3D err") > 1.0
    # Detected corners are not exact: the rendered condition's floor is above the exact one.
    assert _value(runs, "truth", "rendered", "held-out reproj") > 1e-3
    for name in ("peers.md", "peers.csv", "peers_metrics.csv", "peers.png", "README.md"):
        assert (ctx.out / name).is_file(), name
    assert len(pd.read_csv(ctx.out / "peers.csv")) == len(runs)
    readme = (ctx.out / "README.md").read_text()
    assert NOT_INSTALLED in readme and "noise seeds 0" in readme and "held-out" in readme


@pytest.mark.peers
@pytest.mark.slow
def test_peers_scores_aquacal_on_exact_corners(tmp_path):
    """AquaCal's row through the experiment: exact corners give it the true plane (~10 s of AquaCal)."""
    pytest.importorskip("aquacal")
    _, result = _run(tmp_path, TINY)
    runs = result["runs"]
    assert _value(runs, PEER, "corner noise 0 px", "normal err") < 1e-3
    assert _value(runs, PEER, "corner noise 0 px", "baseline err") < 1e-2
    assert _value(runs, PEER, "rendered", "runtime") > 0
