"""Imaging conditions of the paper experiment (bench.harness.conditions): tank changes the images, never the scene."""

import subprocess
import sys

import pandas as pd
import pytest

from uwbench.bench.harness.conditions import (
    IMAGING_TABLES,
    TANK_PRESET,
    ConditionError,
    check_conditions,
    condition_note,
    condition_spec,
    preset_data,
    with_condition,
)
from uwbench.bench.harness.experiments import _table7_side_by_side
from uwbench.scenes.spec import load_spec


def test_tank_sun2024_is_the_sun2024_tank_preset():
    # The tank preset was written as sun2024 plus tank tables: the condition must reproduce it exactly,
    # or the two drifted apart.
    a, b = condition_spec("sun2024", "tank"), load_spec("sun2024-tank")
    assert a.to_dict() == b.to_dict()  # one spec, so one capture (the cache key is the resolved spec)


@pytest.mark.parametrize("preset", sorted(TANK_PRESET))
def test_tank_keeps_the_scene_and_changes_only_the_imaging(preset):
    clean, tank = load_spec(preset), condition_spec(preset, "tank")
    assert tank.name == f"{preset}-tank"
    for field in ("board", "cameras", "views", "priors", "seed", "sphere_bar"):
        assert getattr(tank, field) == getattr(clean, field), field
    assert tank.render != clean.render and tank.water is not None and tank.lights
    source = load_spec(TANK_PRESET[preset])  # the imaging is exactly the tank preset's
    for table in IMAGING_TABLES:
        assert getattr(tank, table) == getattr(source, table), table
    note = condition_note(tank, "tank")
    assert TANK_PRESET[preset] in note and "JPEG" in note and "water c" in note


def test_clean_is_the_preset_and_data_is_not_changed():
    data = preset_data("sun2024-tilted")
    before = repr(data)
    assert with_condition(data, "clean") == data
    with_condition(data, "tank")
    assert repr(data) == before


def test_bad_conditions_name_the_fix():
    with pytest.raises(ConditionError, match="choose from clean, tank"):
        check_conditions(["murky"])
    with pytest.raises(ConditionError, match="no tank parameters"):
        with_condition(preset_data("aquacal-2cam"), "tank")


def test_condition_flag_is_only_for_paper():
    r = subprocess.run([sys.executable, "-m", "uwbench.bench.cli", "run", "ci", "--condition", "tank"], capture_output=True, text=True)
    assert r.returncode == 2 and "--condition" in r.stderr and "paper" in r.stderr


def test_table7_side_by_side_puts_conditions_beside_the_paper():
    def tab(scale):
        return pd.DataFrame({"method": ["zhang", "truth"], "paper Avg/RMSE/Reproj": ["0.1/0.2/0.3", ""],
                             "Re-projection train": [0.1 * scale, 0.01 * scale], "Re-projection held-out": [0.2 * scale, 0.02 * scale],
                             "normal err deg": [None, 0.0], "d0 err mm": [None, 0.0]})
    result = {c: {"table7": {"sun2024": {"table": tab(s)}}} for c, s in (("clean", 1.0), ("tank", 10.0))}
    df = _table7_side_by_side(result, "sun2024").set_index("method")
    assert df.loc["zhang", "paper train reproj px (real photos)"] == "0.3"
    assert df.loc["zhang", "train reproj px (clean)"] == pytest.approx(0.1)
    assert df.loc["zhang", "train reproj px (tank)"] == pytest.approx(1.0)
    assert df.loc["truth", "held-out reproj px (tank)"] == pytest.approx(0.2)


def _paper_with(monkeypatch, tmp_path, fail_background=False):
    """uwbench.bench.harness.experiments.paper with its per-condition work replaced by recorders: (events, results)."""
    import threading
    import time as _time

    from uwbench.bench.harness import experiments, paper_run

    events = []

    def fake_condition(ctx):
        ctx.before_scenes()
        events.append(("scenes", ctx.condition, ctx.out))
        if ctx.on_scenes_ready is not None:
            ctx.on_scenes_ready()
        _time.sleep(0.05)  # the first condition's first tables, while the background renders
        ctx.before_scenes()
        events.append(("later scenes", ctx.condition))
        return ctx.condition

    def fake_captures(root, condition, scenes, settings=None):
        assert threading.current_thread() is not threading.main_thread()
        _time.sleep(0.01)
        if fail_background:
            raise RuntimeError("render failed")
        events.append(("background", condition, tuple(name for name, _ in scenes)))

    monkeypatch.setattr(paper_run, "paper_condition", fake_condition)
    monkeypatch.setattr(paper_run, "paper_captures", fake_captures)
    ctx = experiments.Context(out=tmp_path, root=tmp_path, progress=False, conditions=("clean", "tank"))
    return events, experiments.paper(ctx)


def test_paper_renders_the_captures_still_to_come_in_the_background(monkeypatch, tmp_path):
    events, results = _paper_with(monkeypatch, tmp_path)
    assert results == {"clean": "clean", "tank": "tank"}
    background = [e[1:] for e in events if e[0] == "background"]
    # Started once clean's first scene is there: clean's other scenes first, then every tank scene.
    assert background == [("clean", ("sun2024-tilted", "liu2022-sim")), ("tank", ("sun2024", "sun2024-tilted", "liu2022-sim"))]
    order = [e[:2] for e in events]
    assert order.index(("scenes", "clean")) < order.index(("background", "clean"))
    assert [e[2] for e in events if e[0] == "scenes"] == [tmp_path, tmp_path / "tank"]


def test_a_failed_background_render_stops_the_run(monkeypatch, tmp_path):
    with pytest.raises(RuntimeError, match="render failed"):
        _paper_with(monkeypatch, tmp_path, fail_background=True)
