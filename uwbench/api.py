"""The public API for calibrators written outside uwbench: what a plugin imports (docs/plugins.md).

Every name here is the object uwbench's own methods use (re-exported from uwbench.methods, where it
lives; tests/test_plugins.py holds each to that), so a plugin is written against the same interface
as the built-ins:

- the input: ``Observations`` (observations.json: ``Board``, the corners per set, view and camera,
  the priors), ``load_observations``;
- the result: ``Calibration`` (calibration.json), built from ``CameraModel`` (K, distortion, an
  optional flat ``Port``, its place in the rig) and ``Pose`` (R, t) per view and camera;
- the wrapper: ``method_entry(NAME, OPTIONS)`` around a solver, with ``Option`` per option; it
  checks options, holds views out, times the run, computes the residuals, and turns the data
  errors below into ``converged: false`` with their message as the reason;
- the errors a calibrator raises: ``MethodError`` (the data cannot support the method),
  ``ModelError`` (a point or pixel the model cannot map), ``OptionError`` (a bad option value),
  ``ObservationsError`` (malformed observations); and ``UwbenchError``, their base;
- helpers the built-ins share: ``estimate_rig_pose`` (a view's pose with the cameras fixed),
  ``residual_stats``, ``project`` / ``backproject`` (the flat-port model as functions).

Importing it imports uwbench.methods' interface and nothing of the renderer or the harness.
"""

from __future__ import annotations

from uwbench.core.errors import UwbenchError
from uwbench.methods.calibration import Calibration
from uwbench.methods.camera import CameraModel, Pose
from uwbench.methods.entry import Option, method_entry
from uwbench.methods.errors import MethodError, ModelError, ObservationsError, OptionError
from uwbench.methods.flatport import Port, backproject, project
from uwbench.methods.observations import Board, Observations, load_observations
from uwbench.methods.residuals import estimate_rig_pose, residual_stats

__all__ = [
    "Board", "Calibration", "CameraModel", "MethodError", "ModelError", "Observations", "ObservationsError", "Option",
    "OptionError", "Port", "Pose", "UwbenchError", "backproject", "estimate_rig_pose", "load_observations", "method_entry",
    "project", "residual_stats",
]
