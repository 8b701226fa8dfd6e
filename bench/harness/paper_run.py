"""The ``paper`` experiment: every table and figure of the seed papers under each imaging condition.

:func:`paper` runs :func:`paper_condition` per condition, while a background thread renders and
detects the captures still to come.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
from pathlib import Path

from uwbench.bench.harness.experiment_context import QUICK, Context, PaperSettings
from uwbench.bench.harness.paper_liu import liu_fig6, liu_fig8, liu_table1
from uwbench.bench.harness.paper_liu_table4 import liu_table4
from uwbench.bench.harness.paper_sun import sun_table7, sun_tables
from uwbench.bench.harness.pipeline import (
    _heldout_spec,
    prepare,
    scene,
)
from uwbench.bench.harness.pipeline import preset_spec as _spec

# The paper's scenes: (preset, with its held-out capture), in the order the tables need them:
# Sun's Tables 3/4/6 the first, his Table 7 the second too, Liu's tables the third.
PAPER_SCENES = (("sun2024", True), ("sun2024-tilted", True), ("liu2022-sim", False))


def paper_spec(name: str, condition: str, settings: PaperSettings):
    """A paper scene at the settings' size (its sphere bar reduced to settings.sphere_postures when set)."""
    spec = _spec(name, scale=settings.scale, condition=condition)
    if settings.sphere_postures and spec.sphere_bar is not None:
        spec = dataclasses.replace(spec, name=f"{spec.name}-postures{settings.sphere_postures}",
                                   sphere_bar=dataclasses.replace(spec.sphere_bar, postures=settings.sphere_postures))
    return spec


def paper_captures(root: Path, condition: str, scenes=PAPER_SCENES, settings: PaperSettings | None = None) -> None:
    """Render and detect ``scenes`` of the paper under ``condition`` (what paper_condition's scene
    calls then find in the cache), without progress bars: the background work of :func:`paper`."""
    for name, heldout in scenes:
        spec = paper_spec(name, condition, settings or PaperSettings())
        prepare(spec, root, progress=False)
        if heldout:
            prepare(_heldout_spec(spec), root, progress=False)


def paper_condition(ctx: Context) -> dict:
    """Every table and figure of the papers under ``ctx.condition``, into ``ctx.out``.

    Each scene is asked for just before the first table that needs it: if :func:`paper`'s
    background thread is rendering it, scene() waits for that render (scenes.capture's lock) and
    takes it from the cache.
    """
    cond = ctx.condition

    def ask(name, heldout):
        if ctx.before_scenes is not None:
            ctx.before_scenes()
        return scene(ctx, paper_spec(name, cond, ctx.settings), heldout=heldout)

    sun = ask(*PAPER_SCENES[0])
    if ctx.on_scenes_ready is not None:
        ctx.on_scenes_ready()
    sun_tables(ctx, sun)
    t7 = sun_table7(ctx, sun, ask(*PAPER_SCENES[1]))
    liu = ask(*PAPER_SCENES[2])
    t1 = liu_table1(ctx, liu)
    # Figs. 6 and 8 use synthetic corners and points (no images): the same under every condition, so run once.
    f6 = liu_fig6(ctx, liu, seeds=ctx.settings.fig6_seeds, sigmas=ctx.settings.fig6_sigmas) if cond == "clean" else None
    f8 = liu_fig8(ctx) if cond == "clean" else None
    t4 = liu_table4(ctx, liu)
    return {"table7": t7, "table1": t1, "fig6": f6, "fig8": f8, "table4": t4}


def condition_out(out: Path, condition: str) -> Path:
    """Where a condition's files go: clean at the top of the report folder, the others in a subfolder."""
    return out if condition == "clean" else out / condition


def paper(ctx: Context) -> dict:
    """The papers' tables under each of ``ctx.conditions`` (clean and tank by default): {condition: results}.

    Once the first condition's first scene is ready, a background thread renders and detects the
    rest, in the order the tables need them: the first condition's other scenes, then every later
    condition's. It takes the cores the calibrations leave idle (between batches, during
    serial scoring and figures), and a condition never waits for captures it does not need yet.
    Renders never overlap each other (scenes.capture's lock), nor detections of one capture
    (bench.rig.detect's); every result is the same as in sequence. A failure in the thread stops the
    run the next time a condition asks for captures; one the main thread no longer waited for (it
    rendered that capture itself, where the thread had stopped) is logged at the end.
    """
    import threading

    results = {}
    work = [(ctx.conditions[0], PAPER_SCENES[1:])] + [(cond, PAPER_SCENES) for cond in ctx.conditions[1:]]
    background: dict = {}

    def render_ahead():
        try:
            for cond, scenes in work:
                paper_captures(ctx.root, cond, scenes, ctx.settings)
        except BaseException as exc:  # noqa: BLE001 - raised in the main thread when it next asks for captures
            background["error"] = exc

    def start_background():
        if "thread" not in background:
            if ctx.progress:
                what = ", ".join(f"{cond} {'+'.join(n for n, _ in scenes)}" for cond, scenes in work)
                print(f"paper: rendering the captures still to come ({what}) in the background while "
                      f"{ctx.conditions[0]} calibrates", file=sys.stderr)
            background["thread"] = threading.Thread(target=render_ahead, name="uwbench-paper-captures", daemon=True)
            background["thread"].start()

    def raise_background_error():
        if "error" in background:
            raise background["error"]

    for i, cond in enumerate(ctx.conditions):
        c = dataclasses.replace(ctx, out=condition_out(ctx.out, cond), condition=cond,
                                on_scenes_ready=start_background if i == 0 else None, before_scenes=raise_background_error)
        c.out.mkdir(parents=True, exist_ok=True)
        results[cond] = paper_condition(c)
    if "thread" in background:
        background["thread"].join()
        if "error" in background:
            exc = background["error"]
            logging.getLogger("uwbench.paper").warning(
                "the background render failed (%s: %s); the main thread rendered what it needed itself", type(exc).__name__, exc)
    return results


def paper_quick(ctx: Context) -> dict:
    """The paper's tables on small images with short GA runs (experiment_context.QUICK), clean condition
    only: what CI regenerates under a second configuration to check that every printed number holds."""
    ctx = dataclasses.replace(ctx, settings=QUICK, conditions=("clean",))
    return paper(ctx)
