"""Run independent jobs (the calibrations of an experiment, the tasks of a sweep) on Dask, or in-process.

Default: a ``LocalCluster`` of one single-threaded worker process per core (forked from one server
process that has the jobs' modules loaded: bench.runtime.forkserver), BLAS/OpenMP and
OpenCV pinned to one thread each (the methods' numpy is single-threaded work, so processes are
what scales, and a threaded BLAS in every process would oversubscribe the cores). ``scheduler``
(or $UWBENCH_SCHEDULER) names a running scheduler, e.g. tcp://host:8786, to spread the jobs over
a real cluster; its workers need uwbench installed and the same filesystem for captures and
results. ``workers=1`` runs everything in this process (no Dask), pinned the same way. Results
come back in job order; a progress bar with an ETA counts finished jobs. Jobs are cached by their
callers, so a run that dies resumes where it stopped.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
from collections.abc import Callable
from typing import Any

from uwbench.core.errors import UsageError

log = logging.getLogger("uwbench.executor")

# Environment of every local worker process: one thread per BLAS / OpenMP pool (set before numpy loads).
SINGLE_THREAD_ENV = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                                      "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")}
# A local worker's own housekeeping competes with its job for the GIL and, on a machine with one
# core per worker, for the core: the statistical profiler samples every thread's stack every 10 ms
# (nothing here reads its profiles: off), the event-loop watchdog ticks every 20 ms, the system and
# memory monitors poll every 0.5 s / 0.1 s. Slower ticks and polls lose nothing for jobs of seconds
# (the nannies hand this config to the worker processes). The local scheduler sends a worker its next
# job only when the last one ended (worker-saturation 1.0; Dask's default 1.1 sends one more ahead):
# a job sent ahead waits behind the worker's running one, though another worker is free. A sweep's
# lockstep jobs (15 s each) dealt one per worker then ran one after the other on one of them, now and
# again, while the other ran the short jobs and then idled (measured: 28.9 s against 20.7 s).
LOCAL_WORKER_CONFIG = {"distributed.worker.profile.enabled": False, "distributed.admin.tick.interval": "500ms",
                       "distributed.admin.system-monitor.interval": "2s",
                       "distributed.worker.memory.monitor-interval": "1s",
                       "distributed.scheduler.worker-saturation": 1.0}


# glibc malloc for the jobs' numpy temporaries: keep blocks up to 32 MiB on the heap and up to
# 64 MiB of freed heap in the process. With glibc's defaults every temporary over 128 KiB (sun_ga's
# strategy 1 scores population x 10 images x 54 corners, ~216 KiB per float32 array) can be a fresh
# mmap whose pages fault in on first touch; Dask's workers are worse, as the MALLOC_TRIM_THRESHOLD_
# they are spawned with also turns off glibc's adaptive threshold. Strategy 1, 1000 generations, one
# process: 5.6 s default, 15.3 s with Dask's variable, 3.7 s tuned. Set in every process that runs
# jobs (local or remote workers, or this one with workers=1) when its first job starts.
MALLOC_MMAP_THRESHOLD_BYTES = 32 << 20
MALLOC_TRIM_THRESHOLD_BYTES = 64 << 20
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
_malloc_tuned: bool | None = None  # None: not tried yet in this process


def tune_malloc() -> bool:
    """Apply the malloc thresholds above once per process; True where glibc took them (False elsewhere)."""
    global _malloc_tuned
    if _malloc_tuned is None:
        _malloc_tuned = False
        try:
            import ctypes

            libc = ctypes.CDLL("libc.so.6")
            _malloc_tuned = bool(libc.mallopt(_M_MMAP_THRESHOLD, MALLOC_MMAP_THRESHOLD_BYTES)
                                 and libc.mallopt(_M_TRIM_THRESHOLD, MALLOC_TRIM_THRESHOLD_BYTES))
        except (OSError, AttributeError):  # not glibc (macOS, Windows, musl without mallopt)
            pass
    return _malloc_tuned


@contextlib.contextmanager
def single_threaded():
    """BLAS/OpenMP (threadpoolctl) and OpenCV limited to one thread inside the block, restored after."""
    import cv2
    from threadpoolctl import threadpool_limits

    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1):
            yield
    finally:
        cv2.setNumThreads(before)


def _pinned(fn: Callable[..., Any], *args):
    tune_malloc()
    with single_threaded():
        return fn(*args)


def _pinned_job(fn_and_args: tuple) -> Any:
    fn, args = fn_and_args
    return _pinned(fn, *args)


# A job of several calibrations or tasks (a lockstep batch) reports how far it is through this
# topic, so the progress bar moves while it runs instead of in one step at its end.
PROGRESS_TOPIC = "uwbench-job-progress"
_in_process_progress: Callable[[float], None] | None = None  # map_jobs's, around an in-process job


def job_progress(fraction: float) -> None:
    """From inside a map_jobs job: the fraction of its work done (0..1), for the progress bar.

    In-process the bar moves at once; on a Dask worker the fraction goes to the client as an event
    (Worker.log_event; map_jobs subscribes to it). Elsewhere (not in a map_jobs job) it does nothing.
    """
    if _in_process_progress is not None:
        _in_process_progress(fraction)
        return
    try:
        from distributed import get_worker

        worker = get_worker()
        key = worker.get_current_task()
    except (ImportError, ValueError, KeyError):  # no distributed, not in a worker, or not in a task's thread
        return
    worker.log_event(PROGRESS_TOPIC, {"key": str(key), "fraction": float(fraction)})


class _JobBar:
    """The bar's share of each job: ``sizes[i]`` units, moved by the job's reported fraction in whole
    units (never the last one before the job ends) and completed when it ends. Thread-safe (on a
    cluster the fractions arrive on the client's event-loop thread)."""

    def __init__(self, bar, sizes: list[int]):
        import threading

        self.bar, self.sizes = bar, sizes
        self.shown = [0] * len(sizes)
        self.finished = [False] * len(sizes)
        self.lock = threading.Lock()

    def fraction(self, i: int, f: float) -> None:
        with self.lock:
            if self.finished[i]:
                return
            units = min(int(self.sizes[i] * max(0.0, min(1.0, f))), self.sizes[i] - 1)
            if units > self.shown[i]:
                self.bar.update(units - self.shown[i])
                self.shown[i] = units

    def finish(self, i: int) -> None:
        with self.lock:
            if not self.finished[i]:
                self.bar.update(self.sizes[i] - self.shown[i])
                self.shown[i], self.finished[i] = self.sizes[i], True


def connect(scheduler: str):
    """A Dask client of a running scheduler; OSError naming the address when none answers."""
    from dask.distributed import Client

    try:
        return Client(scheduler, timeout="20s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise OSError(f"--scheduler {scheduler}: no Dask scheduler answered ({' '.join(str(exc).split())[:200]}); "
                      "start one with `dask scheduler` and workers with `dask worker ADDRESS`, or drop --scheduler") from None


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, e.g. a container's or taskset's share)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # no sched_getaffinity (macOS, Windows)
        return os.cpu_count() or 1


