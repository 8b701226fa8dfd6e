"""Sweeps: ``uwbench sweep SWEEP.toml`` — every method over any scene key, method option or noise level.

A sweep file (docs/formats.md#sweep-files) names a scene, methods, seeds and ``[axes]``. The
plan (:func:`plan`) expands the axes (``grid`` or ``zip``) into tasks — scene variant × method ×
options × seed — and validates everything before anything runs: a spec axis edits the scene's
TOML data by its dotted path and re-parses it through scenes.spec, so a bad value gets the spec's
own error naming the field; a method option goes through the method's own Option checks.

Each task has a content-hash key. :func:`run_task` (on a Dask worker, or in-process) writes the
task's tidy rows atomically to ``DIR/results/KEY.parquet``; a finished key is never run again, so
a killed sweep resumes with every task's rows exactly once. A task that fails records
``converged = false`` and its reason; it never stops the sweep.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import io
import itertools
import json
import logging
import math
import re
import shutil
import time
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from uwbench.core.errors import DataError

if TYPE_CHECKING:
    # A worker's tasks make their rows as records and write them with pyarrow: pandas (~0.25 s of
    # every worker's start) is imported only by the client's reading, summary and figures.
    import pandas as pd

log = logging.getLogger("uwbench.sweep")

SWEEP_SCHEMA = "uwbench.sweep/1"
# Bump when the rows a task writes change meaning or columns: old result files then no longer match.
ROW_REVISION = 1
BUILTIN_DIR = Path(str(resources.files("uwbench.bench.harness") / "sweeps"))
SOURCES = ("synthetic", "render")
MODES = ("grid", "zip")
NOISE_KEYS = {
    "corner_px": ("synthetic", "i.i.d. Gaussian noise (px, per coordinate) added to the exact corner projections"),
    "image_gray": ("render", "i.i.d. Gaussian noise (8-bit grey levels) added to the rendered images before detection"),
}
# Calibrators of one camera: on a stereo scene they get the first camera's observations (as the
# paper's Liu Fig. 6 ran sun_ga on the left camera), rather than failing every task.
MONOCULAR = ("sun_ga",)
TRUTH = "truth"
# Spec keys that give the same quantity another way: setting one drops the others, so an axis
# "cameras[0].port.tilt_deg" works on a preset that states its port normal.
ALTERNATIVES = {
    "tilt_deg": ("normal",), "tilt_azimuth_deg": ("normal",), "normal": ("tilt_deg", "tilt_azimuth_deg"),
    "fx": ("hfov_deg",), "hfov_deg": ("fx",),
    "distance_mm": ("distance_levels_mm",), "distance_levels_mm": ("distance_mm",),
    "rig_from_camera": ("camera_from_rig",), "camera_from_rig": ("rig_from_camera",),
}
FILE_KEYS = {"name", "description", "scene", "scale", "methods", "seeds", "mode", "source", "axes", "options"}
# The figures: (file stem, title, metric, set, split); cameras are averaged.
FIGURES = [
    ("held_out_reprojection", "held-out re-projection (px, mean ‖e‖)", "reprojection_px", "water", "held_out"),
    ("normal_error", "port normal error (deg)", "normal_angle_deg", "-", "-"),
    ("d0_error", "d0 error (mm, estimated − true)", "d0_error_mm", "-", "-"),
    ("baseline_error", "stereo baseline error (mm, estimated − true)", "baseline_error_mm", "-", "-"),
]
# Metrics named like this get a figure too when a method reports them (the sphere-bar target).
EXTRA_FIGURE_PATTERN = re.compile(r"sphere|spacing")
_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[(?:\d+|\*)\])*)")


class SweepError(DataError):
    """A sweep file that cannot run; the message names the file, the key and the fix."""


# --------------------------------------------------------------------------- the sweep file


@dataclass(frozen=True)
class Axis:
    key: str
    values: tuple
    kind: str  # "spec" | "method" | "noise"
    method: str | None = None  # kind "method": the method, or "all"
    option: str | None = None  # kind "method": the option; kind "noise": corner_px | image_gray


@dataclass
class Sweep:
    name: str
    description: str
    scene: str
    scene_data: dict
    scene_source: str
    scale: float
    methods: list[str]
    seeds: list[int]
    mode: str
    source: str
    axes: list[Axis]
    options: dict[str, dict]
    path: str
    text: str = field(repr=False, default="")

    def definition(self) -> dict:
        """What the sweep is, as plain data (DIR/sweep.json; a --resume must find the same)."""
        return {"schema": SWEEP_SCHEMA, "name": self.name, "description": self.description, "scene": self.scene,
                "scene_data": self.scene_data, "scale": self.scale, "methods": self.methods, "seeds": self.seeds,
                "mode": self.mode, "source": self.source, "axes": {a.key: list(a.values) for a in self.axes},
                "options": self.options}


def builtin_names() -> list[str]:
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def builtin_summary(name: str) -> str:
    data = tomllib.loads((BUILTIN_DIR / f"{name}.toml").read_text())
    return str(data.get("description", ""))


def resolve_sweep_path(path_or_name: str | Path) -> Path | None:
    """The sweep file of a path or a built-in name; None when it is neither."""
    p = Path(path_or_name)
    if p.is_file():
        return p
    if p.suffix != ".toml" and (BUILTIN_DIR / f"{path_or_name}.toml").is_file():
        return BUILTIN_DIR / f"{path_or_name}.toml"
    return None


def _scene_data(scene: str, base_dir: Path, where: str) -> tuple[dict, str]:
    """The raw TOML data of a preset or a spec file: axes edit this, then scenes.spec parses it."""
    from uwbench.scenes.spec import PRESET_DIR, preset_names

    p = Path(scene)
    if p.suffix == ".toml" or "/" in scene:
        p = p if p.is_absolute() else base_dir / p
        if not p.is_file():
            raise SweepError(f"{where}: scene {scene!r}: no such spec file ({p}); give a preset "
                             f"({', '.join(preset_names())}) or a spec path relative to the sweep file")
        source = str(p)
    else:
        p = PRESET_DIR / f"{scene}.toml"
        if not p.is_file():
            raise SweepError(f"{where}: scene {scene!r} is neither a preset ({', '.join(preset_names())}) nor a .toml spec path")
        source = f"preset {scene}"
    try:
        return tomllib.loads(p.read_bytes().decode("utf-8")), source
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SweepError(f"{where}: scene {source}: not a valid TOML spec ({exc})") from None


def _all_methods() -> list[str]:
    from uwbench import methods

    return methods.available() + [TRUTH]


def _method_options(method: str) -> dict:
    """The declared options of a method (the truth pseudo-method takes only held_out)."""
    from uwbench.methods.entry import COMMON_OPTIONS

    if method == TRUTH:
        return dict(COMMON_OPTIONS)
    from uwbench import methods

    return dict(methods.get(method).calibrate.OPTIONS)


def load_sweep(path_or_name: str | Path) -> Sweep:
    """Read and check a sweep file (or a built-in, by name); every problem names its key."""
    p = resolve_sweep_path(path_or_name)
    if p is None:
        raise SweepError(f"{path_or_name}: no such sweep file or built-in sweep; built-ins: {', '.join(builtin_names())}")
    where = str(p)
    try:
        text = p.read_bytes().decode("utf-8")
        data = tomllib.loads(text)
    except UnicodeDecodeError:
        raise SweepError(f"{where}: not a UTF-8 text file; a sweep is a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{where}: not valid TOML: {exc}") from None
    unknown = sorted(set(data) - FILE_KEYS)
    if unknown:
        raise SweepError(f"{where}: unknown key(s) {unknown}; allowed keys are {sorted(FILE_KEYS)}")
    from uwbench.scenes.spec import SpecError, check_scene_name

    name = data.get("name", p.stem)
    try:
        check_scene_name(name, f"{where}: name")
    except SpecError as exc:
        raise SweepError(str(exc)) from None
    description = data.get("description", "")
    if not isinstance(description, str):
        raise SweepError(f"{where}: description: must be a string (got {description!r:.60})")
    scene = data.get("scene")
    if not isinstance(scene, str) or not scene:
        raise SweepError(f"{where}: scene: required, a preset name or a spec .toml path")
    scene_data, scene_source = _scene_data(scene, p.parent, where)
    scale = data.get("scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale <= 0:
        raise SweepError(f"{where}: scale: must be a positive resolution factor such as 0.5 (got {scale!r})")
    everything = _all_methods()
    meths = data.get("methods", everything)
    if not isinstance(meths, list) or not meths or not all(isinstance(m, str) for m in meths):
        raise SweepError(f"{where}: methods: must be a non-empty list of method names (got {meths!r:.80})")
    bad = [m for m in meths if m not in everything]
    if bad:
        raise SweepError(f"{where}: methods: unknown {bad}; methods are {everything}")
    if len(set(meths)) != len(meths):
        raise SweepError(f"{where}: methods: {meths} names a method twice; give each once")
    seeds = data.get("seeds", 1)
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        if not 1 <= seeds <= 10_000:
            raise SweepError(f"{where}: seeds: a count must be 1..10000 (got {seeds})")
        seeds = list(range(seeds))
    elif not (isinstance(seeds, list) and seeds and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)):
        raise SweepError(f"{where}: seeds: must be a count (5) or a list of non-negative integers ([0, 1, 2]) (got {seeds!r:.80})")
    elif len(set(seeds)) != len(seeds):
        raise SweepError(f"{where}: seeds: {seeds} repeats a seed; each seed would give the same rows twice")
    mode = data.get("mode", "grid")
    if mode not in MODES:
        raise SweepError(f"{where}: mode: must be one of {list(MODES)} (got {mode!r})")
    source = data.get("source", "synthetic")
    if source not in SOURCES:
        raise SweepError(f"{where}: source: must be one of {list(SOURCES)} (got {source!r})")
    axes_raw = data.get("axes", {})
    if not isinstance(axes_raw, dict):
        raise SweepError(f"{where}: axes: must be a table of KEY = [values]")
    axes = [_parse_axis(k, v, where, meths, source) for k, v in axes_raw.items()]
    if mode == "zip":
        lengths = {a.key: len(a.values) for a in axes if len(a.values) > 1}
        if len(set(lengths.values())) > 1:
            raise SweepError(f"{where}: mode = \"zip\": the axes must have equal lengths (or one value, which "
                             f"applies to every task); got {lengths}")
    options = _parse_fixed_options(data.get("options", {}), where, meths)
    return Sweep(name, description, scene, scene_data, scene_source, float(scale), meths, seeds, mode, source, axes,
                 options, where, text)


def _parse_axis(key, values, where: str, meths: list[str], source: str) -> Axis:
    w = f"{where}: axes.{json.dumps(key)}"
    if not isinstance(values, list) or not values:
        raise SweepError(f"{w}: must be a non-empty list of values (got {values!r:.80})")
    if any(isinstance(v, dict) for v in values):
        raise SweepError(f"{w}: values must be numbers, strings, booleans or lists, not tables")
    if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
        raise SweepError(f"{w}: {values!r:.80} repeats a value; each value would run the same tasks twice")
    values = tuple(values)
    head = key.split(".", 1)[0]
    if head == "noise":
        what = key[len("noise."):]
        if what not in NOISE_KEYS:
            raise SweepError(f"{w}: unknown noise key; noise keys are {['noise.' + k for k in NOISE_KEYS]}")
        needs = NOISE_KEYS[what][0]
        if source != needs:
            raise SweepError(f"{w}: applies to source = \"{needs}\" ({NOISE_KEYS[what][1]}); this sweep's source is \"{source}\"")
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise SweepError(f"{w}: {v!r} is not a noise level; give finite numbers >= 0")
        return Axis(key, values, "noise", option=what)
    if head == "method":
        parts = key.split(".")
        if len(parts) != 3:
            raise SweepError(f"{w}: a method option axis is method.NAME.OPTION (e.g. method.sun_ga.population) "
                             "or method.all.OPTION")
        _, m, opt = parts
        targets = _option_targets(m, opt, w, meths)
        for t in targets:
            for v in values:
                _check_option(t, {opt: v}, f"{w} = {v!r}")
        return Axis(key, values, "method", method=m, option=opt)
    if head in ("name", "description"):
        raise SweepError(f"{w}: the scene's {head} cannot be swept (each variant is named by its content)")
    _parse_path(key, w)
    return Axis(key, values, "spec")


def _option_targets(m: str, opt: str, w: str, meths: list[str]) -> list[str]:
    """The sweep's methods an option applies to: one method, or every method declaring it (``all``)."""
    if m == "all":
        targets = [t for t in meths if opt in _method_options(t)]
        if not targets:
            raise SweepError(f"{w}: no method of this sweep has an option {opt!r}")
        return targets
    if m not in meths:
        raise SweepError(f"{w}: method {m!r} is not in this sweep's methods {meths}")
    if opt not in _method_options(m):
        raise SweepError(f"{w}: {m} has no option {opt!r}; its options are {sorted(_method_options(m))}")
    return [m]


