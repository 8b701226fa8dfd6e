"""uwbench.bench.runtime.executor: jobs on a local Dask cluster, one cluster shared by a run's batches."""

import os

import pytest

from uwbench.bench.runtime.executor import JobPool, map_jobs


def _pid_and_square(x):
    return os.getpid(), x * x


def _fail_on(x, bad):
    if x == bad:
        raise ValueError(f"job {x} failed")
    return x


def test_a_pool_runs_every_batch_on_the_same_worker_processes():
    with JobPool(workers=2) as pool:
        first = map_jobs(_pid_and_square, [(i,) for i in range(6)], pool=pool, progress=False)
        workers = set(pool.client().run(os.getpid).values())
        second = map_jobs(_pid_and_square, [(i,) for i in range(6, 9)], pool=pool, progress=False, cost=[1, 3, 2])
        one = map_jobs(_pid_and_square, [(10,)], pool=pool, progress=False)
        assert set(pool.client().run(os.getpid).values()) == workers  # the same two processes throughout
    assert [v for _, v in first + second + one] == [i * i for i in range(9)] + [100]  # in job order
    assert len(workers) == 2 and os.getpid() not in workers
    assert {p for p, _ in first + second + one} <= workers  # every job ran on the pool's workers


def test_a_failing_job_on_a_pool_raises_or_is_returned():
    with JobPool(workers=2) as pool:
        with pytest.raises(ValueError, match="job 2 failed"):
            map_jobs(_fail_on, [(i, 2) for i in range(4)], pool=pool, progress=False)
        out = map_jobs(_fail_on, [(i, 1) for i in range(3)], pool=pool, progress=False, errors="return")
    assert out[0] == 0 and out[2] == 2 and isinstance(out[1], ValueError)


def test_one_worker_runs_in_this_process_without_a_cluster():
    with JobPool(workers=1) as pool:
        out = map_jobs(_pid_and_square, [(3,), (4,)], pool=pool, progress=False)
        assert pool._client is None
    assert out == [(os.getpid(), 9), (os.getpid(), 16)]


def _timed_job(kind, seconds):
    import time

    from distributed import get_worker

    start = time.time()
    waiting = len(get_worker().state.ready)  # jobs sent to this worker that wait behind this one
    time.sleep(seconds)
    return os.getpid(), kind, start, waiting


def test_the_costliest_jobs_start_first_one_per_worker_and_none_waits_behind_another():
    # A sweep's units: the short single tasks come first, its lockstep jobs (the costliest) last.
    jobs = [("short", 0.05)] * 12 + [("long", 1.0)] * 2
    with JobPool(workers=2) as pool:
        out = map_jobs(_timed_job, jobs, pool=pool, progress=False, cost=[1.0] * 12 + [20.0] * 2)
    first = {}
    for pid, kind, _start, _ in sorted(out, key=lambda o: o[2]):
        first.setdefault(pid, kind)
    assert sorted(first.values()) == ["long", "long"], first  # each worker began with a long job
    assert [w for *_, w in out] == [0] * len(jobs)  # no job was sent to a worker while it was busy


def test_costs_must_match_the_jobs():
    with JobPool(workers=2) as pool, pytest.raises(ValueError, match="2 costs for 3 jobs"):
        map_jobs(_pid_and_square, [(1,), (2,), (3,)], pool=pool, progress=False, cost=[1, 2])


def _malloc_state_in_job(i):
    from uwbench.bench.runtime import executor

    return executor._malloc_tuned


def test_every_job_runs_with_malloc_tuned():
    # glibc's default (and Dask's MALLOC_TRIM_THRESHOLD_) made sun_ga's strategy 1 3x slower in a worker.
    with JobPool(workers=2) as pool:
        on_workers = map_jobs(_malloc_state_in_job, [(i,) for i in range(4)], pool=pool, progress=False)
    in_process = map_jobs(_malloc_state_in_job, [(0,)], workers=1, progress=False)
    assert on_workers == [True] * 4 and in_process == [True]


