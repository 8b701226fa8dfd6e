"""The versioned benchmark suite: ``uwbench-suite/1``, a frozen list of tasks, and its run of the built-in methods.

A task is a scene (a preset), an imaging condition, a resolution scale and a scene seed, exported as a
task bundle (bench.harness.bundle) named after the task: what another tool is given, and what its
calibration is scored on (bench.harness.submission). The list below is frozen: a score on
``uwbench-suite/1`` compares with every other score on it, whichever uwbench version made it. A
changed task list is a new version (``uwbench-suite/2``), never an edit of this one.

``run_suite`` exports every task and calibrates every built-in method that applies (a monocular
method on a one-camera task, a rig method on every task it accepts) on the bundle's train views, the
calibration written as any submission would be (RESULTS/TASK/METHOD.calibration.json), then scored
exactly as `uwbench score` scores a submission (RESULTS/TASK/METHOD.score.json): one scoring path for
the built-ins and for other tools, so a leaderboard (bench.harness.leaderboard) compares like with like.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

from uwbench.core.errors import UsageError
from uwbench.core.files import atomic_write_json

SUITE_VERSION = "uwbench-suite/1"
SCORE_SCHEMA = "uwbench.score/1"


@dataclass(frozen=True)
class SuiteTask:
    name: str  # the bundle's task name (no preset name: a preset file holds the answer)
    preset: object  # a preset name or a spec .toml path (str), or a SceneSpec (a suite of one's own scenes)
    condition: str  # "clean" or "tank" (bench.harness.conditions)
    scale: float  # resolution factor of the preset's images
    seed: int | None  # the scene seed (view poses, board placement); None: the preset's own
    kind: str  # "mono" or "stereo", and the port: what the task tests, for the table's header
    port: str


# uwbench-suite/1: frozen. Mono and stereo, perpendicular and tilted ports, clean and tank renders.
SUITE_V1: tuple[SuiteTask, ...] = (
    SuiteTask("mono-axial", "sun2024", "clean", 0.5, None, "mono", "axial flat port, 1080p at half scale"),
    SuiteTask("mono-tilted", "sun2024-tilted", "clean", 0.5, None, "mono", "flat port tilted 3 deg"),
    SuiteTask("mono-axial-seed2", "sun2024", "clean", 0.5, 2, "mono", "axial flat port, other view poses"),
    SuiteTask("mono-axial-tank", "sun2024", "tank", 0.5, None, "mono", "axial flat port, tank imaging"),
    SuiteTask("stereo-thin-air", "liu2022-sim", "clean", 0.5, None, "stereo", "axial, no glass, 30 mm air"),
    SuiteTask("stereo-window", "housing-stereo-640", "clean", 1.0, None, "stereo", "one tilted window, 640x480"),
    SuiteTask("stereo-window-tank", "housing-stereo-640", "tank", 1.0, None, "stereo", "one tilted window, tank imaging"),
    SuiteTask("stereo-shared-plane", "aquacal-2cam", "clean", 0.5, None, "stereo", "one air|water plane tilted 3 deg, no glass"),
)
SUITES = {SUITE_VERSION: SUITE_V1}

# The built-in methods a suite run scores, in the leaderboard's order; sun_ga over these GA seeds
# (its median is the row; bench.harness.report.median_interval gives the spread).
SUITE_METHODS = ("zhang", "lavest", "li_efl", "bashar_linear", "sun_ga", "liu_4d", "refractive_ba", "aquacal")
GA_SEEDS = (0, 1, 2, 3, 4)


def suite_tasks(version: str = SUITE_VERSION, only: list[str] | None = None) -> list[SuiteTask]:
    if version not in SUITES:
        raise UsageError(f"--suite {version}: not a suite version; versions: {', '.join(SUITES)}")
    tasks = list(SUITES[version])
    if only:
        names = {t.name for t in tasks}
        bad = [n for n in only if n not in names]
        if bad:
            raise UsageError(f"--tasks: {', '.join(bad)} not in {version}; its tasks: {', '.join(sorted(names))}")
        tasks = [t for t in tasks if t.name in only]
    return tasks


def task_spec(task: SuiteTask):
    """The task's SceneSpec: the preset under its condition, at its scale, with its seed."""
    from uwbench.bench.harness.bundle import resolve_spec

    if not isinstance(task.preset, str):  # a SceneSpec already
        spec = task.preset
    else:
        spec = resolve_spec(task.preset, task.condition, task.scale)
    return spec if task.seed is None else dataclasses.replace(spec, seed=int(task.seed))


def export_task(task: SuiteTask, bundles: Path, captures: str | Path, progress: bool = False) -> dict:
    from uwbench.bench.harness.bundle import export_bundle

    return export_bundle(task_spec(task), bundles / task.name, captures=captures, task=task.name, condition=task.condition,
                         progress=progress)