def _check_option(method: str, given: dict, where: str) -> dict:
    """The method's resolved options for ``given``, through its own checks (OptionError -> SweepError)."""
    from uwbench.methods.entry import resolve_options
    from uwbench.methods.errors import OptionError

    try:
        opts = resolve_options(method, _method_options(method), given)
        if method != TRUTH:
            from uwbench import methods

            check = getattr(methods.get(method), "check_options", None)
            if check is not None:
                check(opts)
    except OptionError as exc:
        raise SweepError(f"{where}: {exc}") from None
    return opts


def _parse_fixed_options(raw, where: str, meths: list[str]) -> dict[str, dict]:
    """[options]: fixed method options by method name, ``all`` for every method that declares them."""
    if not isinstance(raw, dict):
        raise SweepError(f"{where}: options: must be a table of METHOD = {{option = value}} (or all = {{...}})")
    out = {}
    for m, table in raw.items():
        w = f"{where}: options.{m}"
        if not isinstance(table, dict):
            raise SweepError(f"{w}: must be a table {{option = value, ...}}")
        for opt, v in table.items():
            for t in _option_targets(m, opt, w, meths):
                _check_option(t, {opt: v}, f"{w}.{opt} = {v!r}")
        out[m] = dict(table)
    return out


# --------------------------------------------------------------------------- editing the spec data


