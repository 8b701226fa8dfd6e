"""The exceptions of the method interface. Each message names the field (or the data) and the fix.

Data problems (:class:`MethodError`, :class:`ModelError`) become ``converged=False`` with a reason
in :func:`methods.entry.method_entry`; file and option problems are raised to the caller.
"""

from __future__ import annotations

from uwbench.core.errors import DataError, RunError, UsageError
from uwbench.methods.flatport import ModelError

__all__ = ["CalibrationFileError", "MethodError", "ModelError", "ObservationsError", "OptionError"]


class ObservationsError(DataError):
    """observations.json is malformed; the message names the field and the fix."""


class CalibrationFileError(DataError):
    """calibration.json is malformed; the message names the field."""


class OptionError(UsageError, ValueError):
    """An unknown or ill-typed method option."""


class MethodError(RunError):
    """The data cannot support the method (too few views, degenerate geometry, divergence)."""