def check_workers(value, name: str) -> int:
    """A worker count as given (an int, or the text of the environment variable ``name``); UsageError
    naming where it came from and the value unless it is an integer >= 1."""
    n = value
    if isinstance(value, str):
        try:
            n = int(value.strip())
        except ValueError:
            n = None
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        given = f"{name}={value}" if isinstance(value, str) else f"{name}={value!r}"
        raise UsageError(f"{given}: the number of worker processes must be an integer >= 1 (1 runs the jobs in "
                         "this process); leave it out for one per CPU")
    return n


def _resolve(workers: int | None, scheduler: str | None, jobs: int | None = None) -> tuple[int, str | None]:
    """(worker count, scheduler address or None). Local workers are no more than the usable CPUs and
    ``jobs`` (a warning says so when more were asked for): each is a process of a single-threaded job,
    and more of them than cores only share the cores, while every one costs its start and its memory.
    A scheduler's workers are its own: the count is not capped."""
    scheduler = scheduler or os.environ.get("UWBENCH_SCHEDULER") or None
    env = os.environ.get("UWBENCH_WORKERS", "")
    if workers is not None:
        asked, source = check_workers(workers, "workers"), "--workers"
    elif env.strip():
        asked, source = check_workers(env, "UWBENCH_WORKERS"), "UWBENCH_WORKERS"
    else:
        asked, source = usable_cpus(), None
    if scheduler is not None:
        return asked, scheduler
    cpus = usable_cpus()
    cap = min(cpus, jobs) if jobs else cpus
    if asked > cap:
        if source is not None:
            why = f"this process may use {cpus} CPUs" if cap == cpus else f"there are {jobs} jobs"
            log.warning("%d workers asked for (%s): starting %d local worker processes, as %s "
                        "(a --scheduler's workers are not capped)", asked, source, cap, why)
        asked = cap
    return asked, scheduler