def train_observations(bundle_dir: Path):
    """The bundle's observations with its held-out views removed: what a calibrator is meant to calibrate on."""
    from uwbench.methods.observations import load_observations

    meta = json.loads((bundle_dir / "bundle.json").read_text())
    obs = load_observations(bundle_dir / meta["files"]["observations"])
    s = meta["scored_set"]
    return obs.subset(s, list(meta["train"][s])), meta


def calibrate_builtin(method: str, bundle_dir: Path, out: Path, options: dict | None = None) -> Path:
    """Calibrate a built-in method on a bundle's train views and write its calibration.json to ``out``."""
    from uwbench import methods

    obs, _ = train_observations(bundle_dir)
    calib = methods.get(method).calibrate(obs, **(options or {}))
    calib.save(out)
    return out


def score_record(rows: list[dict], *, task: str, kind: str, label: str, source: str, seconds: float | None,
                 extra: dict | None = None) -> dict:
    """A score file's content: what `uwbench leaderboard` reads (``kind``: "mono" or "stereo", the headline's choice)."""
    return {"schema": SCORE_SCHEMA, "suite_version": SUITE_VERSION, "task": task, "kind": kind, "method": label,
            "source": source, "seconds": seconds, "rows": rows, **(extra or {})}


def run_suite(results: str | Path, *, version: str = SUITE_VERSION, tasks: list[str] | list[SuiteTask] | None = None,
              method_names: list[str] | None = None, captures: str | Path = "captures", progress: bool = True,
              method_options: dict[str, dict] | None = None) -> dict:
    """Export every task of the suite into RESULTS/bundles/ and score the built-in methods; returns the timings.

    ``tasks``: task names of the suite (default all), or SuiteTask objects (a preset field may be a spec
    .toml path) for a suite of one's own scenes, such as the tests' small ones. ``method_options``: a
    method's options other than its defaults (not for a suite's published rows: its table is the defaults')."""
    from tqdm import tqdm

    from uwbench import methods
    from uwbench.bench.harness.submission import score_submission

    results = Path(results)
    chosen = list(tasks) if tasks and isinstance(tasks[0], SuiteTask) else suite_tasks(version, tasks)
    names = list(method_names or SUITE_METHODS)
    unknown = [m for m in names if m not in SUITE_METHODS]
    if unknown:
        raise UsageError(f"--methods: {', '.join(unknown)} not a suite method; suite methods: {', '.join(SUITE_METHODS)}")
    timings = {"export_s": {}, "calibrate_and_score_s": {}}
    for task in tqdm(chosen, desc="suite", unit="task", disable=not progress):
        t0 = time.perf_counter()
        exported = export_task(task, results / "bundles", captures)
        timings["export_s"][task.name] = time.perf_counter() - t0
        bundle_dir = Path(exported["path"])
        for method in names:
            if method not in methods.available():  # an optional peer (methods.REQUIRES) not installed here
                continue
            given = dict((method_options or {}).get(method, {}))
            runs = [(f"{method}-seed{s}", {**given, "seed": s}) for s in GA_SEEDS] if method == "sun_ga" else [(method, given)]
            for label, options in runs:
                t1 = time.perf_counter()
                cal = calibrate_builtin(method, bundle_dir, results / task.name / f"{label}.calibration.json", options)
                # The reason names the observations file: the bundle, by its task name (no machine paths in a table).
                reason = json.loads(cal.read_text()).get("reason", "").replace(str(bundle_dir / "observations.json"), task.name)
                converged = json.loads(cal.read_text()).get("converged") is True
                # A refusal (a mono method on a rig, AquaCal behind glass) or a failure is a row with its reason.
                rows = score_submission(bundle_dir, cal, fmt="uwbench", captures=captures, label=method) if converged else []
                seconds = time.perf_counter() - t1
                timings["calibrate_and_score_s"][f"{task.name}/{label}"] = seconds
                extra = {"converged": converged, "reason": reason, **({"ga_seed": options["seed"]} if "seed" in options else {})}
                atomic_write_json(results / task.name / f"{label}.score.json",
                                  score_record(rows, task=task.name, kind=task.kind, label=method, source="built-in", seconds=seconds, extra=extra))
    return timings


def file_submission_score(results: str | Path, bundle_dir: str | Path, rows: list[dict], label: str) -> Path:
    """File a submission's score rows (`uwbench score --results`) where `uwbench leaderboard` reads them."""
    import re

    bundle_dir = Path(bundle_dir)
    meta = json.loads((bundle_dir / "bundle.json").read_text())
    kind = "mono" if len(meta["cameras"]) == 1 else "stereo"
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("._") or "submission"
    path = Path(results) / meta["task"] / f"{safe}.score.json"
    rec = score_record(rows, task=meta["task"], kind=kind, label=label, source="submission", seconds=None)
    rec["suite_version"] = meta.get("suite_version", SUITE_VERSION)
    atomic_write_json(path, rec)
    return path
