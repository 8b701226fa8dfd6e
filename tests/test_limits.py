"""No hangs, no runaway resources: a sweep's size is counted before it is planned, worker counts are checked
and local workers are no more than the CPUs and the jobs."""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import pytest

from tests.test_sweep import _worker_processes
from uwbench.bench.cli import main
from uwbench.bench.harness import sweep as sw
from uwbench.bench.harness import sweep_file
from uwbench.bench.runtime import executor
from uwbench.bench.runtime.executor import JobPool, map_jobs, usable_cpus
from uwbench.core.errors import UsageError

# 2 methods x 2 seeds x 3 noise levels.
TWELVE = """
scene = "sun2024"
source = "synthetic"
methods = ["zhang", "truth"]
seeds = 2
[options]
all = { held_out = "last:2" }
[axes]
"views.water" = [6]
"views.air" = [4]
"noise.corner_px" = [0.0, 0.5, 1.0]
"""


def _write(tmp_path: Path, body: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(body)
    return p


def _million(tmp_path: Path) -> Path:
    """A 1000 x 1000 grid of scene variants, one method, one seed: 10^6 tasks."""
    water = ", ".join(str(6 + i) for i in range(1000))
    d0 = ", ".join(f"{5 + 0.01 * i:.2f}" for i in range(1000))
    return _write(tmp_path, f'scene = "sun2024"\nmethods = ["zhang"]\n[axes]\n"views.water" = [{water}]\n'
                            f'"cameras[0].port.d0_mm" = [{d0}]\n')


@pytest.fixture
def pool_starts(monkeypatch):
    """The worker counts of the JobPools started (the CLI's, the sweep's own)."""
    started, real_start = [], JobPool.start

    def start(self):
        started.append(self.workers)
        return real_start(self)

    monkeypatch.setattr(JobPool, "start", start)
    return started


# --------------------------------------------------------------------------- the sweep's size


def test_a_million_task_grid_is_refused_before_it_is_planned(tmp_path, capsys, pool_starts):
    path = _million(tmp_path)
    sweep = sw.load_sweep(path)
    t0 = time.perf_counter()
    with pytest.raises(sw.SweepError) as exc:
        sw.plan(sweep)
    assert time.perf_counter() - t0 < 0.5
    msg = str(exc.value)
    assert "\n" not in msg
    for part in (str(path), "1000000 tasks", '"views.water" (1000) x "cameras[0].port.d0_mm" (1000) x 1 method x 1 seed',
                 "over the limit of 10000", "--max-tasks 1000000", "fewer axis values"):
        assert part in msg
    t0 = time.perf_counter()
    with pytest.raises(sw.SweepError, match="1000000 tasks"):
        sw.run_sweep(sweep, tmp_path / "api", progress=False)
    assert time.perf_counter() - t0 < 0.5
    # The command refuses it from the file's axes, before any worker starts or the file is checked further.
    t0 = time.perf_counter()
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 1
    assert time.perf_counter() - t0 < 1.0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("uwbench sweep: error: ") and "1000000 tasks" in err[0]
    assert pool_starts == []
    assert not (tmp_path / "out").exists() and not (tmp_path / "api").exists()


def test_an_option_grid_counts_its_methods_and_seeds(tmp_path, capsys, pool_starts):
    pops = ", ".join(str(10 + i) for i in range(1000))
    gens = ", ".join(str(10 + i) for i in range(1000))
    path = _write(tmp_path, f'scene = "sun2024"\nmethods = ["sun_ga", "zhang"]\nseeds = 3\n[axes]\n'
                            f'"method.sun_ga.population" = [{pops}]\n"method.sun_ga.generations" = [{gens}]\n')
    t0 = time.perf_counter()
    assert main(["sweep", str(path), "--quiet"]) == 1
    assert time.perf_counter() - t0 < 1.0
    assert "6000000 tasks" in capsys.readouterr().err and pool_starts == []


def test_task_count_from_the_axes_lengths():
    assert sweep_file.task_count("grid", {"a": 3, "b": 4}, 2, 5) == 120
    assert sweep_file.task_count("zip", {"a": 20, "b": 1, "c": 20}, 2, 3) == 120
    assert sweep_file.task_count("grid", {}, 8, 1) == 8
    with pytest.raises(sw.SweepError, match=r"120 tasks \(zip of 3 axes of 20 values x 2 methods x 3 seeds\)"):
        sweep_file.check_task_count("s.toml", "zip", {"a": 20, "b": 1, "c": 20}, 2, 3, max_tasks=100)


def test_max_tasks_lets_a_sweep_over_the_limit_through(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sweep_file, "MAX_TASKS", 10)
    path = _write(tmp_path, TWELVE)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--quiet"]) == 1
    assert "12 tasks" in capsys.readouterr().err and not out.exists()
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--quiet", "--max-tasks", "11"]) == 1
    assert "over the limit of 11" in capsys.readouterr().err
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--quiet", "--max-tasks", "12"]) == 0
    assert "12 tasks (12 run, 0 already finished)" in capsys.readouterr().out
    assert len(sw.plan(sw.load_sweep(path), max_tasks=12)) == 12


@pytest.mark.parametrize("value", [0, -3, "x", True])
def test_a_bad_max_tasks_is_a_usage_error(tmp_path, value):
    with pytest.raises(UsageError, match=r"max_tasks.*integer >= 1"):
        sw.plan(sw.load_sweep(_write(tmp_path, TWELVE)), max_tasks=value)


def test_a_bad_max_tasks_flag_is_exit_2(tmp_path, capsys):
    assert main(["sweep", str(_write(tmp_path, TWELVE)), "--max-tasks", "0"]) == 2
    assert "--max-tasks" in capsys.readouterr().err


# --------------------------------------------------------------------------- worker counts


@pytest.mark.parametrize("value", ["-3", "0", "x", "1.5"])
def test_a_bad_uwbench_workers_is_refused_naming_it(tmp_path, capsys, monkeypatch, pool_starts, value):
    monkeypatch.setenv("UWBENCH_WORKERS", value)
    assert main(["sweep", str(_write(tmp_path, TWELVE)), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"UWBENCH_WORKERS={value}: " in err[0] and "integer >= 1" in err[0]
    assert pool_starts == []
    with pytest.raises(UsageError, match=f"UWBENCH_WORKERS={value}:"):
        map_jobs(abs, [(1,)], progress=False)


@pytest.mark.parametrize("value", ["-3", "0", "x"])
def test_a_bad_workers_flag_is_refused_naming_it(tmp_path, capsys, value):
    assert main(["sweep", str(_write(tmp_path, TWELVE)), f"--workers={value}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "argument --workers:" in err[0] and value in err[0]


@pytest.mark.parametrize("value", [-3, 0, "x", 2.5, True])
def test_a_bad_workers_argument_is_refused_naming_it(tmp_path, value):
    with pytest.raises(UsageError, match=r"workers=.*integer >= 1"):
        JobPool(value)
    with pytest.raises(UsageError, match=r"workers="):
        map_jobs(abs, [(1,)], workers=value, progress=False)
    with pytest.raises(UsageError, match=r"workers="):
        sw.run_sweep(_write(tmp_path, TWELVE), tmp_path / "out", workers=value, progress=False)


def test_local_workers_are_capped_at_the_cpus_and_the_jobs(monkeypatch, caplog):
    monkeypatch.delenv("UWBENCH_WORKERS", raising=False)
    monkeypatch.delenv("UWBENCH_SCHEDULER", raising=False)
    monkeypatch.setattr(executor, "usable_cpus", lambda: 3)
    with caplog.at_level(logging.WARNING, logger="uwbench.executor"):
        assert JobPool(1000).workers == 3
        assert JobPool(1000, jobs=2).workers == 2
        assert JobPool(3, jobs=5).workers == 3
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2
    assert "1000 workers asked for (--workers): starting 3 local worker processes, as this process may use 3 CPUs" in lines[0]
    assert "starting 2 local worker processes, as there are 2 jobs" in lines[1]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="uwbench.executor"):
        assert JobPool(jobs=2).workers == 2  # the default (one per CPU) is capped without a word
        monkeypatch.setenv("UWBENCH_WORKERS", "1000")
        assert JobPool().workers == 3
    assert [r.getMessage() for r in caplog.records][0].startswith("1000 workers asked for (UWBENCH_WORKERS)")
    # A scheduler's workers are its own: not capped (nothing connects until the pool starts).
    assert JobPool(1000, "tcp://127.0.0.1:9").workers == 1000


def test_a_thousand_workers_on_a_four_task_sweep_start_no_more_processes_than_cpus(tmp_path, capsys, caplog, pool_starts):
    path = _write(tmp_path, TWELVE.replace("[0.0, 0.5, 1.0]", "[0.0]"))
    cap = min(usable_cpus(), 4)
    with caplog.at_level(logging.WARNING, logger="uwbench.executor"):
        assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--workers", "1000", "--quiet"]) == 0
    assert pool_starts == [cap]
    assert f"1000 workers asked for (--workers): starting {cap} local worker processes" in caplog.text
    assert "4 tasks (4 run" in capsys.readouterr().out
    if cap > 1:  # the processes themselves, counted while they run
        with JobPool(1000, jobs=4) as pool:
            pool.client()
            assert len(_worker_processes(os.getpid())) == cap
    assert not _worker_processes(os.getpid())
