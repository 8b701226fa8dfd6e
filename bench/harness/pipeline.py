"""Captures, observations and calibrations with content-hash caches.

- :func:`prepare` renders a spec into ``root/NAME`` (scenes.capture's verified cache) and detects
  it (bench.rig.detect.ensure_observations: redone only when the capture or the detector changed).
- :func:`calibrate_cached` runs one method on one observations file (:func:`calibrate_cached_many`
  several, in lockstep where the method can), cached under ``root/.calibrations/METHOD-KEY.json``
  (a uwbench.core.cache.JsonRecordCache) by the content key (:func:`cache_key`) of the observations'
  content, the method, its resolved options, the code of every module of uwbench.methods and
  uwbench.core (and, for a plugin, of its own package: methods.plugins), and the versions of the
  libraries the methods call: Python, numpy, scipy, OpenCV (a new LAPACK or OpenCV can move an
  optimum). Content, not file bytes, and resolved options, not the ones given: the same calibration
  asked for from a file or from memory (a sweep task, :func:`calibrate_cached_obs`), with an option
  given or left at its default, is one entry. An entry
  is used only if its checksum, schema and key match and it passes the calibration schema check;
  an edited or damaged one is recomputed. Atomic writes, so a killed sweep resumes.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

from uwbench.core.cache import JsonRecordCache
from uwbench.methods.calibration import Calibration
from uwbench.methods.errors import CalibrationFileError
from uwbench.methods.observations import load_observations


@lru_cache(maxsize=1)
def methods_code_hash() -> str:
    """Fingerprint of the methods' code and the bottom layer they use (every .py of uwbench.methods and
    uwbench.core, subfolders included; comments and docstrings aside): part of the calibration key."""
    from uwbench import core, methods
    from uwbench.core.cache import code_fingerprint, package_sources

    return code_fingerprint([*package_sources(Path(methods.__file__).parent), *package_sources(Path(core.__file__).parent)])


def prepare(spec, root: str | Path, progress: bool = True, *, intensity_noise_gray: float = 0.0, noise_seed: int = 0):
    """(capture dir, observations path) of ``spec``, rendered and detected as needed."""
    from uwbench.bench.rig.detect import ensure_observations
    from uwbench.scenes.capture import render_capture

    out = Path(root) / spec.name
    render_capture(spec, out, progress=progress)
    return out, ensure_observations(out, progress, intensity_noise_gray=intensity_noise_gray, noise_seed=noise_seed)


def _resolved_options(method: str, options: dict) -> dict:
    """The options the method will run with (its defaults filled in); as given if it refuses them
    (the calibration then reports the bad option)."""
    from uwbench import methods
    from uwbench.methods.entry import resolve_options
    from uwbench.methods.errors import OptionError

    try:
        return resolve_options(method, dict(methods.get(method).calibrate.OPTIONS), options)
    except (OptionError, KeyError, AttributeError, ValueError):
        return dict(options)


def cache_key(obs: str | Path | dict, method: str, options: dict) -> str:
    """The calibration cache key of ``method`` on observations ``obs`` (a file or its parsed dict)."""
    from uwbench import methods
    from uwbench.core.cache import content_key
    from uwbench.methods.versions import versions

    if not isinstance(obs, dict):
        obs = json.loads(Path(obs).read_text())
    key = {"observations": obs, "method": method, "options": _resolved_options(method, options),
           "code": methods_code_hash(), "versions": versions()}
    plugin_code = methods.plugin_fingerprint(method)  # a plugin's own code (None for a built-in: in "code")
    if plugin_code is not None:
        key["plugin_code"] = plugin_code
    return content_key(key)


# The calibration cache's record schema (uwbench.core.cache.JsonRecordCache); its payload is a calibration.json.
CALIBRATION_CACHE_SCHEMA = "uwbench.calibration-cache/1"


def _cache(method: str, cache_dir: str | Path) -> JsonRecordCache:
    from uwbench.methods import file_label

    return JsonRecordCache(cache_dir, CALIBRATION_CACHE_SCHEMA, prefix=f"{file_label(method)}-")


def _read(obs_path: str | Path) -> dict:
    try:
        return json.loads(Path(obs_path).read_text())
    except (OSError, ValueError):
        load_observations(obs_path)  # its error names the file and the fix
        raise


def calibrate_cached(method: str, obs_path: str | Path, options: dict, cache_dir: str | Path) -> dict:
    """calibration.json (as a dict) of ``method`` on ``obs_path``; computed once per content key."""
    return _cached_many(method, [(_read(obs_path), obs_path, options, str(obs_path))], cache_dir)[0]


def calibrate_cached_obs(method: str, obs: dict, options: dict, cache_dir: str | Path, *, source: str) -> dict:
    """calibrate_cached for observations already in memory (``obs``, parsed; ``source`` says where
    they come from, recorded in the calibration's ``extra.observations``)."""
    return _cached_many(method, [(obs, obs, options, source)], cache_dir)[0]


def calibrate_cached_many(method: str, obs_paths: list, options: list[dict], cache_dir: str | Path) -> list[dict]:
    """[calibrate_cached(method, obs, opts, cache_dir) for obs, opts in zip(obs_paths, options)]; the
    ones not cached run together where the method can (its calibrate.lockstep: the same calibrations)."""
    from uwbench.bench.runtime.executor import job_progress

    return _cached_many(method, [(_read(p), p, o, str(p)) for p, o in zip(obs_paths, options)], cache_dir,
                        progress=job_progress)


def _lookup(method: str, obs: dict, options: dict, cache_dir: str | Path) -> tuple[str, JsonRecordCache, dict | None]:
    """(key, the method's cache, the cached calibration.json as a dict or None) of ``method`` on ``obs``."""
    key = cache_key(obs, method, options)
    cache = _cache(method, cache_dir)
    data = cache.get(key)  # None unless the entry is whole and its checksum matches
    if data is not None:
        try:
            Calibration.from_dict(data, str(cache.path(key)))
        except CalibrationFileError:
            return key, cache, None
        if not isinstance(data.get("extra"), dict) or data["extra"].get("cache_key") != key:
            return key, cache, None
    return key, cache, data


def _store(calib: Calibration, key: str, cache: JsonRecordCache, source: str) -> dict:
    calib.extra["cache_key"] = key
    calib.extra["observations"] = source
    data = calib.to_dict()
    cache.put(key, data)
    return data


def _cached_many(method: str, entries: list[tuple], cache_dir: str | Path, errors: str = "raise", progress=None) -> list:
    """Each (observations dict, what to load them from, options, source)'s calibration, from the cache
    or computed (together, in lockstep, where the method can) and stored. ``errors="return"``: a
    calibration that raises is its exception in the list (nothing stored), the others go on.
    ``progress(fraction)``: how far the calibrations are (the cached ones count as done)."""
    from uwbench import methods

    out: list[dict | None] = []
    misses = []
    for obs, load_from, opts, source in entries:
        key, cache, data = _lookup(method, obs, opts, cache_dir)
        out.append(data)
        if data is None:
            misses.append((len(out) - 1, key, cache, load_from, opts, source))
    if misses:
        calibrate = methods.get(method).calibrate
        lockstep = getattr(calibrate, "lockstep", None)
        if lockstep is None:
            def lockstep(jobs, errors, progress):
                done = []
                for o, opts in jobs:
                    done.append(_call_or_exception(calibrate, errors, o, **opts))
                    progress(len(done) / len(jobs))
                return done
        jobs = [(load_from, opts) for _, _, _, load_from, opts, _ in misses]
        hits, n = len(entries) - len(misses), len(entries)

        def share(f):
            if progress is not None:
                progress((hits + f * len(misses)) / n)

        for (i, key, cache, _, _, source), calib in zip(misses, lockstep(jobs, errors=errors, progress=share)):
            out[i] = calib if isinstance(calib, Exception) else _store(calib, key, cache, source)
    return out


def _call_or_exception(fn, errors: str, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except Exception as exc:  # noqa: BLE001 - errors="return" hands it to the caller
        if errors != "return":
            raise
        return exc


def cached_calibration(method: str, obs_path: str | Path, options: dict, cache_dir: str | Path) -> dict | None:
    """The cached calibration.json (a dict) of ``method`` on ``obs_path`` with ``options``, or None."""
    try:
        obs = json.loads(Path(obs_path).read_text())
    except (OSError, ValueError):
        return None  # calibrate_cached reports it
    return _lookup(method, obs, options, cache_dir)[2]


def can_lockstep(method: str) -> bool:
    """Whether ``method`` runs several calibrations together (its calibrate.lockstep), unless
    UWBENCH_LOCKSTEP=0 (each calibration its own job: finer progress and resume steps, the same results)."""
    import os

    from uwbench import methods

    if os.environ.get("UWBENCH_LOCKSTEP", "1").strip() == "0":
        return False
    try:
        return getattr(methods.get(method).calibrate, "lockstep", None) is not None
    except KeyError:
        return False


def lockstep_units(items: list, method_of, options_of, n_workers: int) -> list[list]:
    """A batch's jobs: one item each, except those of a method that runs in lockstep (can_lockstep),
    whose items are dealt into one job per worker by expected cost (each job's calibrations run
    together). ``method_of(item)``, ``options_of(item)``: an item's method and options."""
    from uwbench.bench.runtime.executor import deal

    units, grouped = [], {}
    for item in items:
        method = method_of(item)
        if can_lockstep(method):
            grouped.setdefault(method, []).append(item)
        else:
            units.append([item])
    for method, group in grouped.items():
        units += deal(group, [expected_cost(method, options_of(item)) for item in group], n_workers)
    return units


# Rough relative run times, only to start the long jobs of a batch first (bench.runtime.executor.map_jobs).
_METHOD_COST = {"sun_ga": 20.0, "liu_4d": 3.0, "aquacal": 10.0}


def expected_cost(method: str, options: dict) -> float:
    """A job's relative expected run time: sun_ga's strategy 1 (2000 generations) the longest."""
    cost = _METHOD_COST.get(method, 1.0)
    if method == "sun_ga" and int(options.get("strategy", 3)) == 1:
        cost *= 2  # measured: ~2.2x a strategy-3 run of the same images (2000 generations on all against 500 on each)
    return cost


def write_observations(obs: dict, path: str | Path) -> Path:
    """Store synthetic observations (a dict) so they can be cached and shipped to workers by path.

    The bytes depend only on the content, so the calibration cache key is stable across runs.
    """
    from uwbench.core.files import atomic_write_json

    atomic_write_json(path, obs)
    return Path(path)


def camera_subset(obs: dict, cam: str) -> dict:
    """The observations (a dict) of one camera of a rig: what a monocular method gets on a stereo scene."""
    import copy

    obs = copy.deepcopy(obs)
    obs["cameras"] = [c for c in obs["cameras"] if c["name"] == cam]
    for views in obs["sets"].values():
        for v in views:
            v["corners"] = {cam: v["corners"].get(cam)}
            if "images" in v:
                v["images"] = {cam: v["images"].get(cam)}
    return obs


# Scenes of the experiments (bench.harness.experiments, bench.harness.peers): a capture, its observations, its truth.


def preset_spec(preset: str, *, scale: float = 1.0, condition: str = "clean", **views):
    """A preset under an imaging condition (bench.harness.conditions), with fewer views (``water=8``: named
    NAME-water8, so every experiment that reduces it alike shares its capture), at ``scale``."""
    import dataclasses

    from uwbench.bench.harness.conditions import condition_spec
    from uwbench.scenes.spec import load_spec, scaled

    spec = load_spec(preset) if condition == "clean" else condition_spec(preset, condition)
    if views:
        spec = dataclasses.replace(spec, views=dataclasses.replace(spec.views, **views))
        spec = dataclasses.replace(spec, name=f"{spec.name}-" + "-".join(f"{k}{v}" for k, v in sorted(views.items())))
    return scaled(spec, scale)


def _heldout_spec(spec, n_views: int = 5):
    """An independent capture of the same rig for held-out scoring: another seed, water views only."""
    import dataclasses

    views = dataclasses.replace(spec.views, water=n_views, air=0)
    return dataclasses.replace(spec, name=f"{spec.name}-heldout", seed=spec.seed + 1, views=views)


def scene(ctx, spec, heldout: bool = False) -> dict:
    """{spec, dir, obs, truth[, heldout]} of ``spec`` rendered and detected under ctx.root; its setup recorded in ctx.setups."""
    from uwbench.bench.harness.provenance import setup_record
    from uwbench.scenes.capture import load_truth

    cap, obs_path = prepare(spec, ctx.root, ctx.progress)
    truth = load_truth(cap)
    s = {"spec": spec, "dir": cap, "obs": obs_path, "truth": truth}
    ctx.setups[spec.name] = setup_record(spec, cap)
    if heldout:
        hs = _heldout_spec(spec)
        hcap, hobs = prepare(hs, ctx.root, ctx.progress)
        s["heldout"] = (hobs, load_truth(hcap))
        ctx.setups[hs.name] = setup_record(hs, hcap)
    return s
