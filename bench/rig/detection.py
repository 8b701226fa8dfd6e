"""What the corner finders share: the Detection they return, the error a capture folder raises,
the detector and first-square choices, and cornerSubPix's windows and stopping rule."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from uwbench.core.errors import DataError

# cornerSubPix's half-window: this fraction of the local square (the saddle's own neighbourhood), at most MAX_HALF_WINDOW px
WINDOW_FRACTION = 0.5
MAX_HALF_WINDOW = 25
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200, 1e-5)
DETECTORS = ("auto", "classic", "sb")
FIRST_SQUARES = ("black", "white", "auto")
DEFAULT_FIRST_SQUARE = "black"  # the renderer's board (scenes.render.board_texture)


class CaptureError(DataError):
    """A capture folder that cannot be detected as it is; the message names the file and the fix."""


@dataclass
class Detection:
    """One image's result: its corners, or None and the reason none were found."""

    corners: np.ndarray | None  # (cols*rows, 2) in board order (NaN rows: unseen corners of a ChArUco board), or None
    reason: str = ""
    found_by: str = ""  # the finder that found the grid: "classic", "sb" or "charuco"
    square00: str = ""  # a symmetric chessboard's colour of square (0, 0) as seen ("black" or "white"); the colours do not order it
