"""Running a sweep: ``uwbench sweep SWEEP.toml`` into ``DIR`` (results/, summary.csv, figures, provenance).

:func:`run_sweep` plans the sweep, prepares its inputs once (renders, detections, exact views), runs
the tasks not finished yet on a JobPool, then writes the summary, the figures and the provenance. A
killed sweep resumes with every task's rows exactly once.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

from uwbench.bench.harness.sweep_file import Sweep, SweepError, load_sweep
from uwbench.bench.harness.sweep_plan import Task, plan
from uwbench.bench.harness.sweep_rows import (
    axis_dtypes,
    finished_keys,
    read_results,
    result_keys,
    set_aside,
    unfinished_reason,
    write_rows,
)
from uwbench.bench.harness.sweep_summary import plot_sweep, write_summary
from uwbench.bench.harness.sweep_tasks import failure_rows, job_units, run_tasks

log = logging.getLogger("uwbench.sweep")


def sample_views(spec, views_file: str) -> None:
    """One synthetic variant's exact views into its file in the cache folder (a job: on a worker they
    stay in its memory too). A variant whose poses cannot be sampled is left out: its tasks record why."""
    from uwbench.scenes.synthetic import exact_views

    try:
        exact_views(spec, views_file=views_file)
    except Exception as exc:  # noqa: BLE001 - the tasks' own _task_inputs raises it again, as their failure rows
        log.info("%s: no exact views (%s); its tasks will say why", spec.name, exc)


def prepare_inputs(tasks: list[Task], captures: Path, progress: bool, pool=None) -> None:
    """Render each variant once (the capture cache) and detect each image-noise level once, in this
    process; sample each synthetic variant's exact views once, into the cache folder, where the
    workers read them (each would otherwise sample every variant it meets: 0.16 s for sun2024, 5.2 s
    for liu2022-tank). Several variants not cached yet are sampled on ``pool``'s workers, in parallel."""
    from uwbench.bench.harness.pipeline import prepare
    from uwbench.bench.harness.sweep_crlb import attach_bounds
    from uwbench.bench.rig.detect import ensure_observations_many
    from uwbench.bench.runtime.executor import map_jobs
    from uwbench.scenes.synthetic import views_cached, views_path

    by_variant: dict[str, list[Task]] = {}  # content hash -> the synthetic tasks of that variant
    for t in tasks:
        if t.source == "synthetic":
            by_variant.setdefault(t.spec.content_hash(), []).append(t)
    variants = []  # (spec, its views file) of each variant
    for group in by_variant.values():
        views_file = str(views_path(group[0].spec, captures))
        variants.append((group[0].spec, views_file))
        for t in group:
            t.views_file = views_file
    if pool is not None and not pool.in_process and len(variants) > 1:
        missing = [(spec, views_file) for spec, views_file in variants if not views_cached(views_file)]
        map_jobs(sample_views, missing, pool=pool, desc="exact views", progress=progress, errors="return")
    else:
        for spec, views_file in variants:
            sample_views(spec, views_file)
    attach_bounds(tasks)  # once per variant, noise level and bound setup; before any task is dispatched

    rendered = [t for t in tasks if t.source == "render"]
    caps: dict[str, Path] = {}
    levels: dict[str, list[tuple[float, int]]] = {}
    for t in rendered:
        name = t.render_spec.name
        if name not in caps:
            caps[name] = prepare(t.render_spec, captures, progress)[0]
            levels[name] = []
        if _noise_level(t) not in levels[name]:
            levels[name].append(_noise_level(t))
    # A capture's image-noise levels in one pass: each image is read once for all of them.
    obs_paths = {}
    for name, cap in caps.items():
        for level, path in zip(levels[name], ensure_observations_many(cap, levels[name], progress)):
            obs_paths[(name, level)] = path
    for t in rendered:
        t.capture = str(caps[t.render_spec.name])
        t.obs_path = str(obs_paths[(t.render_spec.name, _noise_level(t))])


def _noise_level(t) -> tuple[float, int]:
    """(grey sigma, noise seed) of a task's observations; noise-free images ignore the seed."""
    return t.image_gray, t.seed if t.image_gray > 0 else 0