def _parse_path(key: str, where: str) -> list:
    """'cameras[0].port.tilt_deg' -> ['cameras', 0, 'port', 'tilt_deg'] ('*' for every list item)."""
    out = []
    for part in key.split("."):
        m = _TOKEN.fullmatch(part)
        if not m:
            raise SweepError(f"{where}: {key!r} is not a dotted spec path such as \"cameras[0].port.tilt_deg\" or \"views.water\"")
        out.append(m.group(1))
        out += [int(i) if i != "*" else "*" for i in re.findall(r"\[(\d+|\*)\]", m.group(2))]
    return out


def set_path(data: dict, key: str, value, where: str = "") -> None:
    """Set ``key`` (a dotted path) in the spec data, in place; tables are created as needed."""
    tokens = _parse_path(key, where or key)

    def walk(node, toks, trail):
        tok, rest = toks[0], toks[1:]
        if isinstance(tok, str) and tok != "*":
            if not isinstance(node, dict):
                raise SweepError(f"{where}: {trail or 'the spec'} is not a table, so it has no key {tok!r}")
            if not rest:
                for alt in ALTERNATIVES.get(tok, ()):
                    if alt in node and alt == "normal" and tok in ("tilt_deg", "tilt_azimuth_deg"):
                        n = np.asarray(node.pop("normal"), float)
                        n = n / np.linalg.norm(n)
                        node.setdefault("tilt_deg", math.degrees(math.acos(min(1.0, n[2]))))
                        node.setdefault("tilt_azimuth_deg", math.degrees(math.atan2(n[1], n[0])))
                    node.pop(alt, None)
                node[tok] = copy.deepcopy(value)
                return
            into_list = isinstance(rest[0], int) or rest[0] == "*"
            if tok not in node:
                if into_list:
                    raise SweepError(f"{where}: the spec has no list {trail + tok!r}")
                node[tok] = {}
            walk(node[tok], rest, f"{trail}{tok}" if into_list else f"{trail}{tok}.")
        else:
            if not isinstance(node, list):
                raise SweepError(f"{where}: {trail} is not a list, so it has no item [{tok}]")
            idx = range(len(node)) if tok == "*" else [tok]
            for i in idx:
                if i >= len(node):
                    raise SweepError(f"{where}: {trail}[{i}] does not exist: the scene has {len(node)} (indices 0..{len(node) - 1})")
                if not rest:
                    node[i] = copy.deepcopy(value)
                else:
                    walk(node[i], rest, f"{trail}[{i}].")

    walk(data, tokens, "")


