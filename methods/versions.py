"""The versions record of a calibration: what its numbers depend on (``extra.versions``)."""

from __future__ import annotations

import platform

import numpy as np


def versions() -> dict:
    """The versions of what a calibration's numbers depend on (recorded in ``extra.versions``)."""
    import cv2
    import scipy

    return {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__, "opencv": cv2.__version__}
