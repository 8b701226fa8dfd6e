"""``uwbench regress --method SPEC``: one calibrator gated alone, against a baseline of its own values.

What a user runs in their own CI for a calibrator that is not part of uwbench (an installed plugin,
or ``package.module:callable``; docs/plugins.md). The method runs on the ci experiment's scenes
(bench.harness.ci_gate.ci_specs; or the scene specs given), each rendered and detected once into
the captures folder (verified caches), with the ci experiment's held-out views (the last 2), and is
scored against the truth; the gated numbers are the ci experiment's (ci_gate.gate_values), compared
by bench.harness.regress's rule. The baseline is an ``uwbench.baseline/1`` file whose ``gate``
records the method, its options and the scenes, so a baseline is never compared with another
method's or another scene's numbers.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from uwbench.bench.harness import report
from uwbench.bench.harness.ci_gate import ci_specs, gate_values
from uwbench.bench.harness.experiment_context import Context
from uwbench.bench.harness.metrics import score
from uwbench.bench.harness.pipeline import scene
from uwbench.bench.harness.provenance import provenance
from uwbench.bench.harness.regress import BaselineError, make_baseline
from uwbench.bench.runtime.executor import JobPool
from uwbench.core.files import atomic_write_json

EXPERIMENT = "regress-method"
HELD_OUT = "last:2"  # the ci experiment's: its scenes' last 2 underwater views are scored with the cameras fixed


def gate_specs(specs: list[str] | None) -> list:
    """The scene specs to gate on: those given (a preset name or a spec .toml each), else the ci experiment's."""
    if not specs:
        return ci_specs()
    from uwbench.scenes.spec import load_spec

    return [load_spec(s) for s in specs]


def gate_record(method: str, options: dict, specs: list) -> dict:
    """What a method's baseline gates: the method as given, its options, the scenes by name."""
    return {"method": method, "options": dict(sorted(options.items())), "scenes": [s.name for s in specs]}


def check_baseline_gate(baseline: dict, path: str | Path, record: dict) -> None:
    """Refuse a baseline made for another method, other options or other scenes (the comparison would be meaningless)."""
    have = baseline.get("gate")
    fix = f"give the --method, --opt and --spec it was made with, or make one for this run with `uwbench regress --method {record['method']} --update`"
    if not isinstance(have, dict):
        raise BaselineError(f"{path}: gate: missing; this is the ci experiment's baseline (`uwbench regress` without --method), "
                            f"not a method's; {fix}")
    for key in ("method", "options", "scenes"):
        if have.get(key) != record[key]:
            raise BaselineError(f"{path}: gate.{key}: the baseline gates {have.get(key)!r}, this run {record[key]!r}; {fix}")


def method_gate(ctx: Context, method: str, options: dict, specs: list) -> pd.DataFrame:
    """The metric rows of ``method`` on each scene (rendered and detected as needed), its calibrations cached."""
    scenes = [scene(ctx, spec) for spec in specs]
    opts = {"held_out": HELD_OUT, **options}
    runs = ctx.calibrate({sc["spec"].name: (method, sc["obs"], opts) for sc in scenes}, f"{method} calibrations")
    frames = []
    for sc in scenes:
        name = sc["spec"].name
        calib = runs[name]
        for w in calib.extra.get("warnings", []) or []:
            ctx.warnings.setdefault((name, method), []).append(w)
        frames.append(score(calib, sc["obs"], sc["truth"], scene=name, method=method))
    df = pd.concat(frames, ignore_index=True)
    ctx.out.mkdir(parents=True, exist_ok=True)
    report.write_text(ctx.out / "metrics.csv", df.to_csv(index=False))
    return df


def run_method_gate(method: str, options: dict, specs: list, out: str | Path, captures: str | Path = "captures",
                    workers: int | None = None, scheduler: str | None = None, progress: bool = True) -> tuple[Context, list[dict]]:
    """(the run's Context, the gated values) of ``method`` on ``specs``; OUT gets metrics.csv and provenance.json."""
    ctx = Context(Path(out), Path(captures), workers, scheduler, progress)
    ctx.out.mkdir(parents=True, exist_ok=True)
    with JobPool(workers, scheduler, jobs=len(specs)) as ctx.pool:
        df = method_gate(ctx, method, options, specs)
    ctx.provenance = provenance(EXPERIMENT, ctx.started, ctx.setups)
    atomic_write_json(ctx.out / "provenance.json", ctx.provenance)
    return ctx, gate_values(df)


def make_method_baseline(now: list[dict], provenance_record: dict, record: dict) -> dict:
    """The baseline of one method: the ci baseline's fields and rule, and the gate it records."""
    return {**make_baseline(now, provenance_record), "experiment": EXPERIMENT, "gate": record}