# --------------------------------------------------------------------------- the plan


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
        return axis.option in _method_options(method)
    return axis.method == method


def _key_base() -> dict:
    """What every task's result depends on besides its own inputs: the methods' code, the libraries."""
    from uwbench.bench.harness.pipeline import methods_code_hash
    from uwbench.methods.versions import versions

    return {"rows": ROW_REVISION, "code": methods_code_hash(), "versions": versions()}


def _task_key(base: dict, payload: dict) -> str:
    return hashlib.sha256(json.dumps({**base, **payload}, sort_keys=True, default=str).encode()).hexdigest()[:32]


def plan(sweep: Sweep) -> list[Task]:
    """Every task of the sweep, validated (a bad variant or option raises before anything runs)."""
    by_key = {a.key: a for a in sweep.axes}
    variants: dict[str, tuple] = {}
    render_keys: dict[str, str] = {}
    tasks: dict[str, Task] = {}
    base = _key_base()
    unedited = _unedited(sweep)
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
        for method in sweep.methods:
            values = {k: (v if _applies(by_key[k], method) else None) for k, v in combo.items()}
            spec, render = variants[json.dumps(spec_edits(combo), sort_keys=True)]
            given = {}
            for m in ("all", method):
                for opt, v in sweep.options.get(m, {}).items():
                    if opt in _method_options(method):
                        given[opt] = v
            for k, v in combo.items():
                a = by_key[k]
                if a.kind == "method" and _applies(a, method):
                    given[a.option] = v
            noise = {a.option: float(combo[k]) for k, a in by_key.items() if a.kind == "noise"}
            for seed in sweep.seeds:
                g = dict(given)
                if "seed" in _method_options(method) and "seed" not in g:
                    g["seed"] = seed  # the task seed also seeds a stochastic method (sun_ga's GA)
                where = f"{sweep.path}: {method} with " + (", ".join(f"{k} = {json.dumps(v)}" for k, v in combo.items()) or "no axes")
                opts = _check_option(method, g, where)
                _check_held_out(method, opts, spec, where)
                payload = {"source": sweep.source, "spec": spec.to_dict(), "method": method, "options": opts, "seed": seed,
                           "corner_px": noise.get("corner_px", 0.0), "image_gray": noise.get("image_gray", 0.0)}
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
                                  render if sweep.source == "render" else None)
    return list(tasks.values())


def _check_held_out(method: str, opts: dict, spec, where: str) -> None:
    from uwbench.methods.entry import held_out_indices
    from uwbench.methods.errors import OptionError

    n = spec.views.air if opts.get("set") == "air" else spec.views.water
    try:
        held_out_indices(opts["held_out"], n)
    except OptionError as exc:
        raise SweepError(f"{where}: {exc}") from None


# --------------------------------------------------------------------------- one task (on a worker)


def axis_dtypes(sweep_axes: list[Axis]) -> dict[str, str]:
    """One column type per axis, the same in every file (the dataset reader needs one schema)."""
    out = {}
    for a in sweep_axes:
        vals = a.values
        if all(isinstance(v, bool) for v in vals):
            out[a.key] = "bool"
        elif all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            out[a.key] = "int64"
        elif all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            out[a.key] = "float64"
        elif all(isinstance(v, str) for v in vals):
            out[a.key] = "string"
        else:
            out[a.key] = "json"  # lists (a distance range): stored as their JSON text
    return out


def _arrow_schema(dtypes: dict[str, str]):
    import pyarrow as pa

    fixed = [("task", pa.string()), ("scene", pa.string()), ("method", pa.string()), ("metric", pa.string()),
             ("value", pa.float64()), ("unit", pa.string()), ("set", pa.string()), ("split", pa.string()),
             ("camera", pa.string()), ("seed", pa.int64()), ("runtime_s", pa.float64()), ("converged", pa.bool_()),
             ("reason", pa.string())]
    kinds = {"bool": pa.bool_(), "int64": pa.int64(), "float64": pa.float64(), "string": pa.string(), "json": pa.string()}
    return pa.schema(fixed + [(k, kinds[t]) for k, t in dtypes.items()])


