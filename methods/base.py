"""The interface a calibrator is written against: observations in, a ``Calibration`` out.

This module is the one import a method author needs; each name lives in a module of its own:

| module | what |
| --- | --- |
| ``methods.observations`` | observations.json: ``Board``, ``Observations``, ``load_observations`` |
| ``methods.camera`` | one camera's model (K, distortion, port, rig place): ``CameraModel`` |
| ``methods.calibration`` | calibration.json: ``Calibration`` (save/load, schema check) |
| ``methods.residuals`` | board poses with cameras fixed and reprojection residuals |
| ``methods.entry`` | ``Option``, ``method_entry``: options, held-out views, failure handling |
| ``methods.errors`` | the exceptions |
| ``methods.versions`` | the versions record (atomic files and JSON: ``uwbench.core.files``) |

Methods import nothing from ``scenes`` or ``bench``: they see what a user of a real rig has.
"""

from __future__ import annotations

from uwbench.core.files import atomic_write_json
from uwbench.methods.calibration import CALIB_SCHEMA, Calibration
from uwbench.methods.camera import CameraModel, Pose
from uwbench.methods.entry import COMMON_OPTIONS, Option, method_entry
from uwbench.methods.errors import CalibrationFileError, MethodError, ModelError, ObservationsError, OptionError
from uwbench.methods.observations import OBS_SCHEMA, SETS, Board, Observations, load_observations
from uwbench.methods.residuals import estimate_rig_pose, residual_stats

__all__ = [
    "CALIB_SCHEMA", "COMMON_OPTIONS", "OBS_SCHEMA", "SETS", "Board", "Calibration", "CalibrationFileError", "CameraModel",
    "MethodError", "ModelError", "Observations", "ObservationsError", "Option", "OptionError", "Pose", "atomic_write_json",
    "estimate_rig_pose", "load_observations", "method_entry", "residual_stats",
]
