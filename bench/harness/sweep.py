"""Sweeps: ``uwbench sweep SWEEP.toml`` — every method over any scene key, method option or noise level.

This module is the sweeps' public entry: it re-exports the names callers use from the modules that
hold them, one concern each:

- :mod:`~uwbench.bench.harness.sweep_file`: the sweep file (docs/formats.md#sweep-files), read and
  checked (:func:`load_sweep`), and :func:`set_path`, which edits a scene's TOML data by a dotted key;
- :mod:`~uwbench.bench.harness.sweep_plan`: the axes expanded (``grid`` or ``zip``) into tasks —
  scene variant × method × options × seed — each with a content-hash key (:func:`plan`);
- :mod:`~uwbench.bench.harness.sweep_tasks`: one task (on a Dask worker, or in-process) calibrated,
  scored and stored (:func:`run_tasks`); a task that fails records ``converged = false`` and its
  reason, it never stops the sweep;
- :mod:`~uwbench.bench.harness.sweep_rows`: the row store, ``DIR/results/KEY.parquet`` written
  atomically with its SHA-256 beside it; a finished (verified) key is never run again, so a killed
  sweep resumes with every task's rows exactly once;
- :mod:`~uwbench.bench.harness.sweep_run`: a whole sweep run (:func:`run_sweep`);
- :mod:`~uwbench.bench.harness.sweep_summary`: summary.csv and the figures.
"""

from __future__ import annotations

from uwbench.bench.harness.sweep_file import (
    ALTERNATIVES,
    BUILTIN_DIR,
    FILE_KEYS,
    MODES,
    NOISE_KEYS,
    SOURCES,
    SWEEP_SCHEMA,
    TRUTH,
    Axis,
    Sweep,
    SweepError,
    _all_methods,
    _scene_data,
    builtin_names,
    builtin_summary,
    check_option,
    load_sweep,
    method_options,
    resolve_sweep_path,
    set_path,
)
from uwbench.bench.harness.sweep_plan import ROW_REVISION, Task, plan
from uwbench.bench.harness.sweep_rows import (
    arrow_column,
    axis_dtypes,
    digest_path,
    finished_keys,
    read_results,
    set_aside,
    write_rows,
)
from uwbench.bench.harness.sweep_run import (
    SweepRun,
    _import_for_summary_in_background,
    prepare_inputs,
    run_sweep,
    sample_views,
)
from uwbench.bench.harness.sweep_summary import EXTRA_FIGURE_PATTERN, FIGURES, plot_sweep, write_summary
from uwbench.bench.harness.sweep_tasks import (
    MONOCULAR,
    failure_rows,
    job_units,
    lockstep_rows,
    run_task,
    run_tasks,
    task_rows,
)

__all__ = [
    "ALTERNATIVES", "BUILTIN_DIR", "EXTRA_FIGURE_PATTERN", "FIGURES", "FILE_KEYS", "MODES", "MONOCULAR", "NOISE_KEYS",
    "ROW_REVISION", "SOURCES", "SWEEP_SCHEMA", "TRUTH", "Axis", "Sweep", "SweepError", "SweepRun", "Task",
    "_all_methods", "_import_for_summary_in_background", "_scene_data", "arrow_column", "axis_dtypes", "builtin_names",
    "builtin_summary", "check_option", "digest_path", "failure_rows", "finished_keys", "job_units", "load_sweep",
    "lockstep_rows", "method_options", "plan", "plot_sweep", "prepare_inputs", "read_results", "resolve_sweep_path",
    "run_sweep", "run_task", "run_tasks", "sample_views", "set_aside", "set_path", "task_rows", "write_rows",
    "write_summary",
]