def _task_inputs(task: Task) -> tuple[dict, dict, str]:
    """(truth, observations as a dict, where they come from) of a task: the method's view of the scene."""
    if task.source == "synthetic":
        from uwbench.scenes.synthetic import synthetic_capture

        # The spec's exact views are sampled once (prepare_inputs, into the cache folder) and read once
        # per process (scenes.synthetic); the noise is drawn per task.
        truth, obs = synthetic_capture(task.spec, task.corner_px, seed=task.seed, views_file=task.views_file)
        source = "synthetic"
    else:
        truth = json.loads((Path(task.capture) / "truth.json").read_text())
        obs = json.loads(Path(task.obs_path).read_text())
        obs["priors"] = task.spec.priors.to_dict()  # the variant's beliefs; the pixels are the base's
        source = str(task.obs_path)
    if task.method in MONOCULAR and len(obs["cameras"]) > 1:
        from uwbench.bench.harness.pipeline import camera_subset

        obs = camera_subset(obs, obs["cameras"][0]["name"])
        source += f" ({obs['cameras'][0]['name']} only)"
    return truth, obs, source


def _cached_calibrations(task: Task, calibrations: str | None) -> bool:
    # Through the calibration cache (bench.harness.pipeline): a task that is also one of an experiment's
    # calibrations (the paper's Fig. 6 and Table 4 at zero noise) runs once for both.
    return calibrations is not None and task.source == "render"


def _calibrate_and_score(task: Task, calibrations: str | None = None) -> tuple[list[dict], object]:
    from uwbench.bench.harness.metrics import score_rows
    from uwbench.bench.harness.oracle import truth_calibration
    from uwbench.methods.entry import held_out_indices
    from uwbench.methods.residuals import compute_residuals

    truth, obs, source = _task_inputs(task)
    if task.method == TRUTH:
        from uwbench.methods.observations import load_observations

        t0 = time.perf_counter()
        o = load_observations(obs)
        calib = truth_calibration(truth)
        calib.held_out = {"water": held_out_indices(task.options["held_out"], len(o.views("water")))}
        calib.residuals = compute_residuals(calib, o)
        calib.runtime_s = time.perf_counter() - t0
    elif _cached_calibrations(task, calibrations):
        from uwbench.bench.harness.pipeline import calibrate_cached_obs
        from uwbench.methods.calibration import Calibration

        calib = Calibration.from_dict(calibrate_cached_obs(task.method, obs, task.options, calibrations, source=source))
    else:
        from uwbench import methods

        calib = methods.get(task.method).calibrate(obs, **task.options)
    return score_rows(calib, obs, truth, scene=task.scene, method=task.method), calib


def _rows_of(task: Task, dtypes: dict[str, str], outcome, t0: float) -> list[dict]:
    """A task's rows from (scored rows, calibration), or one converged = false row for an exception."""
    if isinstance(outcome, Exception):
        msg = str(outcome).strip().splitlines()[-1] if str(outcome).strip() else ""
        return failure_rows(task, dtypes, f"{type(outcome).__name__}: {msg}", time.perf_counter() - t0)
    rows, calib = outcome
    rows = [{k: v for k, v in r.items() if k != "view"} for r in rows if r["view"] == "all"]
    return _with_task_columns(rows, task, dtypes, float(calib.runtime_s), bool(calib.converged), calib.reason or "")


def lockstep_rows(tasks: list[Task], dtypes: dict[str, str], calibrations: str | None = None) -> list[list[dict]]:
    """task_rows of each task of one lockstep method, their calibrations run together
    (calibrate.lockstep: the same calibrations as one by one; through the cache as task_rows's)."""
    from uwbench import methods
    from uwbench.bench.harness.metrics import score_rows
    from uwbench.bench.harness.pipeline import _cached_many
    from uwbench.bench.runtime.executor import job_progress
    from uwbench.methods.calibration import Calibration

    t0 = time.perf_counter()
    method = tasks[0].method
    if any(t.method != method for t in tasks):
        raise ValueError("lockstep_rows: the tasks of one batch share their method")
    inputs: list = []
    for t in tasks:
        try:
            inputs.append(_task_inputs(t))
        except Exception as exc:  # noqa: BLE001 - a task never kills the sweep: its failure is a row
            inputs.append(exc)
    ready = [i for i, inp in enumerate(inputs) if not isinstance(inp, Exception)]
    calibs: list = [None] * len(tasks)
    cached = [i for i in ready if _cached_calibrations(tasks[i], calibrations)]
    fresh = [i for i in ready if not _cached_calibrations(tasks[i], calibrations)]
    before = 0  # the tasks of the parts run so far: the job's progress bar moves over both parts
    for part, run in ((cached, lambda jobs, p: _cached_many(method, [(o, o, opts, src) for o, opts, src in jobs], calibrations,
                                                             errors="return", progress=p)),
                      (fresh, lambda jobs, p: methods.get(method).calibrate.lockstep([(o, opts) for o, opts, _ in jobs],
                                                                                     errors="return", progress=p))):
        if not part:
            continue

        def share(f, before=before, k=len(part)):  # noqa: B008 - binds this part's size now
            job_progress((before + f * k) / len(tasks))

        before += len(part)
        try:
            got = run([(inputs[i][1], tasks[i].options, inputs[i][2]) for i in part], share)
        except Exception as exc:  # noqa: BLE001 - the batched scoring itself failed: every task of the batch says so
            got = [exc] * len(part)
        for i, c in zip(part, got):
            # A cached calibration is scored as stored (calibration.json), as task_rows scores it.
            calibs[i] = Calibration.from_dict(c) if isinstance(c, dict) else c
    out = []
    for t, inp, c in zip(tasks, inputs, calibs):
        outcome = inp if isinstance(inp, Exception) else c
        if not isinstance(outcome, Exception):
            try:
                outcome = (score_rows(c, inp[1], inp[0], scene=t.scene, method=t.method), c)
            except Exception as exc:  # noqa: BLE001
                outcome = exc
        out.append(_rows_of(t, dtypes, outcome, t0))
    return out