@dataclass
class SweepRun:
    sweep: Sweep
    out: Path
    tasks: list[Task]
    ran: int
    skipped: int
    wall_s: float
    figures: list[Path]


def _refuse_foreign_folder(out: Path) -> None:
    """A sweep writes its summary.csv, figures and provenance.json into a new or empty folder or a
    sweep's own (its sweep.json there), never over files of the same names that someone else put there."""
    from uwbench.core.locks import LOCK_NAME

    if not out.is_dir() or (out / "sweep.json").is_file():
        return
    # An empty results/ is what a run killed before it wrote sweep.json leaves.
    theirs = sorted(p.name for p in out.iterdir() if p.name != LOCK_NAME
                    and not (p.name == "results" and p.is_dir() and not any(p.iterdir())))
    if theirs:
        shown = ", ".join(theirs[:3]) + (", ..." if len(theirs) > 3 else "")
        raise SweepError(f"--out {out}: holds files that are not a sweep's ({shown}) and no sweep.json; run the sweep into "
                         "a new or empty folder, or into the folder of an earlier run of it")


def run_sweep(sweep: Sweep | str | Path, out: str | Path | None = None, *, captures: str | Path = "captures",
              workers: int | None = None, scheduler: str | None = None, resume: bool = False, progress: bool = True,
              stale: str = "move", timings: dict | None = None, figures: bool = True, pool=None,
              close_pool: bool = False, calibrations: str | Path | None = None, max_tasks: int | None = None) -> SweepRun:
    """Run (or resume) a sweep into ``out``: results/, summary.csv, one figure per metric, provenance.json.

    Finished tasks (a readable results/KEY.parquet) are skipped. Result files of keys that are not
    tasks of this sweep (the sweep file, the methods' code or the library versions changed) are
    moved to ``out/stale/`` (``stale="move"``) or deleted (``"delete"``, for caches), never mixed in.
    ``figures=False`` skips the figures (a caller that plots its own). ``pool``: a
    bench.runtime.executor.JobPool to run on (a caller's cluster, kept open unless ``close_pool``: then closed
    as this run's own is, in the background once the tasks are done) instead of this run's own.
    ``calibrations``: a calibration cache folder (bench.harness.pipeline's) that rendered tasks calibrate
    through, shared with other calibrations of the same observations (the paper's). The rows are
    the same either way but for the re-fit metrics (split train_refit): they start from the poses
    as stored in calibration.json and may move in the last digits (measured: <= 3e-8 relative).
    ``max_tasks``: the most tasks to plan (default sweep_file.MAX_TASKS); a larger sweep is refused
    (SweepError) before anything starts. This run's own workers are no more than its tasks.
    """
    from uwbench.bench.runtime.executor import JobPool

    started = time.perf_counter()
    sweep = sweep if isinstance(sweep, Sweep) else load_sweep(sweep)
    out = Path(out) if out else Path("sweeps") / sweep.name
    n_tasks = sweep.check_size(max_tasks)
    definition = sweep.definition()
    _refuse_foreign_folder(out)
    if resume:
        prev = out / "sweep.json"
        if not prev.is_file():
            raise SweepError(f"--resume: {out} holds no sweep (no {prev}); drop --resume to start it, or give the --out it ran into")
        if json.loads(prev.read_text()) != json.loads(json.dumps(definition)):
            raise SweepError(f"--resume: {out} holds another definition of the sweep than {sweep.path}; drop --resume "
                             "to run this one there (finished tasks that still match are kept)")
    own_pool = pool is None or close_pool
    if pool is None:  # the workers start while the sweep is planned and its inputs prepared
        pool = JobPool(workers, scheduler, jobs=n_tasks).start()
    try:
        return _run_planned(sweep, out, definition, Path(captures), pool, own_pool, progress, stale, timings, figures, calibrations,
                            started, workers, scheduler, max_tasks)
    finally:
        if own_pool:
            pool.close()