def test_sweep_benchmark_speedups_are_medians_over_repeats():
    from uwbench.bench.harness.benchmarks import sweep_speedups

    rows = [{"workers": 1, "speedup_wall": 1.0, "speedup_tasks": 1.0, "task_slowdown": 1.0}] * 3 + [
        {"workers": 2, "speedup_wall": w, "speedup_tasks": t, "task_slowdown": d}
        for w, t, d in ((1.9, 2.0, 1.0), (1.5, 1.6, 1.2), (1.8, 1.85, 1.05))]
    s = sweep_speedups(rows)[2]
    assert (s["wall_median"], s["wall_min"], s["wall_max"], s["tasks_median"], s["task_slowdown_median"], s["repeats"]) == (
        1.8, 1.5, 1.9, 1.85, 1.05, 3)
    assert (s["wall_at_task_speed_median"], s["wall_at_task_speed_min"], s["wall_at_task_speed_max"]) == pytest.approx(
        (1.89, 1.8, 1.9))  # 1.9 x 1.0, 1.5 x 1.2, 1.8 x 1.05


def _reporting_job(x, steps):
    from uwbench.bench.runtime.executor import job_progress

    for k in range(1, steps + 1):
        job_progress(k / steps)
        if steps > 1:
            import time

            time.sleep(0.3)  # the events reach the client while the job still runs
    return x


class _RecordingBar:
    """tqdm stand-in: what map_jobs's bar was told."""

    instances: list = []

    def __init__(self, *a, total=None, initial=0, **kw):
        self.total, self.n, self.updates = total, initial, []
        _RecordingBar.instances.append(self)

    def update(self, n):
        self.updates.append(n)
        self.n += n

    def close(self):
        pass


@pytest.mark.parametrize("workers", [1, 2])
def test_a_job_of_several_units_moves_the_bar_while_it_runs(monkeypatch, workers):
    import tqdm

    monkeypatch.setattr(tqdm, "tqdm", _RecordingBar)
    _RecordingBar.instances.clear()
    with JobPool(workers) as pool:
        out = map_jobs(_reporting_job, [(1, 4), (2, 1)], pool=pool, sizes=[8, 1])
    assert out == [1, 2]
    bar = _RecordingBar.instances[-1]
    assert bar.total == 9 and bar.n == 9  # every unit once: the reported ones and the rest at the end
    assert all(u > 0 for u in bar.updates)
    # The four-step job moved the bar before it ended (units 2, 4, 6 of its 8; never all 8 early).
    assert len(bar.updates) >= 4, bar.updates


def _heartbeat_filters(dask_worker):
    import logging

    from uwbench.bench.runtime.workerlog import ClosingHeartbeatFilter

    return [f.worker is dask_worker for f in logging.getLogger("distributed.worker").filters
            if isinstance(f, ClosingHeartbeatFilter)]


def test_a_closing_worker_drops_only_its_failed_heartbeat_record():
    import logging
    from types import SimpleNamespace

    from distributed.core import Status

    from uwbench.bench.runtime.workerlog import HEARTBEAT_FAILED, ClosingHeartbeatFilter

    def record(msg):
        return logging.LogRecord("distributed.worker", logging.ERROR, __file__, 1, msg, None, None)

    worker = SimpleNamespace(status=Status.running)
    quiet = ClosingHeartbeatFilter(worker)
    assert quiet.filter(record(HEARTBEAT_FAILED + "."))  # a running worker's: the scheduler went away
    worker.status = Status.closing
    assert not quiet.filter(record(HEARTBEAT_FAILED + "."))
    assert quiet.filter(record("Compute Failed"))  # anything else passes, closing or not
    # Every worker of a local cluster has the filter, bound to itself (one each: no filters pile up).
    with JobPool(workers=2) as pool:
        assert list(pool.client().run(_heartbeat_filters).values()) == [[True], [True]]
