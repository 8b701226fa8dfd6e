"""The Cramér-Rao bound in the sweeps: the rows' crlb and reported_std columns, the summary's efficiency
and coverage, the bound on the figures (bench.harness.sweep_crlb, sweep_efficiency)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from uwbench.bench.harness import crlb, sweep_crlb, sweep_efficiency
from uwbench.bench.harness import sweep as sw

ROOT = Path(__file__).resolve().parents[1]
NOISE = 0.5
# 4 of the 6 water views are calibrated on (2 held out), and all 4 air views.
BODY = f"""
scene = "sun2024"
source = "synthetic"
methods = ["zhang", "refractive_ba", "truth"]
seeds = 3
[options]
all = {{ held_out = "last:2" }}
[axes]
"noise.corner_px" = [0.0, {NOISE}]
"views.water" = [6]
"views.air" = [4]
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny sweep, run in-process, with every call of the bound counted."""
    tmp = tmp_path_factory.mktemp("sweep_crlb")
    path = tmp / "s.toml"
    path.write_text(BODY)
    calls = []
    real = crlb.compute_bound

    def counted(*args, **kwargs):
        calls.append((args, kwargs))
        return real(*args, **kwargs)

    mp = pytest.MonkeyPatch()
    mp.setattr(crlb, "compute_bound", counted)
    try:
        run = sw.run_sweep(path, tmp / "out", captures=tmp / "caps", workers=1, progress=False)
    finally:
        mp.undo()
    return run, sw.read_results(run.out), calls


def _variant_spec():
    """The sweep's variant built here, from the preset's TOML data (not through the sweep's plan)."""
    import tomllib

    from uwbench.scenes.spec import PRESET_DIR, parse_spec

    data = tomllib.loads((PRESET_DIR / "sun2024.toml").read_text())
    data["views"]["water"], data["views"]["air"] = 6, 4
    return parse_spec(data)


def test_the_crlb_column_is_the_bound_of_the_views_calibrated_on_once_per_variant(tiny):
    run, rows, calls = tiny
    # One bound per noise level (zero noise: the bound at 1 px, times 0), not one per task or seed.
    assert len(run.tasks) == 3 * 3 * 2 and len(calls) == 2
    spec = _variant_spec()
    train = crlb.compute_bound(spec, NOISE, held_out={"water": [4, 5]})
    every = crlb.compute_bound(spec, NOISE)
    assert train.views == {"water": 4, "air": 4}
    got = rows[(rows["noise.corner_px"] == NOISE) & rows["crlb"].notna()]
    assert set(got["method"]) == {"zhang", "refractive_ba", "truth"}
    for metric, quantity in (("normal_angle_deg", "cam0.normal_angle_deg"), ("d0_error_mm", "cam0.d0_mm"), ("fx_error_px", "cam0.fx")):
        values = got[got["metric"] == metric]["crlb"]
        assert len(values) and values.to_numpy() == pytest.approx(train.sigma_of(quantity), rel=1e-9), metric
        # the held-out views are not in it: with them the bound is smaller
        assert train.sigma_of(quantity) > 1.01 * every.sigma_of(quantity), metric
    # the bound holds t and n_water known, a baseline needs a rig: no bound for those rows
    assert rows[rows["metric"].isin(["t_error_mm", "n_water_error", "reprojection_px"])]["crlb"].isna().all()
    zero = rows[(rows["noise.corner_px"] == 0.0) & rows["metric"].isin(["d0_error_mm", "fx_error_px"])]
    assert (zero["crlb"] == 0).all() and len(zero)
    # the method's own sigma: refractive_ba's calibration std; the truth reports none
    ba = got[(got["method"] == "refractive_ba") & (got["metric"] == "d0_error_mm")]
    assert (ba["reported_std"] > 0).all() and got[got["method"] == "truth"]["reported_std"].isna().all()


def test_the_summary_efficiency_is_rmse_over_the_bound_from_the_rows(tiny):
    run, rows, _ = tiny
    summary = pd.read_csv(run.out / "summary.csv")
    for metric in ("d0_error_mm", "fx_error_px", "normal_angle_deg"):
        g = rows[(rows["method"] == "refractive_ba") & (rows["metric"] == metric) & (rows["noise.corner_px"] == NOISE)]
        e, sigma = g["value"].to_numpy(), g["crlb"].iloc[0]
        s = summary[(summary["method"] == "refractive_ba") & (summary["metric"] == metric) & (summary["noise.corner_px"] == NOISE)]
        assert len(s) == 1
        assert s["efficiency"].iloc[0] == pytest.approx(math.sqrt(np.mean(e**2)) / sigma, rel=1e-12), metric
        if metric == "normal_angle_deg":  # unsigned: no bias; its coverage is the NEES alone
            assert math.isnan(s["bias_over_crlb"].iloc[0]) and s["coverage"].iloc[0] == sweep_efficiency.UNSIGNED_COVERAGE
        else:
            assert s["bias_over_crlb"].iloc[0] == pytest.approx(np.mean(e) / sigma, rel=1e-12)
            assert s["sd_over_crlb"].iloc[0] == pytest.approx(np.std(e, ddof=1) / sigma, rel=1e-12)
            z = e / g["reported_std"].to_numpy()
            assert s["nees"].iloc[0] == pytest.approx(np.mean(z**2), rel=1e-12)
            assert s["within_2sigma"].iloc[0] == pytest.approx(np.mean(np.abs(z) <= 2))
    # zero noise: the bound is 0 and the efficiency undefined; the truth is no estimator
    zero = summary[(summary["noise.corner_px"] == 0.0) & summary["crlb"].eq(0)]
    assert len(zero) and zero["efficiency"].isna().all()
    assert summary[summary["method"] == "truth"]["efficiency"].isna().all()
    md = (run.out / "summary.md").read_text()
    assert "| refractive_ba | d0_error_mm | cam0 |" in md and "the efficiency undefined" in md


def test_the_bound_is_drawn_on_the_error_figures(tiny, monkeypatch):
    from matplotlib.axes import Axes

    run, rows, _ = tiny
    dashed = []
    real = Axes.plot

    def plot(self, *args, **kwargs):
        if kwargs.get("label") == "CRLB σ":
            dashed.append((self, list(args[1])))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Axes, "plot", plot)
    sw.plot_sweep(rows, run.sweep, run.out)
    dashed = [(ax.get_ylabel(), v) for ax, v in dashed]  # the labels are set once the lines are drawn
    # one line per parameter figure: normal and d0 error (held-out re-projection has no bound)
    assert {y for y, _ in dashed} == {"port normal error (deg)", "d0 error (mm, estimated − true)"}
    d0 = next(v for y, v in dashed if y.startswith("d0"))
    assert d0[0] == 0 and d0[1] == pytest.approx(rows[(rows["metric"] == "d0_error_mm") & (rows["noise.corner_px"] == NOISE)]["crlb"].iloc[0])