def _run_planned(sweep, out, definition, captures, pool, own_pool, progress, stale, timings, figures, calibrations, started, workers,
                 scheduler, max_tasks) -> SweepRun:
    from uwbench.bench.harness.pipeline import expected_cost
    from uwbench.bench.runtime.executor import map_jobs
    from uwbench.core.files import atomic_write_json

    tasks = plan(sweep, max_tasks)
    dtypes = axis_dtypes(sweep.axes)
    results = out / "results"
    results.mkdir(parents=True, exist_ok=True)
    for tmp in results.glob(".*.tmp"):  # a write a kill interrupted
        tmp.unlink(missing_ok=True)
    keys = {t.key for t in tasks}
    done = finished_keys(results)
    set_aside(results, result_keys(results) - keys, out, stale, done)
    done &= keys
    for key in sorted(result_keys(results) - done):
        log.warning("%s: %s; its task runs again", results / f"{key}.parquet", unfinished_reason(results / f"{key}.parquet"))
    atomic_write_json(out / "sweep.json", definition)
    todo = [t for t in tasks if t.key not in done]
    prepare_inputs(todo, captures, progress, pool)
    if not pool.in_process:
        _import_for_summary_in_background(figures)
    cal = None if calibrations is None else str(calibrations)
    units = job_units(todo, pool.workers)
    outcome = map_jobs(run_tasks, [(u, str(results), dtypes, cal) for u in units],
                       desc=f"sweep {sweep.name}", progress=progress, errors="return", initial=len(done), total=len(tasks),
                       timings=timings, cost=[sum(expected_cost(t.method, t.options) for t in u) for u in units], pool=pool,
                       sizes=[len(u) for u in units])
    if own_pool:
        pool.close_in_background()  # the workers' memory back while the summary and figures are made
    for u, o in zip(units, outcome):
        if isinstance(o, BaseException):  # its worker died, repeatedly (Dask's KilledWorker): recorded, not fatal
            reason = f"{type(o).__name__}: {' '.join(str(o).split())[:300]}"
            for t in u:
                if unfinished_reason(results / f"{t.key}.parquet") is not None:
                    write_rows(failure_rows(t, dtypes, reason), results / f"{t.key}.parquet", dtypes)
    rows = read_results(out)
    rows = rows[rows["task"].isin(keys)]
    write_summary(rows, sweep, out / "summary.csv")
    figures = plot_sweep(rows, sweep, out) if figures else []
    wall = time.perf_counter() - started
    atomic_write_json(out / "provenance.json", _provenance(sweep, tasks, len(todo), len(done), wall, workers, scheduler, captures))
    return SweepRun(sweep, out, tasks, len(todo), len(done), wall, figures)


def _import_for_summary_in_background(figures: bool) -> None:
    """Import what reading the results and drawing the figures need (pandas, pyarrow's reader,
    matplotlib: ~1.1 s in a fresh process) in a thread, while the workers run the tasks: this process
    only waits for them then, and the imports would otherwise add to the sweep's end."""
    import sys
    import threading

    def imports():
        try:
            import pandas  # noqa: F401
            import pyarrow.dataset  # noqa: F401
            import pyarrow.parquet  # noqa: F401

            if figures:
                from uwbench.bench.harness.report import _plt

                _plt()
        except Exception:  # noqa: BLE001 - the import where it is needed reports it, in the main thread
            pass

    if "pandas" not in sys.modules or (figures and "matplotlib.pyplot" not in sys.modules):
        threading.Thread(target=imports, name="uwbench-summary-imports", daemon=True).start()


def _provenance(sweep: Sweep, tasks: list[Task], ran: int, skipped: int, wall: float, workers, scheduler, captures) -> dict:
    from uwbench.bench.harness.provenance import provenance, setup_record

    seen, setups = {}, {}
    for t in tasks:
        seen.setdefault(t.scene, t)
    for name, t in seen.items():
        setups[name] = setup_record(t.spec, Path(t.capture) if t.capture else Path("-"))
    prov = provenance(f"sweep {sweep.name}", time.perf_counter() - wall, setups)
    prov["sweep"] = sweep.definition() | {"file": sweep.path}
    prov["tasks"] = {"total": len(tasks), "ran": ran, "skipped_finished": skipped}
    prov["execution"] = {"workers": workers, "scheduler": scheduler}
    return prov