def _with_task_columns(rows: list[dict], task: Task, dtypes: dict[str, str], runtime: float, converged: bool,
                       reason: str) -> list[dict]:
    common = {"task": task.key, "seed": task.seed, "runtime_s": runtime, "converged": converged, "reason": reason}
    for k, t in dtypes.items():
        v = task.axis_values.get(k)
        common[k] = json.dumps(v) if t == "json" and v is not None else v
    return [{**r, **common} for r in rows]


def failure_rows(task: Task, dtypes: dict[str, str], reason: str, runtime: float = math.nan) -> list[dict]:
    """The one row of a task that produced nothing else: converged = 0, with its reason."""
    from uwbench.bench.harness.metrics import METRICS

    row = {"method": task.method, "scene": task.scene, "set": "-", "split": "-", "camera": "all",
           "metric": "converged", "value": 0.0, "unit": METRICS["converged"][0]}
    return _with_task_columns([row], task, dtypes, runtime, False, reason)


def task_rows(task: Task, dtypes: dict[str, str], calibrations: str | None = None) -> list[dict]:
    """The task's tidy rows as records (view 'all' only); a failure of any kind is one converged = false row."""
    t0 = time.perf_counter()
    try:
        outcome = _calibrate_and_score(task, calibrations)
    except Exception as exc:  # noqa: BLE001 - a task never kills the sweep: its failure is a row
        outcome = exc
    return _rows_of(task, dtypes, outcome, t0)


def arrow_column(values: list, arrow_type):
    """A pyarrow array of ``values`` (None: null; NaN floats: null, as pandas' writer stores them) built
    from its buffers: pa.array on any input imports pandas (pyarrow checks for pandas objects), ~0.25 s
    of a worker's start that its tasks need nowhere else. float64, int64, bool and string columns."""
    import pyarrow as pa

    def bits(flags) -> bytes:
        return np.packbits(np.asarray(flags, dtype=bool), bitorder="little").tobytes()

    if pa.types.is_float64(arrow_type):
        data = np.array([math.nan if v is None else v for v in values], dtype=np.float64)
        valid = ~np.isnan(data)
        body = [pa.py_buffer(data.tobytes())]
    else:
        valid = np.array([v is not None for v in values], dtype=bool)
        if pa.types.is_int64(arrow_type):
            body = [pa.py_buffer(np.array([v if v is not None else 0 for v in values], dtype=np.int64).tobytes())]
        elif pa.types.is_boolean(arrow_type):
            body = [pa.py_buffer(bits([bool(v) if v is not None else False for v in values]))]
        elif pa.types.is_string(arrow_type):
            encoded = [str(v).encode() if v is not None else b"" for v in values]
            offsets = np.cumsum([0] + [len(e) for e in encoded], dtype=np.int64)
            if offsets[-1] >= 2**31:
                raise ValueError(f"arrow_column: {offsets[-1]} bytes of text is more than one string column holds")
            body = [pa.py_buffer(offsets.astype(np.int32).tobytes()), pa.py_buffer(b"".join(encoded))]
        else:
            raise TypeError(f"arrow_column: no {arrow_type} columns (float64, int64, bool and string only)")
    nulls = int(len(values) - valid.sum())
    array = pa.Array.from_buffers(arrow_type, len(values), [pa.py_buffer(bits(valid)) if nulls else None] + body,
                                  null_count=nulls)
    array.validate(full=True)
    return array