def _rows(errors, stds, sigma=1.0, axis="noise.corner_px"):
    return pd.DataFrame({"method": "refractive_ba", axis: 0.2, "metric": "d0_error_mm", "unit": "mm", "set": "-",
                         "split": "-", "camera": "cam0", "value": errors, "crlb": sigma, "reported_std": stds, "converged": True})


def test_an_over_confident_std_is_flagged_and_an_honest_one_is_not(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('scene = "sun2024"\nmethods = ["refractive_ba"]\nseeds = 200\n[axes]\n"noise.corner_px" = [0.2]\n')
    sweep = sw.load_sweep(path)
    e = np.random.default_rng(5).normal(0.0, 1.0, 200)
    honest = sweep_efficiency.efficiency_table(_rows(e, 1.0), sweep).iloc[0]
    assert honest["coverage"] == "consistent" and honest["nees"] == pytest.approx(1.0, abs=0.25)
    assert honest["efficiency"] == pytest.approx(1.0, abs=0.1)
    tight = sweep_efficiency.efficiency_table(_rows(e, 1.0 / 3), sweep).iloc[0]
    assert tight["coverage"] == "over-confident" and tight["nees"] > 5
    assert "over-confident" in sweep_efficiency.efficiency_markdown(sweep_efficiency.efficiency_table(_rows(e, 1.0 / 3), sweep), sweep)
    none = sweep_efficiency.efficiency_table(_rows(e, np.nan), sweep).iloc[0]
    assert none["coverage"] == "not reported" and math.isnan(none["nees"])


def test_a_rendered_sweep_gets_no_bound_and_the_docs_say_why(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('scene = "sun2024"\nscale = 0.25\nsource = "render"\nmethods = ["refractive_ba"]\n'
                    '[axes]\n"noise.image_gray" = [0.0]\n')
    sweep = sw.load_sweep(path)
    tasks = sw.plan(sweep)
    sweep_crlb.attach_bounds(tasks)
    assert tasks and all(t.bound_setup is None and t.crlb is None for t in tasks)
    rows = sweep_crlb.bound_columns([{"metric": "d0_error_mm", "camera": "cam0"}], tasks[0].crlb, {"cam0": {"d0_mm": 0.3}})
    assert math.isnan(rows[0]["crlb"]) and rows[0]["reported_std"] == 0.3
    table = sweep_efficiency.efficiency_table(_rows([0.1, -0.2, 0.3], 0.3, sigma=np.nan, axis="noise.image_gray"), sweep)
    assert math.isnan(table["efficiency"].iloc[0]) and "not i.i.d. Gaussian" in table["note"].iloc[0]
    docs = " ".join((ROOT / "docs" / "sweeps.md").read_text().split())
    assert "A rendered sweep gets no bound" in docs and "not i.i.d. Gaussian of a known σ" in docs


def test_the_bound_follows_refractive_ba_s_options_and_a_monocular_method_s_camera(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('scene = "liu2022-sim"\nmethods = ["refractive_ba", "sun_ga", "zhang"]\n'
                    '[options]\nrefractive_ba = { free = "normal,d0,n_water", dist_terms = 2 }\nall = { held_out = "1,3" }\n'
                    '[axes]\n"noise.corner_px" = [0.2]\n')
    tasks = {t.method: t for t in sw.plan(sw.load_sweep(path))}
    for m, t in tasks.items():
        assert t.bound_setup["free"] == "normal,d0,n_water" and t.bound_setup["dist_terms"] == 2, m
        assert t.bound_setup["held_out"] == {"water": [1, 3]}, m
    assert tasks["sun_ga"].bound_setup["camera"] == "left" and tasks["refractive_ba"].bound_setup["camera"] is None
    mono = crlb.compute_bound(tasks["sun_ga"].spec, 0.2, held_out={"water": [1, 3]}, camera="left")
    assert mono.cameras == ["left"] and mono.views == {"water": 14, "air": 12}
    with pytest.raises(Exception, match="first camera"):
        crlb.compute_bound(tasks["sun_ga"].spec, 0.2, camera="right")
