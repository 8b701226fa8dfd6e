"""Checkerboard corner detection: ``uwbench detect DIR`` -> DIR/observations.json.

It reads the images and DIR/capture.json (board geometry, camera names and sizes, the user's
priors: what a user knows about their own rig), never truth.json. The images may be renders
(16-bit linear PNG) or a user's photos (8- or 16-bit PNG, JPEG, TIFF; grey or colour).

This module is the detection's public entry; the work is done in:

- ``chessboard``: a chessboard's corners in one image (finders, refinement, board order);
- ``charuco``: a ChArUco board's corners in one image, by marker id;
- ``capture_meta`` / ``capture_files``: capture.json checked; images read, a render verified;
- ``capture_detection``: every image of a capture -> observations.json (and noise variants);
- ``source_record`` / ``observations_cache``: what a file was detected from, and detecting again
  only when that changed;
- ``detection``: what those share (Detection, CaptureError, the detector choices).
"""

from __future__ import annotations

from uwbench.bench.rig.capture_detection import detect_capture, detect_capture_variants
from uwbench.bench.rig.capture_files import read_linear, verify_capture
from uwbench.bench.rig.capture_meta import load_capture_meta
from uwbench.bench.rig.charuco import charuco_board_of, detect_charuco
from uwbench.bench.rig.chessboard import DETECT_BLUR_SIGMA_PX, detect_corners, turn_board
from uwbench.bench.rig.detection import DEFAULT_FIRST_SQUARE, DETECTORS, FIRST_SQUARES, CaptureError, Detection
from uwbench.bench.rig.observations_cache import ensure_observations, ensure_observations_many, observations_name, stale_reason
from uwbench.bench.rig.source_record import detector_revision, observation_source

__all__ = [
    "DEFAULT_FIRST_SQUARE", "DETECTORS", "DETECT_BLUR_SIGMA_PX", "FIRST_SQUARES", "CaptureError", "Detection",
    "charuco_board_of", "detect_capture", "detect_capture_variants", "detect_charuco", "detect_corners",
    "detector_revision", "ensure_observations", "ensure_observations_many", "load_capture_meta", "observation_source",
    "observations_name", "read_linear", "stale_reason", "turn_board", "verify_capture",
]