def write_rows(rows: list[dict], path: Path, dtypes: dict[str, str]) -> None:
    """A task's records as one Parquet file of the sweep's schema (atomically). NaN floats are
    stored as nulls, as pandas' own writer stores them (read back, both are NaN)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from uwbench.core.files import atomic_write_bytes

    schema = _arrow_schema(dtypes)
    table = pa.Table.from_arrays([arrow_column([r.get(f.name) for r in rows], f.type) for f in schema], schema=schema)
    buf = io.BytesIO()
    pq.write_table(table, buf)
    # Temp names start with '.', which the dataset reader skips: a half-written task is never read.
    atomic_write_bytes(path, buf.getvalue())


def run_task(task: Task, results_dir: str, dtypes: dict[str, str], calibrations: str | None = None) -> dict:
    """Run one task and store its rows as results_dir/KEY.parquet (atomically); a short summary back.

    ``calibrations``: a calibration cache folder (bench.harness.pipeline) for the rendered tasks' calibrations.
    """
    return run_tasks([task], results_dir, dtypes, calibrations)[0]


def run_tasks(tasks: list[Task], results_dir: str, dtypes: dict[str, str], calibrations: str | None = None) -> list[dict]:
    """Each task's rows stored as results_dir/KEY.parquet, a short summary of each back; the tasks of
    a lockstep method (several in one job) run their calibrations together."""
    each = [task_rows(tasks[0], dtypes, calibrations)] if len(tasks) == 1 else lockstep_rows(tasks, dtypes, calibrations)
    out = []
    for task, rows in zip(tasks, each):
        write_rows(rows, Path(results_dir) / f"{task.key}.parquet", dtypes)
        out.append({"task": task.key, "converged": bool(rows[0]["converged"]), "rows": len(rows)})
    return out


def job_units(tasks: list[Task], n_workers: int) -> list[list[Task]]:
    """The jobs of a sweep: one task each, except a lockstep method's (sun_ga), whose tasks are dealt
    into one job per worker by expected cost (each job's calibrations run together). The truth
    oracle is no method, so never in lockstep."""
    from uwbench.bench.harness.pipeline import lockstep_units

    return lockstep_units(tasks, lambda t: t.method, lambda t: t.options, n_workers)


# --------------------------------------------------------------------------- running a sweep


def finished_keys(results: Path) -> set[str]:
    """Keys whose result file is complete (its Parquet footer reads); broken files are removed."""
    import pyarrow.parquet as pq

    done = set()
    for p in results.glob("*.parquet"):
        try:
            pq.read_metadata(p)
            done.add(p.stem)
        except Exception:  # noqa: BLE001 - not a readable Parquet file: the task runs again
            log.warning("%s: unreadable result file; its task runs again", p)
            p.unlink(missing_ok=True)
    return done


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


def run_sweep(sweep: Sweep | str | Path, out: str | Path | None = None, *, captures: str | Path = "captures",
              workers: int | None = None, scheduler: str | None = None, resume: bool = False, progress: bool = True,
              stale: str = "move", timings: dict | None = None, figures: bool = True, pool=None,
              close_pool: bool = False, calibrations: str | Path | None = None) -> SweepRun:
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
    """
    from uwbench.bench.runtime.executor import JobPool

    started = time.perf_counter()
    sweep = sweep if isinstance(sweep, Sweep) else load_sweep(sweep)
    out = Path(out) if out else Path("sweeps") / sweep.name
    definition = sweep.definition()
    if resume:
        prev = out / "sweep.json"
        if not prev.is_file():
            raise SweepError(f"--resume: {out} holds no sweep (no {prev}); drop --resume to start it, or give the --out it ran into")
        if json.loads(prev.read_text()) != json.loads(json.dumps(definition)):
            raise SweepError(f"--resume: {out} holds another definition of the sweep than {sweep.path}; drop --resume "
                             "to run this one there (finished tasks that still match are kept)")
    own_pool = pool is None or close_pool
    if pool is None:  # the workers start while the sweep is planned and its inputs prepared
        pool = JobPool(workers, scheduler).start()
    try:
        return _run_planned(sweep, out, definition, Path(captures), pool, own_pool, progress, stale, timings, figures, calibrations,
                            started, workers, scheduler)
    finally:
        if own_pool:
            pool.close()


def _run_planned(sweep, out, definition, captures, pool, own_pool, progress, stale, timings, figures, calibrations, started, workers,
                 scheduler) -> SweepRun:
    from uwbench.bench.harness.pipeline import expected_cost
    from uwbench.bench.runtime.executor import map_jobs
    from uwbench.core.files import atomic_write_json

    tasks = plan(sweep)
    dtypes = axis_dtypes(sweep.axes)
    results = out / "results"
    results.mkdir(parents=True, exist_ok=True)
    for tmp in results.glob(".*.tmp"):  # a write a kill interrupted
        tmp.unlink(missing_ok=True)
    keys = {t.key for t in tasks}
    done = finished_keys(results)
    _set_aside(results, done - keys, out, stale)
    done &= keys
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
                if not (results / f"{t.key}.parquet").exists():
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


def _set_aside(results: Path, keys: set[str], out: Path, stale: str) -> None:
    if not keys:
        return
    if stale == "delete":
        for k in keys:
            (results / f"{k}.parquet").unlink(missing_ok=True)
        return
    dest = out / "stale" / time.strftime("%Y%m%d-%H%M%S")
    dest.mkdir(parents=True, exist_ok=True)
    for k in keys:
        shutil.move(str(results / f"{k}.parquet"), dest / f"{k}.parquet")
    log.warning("%s: %d result file(s) were not tasks of this sweep (the sweep, the methods' code or the library "
                "versions changed); moved to %s", results, len(keys), dest)


def read_results(out: str | Path) -> pd.DataFrame:
    """DIR/results as one DataFrame (what ``pandas.read_parquet(DIR / "results")`` gives)."""
    import pandas as pd

    return pd.read_parquet(Path(out) / "results")


# --------------------------------------------------------------------------- summary and figures


def _axis_columns(sweep: Sweep) -> list[str]:
    return [a.key for a in sweep.axes]


def write_summary(rows: pd.DataFrame, sweep: Sweep, path: Path) -> pd.DataFrame:
    """Per (method, axis values, metric, set, split, camera): seeds, converged seeds, median, 10/90 %, mean."""
    from uwbench.bench.harness.report import write_text

    keys = ["method"] + _axis_columns(sweep) + ["metric", "unit", "set", "split", "camera"]
    conv = rows[rows["metric"] == "converged"].groupby(keys[: 1 + len(sweep.axes)], dropna=False, sort=False)["value"]
    vals = rows[rows["metric"] != "converged"].groupby(keys, dropna=False, sort=False)["value"]
    # pandas' grouped quantile (linear interpolation, as Series.quantile), not one Series.quantile per
    # group: ~2 s for a 35-task sweep's 1355 groups that way. Its interpolation may differ from
    # Series.quantile's in the last bit (measured: at most 2e-16 relative).
    s = vals.agg(["count", "median"]).set_axis(["n", "median"], axis=1)
    s["p10"], s["p90"], s["mean"] = vals.quantile(0.1), vals.quantile(0.9), vals.mean()
    s = s.reset_index()
    c = conv.agg(seeds="count", converged_seeds="sum").reset_index()
    c["converged_seeds"] = c["converged_seeds"].astype(int)
    s = c.merge(s, on=keys[: 1 + len(sweep.axes)], how="left")
    write_text(path, s.to_csv(index=False))
    return s


def _figure_metrics(rows: pd.DataFrame) -> list[tuple]:
    present = set(rows["metric"])
    figs = [f for f in FIGURES if f[2] in present]
    figs += [(m, m, m, None, None) for m in sorted(present) if EXTRA_FIGURE_PATTERN.search(m)]
    return figs


def _x_values(values: list, dtype: str) -> tuple[dict, list[str] | None]:
    """Positions on the x axis: the numbers themselves, or 0..n-1 with labels for other values."""
    if dtype in ("int64", "float64"):
        return {v: float(v) for v in values}, None
    return {v: float(i) for i, v in enumerate(values)}, [str(v) for v in values]


def plot_sweep(rows: pd.DataFrame, sweep: Sweep, out: Path) -> list[Path]:
    """One figure per metric of interest: median per method vs the first varying axis, 10-90 % band over seeds.

    Further varying axes make one panel per combination of their values. A method the axis does
    not apply to (another method's option) is a dashed line at its median.
    """
    from uwbench.bench.harness.report import _plt, save_figure

    varying = [a for a in sweep.axes if len(a.values) > 1]
    if not varying or rows.empty:
        return []
    dtypes = axis_dtypes(sweep.axes)
    x_axis, panel_axes = varying[0], varying[1:]
    order = [json.dumps(v) if dtypes[x_axis.key] == "json" else v for v in x_axis.values]
    pos, labels = _x_values(order, dtypes[x_axis.key])
    panels = [dict(zip([a.key for a in panel_axes], vals)) for vals in itertools.product(*[a.values for a in panel_axes])] \
        if sweep.mode == "grid" else [{}]
    plt = _plt()
    written = []
    for stem, title, metric, set_name, split in _figure_metrics(rows):
        sel = rows[(rows["metric"] == metric) & rows["converged"]]
        if set_name is not None:
            sel = sel[(sel["set"] == set_name) & (sel["split"] == split)]
        if sel.empty:
            continue
        per_task = sel.groupby(["task", "method"] + [a.key for a in varying], dropna=False, sort=False)["value"].mean().reset_index()
        fig, axes = plt.subplots(1, len(panels), figsize=(6.2 * len(panels), 4.2), squeeze=False)
        for ax, panel in zip(axes[0], panels):
            d = per_task
            for k, v in panel.items():
                d = d[d[k].isna() | (d[k] == (json.dumps(v) if dtypes[k] == "json" else v))]
            for m in sweep.methods:
                g = d[d["method"] == m]
                if g.empty:
                    continue
                color = f"C{sweep.methods.index(m) % 10}"  # one colour per method in every panel and figure
                if g[x_axis.key].isna().all():
                    ax.axhline(float(g["value"].median()), color=color, ls="--", lw=1, label=f"{m} (not swept)")
                    continue
                q = g.groupby(x_axis.key, sort=False)["value"].agg(
                    med="median", lo=lambda v: v.quantile(0.1), hi=lambda v: v.quantile(0.9)).reset_index()
                q["x"] = q[x_axis.key].map(pos)
                q = q.sort_values("x")
                ax.plot(q["x"], q["med"], marker="o", color=color, label=m)
                ax.fill_between(q["x"], q["lo"], q["hi"], color=color, alpha=0.15, lw=0)
            if labels:
                ax.set_xticks(list(pos.values()), labels, rotation=15)
            ax.set_xlabel(x_axis.key)
            ax.set_ylabel(title)
            if metric == "reprojection_px" and (d["value"] > 0).all():
                ax.set_yscale("log")
            ax.grid(alpha=0.3)
            if panel:
                ax.set_title(", ".join(f"{k} = {v}" for k, v in panel.items()), fontsize=9)
        axes[0][0].legend(fontsize=7)
        n_seeds = len(sweep.seeds)
        fig.suptitle(f"sweep {sweep.name} on {sweep.scene} ({sweep.source}): median over {n_seeds} seed(s), band 10–90 %")
        path = out / f"{stem}.png"
        save_figure(fig, path)
        written.append(path)
    return written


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
