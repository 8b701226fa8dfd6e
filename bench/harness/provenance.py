"""provenance.json (``uwbench.provenance/1``): what produced a report, written beside every one.

One record per run (``uwbench run``, ``uwbench sweep``, the gate's baseline): git SHA and dirty flag,
the versions of every library the numbers depend on (the methods' own record plus pandas, Mitsuba,
drjit, the variant and the kernels' ISA), the machine, the wall time, every scene's setup and seed,
and the metric and split definitions.
"""

from __future__ import annotations

import os
import platform
import subprocess
import time
from pathlib import Path

SCHEMA = "uwbench.provenance/1"


def git_state(checkout: str | Path | None = None) -> tuple[str, bool | None]:
    """(HEAD's SHA, uncommitted changes present) of the checkout this code runs from (or ``checkout``).

    The committed reports/ folder is left out of the check: a run rewrites its own reports there
    before it records its provenance, and that is not a change to what produced them.
    """
    here = Path(checkout) if checkout is not None else Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=here).stdout.strip()
        status = ["git", "status", "--porcelain", "--", ":/", ":(top,exclude)reports"]
        dirty = bool(subprocess.run(status, capture_output=True, text=True, check=True, cwd=here).stdout.strip())
    except (subprocess.CalledProcessError, FileNotFoundError):
        return "unknown (not a git checkout)", None
    return sha, dirty


def versions() -> dict:
    import pandas as pd

    from uwbench.methods.versions import versions as method_versions
    from uwbench.scenes.render import mitsuba_versions

    return {**method_versions(), "pandas": pd.__version__, **mitsuba_versions()}


def provenance(experiment: str, started: float, setups: dict) -> dict:
    from uwbench.bench.harness.metrics import METRICS, SPLITS

    sha, dirty = git_state()
    return {
        "schema": SCHEMA, "experiment": experiment, "git_sha": sha, "git_dirty": dirty,
        "versions": versions(),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        "wall_s": time.perf_counter() - started, "setups": setups,
        "metric_definitions": {k: {"unit": u, "definition": d} for k, (u, d) in METRICS.items()},
        "split_definitions": SPLITS,
    }


def setup_record(spec, cap: Path) -> dict:
    """One scene's setup as provenance records it: seed, cameras and ports, views, board, render mode."""
    return {
        "scene": spec.name, "capture": str(cap), "seed": spec.seed,
        "cameras": [{"name": c.name, "image_size": list(c.image_size), "tilt_deg": c.tilt_deg,
                     "port": None if c.port is None else c.port.to_dict()} for c in spec.cameras],
        "views": {"water": spec.views.water, "air": spec.views.air, "distance_mm": list(spec.views.distance_mm)},
        "board": {"cols": spec.board.cols, "rows": spec.board.rows, "square_mm": spec.board.square_mm},
        "render": {"mode": spec.render.mode, "noise": spec.render.noise},
    }
