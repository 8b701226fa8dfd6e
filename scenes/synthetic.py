"""Observations without rendering: the exact corner projections of a spec, plus seeded pixel noise.

For what corner *detection* cannot isolate: the methods' tests (noise-free data), the
uncertainty Monte Carlo and the corner-noise sweeps (Liu's Fig. 6, noise in px). The poses,
cameras and truth are the same as a render of the spec would have (``truth.json`` minus images).
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from uwbench.core import cache
from uwbench.core.errors import DataError
from uwbench.scenes.capture import capture_record, renderer_fingerprint, sample_all_poses, truth_record, truth_views
from uwbench.scenes.spec_model import SceneSpec

# The noise-free views of the last few specs, by content hash, pickled (each call gets its own copy).
# Sampling the poses is most of a synthetic capture's cost (0.16 s for sun2024, 0.67 s for liu2022-sim,
# 5.2 s for liu2022-tank), and a sweep asks for the same spec's views once per noise level and seed.
_VIEWS_CACHE: dict[str, bytes] = {}
_VIEWS_CACHE_SIZE = 8
# On disk (a cache folder's .views/KEY.json, a uwbench.core.cache.JsonRecordCache entry), the views
# are shared by processes (a sweep's workers) and kept between runs: written once per spec, read by
# every process that needs them.
VIEWS_SCHEMA = "uwbench.views/2"
VIEWS_DIR = ".views"
_SHARED: set[tuple[str, str]] = set()  # (spec content hash, absolute cache folder): its file read or written here


def views_key(spec: SceneSpec) -> str:
    """The views file's key: the resolved spec, the code that samples poses and projects corners
    (the renderer's fingerprint covers it) and numpy's version (its RNG and float maths)."""
    return cache.content_key({"spec": spec.content_hash(), "code": renderer_fingerprint(), "numpy": np.__version__}, 32)


def views_path(spec: SceneSpec, cache_dir: str | Path) -> Path:
    return Path(cache_dir) / VIEWS_DIR / f"{views_key(spec)}.json"


def _views_cache(path: Path) -> cache.JsonRecordCache:
    """The views files of ``path``'s folder (a views_path): entry KEY is the file KEY.json."""
    return cache.JsonRecordCache(path.parent, VIEWS_SCHEMA)


def _read_views(path: Path, key: str):
    """The views stored at ``path`` when the file is whole and its schema, key and checksum match;
    else None (the caller samples them again)."""
    return _views_cache(path).get(key)


def _store_views(path: Path, key: str, views) -> None:
    """Write the views atomically; a folder that cannot be written costs time, never the result."""
    _views_cache(path).put(key, views)


def views_cached(views_file: str | Path) -> bool:
    """True when ``views_file`` (views_path) holds views that verify."""
    path = Path(views_file)
    return _read_views(path, path.stem) is not None


def exact_views(spec: SceneSpec, cache_dir: str | Path | None = None, *,
                views_file: str | Path | None = None) -> dict[str, list[dict]]:
    """truth_views(spec, sample_all_poses(spec)): the spec's poses and exact corners, a fresh copy per call.

    ``cache_dir``: a cache folder (a sweep's captures) whose ``.views/KEY.json`` holds them: read
    when it verifies, else sampled and written there (atomically); views this process already holds
    are written there too, once, when the folder lacks them. The same views either way.
    ``views_file``: that file, named by a caller that knows it (views_path): a sweep's worker, which
    so skips the key's code fingerprint (~0.2 s, as long as sampling sun2024's views).
    """
    if views_file is None and cache_dir is not None:
        views_file = views_path(spec, cache_dir)
    path = None if views_file is None else Path(views_file)
    mem_key = spec.content_hash()
    where = None if path is None else (mem_key, str(path.absolute()))
    if mem_key not in _VIEWS_CACHE:
        views = None if path is None else _read_views(path, path.stem)
        if views is None:
            views = truth_views(spec, sample_all_poses(spec))
            if path is not None:
                _store_views(path, path.stem, views)
        if where is not None:
            _SHARED.add(where)
        if len(_VIEWS_CACHE) >= _VIEWS_CACHE_SIZE:
            _VIEWS_CACHE.pop(next(iter(_VIEWS_CACHE)))
        _VIEWS_CACHE[mem_key] = pickle.dumps(views, protocol=pickle.HIGHEST_PROTOCOL)
    elif where is not None and where not in _SHARED:  # held here, maybe not in that folder yet
        if _read_views(path, path.stem) is None:
            _store_views(path, path.stem, pickle.loads(_VIEWS_CACHE[mem_key]))
        _SHARED.add(where)
    return pickle.loads(_VIEWS_CACHE[mem_key])


def synthetic_capture(spec: SceneSpec, noise_px: float = 0.0, seed: int = 0,
                      views_file: str | Path | None = None) -> tuple[dict, dict]:
    """(truth, observations) dicts for ``spec``; corners get i.i.d. N(0, noise_px^2) per coordinate.
    ``views_file``: the file the exact views are shared through (exact_views)."""
    if noise_px < 0:
        raise DataError(f"noise_px must be >= 0 (got {noise_px})")
    truth_sets = exact_views(spec, views_file=views_file)
    truth = truth_record(spec, truth_sets, versions={"synthetic": True})
    obs = capture_record(spec, truth_sets)
    # The methods' observations contract (methods.observations.OBS_SCHEMA): scenes may not import
    # methods, and every consumer loads this through load_observations, which checks the schema.
    obs["schema"] = "uwbench.observations/1"
    rng = np.random.default_rng([spec.seed, seed, 17])
    for set_name, views in truth_sets.items():
        for k, v in enumerate(views):
            obs["sets"][set_name][k]["corners"] = {
                cam: (np.asarray(c) + rng.normal(0.0, noise_px, np.shape(c))).tolist() if noise_px > 0 else c
                for cam, c in v["corners"].items()
            }
    obs["failures"] = []
    obs["synthetic"] = {"noise_px": noise_px, "seed": seed}
    return truth, obs
