"""Observations without rendering: the exact corner projections of a spec, plus seeded pixel noise.

For what corner *detection* cannot isolate: the methods' tests (noise-free data), the
uncertainty Monte Carlo and the corner-noise sweeps (Liu's Fig. 6, noise in px). The poses,
cameras and truth are the same as a render of the spec would have (``truth.json`` minus images).
"""

from __future__ import annotations

import numpy as np

from .capture import capture_record, sample_all_poses, truth_record, truth_views
from .spec import SceneSpec


def synthetic_capture(spec: SceneSpec, noise_px: float = 0.0, seed: int = 0) -> tuple[dict, dict]:
    """(truth, observations) dicts for ``spec``; corners get i.i.d. N(0, noise_px^2) per coordinate."""
    if noise_px < 0:
        raise ValueError(f"noise_px must be >= 0 (got {noise_px})")
    truth_sets = truth_views(spec, sample_all_poses(spec))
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