def _start_client(workers: int, scheduler: str | None):
    """(client, cluster or None): a client of ``scheduler``, or of a new LocalCluster of ``workers`` processes."""
    from dask.distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.ERROR)
    if scheduler:
        return connect(scheduler), None
    import dask

    from uwbench.bench.runtime.forkserver import ClientState, start_method
    from uwbench.bench.runtime.workerlog import QuietClose

    # The variables a nanny sets for its worker (Dask's pre-spawn and nanny environ, ours): a forked
    # worker takes the rest of this process's environment from ClientState, these as the nanny set them.
    nanny_env = set(SINGLE_THREAD_ENV) | set(dask.config.get("distributed.nanny.pre-spawn-environ")) \
        | set(dask.config.get("distributed.nanny.environ")) | {"PYTHONHASHSEED"}
    with dask.config.set({**LOCAL_WORKER_CONFIG, "distributed.worker.multiprocessing-method": start_method()}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR, env=SINGLE_THREAD_ENV,
                               plugins=(ClientState(keep=nanny_env), QuietClose()))
    return Client(cluster), cluster


class JobPool:
    """One Dask cluster shared by every map_jobs call of a run (an experiment's batches, its sweeps).

    Started on first use and closed on exit: a run of many small batches pays for the worker
    processes (their start and imports, ~1-3 s) once, not once per batch. ``workers=1`` (no
    scheduler) never starts one: its batches run in the calling process. ``jobs``: the most jobs it
    will run at once, where known (a sweep's tasks): no more local workers start than that.
    """

    def __init__(self, workers: int | None = None, scheduler: str | None = None, jobs: int | None = None):
        self.workers, self.scheduler = _resolve(workers, scheduler, jobs)
        self._client = self._cluster = None
        self._starting = None  # a Future of (client, cluster) while start() runs in the background
        self._closing = None  # the thread of close_in_background while it runs

    @property
    def in_process(self) -> bool:
        return self.scheduler is None and self.workers == 1

    def start(self) -> JobPool:
        """Begin starting the cluster in a background thread, so the caller can plan meanwhile."""
        if not self.in_process and self._client is None and self._starting is None:
            import threading
            from concurrent.futures import Future

            # Imported here, not in the thread: an import holds the GIL, and one in the thread while the
            # caller imports its own modules (a CLI run's first second) made both twice as slow, so the
            # worker processes were spawned only after both (measured: at 1.9 s of a sweep, not 0.8 s).
            import dask.distributed  # noqa: F401

            future: Future = Future()

            def run():
                try:
                    future.set_result(_start_client(self.workers, self.scheduler))
                except BaseException as exc:  # noqa: BLE001 - handed to whoever asks for the client
                    future.set_exception(exc)

            threading.Thread(target=run, name="uwbench-pool-start", daemon=True).start()
            self._starting = future
        return self

    def client(self):
        if self._client is None:
            if self._starting is not None:
                starting, self._starting = self._starting, None
                self._client, self._cluster = starting.result()
            else:
                self._client, self._cluster = _start_client(self.workers, self.scheduler)
        return self._client

    def close_in_background(self) -> None:
        """Begin closing the cluster (workers, scheduler) in a thread: a caller with work of its own left
        (a sweep's summary and figures) need not wait for the processes to exit; close() joins it."""
        if self._closing is None and (self._client is not None or self._starting is not None):
            import threading

            self._closing = threading.Thread(target=self._close, name="uwbench-pool-close", daemon=True)
            self._closing.start()

    def close(self):
        if self._closing is not None:
            closing, self._closing = self._closing, None
            closing.join()
        self._close()

    def _close(self):
        if self._starting is not None:  # started but never used: wait for it, then close it
            try:
                self.client()
            except Exception:  # noqa: BLE001 - a cluster that failed to start has nothing to close
                self._starting = None
        if self._client is not None:
            self._client.close()
        if self._cluster is not None:
            self._cluster.close()
        self._client = self._cluster = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def map_jobs(fn: Callable[..., Any], jobs: list[tuple], *, workers: int | None = None, scheduler: str | None = None,
             desc: str = "jobs", progress: bool = True, errors: str = "raise", initial: int = 0,
             total: int | None = None, timings: dict | None = None, cost: list[float] | None = None,
             pool: JobPool | None = None, sizes: list[int] | None = None) -> list[Any]:
    """``[fn(*job) for job in jobs]``, in parallel.

    ``errors="return"``: a job whose worker died or that raised gives its exception in place of a
    result instead of stopping the others. ``initial``/``total``: the progress bar counts jobs
    finished before this call (a resumed sweep) so its ETA is of the whole. ``timings``, if given,
    receives ``start_s`` (cluster and client up) and ``run_s`` (first submit to last result).
    ``cost``: each job's expected run time (any unit); on a cluster the costliest start first, so a long
    job does not begin last and leave the other workers idle at the end. Results are unaffected.
    ``pool``: run on that JobPool's cluster (its workers and scheduler; kept open for the next call)
    instead of starting and closing one for this call. ``sizes``: what each job counts for on the
    progress bar (a job of several tasks; default 1 each; ``initial`` and ``total`` in the same unit).
    """
    import time

    from tqdm import tqdm

    t0 = time.perf_counter()
    timings = {} if timings is None else timings

    if pool is not None:
        workers, scheduler = pool.workers, pool.scheduler
    else:
        workers, scheduler = _resolve(workers, scheduler)
    if not jobs:
        return []
    sizes = list(sizes) if sizes is not None else [1] * len(jobs)
    bar = tqdm(total=total if total is not None else sum(sizes) + initial, initial=initial, desc=desc, unit="job",
               disable=not progress, leave=False, smoothing=0.1)
    shares = _JobBar(bar, sizes)
    if scheduler is None and (workers == 1 or (len(jobs) == 1 and pool is None)):
        global _in_process_progress
        results: list[Any] = []
        tune_malloc()
        before = _in_process_progress
        with single_threaded():
            try:
                for i, job in enumerate(jobs):
                    _in_process_progress = functools.partial(shares.fraction, i)
                    try:
                        results.append(fn(*job))
                    except Exception as exc:  # noqa: BLE001 - errors="return" hands it to the caller
                        if errors != "return":
                            raise
                        results.append(exc)
                    shares.finish(i)
            finally:
                _in_process_progress = before
        bar.close()
        timings.update(start_s=0.0, run_s=time.perf_counter() - t0)
        return results
    from dask.distributed import as_completed

    if pool is not None:
        client, cluster = pool.client(), None
    else:
        client, cluster = _start_client(min(workers, len(jobs)), scheduler)
    try:
        t1 = time.perf_counter()
        timings["start_s"] = t1 - t0
        costs = list(cost) if cost is not None else [0.0] * len(jobs)
        if len(costs) != len(jobs):
            raise ValueError(f"map_jobs: {len(costs)} costs for {len(jobs)} jobs")
        # One graph of every job, the costliest first (ties in job order): the scheduler runs a graph's
        # tasks in its order and queues them until a worker is free. Jobs submitted one by one were
        # placed on workers as they arrived, the first few before the scheduler had seen the rest.
        by_cost = sorted(range(len(jobs)), key=lambda i: -costs[i])
        mapped = client.map(_pinned_job, [(fn, jobs[i]) for i in by_cost], pure=False)
        futures = [None] * len(jobs)
        for i, fut in zip(by_cost, mapped):
            futures[i] = fut
        index = {f.key: i for i, f in enumerate(futures)}
        by_name = {str(k): i for k, i in index.items()}

        def on_progress(event):
            msg = event[1]
            i = by_name.get(msg.get("key")) if isinstance(msg, dict) else None
            if i is not None:  # (an event of another batch's job on a shared cluster: not this bar's)
                shares.fraction(i, msg.get("fraction", 0.0))

        reported = any(n > 1 for n in sizes)  # only a job of several units reports its progress
        if reported:
            client.subscribe_topic(PROGRESS_TOPIC, on_progress)
        results = [None] * len(jobs)
        try:
            for fut in as_completed(futures):
                try:
                    results[index[fut.key]] = fut.result()
                except Exception as exc:  # noqa: BLE001 - KilledWorker and the job's own errors
                    if errors != "return":
                        raise
                    results[index[fut.key]] = exc
                shares.finish(index[fut.key])
        except BaseException:
            if pool is not None:  # a shared cluster must not go on with this batch's jobs
                client.cancel(futures)
            raise
        finally:
            if reported:
                with contextlib.suppress(Exception):  # a closed client has nothing to unsubscribe
                    client.unsubscribe_topic(PROGRESS_TOPIC)
        bar.close()
        timings["run_s"] = time.perf_counter() - t1
        return results
    finally:
        if pool is None:
            client.close()
            if cluster is not None:
                cluster.close()


def deal(items: list, costs: list[float], n: int) -> list[list]:
    """``items`` in at most ``n`` groups of about equal total cost (the costliest first, each to the
    group with the least so far), each group in the items' order."""
    groups: list[list[int]] = [[] for _ in range(max(1, min(n, len(items))))]
    load = [0.0] * len(groups)
    for i in sorted(range(len(items)), key=lambda i: -costs[i]):
        g = load.index(min(load))
        groups[g].append(i)
        load[g] += costs[i]
    return [[items[i] for i in sorted(g)] for g in groups if g]
