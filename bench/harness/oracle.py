"""The ``truth`` pseudo-method: a Calibration built from truth.json.

Every metric computed on it is the harness's own floor: on noise-free observations (the exact
corner projections) its reprojection error is ~1e-12 px and every parameter error is 0 (tests
hold it to < 1e-6 px and exactly 0). On detected corners its residual is the detection error.
"""

from __future__ import annotations

import numpy as np

from uwbench.methods.calibration import Calibration
from uwbench.methods.camera import CameraModel
from uwbench.methods.observations import Observations, load_observations
from uwbench.methods.residuals import compute_residuals


def truth_cameras(truth: dict) -> list[CameraModel]:
    """The true cameras: truth.json's camera records have the calibration contract's camera fields."""
    return [CameraModel.from_dict(c, f"truth.json cameras[{i}]") for i, c in enumerate(truth["cameras"])]


def truth_calibration(truth: dict, obs: Observations | dict | None = None) -> Calibration:
    """The true cameras and every view's true pose; residuals against ``obs`` when given."""
    views = {
        s: [{cam: (np.array(p["R"], float), np.array(p["t"], float)) for cam, p in v["camera_from_board"].items()} for v in vs]
        for s, vs in truth["sets"].items()
    }
    calib = Calibration("truth", {}, truth_cameras(truth), views, extra={"scene": truth.get("scene")})
    if obs is not None:
        calib.residuals = compute_residuals(calib, load_observations(obs))
    return calib
