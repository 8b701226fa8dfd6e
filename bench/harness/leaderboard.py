"""`uwbench leaderboard RESULTS --out DIR`: one table of a suite's scores, built-in runs and submissions alike.

Reads every ``*.score.json`` under RESULTS (what `uwbench suite` writes for the built-in methods and
`uwbench score --out` for a submission: bench.harness.suite.SCORE_SCHEMA), one row per method or
submission, one column per task of the suite, each cell the task's headline metric:

- a one-camera task: the held-out reprojection error (px; mean ||e|| over the held-out views' corners,
  their poses re-estimated with the calibrated camera fixed), the one number every model has;
- a rig task: the held-out 3D error (mm; RMS ||X_est - X_true|| of the held-out corners triangulated
  from every camera that saw them, in the first camera's frame).

A random method scored over several seeds (sun_ga) shows its median and the median's interval over
them (bench.harness.report.fmt_spread). A method that refused or failed a task shows why (a short
word in the cell, the reason in the notes). The CSV holds every metric row of every score, long format,
for other tables; provenance.json records the suite version, the files read and their digests.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from uwbench.core.errors import DataError, UsageError
from uwbench.core.files import atomic_write_json, sha256_file

HEADLINES = {  # task kind -> (metric, split, unit, what)
    "mono": ("reprojection_px", "held_out", "px", "held-out reprojection, mean ||e|| (px)"),
    "stereo": ("points3d_rms_mm", "held_out", "mm", "held-out 3D error, RMS ||X_est - X_true|| (mm)"),
}


def load_scores(results: str | Path) -> list[dict]:
    """Every score record under ``results`` (sorted by path), checked for its schema and suite version."""
    from uwbench.bench.harness.suite import SCORE_SCHEMA

    results = Path(results)
    if not results.is_dir():
        raise UsageError(f"{results}: not a folder; give the folder `uwbench suite --out` (and `uwbench score --out`) wrote")
    records = []
    for path in sorted(results.rglob("*.score.json")):
        try:
            rec = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise DataError(f"{path}: not a readable score file ({exc}); score again or remove it") from None
        if not isinstance(rec, dict) or rec.get("schema") != SCORE_SCHEMA:
            raise DataError(f"{path}: schema: expected {SCORE_SCHEMA!r}, got {rec.get('schema') if isinstance(rec, dict) else rec!r}")
        for key in ("task", "method", "rows", "suite_version"):
            if key not in rec:
                raise DataError(f"{path}: {key}: required in a score file")
        rec["_path"] = path
        records.append(rec)
    if not records:
        raise DataError(f"{results}: no *.score.json here; run `uwbench suite --out {results}` or `uwbench score BUNDLE CAL --out ...`")
    return records


def headline_value(rows: list[dict], kind: str) -> float | None:
    """The task's headline number from one score's rows (the mean over a rig's further cameras where per camera)."""
    metric, split, _, _ = HEADLINES[kind]
    vals = [r["value"] for r in rows if r.get("metric") == metric and r.get("split", split) == split and str(r.get("view")) == "all"
            and r.get("value") is not None and math.isfinite(float(r["value"]))]
    return float(sum(vals) / len(vals)) if vals else None


def _columns(records: list[dict], version: str) -> list[tuple[str, str]]:
    """(task, kind) of every task scored: the suite's in its order, then any others by name."""
    from uwbench.bench.harness.suite import SUITES

    kinds: dict[str, str] = {}
    for r in records:
        kind = r.get("kind")
        if kind not in HEADLINES:
            raise DataError(f"{r['_path']}: kind: must be one of {list(HEADLINES)}, got {kind!r}")
        if kinds.setdefault(r["task"], kind) != kind:
            raise DataError(f"{r['_path']}: task {r['task']} is {kind} here but {kinds[r['task']]} in another score file")
    order = [t.name for t in SUITES.get(version, ())]
    return sorted(kinds.items(), key=lambda tk: (order.index(tk[0]) if tk[0] in order else len(order), tk[0]))


def entry_name(record: dict) -> str:
    return record["method"] if record.get("source") == "built-in" else f"{record['method']} (submitted)"


def leaderboard_table(records: list[dict], version: str) -> tuple[list[str], list[list[str]], list[str]]:
    """(header, rows, notes) of the headline table."""
    from uwbench.bench.harness.report import fmt_spread, fmt_value

    versions = sorted({r["suite_version"] for r in records})
    if versions != [version]:
        raise DataError(f"scores of {', '.join(versions)} read; a leaderboard compares one suite version ({version}): "
                        "keep other versions' scores in another folder")
    columns = _columns(records, version)
    from uwbench.bench.harness.suite import SUITE_METHODS

    # The built-ins in the suite's order, then the submissions by name.
    labels = sorted(dict.fromkeys(entry_name(r) for r in records),
                    key=lambda n: (SUITE_METHODS.index(n) if n in SUITE_METHODS else len(SUITE_METHODS), n))
    by_cell: dict[tuple[str, str], list[dict]] = {}
    for r in records:
        by_cell.setdefault((entry_name(r), r["task"]), []).append(r)
    header = ["method", *[f"{task} ({HEADLINES[kind][2]})" for task, kind in columns]]
    rows, notes = [], []
    for name in labels:
        row = [name]
        for task, kind in columns:
            recs = by_cell.get((name, task), [])
            finite = [v for v in (headline_value(r["rows"], kind) for r in recs) if v is not None]
            if not recs:
                row.append("")
            elif not finite:
                why = recs[0].get("reason") or "no headline metric in its rows"
                # A MethodError is the method declining data it does not model or cannot support (one camera, glass,
                # a degenerate solve it detects): its reason, not a failed fit.
                row.append("declined" if why.startswith("MethodError") else "failed")
                notes.append(f"{name} on {task}: {why}")
            elif len(recs) > 1:
                row.append(fmt_spread(finite))
                if len(finite) < len(recs):
                    notes.append(f"{name} on {task}: {len(recs) - len(finite)} of {len(recs)} seeds did not converge")
            else:
                row.append(fmt_value(finite[0]))
        rows.append(row)
    return header, rows, notes


def write_leaderboard(results: str | Path, out: str | Path, version: str | None = None) -> Path:
    """Write OUT/leaderboard.md, leaderboard.csv and provenance.json from the scores under RESULTS; returns the .md."""
    import pandas as pd

    from uwbench.bench.harness.provenance import git_state, versions
    from uwbench.bench.harness.report import write_text
    from uwbench.bench.harness.suite import SUITE_VERSION, suite_tasks

    records = load_scores(results)
    version = version or SUITE_VERSION
    header, rows, notes = leaderboard_table(records, version)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# Leaderboard: {version}", "",
             f"Scores read from {len(records)} score files. One row per method (built-in) or submission; one column per task, "
             "its headline metric:", ""]
    for kind, (_, _, _, what) in HEADLINES.items():
        lines.append(f"- {kind} task: {what}")
    described = {t.name: t for t in suite_tasks(version)}
    lines += ["", f"Tasks ({version}'s, frozen, where listed there):", ""]
    for task, kind in _columns(records, version):
        t = described.get(task)
        lines.append(f"- `{task}`: {kind}" + (f", {t.port}; {t.condition} imaging, scale {t.scale:g}, scene seed "
                                             f"{'the preset' + chr(39) + 's' if t.seed is None else t.seed}" if t else
                                             " (not a task of this suite version)"))
    lines += ["", "Every calibration is scored the same way (`uwbench score`): each view's board pose re-estimated with the "
              "submitted cameras fixed; the priors a method is given are the bundle's (glass thickness and indices as a "
              "housing datasheet states them; never the port's d0 or normal). A random method over several seeds shows "
              "median [interval of the median].", ""]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "|".join("---" for _ in header) + "|")
    lines += ["| " + " | ".join(c or "—" for c in r) + " |" for r in rows]
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    md = out / "leaderboard.md"
    write_text(md, "\n".join(lines) + "\n")
    long = [{"task": r["task"], "entry": r["method"], "source": r.get("source", ""), "ga_seed": r.get("ga_seed"), **row}
            for r in records for row in r["rows"]]
    csv = out / "leaderboard.csv"
    tmp = csv.with_name(csv.name + ".tmp")
    pd.DataFrame(long).to_csv(tmp, index=False)
    tmp.replace(csv)
    commit, dirty = git_state()
    atomic_write_json(out / "provenance.json", {
        "suite_version": version, "git_commit": commit, "git_dirty": dirty, "versions": versions(),
        "scores": {str(r["_path"].relative_to(Path(results))): sha256_file(r["_path"]) for r in records},
    })
    return md
