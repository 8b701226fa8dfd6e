"""A sweep's plan: its axes expanded (``grid`` or ``zip``) into tasks, each with a content-hash key.

A task is scene variant x method x options x seed; :func:`plan` validates every variant and option
before anything runs. The key covers what the task's rows depend on (its inputs, the methods' code, the
library versions), so a finished key is never run again.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
from dataclasses import dataclass

from uwbench.bench.harness.sweep_crlb import BOUND_MODEL, bound_setup
from uwbench.bench.harness.sweep_file import TRUTH, Axis, Sweep, SweepError, check_option, method_options, set_path

# Bump when the rows a task writes change meaning or columns: old result files then no longer match.
ROW_REVISION = 2


@dataclass
class Task:
    key: str
    method: str
    options: dict
    seed: int
    axis_values: dict  # axis key -> the value (None where the axis does not apply to this method)
    scene: str  # the variant's name
    spec: object  # scenes.spec.SceneSpec of the variant
    source: str
    corner_px: float = 0.0
    image_gray: float = 0.0
    render_spec: object = None  # source render: the spec that is rendered (the variant with the base priors)
    capture: str | None = None  # filled by prepare_inputs
    obs_path: str | None = None
    views_file: str | None = None  # synthetic: the cache file of the spec's exact views (prepare_inputs)
    # synthetic: what the task's Cramér-Rao bound is of (sweep_crlb.bound_setup); None: no bound (render)
    bound_setup: dict | None = None
    crlb: dict | None = None  # {(metric, camera): the bound's sigma}, filled by prepare_inputs (sweep_crlb)


def _variant(sweep: Sweep, edits: dict, unedited) -> tuple[object, object]:
    """(the variant's SceneSpec, the spec to render) for spec edits {dotted key: value}."""
    from uwbench.scenes.spec import ScaleError, SpecError, parse_spec, scaled

    data = copy.deepcopy(sweep.scene_data)
    what = ", ".join(f"{k} = {json.dumps(v)}" for k, v in edits.items())
    where = f"{sweep.path}: axes {what}"
    for k, v in edits.items():
        set_path(data, k, v, where)
    try:
        spec = scaled(parse_spec(data, sweep.scene_source), sweep.scale)
    except ScaleError as exc:
        raise SweepError(f"{sweep.path}: scale: {exc}") from None
    except SpecError as exc:
        raise SweepError(f"{where}: {exc}") from None
    if not edits:
        return unedited, unedited
    # Priors change what the methods are told, not the pixels: a prior-mismatch axis renders once.
    render = dataclasses.replace(spec, priors=unedited.priors)
    same_pixels = dataclasses.replace(render, name=unedited.name).to_dict() == unedited.to_dict()
    return _named(spec), unedited if same_pixels else _named(render)


def _named(spec):
    """The spec named NAME+HASH of its content: variants must not share a capture folder."""
    h = dataclasses.replace(spec, name="").content_hash()[:10]
    return dataclasses.replace(spec, name=f"{spec.name}+{h}")


def _unedited(sweep: Sweep):
    from uwbench.scenes.spec import ScaleError, SpecError, parse_spec, scaled

    try:
        return scaled(parse_spec(copy.deepcopy(sweep.scene_data), sweep.scene_source), sweep.scale)
    except ScaleError as exc:
        raise SweepError(f"{sweep.path}: scale: {exc}") from None
    except SpecError as exc:
        raise SweepError(f"{sweep.path}: scene {sweep.scene}: {exc}") from None


def _combinations(sweep: Sweep) -> list[dict]:
    if not sweep.axes:
        return [{}]
    if sweep.mode == "grid":
        return [dict(zip([a.key for a in sweep.axes], vals)) for vals in itertools.product(*[a.values for a in sweep.axes])]
    n = max(len(a.values) for a in sweep.axes)
    return [{a.key: a.values[i] if len(a.values) > 1 else a.values[0] for a in sweep.axes} for i in range(n)]


def _applies(axis: Axis, method: str) -> bool:
    if axis.kind != "method":
        return True
    if axis.method == "all":
        return axis.option in method_options(method)
    return axis.method == method


def _key_base() -> dict:
    """What every task's result depends on besides its own inputs: the methods' code, the bound's code (its
    crlb column), the libraries."""
    from uwbench.bench.harness import crlb, sweep_crlb
    from uwbench.bench.harness.pipeline import methods_code_hash
    from uwbench.core.cache import code_fingerprint
    from uwbench.methods.versions import versions

    bound_code = code_fingerprint([crlb.__file__, sweep_crlb.__file__])
    return {"rows": ROW_REVISION, "code": methods_code_hash(), "bound_code": bound_code, "versions": versions()}


def _task_key(base: dict, payload: dict) -> str:
    return hashlib.sha256(json.dumps({**base, **payload}, sort_keys=True, default=str).encode()).hexdigest()[:32]


def plan(sweep: Sweep, max_tasks: int | None = None) -> list[Task]:
    """Every task of the sweep, validated (a bad variant or option raises before anything runs).

    A sweep of more than ``max_tasks`` tasks (default sweep_file.MAX_TASKS) is refused first, from its
    axes' lengths, before any variant is built."""
    sweep.check_size(max_tasks)
    by_key = {a.key: a for a in sweep.axes}
    variants: dict[str, tuple] = {}
    render_keys: dict[str, str] = {}
    tasks: dict[str, Task] = {}
    base = _key_base()
    unedited = _unedited(sweep)
    from uwbench.methods import plugin_fingerprint

    plugin_code = {m: None if m == TRUTH else plugin_fingerprint(m) for m in sweep.methods}  # a plugin's own code; None: built-in

    if sweep.source == "render":
        from uwbench.bench.rig.detect import detector_revision
        from uwbench.scenes.capture import cache_key as capture_key
    combos = _combinations(sweep)

    def spec_edits(combo):
        return {k: v for k, v in combo.items() if by_key[k].kind == "spec"}

    for combo in combos:  # every scene variant first: a bad spec value is reported before any option
        vkey = json.dumps(spec_edits(combo), sort_keys=True)
        if vkey not in variants:
            variants[vkey] = _variant(sweep, spec_edits(combo), unedited)
    for combo in combos:
        # The bound is of refractive_ba's model with refractive_ba's options at this combination.
        # (its defaults when the sweep does not run it: then no option of the sweep is refractive_ba's).
        ba_opts = None if sweep.source != "synthetic" else check_option(
            BOUND_MODEL, _given(sweep, by_key, combo, BOUND_MODEL) if BOUND_MODEL in sweep.methods else {}, sweep.path)
        for method in sweep.methods:
            values = {k: (v if _applies(by_key[k], method) else None) for k, v in combo.items()}
            spec, render = variants[json.dumps(spec_edits(combo), sort_keys=True)]
            given = _given(sweep, by_key, combo, method)
            noise = {a.option: float(combo[k]) for k, a in by_key.items() if a.kind == "noise"}
            for seed in sweep.seeds:
                g = dict(given)
                if "seed" in method_options(method) and "seed" not in g:
                    g["seed"] = seed  # the task seed also seeds a stochastic method (sun_ga's GA)
                where = f"{sweep.path}: {method} with " + (", ".join(f"{k} = {json.dumps(v)}" for k, v in combo.items()) or "no axes")
                opts = check_option(method, g, where)
                _check_held_out(method, opts, spec, where)
                payload = {"source": sweep.source, "spec": spec.to_dict(), "method": method, "options": opts, "seed": seed,
                           "corner_px": noise.get("corner_px", 0.0), "image_gray": noise.get("image_gray", 0.0)}
                if plugin_code[method] is not None:
                    payload["plugin_code"] = plugin_code[method]  # an edited plugin's tasks run again
                if sweep.source == "render":
                    if render.name not in render_keys:
                        render_keys[render.name] = capture_key(render)
                    payload["capture_key"] = render_keys[render.name]
                    payload["detector"] = detector_revision()
                key = _task_key(base, payload)
                if key in tasks:
                    continue  # an axis this method ignores (another method's option): one task, not one per value
                tasks[key] = Task(key, method, opts, seed, values, spec.name, spec, sweep.source,
                                  noise.get("corner_px", 0.0), noise.get("image_gray", 0.0),
                                  render if sweep.source == "render" else None,
                                  bound_setup=None if ba_opts is None else bound_setup(method, opts, ba_opts, spec))
    return list(tasks.values())


def _given(sweep: Sweep, by_key: dict, combo: dict, method: str) -> dict:
    """The options a method is given at one combination: [options] (``all``, then its own), then its axes."""
    given = {}
    for m in ("all", method):
        for opt, v in sweep.options.get(m, {}).items():
            if opt in method_options(method):
                given[opt] = v
    for k, v in combo.items():
        a = by_key[k]
        if a.kind == "method" and _applies(a, method):
            given[a.option] = v
    return given


def _check_held_out(method: str, opts: dict, spec, where: str) -> None:
    from uwbench.methods.entry import held_out_indices
    from uwbench.methods.errors import OptionError

    n = spec.views.air if opts.get("set") == "air" else spec.views.water
    try:
        held_out_indices(opts["held_out"], n)
    except OptionError as exc:
        raise SweepError(f"{where}: {exc}") from None
