"""Run independent jobs (calibrations of a sweep) on Dask distributed, or in-process.

Default: a local cluster of one single-threaded worker process per core (numpy in the methods is
single-threaded, so processes are what scales). ``scheduler`` (or $UWBENCH_SCHEDULER) names a
running scheduler, e.g. tcp://host:8786, to spread a sweep over a real cluster; its workers need
uwbench installed. ``workers=1`` runs everything in this process (no Dask). Results come back in
job order; a progress bar counts finished jobs. Jobs are cached by their callers, so a sweep that
dies resumes where it stopped.
"""

from __future__ import annotations

import os
from typing import Any, Callable


def map_jobs(fn: Callable[..., Any], jobs: list[tuple], *, workers: int | None = None, scheduler: str | None = None,
             desc: str = "jobs", progress: bool = True) -> list[Any]:
    from tqdm import tqdm

    scheduler = scheduler or os.environ.get("UWBENCH_SCHEDULER") or None
    workers = workers or int(os.environ.get("UWBENCH_WORKERS", 0)) or os.cpu_count() or 1
    if not jobs:
        return []
    if scheduler is None and (workers == 1 or len(jobs) == 1):
        return [fn(*job) for job in tqdm(jobs, desc=desc, unit="job", disable=not progress, leave=False)]
    import logging

    from dask.distributed import Client, LocalCluster, as_completed

    logging.getLogger("distributed").setLevel(logging.ERROR)
    if scheduler:
        client, cluster = Client(scheduler), None
    else:
        cluster = LocalCluster(n_workers=min(workers, len(jobs)), threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster)
    try:
        futures = [client.submit(fn, *job, pure=False) for job in jobs]
        index = {f.key: i for i, f in enumerate(futures)}
        results: list[Any] = [None] * len(jobs)
        bar = tqdm(total=len(jobs), desc=desc, unit="job", disable=not progress, leave=False)
        for fut in as_completed(futures):
            results[index[fut.key]] = fut.result()
            bar.update()
        bar.close()
        return results
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
