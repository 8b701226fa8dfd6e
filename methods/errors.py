"""The exceptions of the method interface. Each message names the field (or the data) and the fix.

Data problems (:class:`MethodError`, :class:`ModelError`) become ``converged=False`` with a reason
in :func:`methods.entry.method_entry`; file and option problems are raised to the caller.
"""

from __future__ import annotations

from .flatport import ModelError

__all__ = ["CalibrationFileError", "MethodError", "ModelError", "ObservationsError", "OptionError"]


class ObservationsError(ValueError):
    """observations.json is malformed; the message names the field and the fix."""


class CalibrationFileError(ValueError):
    """calibration.json is malformed; the message names the field."""


class OptionError(ValueError):
    """An unknown or ill-typed method option."""


class MethodError(RuntimeError):
    """The data cannot support the method (too few views, degenerate geometry, divergence)."""
