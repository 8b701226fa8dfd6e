"""Observations without rendering: the exact corner projections of a spec, plus seeded pixel noise.

For what corner *detection* cannot isolate: the methods' tests (noise-free data), the
uncertainty Monte Carlo and the corner-noise sweeps (Liu's Fig. 6, noise in px). The poses,
cameras and truth are the same as a render of the spec would have (``truth.json`` minus images).
"""

from __future__ import annotations

import pickle

import numpy as np

from .capture import capture_record, sample_all_poses, truth_record, truth_views
from .spec import SceneSpec

# The noise-free views of the last few specs, by content hash, pickled (each call gets its own copy).
# Sampling the poses is most of a synthetic capture's cost (0.2 s for sun2024, 0.8 s for liu2022-sim,
# 7 s for liu2022-tank), and a sweep asks for the same spec's views once per noise level and seed.
_VIEWS_CACHE: dict[str, bytes] = {}
_VIEWS_CACHE_SIZE = 8


def exact_views(spec: SceneSpec) -> dict[str, list[dict]]:
    """truth_views(spec, sample_all_poses(spec)): the spec's poses and exact corners, a fresh copy per call."""
    key = spec.content_hash()
    if key not in _VIEWS_CACHE:
        if len(_VIEWS_CACHE) >= _VIEWS_CACHE_SIZE:
            _VIEWS_CACHE.pop(next(iter(_VIEWS_CACHE)))
        _VIEWS_CACHE[key] = pickle.dumps(truth_views(spec, sample_all_poses(spec)), protocol=pickle.HIGHEST_PROTOCOL)
    return pickle.loads(_VIEWS_CACHE[key])


def synthetic_capture(spec: SceneSpec, noise_px: float = 0.0, seed: int = 0) -> tuple[dict, dict]:
    """(truth, observations) dicts for ``spec``; corners get i.i.d. N(0, noise_px^2) per coordinate."""
    if noise_px < 0:
        raise ValueError(f"noise_px must be >= 0 (got {noise_px})")
    truth_sets = exact_views(spec)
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
