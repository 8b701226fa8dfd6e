"""Checkerboard corner detection: ``uwbench detect DIR`` -> DIR/observations.json.

It reads the images and DIR/capture.json (board geometry, camera names and sizes, the user's
priors: what a user knows about their own rig), never truth.json. The images may be renders
(16-bit linear PNG) or a user's photos (8- or 16-bit PNG, JPEG, TIFF; grey or colour).

Finding (``detector``): OpenCV's findChessboardCorners on a downscaled 8-bit copy (speed and
robustness; adaptive thresholds for vignetting and uneven light), findChessboardCornersSB, or the
first, then the second (``auto``). findChessboardCorners runs first with OpenCV's fast check, which
rejects in milliseconds an image its full search would spend seconds failing on, and in full only
where nothing else found the grid (see detect_corners). Refinement uses cornerSubPix on the
full-resolution image after a Gaussian pre-blur (sharp renders alias at edges and photos carry
noise and JPEG blocks; the blur turns both into a smooth saddle, see DETECT_BLUR_SIGMA_PX).
OpenCV's row-major order may start at either end of the board; the checker colours decide:
capture.json's ``board.first_square`` is the colour of square (0, 0), the one diagonally outside
corner 0 (the renderer's is black: scenes.render.board_texture), which the 180-degree turn swaps.
"""

from __future__ import annotations

import hashlib
import logging
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from uwbench.core.errors import DataError
from uwbench.core.files import atomic_write_json, read_json, sha256_file
from uwbench.methods.observations import OBS_SCHEMA, SETS, corners_to_json, schema_for
from uwbench.scenes.capture import CACHE_FILE, CAPTURE_SCHEMA, read_manifest

log = logging.getLogger("uwbench.detect")



@lru_cache(maxsize=1)
def detector_revision() -> str:
    """What the detected corners depend on: this module's code, OpenCV and numpy (cache key).

    Replaces a revision number bumped by hand: a change to detection re-detects cached
    observations, a comment edit does not.
    """
    from uwbench.core.cache import code_fingerprint

    blob = f"{code_fingerprint([__file__])}|opencv {cv2.__version__}|numpy {np.__version__}"
    return hashlib.sha256(blob.encode()).hexdigest()[:16]

DETECT_BLUR_SIGMA_PX = 2.0  # measured: sigma 2 px brings a 256-spp render to ~0.01 px
_FIND_MAX_WIDTH = 1024
_WINDOW_FRACTION = 0.5
_MAX_HALF_WINDOW = 25
_OFF_GRID_FRACTION = 0.3  # of a square: a wrong saddle is ~1 square off, distortion bends the grid by a few %
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200, 1e-5)
DETECTORS = ("auto", "classic", "sb")
FIRST_SQUARES = ("black", "white", "auto")
DEFAULT_FIRST_SQUARE = "black"  # the renderer's board (scenes.render.board_texture)


class CaptureError(DataError):
    """A capture folder that cannot be detected as it is; the message names the file and the fix."""




@dataclass
class Detection:
    corners: np.ndarray | None  # (cols*rows, 2) in board order (NaN rows: unseen corners of a ChArUco board), or None
    reason: str = ""
    found_by: str = ""  # the finder that found the grid: "classic", "sb" or "charuco"


def read_linear(path: str | Path) -> np.ndarray:
    """A stored image as float32 in [0, 1] (16-bit or 8-bit PNG, single channel or RGB)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        why = "missing" if not Path(path).is_file() else "not an image OpenCV can decode"
        raise CaptureError(f"{path}: cannot read the image ({why}); restore it or re-render the capture")
    if img.ndim == 3:
        img = img[..., :3].mean(axis=2)
    scale = 65535.0 if img.dtype == np.uint16 else 255.0 if img.dtype == np.uint8 else 1.0
    return img.astype(np.float32) / scale


def _square_contrast(grid: np.ndarray, blurred: np.ndarray, cols: int, rows: int) -> float:
    """Mean of the squares with (a + b) odd minus those with (a + b) even, for one grid order.

    Positive when the even squares are black: square (0, 0) black, the renderer's board.
    """
    centres = 0.25 * (grid[:-1, :-1] + grid[1:, :-1] + grid[:-1, 1:] + grid[1:, 1:])  # squares a = 1..cols-1, b = 1..rows-1
    b, a = np.mgrid[1:rows, 1:cols]
    vals = cv2.remap(blurred, centres[..., 0].astype(np.float32), centres[..., 1].astype(np.float32), cv2.INTER_LINEAR)
    return float(vals[(a + b) % 2 == 1].mean() - vals[(a + b) % 2 == 0].mean())


def _grid_order(grid: np.ndarray, img: np.ndarray, cols: int, rows: int) -> tuple[np.ndarray | None, str]:
    """Board order with square (0, 0) black from OpenCV's grid (rows, cols, 2): handedness, then colours.

    Of the four readings of the grid two are right-handed (board x, y and z, away from the camera,
    appear right-handed in the image: x right, y down); they differ by the 180-degree turn, which
    with cols + rows odd swaps the square colours. The one whose even squares are dark is returned;
    a board printed the other way round is the same order turned (turn_board).
    """
    blurred = cv2.GaussianBlur(img, (0, 0), 1.0)
    best, best_contrast = None, 0.0
    for g in (grid, grid[::-1, ::-1], grid[:, ::-1], grid[::-1, :]):
        ex = g[0, 1] - g[0, 0]
        ey = g[1, 0] - g[0, 0]
        if ex[0] * ey[1] - ex[1] * ey[0] <= 0:
            continue
        contrast = _square_contrast(g, blurred, cols, rows)
        if contrast > best_contrast:
            best, best_contrast = g, contrast
    if best is None:
        return None, "no orientation of the detected grid has the board's colour pattern"
    return best.reshape(-1, 2), ""


def turn_board(corners: np.ndarray, cols: int, rows: int) -> np.ndarray:
    """The same corners in the order of the board turned by 180 degrees (square (0, 0) of the other colour)."""
    return np.asarray(corners).reshape(rows, cols, 2)[::-1, ::-1].reshape(-1, 2).copy()


def _local_square_px(grid: np.ndarray) -> np.ndarray:
    """Per corner, the shortest distance to a grid neighbour (rows, cols) -> (rows*cols,)."""
    big = np.full(grid.shape[:2], np.inf)
    dx = np.linalg.norm(np.diff(grid, axis=1), axis=2)
    dy = np.linalg.norm(np.diff(grid, axis=0), axis=2)
    out = big.copy()
    out[:, :-1] = np.minimum(out[:, :-1], dx)
    out[:, 1:] = np.minimum(out[:, 1:], dx)
    out[:-1, :] = np.minimum(out[:-1, :], dy)
    out[1:, :] = np.minimum(out[1:, :], dy)
    return out.ravel()


def _finder_image(img: np.ndarray, max_width: int | None) -> tuple[np.ndarray, float]:
    """An 8-bit copy for OpenCV's finders (they threshold), at most ``max_width`` wide, and its scale."""
    h, w = img.shape
    scale = 1.0 if max_width is None else min(1.0, max_width / w)
    small = img if scale == 1.0 else cv2.resize(img, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    hi = float(np.percentile(small, 99.5)) or 1.0
    # Display gamma for the finder only: it thresholds, and dark squares of a linear render need
    # the contrast (on a photo, already gamma-encoded, it only brightens the dark squares).
    return np.clip(255.0 * (np.clip(small, 0, None) / hi) ** (1 / 2.2), 0, 255).astype(np.uint8), scale


def _find_classic(img: np.ndarray, cols: int, rows: int, fast_check: bool = False) -> np.ndarray | None:
    """findChessboardCorners' grid (rows, cols, 2) at full-resolution pixel coordinates, or None.

    It fails on some boards that touch the image border; a grey frame around the image and a few
    flag sets fix most of those. Adaptive thresholding copes with vignetting and uneven light.
    ``fast_check``: each flag set with CALIB_CB_FAST_CHECK, which only ever adds an early "not
    found" (a grid it lets through is the full search's grid, corner for corner).
    """
    small8, scale = _finder_image(img, _FIND_MAX_WIDTH)
    pad = 32
    padded = cv2.copyMakeBorder(small8, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=128)
    adaptive = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    check = cv2.CALIB_CB_FAST_CHECK if fast_check else 0
    for image, offset, flags in [(padded, pad, adaptive), (small8, 0, adaptive), (padded, pad, 0), (small8, 0, 0)]:
        found, corners = cv2.findChessboardCorners(image, (cols, rows), flags=flags | check)
        if found:
            coarse = corners.reshape(rows, cols, 2).astype(np.float64) - offset
            # The finder works in the resized image's pixel centres; map back to full resolution.
            return (coarse + 0.5) / scale - 0.5
    return None


def _find_sb(img: np.ndarray, cols: int, rows: int, max_width: int | None) -> np.ndarray | None:
    """findChessboardCornersSB's grid (rows, cols, 2) at full-resolution pixel coordinates, or None.

    At full resolution (max_width None) its own sub-pixel fit is the result (``detector="sb"``);
    downscaled it only finds the grid for cornerSubPix (the fallback of ``detector="auto"``).
    """
    small8, scale = _finder_image(img, max_width)
    # Not CALIB_CB_NORMALIZE_IMAGE: its histogram equalisation loses every board in front of a
    # large dark background (measured: 0 of 36 JPEG photos found, 36 of 36 without it).
    flags = cv2.CALIB_CB_EXHAUSTIVE | (cv2.CALIB_CB_ACCURACY if scale == 1.0 else 0)
    found, corners = cv2.findChessboardCornersSB(small8, (cols, rows), flags=flags)
    if not found:
        return None
    return (corners.reshape(rows, cols, 2).astype(np.float64) + 0.5) / scale - 0.5


def _refine(ordered: np.ndarray, img: np.ndarray, cols: int, rows: int, blur_sigma_px: float) -> tuple[np.ndarray | None, str]:
    """cornerSubPix on the pre-blurred image, per-corner windows; (corners, "") or (None, why)."""
    h, w = img.shape
    square = _local_square_px(ordered.reshape(rows, cols, 2))
    # The blur may not reach the neighbouring saddles: on squares under 12 px a 2 px blur pulls
    # corners by up to 1.7 px (measured on 5 px squares; 0.25 px with sigma = square / 6).
    blur_sigma_px = min(blur_sigma_px, max(0.5, float(np.median(square)) / 6))
    blurred = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur_sigma_px)
    # Per-corner windows: half a square (the saddle's own neighbourhood, not its neighbours'),
    # kept inside the image so the border never enters the sums.
    border = np.minimum.reduce([ordered[:, 0], ordered[:, 1], w - 1 - ordered[:, 0], h - 1 - ordered[:, 1]])
    halves = np.clip(np.minimum(_WINDOW_FRACTION * square, border - 2 * blur_sigma_px - 1), 2, _MAX_HALF_WINDOW)
    refined = np.empty_like(ordered)
    for half in np.unique(halves.astype(int)):
        sel = halves.astype(int) == half
        pts = ordered[sel].astype(np.float32).reshape(-1, 1, 2).copy()
        refined[sel] = cv2.cornerSubPix(blurred, pts, (int(half), int(half)), (-1, -1), _SUBPIX_CRITERIA).reshape(-1, 2)
    moved = np.linalg.norm(refined - ordered, axis=1)
    limit = np.maximum(halves, 4.0)
    if np.any(moved > limit):
        k = int(np.argmax(moved - limit))
        return None, f"cornerSubPix moved corner {k} by {moved[k]:.1f} px, more than its window: blurred or occluded board"
    off = _off_grid(refined.reshape(rows, cols, 2))
    if np.any(off > _OFF_GRID_FRACTION):
        k = int(np.argmax(off))
        return None, (f"corner {k} lies {off[k]:.0%} of a square off the grid its neighbours predict: a finder error "
                      "(glare, a crease or noise at that corner)")
    return refined, ""


def _off_grid(grid: np.ndarray) -> np.ndarray:
    """Per corner, its distance from the nearest prediction by two grid neighbours, in local squares.

    Predictions: the midpoint of the two neighbours on either side, or the extrapolation from the
    next two on one side, along rows and columns. Perspective and lens distortion bend the grid
    lines by a few % of a square; a corner the finder put on the wrong saddle is off by ~a square,
    and the best of its predictions (some may use a bad neighbour) still sees it.
    """
    rows, cols = grid.shape[:2]
    best = np.full((rows, cols), np.inf)
    square = _local_square_px(grid).reshape(rows, cols)
    for g, b, sq in ((grid, best, square), (grid.transpose(1, 0, 2), best.T, square.T)):
        n = g.shape[1]
        preds = []
        if n >= 3:
            mid = np.full_like(g, np.nan)
            mid[:, 1:-1] = 0.5 * (g[:, :-2] + g[:, 2:])
            left = np.full_like(g, np.nan)
            left[:, 2:] = 2 * g[:, 1:-1] - g[:, :-2]
            right = np.full_like(g, np.nan)
            right[:, :-2] = 2 * g[:, 1:-1] - g[:, 2:]
            preds = [mid, left, right]
        for p in preds:
            d = np.linalg.norm(g - p, axis=2) / sq
            np.fmin(b, d, out=b)
    return np.where(np.isfinite(best), best, 0.0).ravel()


def _why_not_found(img: np.ndarray, cols: int, rows: int, tried: str) -> str:
    """The reason for an image without a complete grid, naming the cause when the image shows it.

    findChessboardCornersSB with CALIB_CB_LARGER finds the largest visible piece of a board (any
    size from 3 x 3, its size in the meta grid): a piece smaller than the board, with corners near
    the image edge, is a board partly outside the image.
    """
    why = f"no complete {cols} x {rows} grid of inner corners found ({tried})"
    small8, _ = _finder_image(img, _FIND_MAX_WIDTH)
    found, piece, meta = cv2.findChessboardCornersSBWithMeta(small8, (3, 3), cv2.CALIB_CB_LARGER | cv2.CALIB_CB_EXHAUSTIVE)
    if found and meta is not None and meta.size < cols * rows:
        uv = piece.reshape(-1, 2)
        H, W = small8.shape
        square = float(np.median(np.linalg.norm(np.diff(uv, axis=0), axis=1)))
        edge = float(min(uv[:, 0].min(), uv[:, 1].min(), W - 1 - uv[:, 0].max(), H - 1 - uv[:, 1].max()))
        part = f"only {meta.size} of its {cols * rows} inner corners are visible"
        if edge < 2.0 * square:
            return f"{why}: {part}, next to the image edge: the board is partly outside the image; keep every inner corner inside the frame"
        return f"{why}: {part}: the board is partly occluded or in shadow"
    return f"{why}: every inner corner must be visible; the board may be outside the image, occluded, too small, too oblique or blurred"


def detect_corners(img: np.ndarray, cols: int, rows: int, blur_sigma_px: float = DETECT_BLUR_SIGMA_PX, *,
                   detector: str = "auto", first_square: str = DEFAULT_FIRST_SQUARE) -> Detection:
    """Corners of a cols x rows inner-corner board in a linear image (h, w) float, board order.

    ``detector``: ``classic`` (findChessboardCorners, then cornerSubPix), ``sb``
    (findChessboardCornersSB with its own sub-pixel fit) or ``auto`` (classic; where it finds no
    grid or its refinement fails, SB's grid refined by the same cornerSubPix, so every corner of a
    capture has the same refinement). ``first_square``: the colour of square (0, 0), ``black`` (the
    renderer's) or ``white``; ``auto`` is decided per capture by detect_capture, not per image.
    """
    if detector not in DETECTORS:
        raise DataError(f"detector: {detector!r} is not one of {list(DETECTORS)}")
    if first_square not in ("black", "white"):
        raise DataError(f"first_square: {first_square!r} must be 'black' or 'white' for one image (auto is per capture: detect_capture)")
    # The fast check first: where the full search fails, it fails slowly (1-2 s per flag set on a noisy
    # tank image, against milliseconds for a find), and the fast check rejects most of those images
    # at once. It also rejects some boards the full search finds, so the full search stays, last.
    # On the paper's tank captures this cut detection from 90 to 38 CPU-s (liu2022-sim-tank, 56
    # images x 5 noise levels); 4 of those 280 detections moved, by at most 0.035 px (another flag
    # set's grid, refined by the same cornerSubPix), none of the clean or sun2024 captures' moved.
    finders = {"classic": ("classic-fast", "classic"), "sb": ("sb",), "auto": ("classic-fast", "sb", "classic")}[detector]
    failures = []
    for finder in finders:
        if finder.startswith("classic"):
            grid = _find_classic(img, cols, rows, fast_check=finder == "classic-fast")
            finder = "classic"
        else:
            grid = _find_sb(img, cols, rows, None if detector == "sb" else _FIND_MAX_WIDTH)
        if grid is None:
            continue
        ordered, why = _grid_order(grid, img, cols, rows)
        if ordered is not None:
            corners, why = (ordered, "") if detector == "sb" else _refine(ordered, img, cols, rows, blur_sigma_px)
            if corners is not None:
                return Detection(corners if first_square == "black" else turn_board(corners, cols, rows), "", finder)
        if f"{finder}: {why}" not in failures:  # the full search often refinds the fast check's grid
            failures.append(f"{finder}: {why}")
    if failures:
        return Detection(None, "; ".join(failures))
    return Detection(None, _why_not_found(img, cols, rows, " then ".join(dict.fromkeys(f.removesuffix("-fast") for f in finders))))


# ChArUco refinement: the chessboard's own (cornerSubPix on the pre-blurred image, half-square
# windows) after painting each marker over with the white of its square, so the windows see a
# chessboard. Measured on aquacal-2cam-charuco, optics only, all 12 water + 10 in-air views of both
# cameras (44 images), per-image mean |detected - true|:
#   full resolution (~30-60 px squares): median 0.0104 px, worst 0.0204 (a chessboard in the same
#     poses: median 0.0095, worst 0.0211); the earlier gradient fit over a cross of pixels inside
#     the markers' white inset: median 0.018, worst 0.042 (19 of 44 images over 0.02);
#   half resolution (15-31 px squares): median 0.0119, worst 0.056 (chessboard: worst 0.026); the
#     cross fit: median 0.017, worst 0.077 (18 over 0.02). The images over 0.02 are the most
#     distant, most oblique views (15-16 px squares), where the chessboard is over 0.02 too, and
#     boards whose rows lie within ~10 deg of the pixel rows: in-air view 1 of the 2 + 2 view
#     capture (18 px squares, rows 6-8 deg off) gives 0.0204 / 0.0218 px (left / right), a
#     chessboard in the same poses 0.0191 / 0.0220 with the chess detector. Edges that nearly follow
#     the pixel grid make cornerSubPix lock to the pixel phase; spp 1024 changes nothing, more blur
#     helps (the chessboard: 0.0161 at sigma 3 px), tests/test_charuco.py keeps the case as xfail.
# The cross fit's error came from its few pixels: a strip of 0.075 squares either side of each grid
# line leaves the blurred edge truncated where the marker edges start, and no weighting damps the
# far arms where refraction bends the edges.
_CHARUCO_PAINT_MARGIN_SQUARES = 0.02  # the painted square reaches this far past each marker's edge
_CHARUCO_PAINT_DILATE_MIN_SQUARE_PX = 30  # from this square size the paint also covers 1 px more (the marker's anti-aliased rim)
_CHARUCO_BLUR_PER_SQUARE = 1 / 12  # sigma = square / 12 in 0.5..2 px (measured at half resolution: square / 8 0.0146 px median)
_CHARUCO_BLUR_RANGE_PX = (0.5, 2.0)
_CHARUCO_MIN_CORNERS = 6  # fewer seen corners make no usable view
_CHARUCO_UPSAMPLE = 2
_CHARUCO_UPSAMPLE_MAX_SIDE = 2048  # larger images have marker cells big enough to decode at their own size


def charuco_board_of(board: dict):
    """uwbench.scenes.spec.BoardSpec of capture.json's ChArUco board record (its OpenCV CharucoBoard: .opencv_charuco())."""
    from uwbench.scenes.spec import BoardSpec

    return BoardSpec(int(board["cols"]), int(board["rows"]), float(board["square_mm"]), type="charuco",
                     dictionary=board["dictionary"], marker_ratio=float(board["marker_ratio"]))


_SQUARE_UNIT = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)


def _paint_markers(img: np.ndarray, uv: np.ndarray, corner_mm: np.ndarray, markers_mm: np.ndarray, square_mm: float,
                   square_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(a copy of ``img`` with every marker whose square has 4 or more detected corners within 1.6 squares
    painted over, out to _CHARUCO_PAINT_MARGIN_SQUARES past its edge, with the median of the white
    inset around it; placed by the homography (board mm -> px) of those corners, the markers painted (bool))."""
    out = img.copy()
    painted = np.zeros(len(markers_mm), bool)
    dilate = square_px >= _CHARUCO_PAINT_DILATE_MIN_SQUARE_PX
    for m, quad in enumerate(markers_mm):
        centre = quad.mean(axis=0)
        near = np.abs(corner_mm - centre).max(axis=1) <= 1.6 * square_mm
        if near.sum() < 4:
            continue
        H, _ = cv2.findHomography(corner_mm[near], uv[near])
        if H is None:
            continue
        half = float(np.abs(quad - centre).max()) + _CHARUCO_PAINT_MARGIN_SQUARES * square_mm
        paint_px = cv2.perspectiveTransform((centre + _SQUARE_UNIT * half)[None], H)[0]
        inset_px = cv2.perspectiveTransform((centre + _SQUARE_UNIT * (0.5 - _CHARUCO_PAINT_MARGIN_SQUARES) * square_mm)[None], H)[0]
        inside = np.zeros(img.shape, np.uint8)
        cv2.fillConvexPoly(inside, np.round(paint_px).astype(np.int32), 1)
        if dilate:
            inside = cv2.dilate(inside, np.ones((3, 3), np.uint8))
        ring = np.zeros(img.shape, np.uint8)
        cv2.fillConvexPoly(ring, np.round(inset_px).astype(np.int32), 1)
        ring &= 1 - inside
        if ring.sum() < 4:
            continue
        out[inside > 0] = np.median(img[ring > 0])
        painted[m] = True
    return out, painted


def _refine_charuco(img: np.ndarray, ids: np.ndarray, uv: np.ndarray, board) -> np.ndarray:
    """cornerSubPix on the pre-blurred image with its markers painted white (_paint_markers); NaN for
    a corner whose half-square window (plus the blur) the image edge cuts (a one-sided fit is biased)
    or that cornerSubPix moved further than its window."""
    cb = board.opencv_charuco()
    corner_mm = np.asarray(cb.getChessboardCorners(), float)[ids, :2]
    markers_mm = np.asarray(cb.getObjPoints(), float)[:, :, :2]
    one_apart = np.isclose(np.abs(corner_mm[:, None] - corner_mm[None]).sum(axis=2), board.square_mm)
    square = float(np.median(np.linalg.norm(uv[:, None] - uv[None], axis=2)[one_apart])) if one_apart.any() else 20.0
    sigma = float(np.clip(square * _CHARUCO_BLUR_PER_SQUARE, *_CHARUCO_BLUR_RANGE_PX))
    painted_img, painted = _paint_markers(img.astype(np.float32), uv, corner_mm, markers_mm, board.square_mm, square)
    # A corner beside a marker left unpainted (its square's corners not seen, e.g. cut by the image
    # edge) has that marker in its window: measured 0.16-0.18 px off on a board half out of the image.
    beside = np.all(np.abs(markers_mm.mean(axis=1)[None] - corner_mm[:, None]) < board.square_mm, axis=2)
    clean = ~np.any(beside & ~painted[None], axis=1)
    blurred = cv2.GaussianBlur(painted_img, (0, 0), sigma)
    h, w = img.shape
    half = int(np.clip(_WINDOW_FRACTION * square, 2, _MAX_HALF_WINDOW))
    border = np.minimum.reduce([uv[:, 0], uv[:, 1], w - 1 - uv[:, 0], h - 1 - uv[:, 1]])
    inside = (border >= half + 2 * sigma + 1) & clean
    out = np.full_like(uv, np.nan)
    if inside.any():
        pts = uv[inside].astype(np.float32).reshape(-1, 1, 2).copy()
        out[inside] = cv2.cornerSubPix(blurred, pts, (half, half), (-1, -1), _SUBPIX_CRITERIA).reshape(-1, 2)
    moved = np.linalg.norm(out - uv, axis=1)
    out[~(moved <= half)] = np.nan
    return out


def detect_charuco(img: np.ndarray, board) -> Detection:
    """The chessboard corners of a ChArUco board (scenes.spec.BoardSpec) in a linear image, by id.

    cv2.aruco.CharucoDetector finds the markers and interpolates the corners between them, so a
    board partly outside the image or occluded gives the corners it sees: the result is a board-order
    (cols*rows, 2) array with NaN rows for the others (methods.observations), None under
    _CHARUCO_MIN_CORNERS seen corners. Refinement: _refine_charuco.
    """
    # Markers are decoded from a linear 8-bit copy at twice the size: on half-resolution renders
    # (2 px marker cells) that finds 99.5 % of the corners, against 79 % on the finders' gamma copy
    # at its own size (aquacal-2cam-charuco, 8 images); tryRefineMarkers recovers markers the
    # first pass missed from the board's layout.
    hi = float(np.percentile(img, 99.5)) or 1.0
    up = _CHARUCO_UPSAMPLE if max(img.shape) <= _CHARUCO_UPSAMPLE_MAX_SIDE else 1
    img8 = np.clip(255.0 * np.clip(img, 0, None) / hi, 0, 255).astype(np.uint8)
    if up > 1:
        img8 = cv2.resize(img8, None, fx=up, fy=up, interpolation=cv2.INTER_CUBIC)
    params = cv2.aruco.CharucoParameters()
    params.tryRefineMarkers = True
    charuco_corners, charuco_ids, _, marker_ids = cv2.aruco.CharucoDetector(board.opencv_charuco(), params).detectBoard(img8)
    n = 0 if charuco_ids is None else len(charuco_ids)
    if n < _CHARUCO_MIN_CORNERS:
        markers = 0 if marker_ids is None else len(marker_ids)
        return Detection(None, f"ChArUco: {n} of the board's {board.cols * board.rows} corners found ({markers} markers), fewer than "
                               f"{_CHARUCO_MIN_CORNERS}; the board may be outside the image, too small, too oblique or blurred")
    ids = charuco_ids.ravel().astype(int)
    coarse = (charuco_corners.reshape(-1, 2).astype(np.float64) + 0.5) / up - 0.5
    uv = _refine_charuco(img, ids, coarse, board)
    corners = np.full((board.cols * board.rows, 2), np.nan)
    corners[ids] = uv
    if np.isfinite(corners).all(axis=1).sum() < _CHARUCO_MIN_CORNERS:
        return Detection(None, f"ChArUco: fewer than {_CHARUCO_MIN_CORNERS} corners far enough inside the image to refine")
    return Detection(corners, "", "charuco")


def _fail(path: Path, field: str, what: str) -> CaptureError:
    return CaptureError(f"{path}: {field}: {what}")


def load_capture_meta(capture_dir: str | Path) -> dict:
    """capture.json, checked: board, cameras, priors and sets of relative image paths inside the folder."""
    capture_dir = Path(capture_dir)
    path = capture_dir / "capture.json"
    if not path.is_file():
        raise CaptureError(f"{capture_dir} is not a capture: capture.json is missing (run `uwbench render` first)")
    try:
        meta = read_json(path)
    except ValueError as exc:
        raise CaptureError(f"{exc}; re-render the capture or rewrite capture.json") from None
    if not isinstance(meta, dict):
        raise _fail(path, "top level", "must be a JSON object")
    if meta.get("schema", CAPTURE_SCHEMA) != CAPTURE_SCHEMA:
        raise _fail(path, "schema", f"expected 'uwbench.capture/1', got {meta.get('schema')!r}")
    board = meta.get("board")
    if not isinstance(board, dict):
        raise _fail(path, "board", "required, an object with cols, rows, square_mm")
    for key in ("cols", "rows"):
        v = board.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 2:
            raise _fail(path, f"board.{key}", f"must be an integer >= 2 (inner corners), got {v!r}")
    sq = board.get("square_mm")
    if isinstance(sq, bool) or not isinstance(sq, (int, float)) or not np.isfinite(sq) or sq <= 0:
        raise _fail(path, "board.square_mm", f"must be a positive number of mm, got {sq!r}")
    kind = board.get("type", "chess")
    if kind not in ("chess", "charuco"):
        raise _fail(path, "board.type", f"must be 'chess' or 'charuco', got {kind!r}")
    if kind == "charuco":
        from uwbench.scenes.spec import SpecError, _parse_board

        try:  # the spec's own checks of a ChArUco board (dictionary name, markers enough, ratio)
            _parse_board({k: board[k] for k in ("cols", "rows", "square_mm", "type", "dictionary", "marker_ratio") if k in board})
        except SpecError as exc:
            raise _fail(path, "board", f"{exc}") from None
    elif (board["cols"] + board["rows"]) % 2 == 0:
        raise _fail(path, "board", f"cols + rows must be odd (got {board['cols']} + {board['rows']}): such a board looks the same "
                    "turned by 180 degrees, so its corners cannot be ordered alike in every view; count the inner corners "
                    "again, or print a board such as 9 x 6")
    if board.get("first_square", DEFAULT_FIRST_SQUARE) not in FIRST_SQUARES:
        raise _fail(path, "board.first_square", f"must be one of {list(FIRST_SQUARES)} (the colour of the square diagonally "
                    f"outside corner 0), got {board.get('first_square')!r}")
    cams = meta.get("cameras")
    if not isinstance(cams, list) or not cams:
        raise _fail(path, "cameras", "required, a non-empty list of {name, image_size}")
    for i, c in enumerate(cams):
        if not isinstance(c, dict) or not isinstance(c.get("name"), str) or not c["name"]:
            raise _fail(path, f"cameras[{i}].name", "required, a non-empty string")
        size = c.get("image_size")
        if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
            raise _fail(path, f"cameras[{i}].image_size", f"must be [width, height] in pixels, got {size!r}")
    names = [c["name"] for c in cams]
    if not isinstance(meta.get("priors"), dict):
        raise _fail(path, "priors", "required, an object with n_air, n_glass, n_water")
    sets = meta.get("sets")
    if not isinstance(sets, dict) or not sets:
        raise _fail(path, "sets", f"required, an object of {list(SETS)} lists of views")
    root = capture_dir.resolve()
    for set_name, views in sets.items():
        if set_name not in SETS:
            raise _fail(path, f"sets.{set_name}", f"unknown set; sets are {list(SETS)}")
        if not isinstance(views, list):
            raise _fail(path, f"sets.{set_name}", "must be a list of views {images: {camera: path}}")
        for k, v in enumerate(views):
            imgs = v.get("images") if isinstance(v, dict) else None
            if not isinstance(imgs, dict) or not imgs:
                raise _fail(path, f"sets.{set_name}[{k}].images", "required, an object {camera: relative image path}")
            for cam, rel in imgs.items():
                where = f"sets.{set_name}[{k}].images.{cam}"
                if cam not in names:
                    raise _fail(path, where, f"camera {cam!r} is not in cameras ({names})")
                if not isinstance(rel, str) or not rel or Path(rel).is_absolute() or not (root / rel).resolve().is_relative_to(root):
                    raise _fail(path, where, f"must be a path relative to the capture folder, inside it (got {rel!r})")
    return meta


def verify_capture(capture_dir: str | Path, meta: dict) -> str | None:
    """The capture's key after checking that it is one finished render; None for a user's own photos.

    A rendered capture must have its manifest, marked complete, and capture.json and every image it
    lists must hash to the manifest's digests: otherwise the folder may mix two renders (a spec
    changed, the render interrupted) and its corners would silently belong to neither.
    """
    capture_dir = Path(capture_dir)
    finish = f"finish or redo it with `uwbench render SPEC --out {capture_dir}` (SPEC: the spec or preset it was rendered from)"
    try:
        manifest = read_manifest(capture_dir)
    except ValueError as exc:
        raise CaptureError(f"{exc}; the render cannot be verified: {finish}") from None
    if manifest is None:
        # truth.json's existence (never its contents) also says "rendered": captures written before
        # capture.json carried the flag.
        if meta.get("rendered") is True or (capture_dir / "truth.json").exists():
            raise CaptureError(f"{capture_dir}: a rendered capture without its {CACHE_FILE}, so its images cannot be verified; {finish}")
        return None
    if not manifest.get("complete"):
        raise CaptureError(
            f"{capture_dir}: the render did not finish ({CACHE_FILE} says complete: false), its images may mix two "
            f"specs; {finish}"
        )
    files = manifest.get("files", {})
    rels = ["capture.json"] + [rel for views in meta["sets"].values() for v in views for rel in v["images"].values()]
    for rel in rels:
        if rel not in files:
            raise CaptureError(f"{capture_dir / rel}: not part of the render recorded in {CACHE_FILE}; {finish}")
        p = capture_dir / rel
        if not p.is_file() or sha256_file(p) != files[rel]:
            raise CaptureError(f"{p}: missing or changed since it was rendered (its hash differs from {CACHE_FILE}); {finish}")
    return manifest.get("key")


def _read_checked(path: Path, cam: dict) -> np.ndarray:
    img = read_linear(path)
    w, h = cam["image_size"]
    if img.shape != (h, w):
        raise CaptureError(
            f"{path}: image is {img.shape[1]} x {img.shape[0]} px but capture.json gives camera {cam['name']!r} "
            f"{w} x {h}; replace the image or correct cameras[].image_size"
        )
    return img


def _resolve_first_square(first_square: str, dets: dict) -> str:
    """The colour of square (0, 0) for the whole capture; ``auto``: the majority over its images.

    Either colour gives a consistent board frame (cols + rows odd); ``auto`` takes the one that
    puts corner 0 nearer the image's top-left than the opposite corner in most images, i.e. the
    board frame the board was mostly held in (x right, y down). Decided once, so every view of
    the capture uses the same corner 0; a tie keeps the renderer's black.
    """
    if first_square != "auto":
        return first_square
    votes = [np.sum(d.corners[0]) > np.sum(d.corners[-1]) for d in dets.values() if d.corners is not None]
    return "white" if 2 * sum(votes) > len(votes) else "black"


def observation_source(capture_dir: Path, capture_key: str | None, detector: str, intensity_noise_gray: float,
                       noise_seed: int) -> dict:
    """What observations.json's ``source`` records about how it was made; equal sources, equal corners.

    ``capture_json`` (the SHA-256 of capture.json) is what tells a user's own photos, which have no
    render key, that they were imported again (another board, priors or set of images).
    """
    path = capture_dir / "capture.json"
    return {
        "capture_key": capture_key,
        "capture_json": sha256_file(path) if path.is_file() else None,
        "detector_revision": detector_revision(),
        "detector": detector,
        "intensity_noise_gray": intensity_noise_gray,
        "noise_seed": noise_seed if intensity_noise_gray > 0 else None,
    }


def detect_capture(capture_dir: str | Path, progress: bool = True, *, detector: str = "auto",
                   intensity_noise_gray: float = 0.0, noise_seed: int = 0, out_name: str = "observations.json") -> dict:
    """Detect every image of a capture and write ``out_name`` (observations.json); returns the observations.

    ``detector``: see detect_corners. The board's ``first_square`` in capture.json (default black)
    orders the corners; ``auto`` is decided once for the capture (_resolve_first_square).
    ``intensity_noise_gray`` > 0 adds i.i.d. Gaussian image noise of that many 8-bit grey levels
    (sigma / 255 of full scale) to every image before detection, seeded per image from
    ``noise_seed``: the image-noise sweeps of the reports, without re-rendering.
    """
    return detect_capture_variants(capture_dir, [(intensity_noise_gray, noise_seed, out_name)], progress, detector=detector)[0]


def detect_capture_variants(capture_dir: str | Path, variants: list[tuple[float, int, str]], progress: bool = True, *,
                            detector: str = "auto") -> list[dict]:
    """detect_capture for several (intensity_noise_gray, noise_seed, out_name) at once; each variant's
    file and observations are what detect_capture would give for it alone.

    Each image is read once for all the variants, and its standard-normal noise drawn once per
    noise seed: a level's noise is that draw times sigma, the same numbers numpy's normal(0, sigma)
    gives from the same generator, so the levels of a seed differ only in amplitude, as before.
    """
    from tqdm import tqdm

    if detector not in DETECTORS:
        raise DataError(f"detector: {detector!r} is not one of {list(DETECTORS)}")
    if not variants:
        return []
    capture_dir = Path(capture_dir)
    meta = load_capture_meta(capture_dir)
    key = verify_capture(capture_dir, meta)
    cams_by_name = {c["name"]: c for c in meta["cameras"]}
    board = meta["board"]
    cols, rows = int(board["cols"]), int(board["rows"])
    charuco = charuco_board_of(board) if board.get("type") == "charuco" else None
    if charuco is not None and detector != "auto":
        raise DataError(f"detector: {detector!r} finds chessboards; {capture_dir} has a ChArUco board, found by its markers "
                         "(cv2.aruco): use --detector auto")
    jobs = [(s, i, cam, rel) for s, views in meta["sets"].items() for i, v in enumerate(views) for cam, rel in v["images"].items()]

    def detect(img) -> Detection:
        try:
            return detect_charuco(img, charuco) if charuco is not None else detect_corners(img, cols, rows, detector=detector)
        except cv2.error as exc:  # an image OpenCV's finder cannot take (degenerate content): a failure, not a crash
            return Detection(None, f"OpenCV failed on this image: {exc.err or exc}")

    def detect_one(job) -> list[Detection]:
        set_name, i, cam, rel = job
        img = _read_checked(capture_dir / rel, cams_by_name[cam])
        unit_noise: dict[int, np.ndarray] = {}
        dets = []
        for gray, seed, _ in variants:
            if gray > 0:
                if seed not in unit_noise:
                    rng = np.random.default_rng([seed, SETS.index(set_name), i, list(cams_by_name).index(cam)])
                    unit_noise[seed] = rng.standard_normal(img.shape)
                dets.append(detect((img + (gray / 255.0) * unit_noise[seed]).astype(np.float32)))
            else:
                dets.append(detect(img))
        return dets

    # Images are independent and OpenCV's finders release the GIL: one thread per core OpenCV may
    # use (one inside a pinned worker job). Each image's noise is seeded by its own indices, so the
    # result does not depend on the thread count or order.
    results: list[dict] = [{} for _ in variants]
    with ThreadPoolExecutor(max_workers=max(1, min(cv2.getNumThreads(), len(jobs)))) as threads:
        per_image = threads.map(detect_one, jobs)
        for job, dets in zip(jobs, tqdm(per_image, total=len(jobs), desc="detect", unit="img", disable=not progress,
                                        leave=False)):
            for res, det in zip(results, dets):
                res[job[:3]] = det
    return [_write_observations(capture_dir, meta, key, res, detector, gray, seed, out_name, charuco)
            for res, (gray, seed, out_name) in zip(results, variants)]


def _write_observations(capture_dir: Path, meta: dict, key: str | None, results: dict, detector: str, intensity_noise_gray: float,
                        noise_seed: int, out_name: str, charuco) -> dict:
    """observations.json from one variant's detections {(set, view, camera): Detection}."""
    board = meta["board"]
    cols, rows = int(board["cols"]), int(board["rows"])
    obs = {
        "schema": OBS_SCHEMA,
        "board": {"cols": cols, "rows": rows, "square_mm": float(board["square_mm"])},
        "cameras": [{"name": c["name"], "image_size": list(c["image_size"])} for c in meta["cameras"]],
        "priors": dict(meta["priors"]),
        "sets": {},
        "failures": [],
    }
    for set_name, views in meta["sets"].items():
        for i, v in enumerate(views):
            for cam, rel in v["images"].items():
                det = results[(set_name, i, cam)]
                if det.corners is None:
                    log.warning("%s: %s", rel, det.reason)
                    obs["failures"].append({"set": set_name, "view": i, "camera": cam, "image": rel, "reason": det.reason})
    if charuco is None:
        first_square = _resolve_first_square(board.get("first_square", DEFAULT_FIRST_SQUARE), results)
        if first_square == "white":
            results = {k: Detection(turn_board(d.corners, cols, rows), d.reason, d.found_by) if d.corners is not None else d
                       for k, d in results.items()}
        obs["board"]["first_square"] = first_square
    else:  # the markers' ids number the corners: no colour decides the order
        obs["board"].update(type="charuco", dictionary=charuco.dictionary, marker_ratio=charuco.marker_ratio)
    for set_name, views in meta["sets"].items():
        obs["sets"][set_name] = []
        for i, v in enumerate(views):
            dets = {cam: results[(set_name, i, cam)] for cam in v["images"]}
            obs["sets"][set_name].append({
                "images": dict(v["images"]),
                "corners": {cam: corners_to_json(d.corners) for cam, d in dets.items()},
                "found_by": {cam: d.found_by for cam, d in dets.items() if d.corners is not None},
            })
    obs["schema"] = schema_for(c for views in obs["sets"].values() for v in views for c in v["corners"].values())
    obs["source"] = observation_source(capture_dir, key, detector, intensity_noise_gray, noise_seed)
    atomic_write_json(capture_dir / out_name, obs)
    return obs


def _capture_key(capture_dir: Path) -> str | None:
    """The manifest's key (None without one); CaptureError naming the manifest when it is corrupt."""
    try:
        manifest = read_manifest(capture_dir)
    except ValueError as exc:
        raise CaptureError(f"{exc}; re-render with `uwbench render SPEC --out {capture_dir}`") from None
    return None if manifest is None else manifest.get("key")


def stale_reason(capture_dir: str | Path, obs_path: str | Path) -> str:
    """Why ``obs_path`` no longer describes the capture's images ("" when it still does).

    A rendered capture's manifest key changes with every re-render; a user's own photos have no
    key, and their observations are stale when capture.json changed (``uwbench import`` again).
    Photos replaced under the same names are not seen: detect again after replacing any.
    """
    capture_dir = Path(capture_dir)
    key = _capture_key(capture_dir)
    try:
        data = read_json(obs_path)
    except ValueError:
        return f"{obs_path} is unreadable"
    src = data.get("source") if isinstance(data, dict) else None
    src = src if isinstance(src, dict) else {}
    if key is None:
        meta_path = capture_dir / "capture.json"
        was = src.get("capture_json")
        if was is not None and meta_path.is_file() and was != sha256_file(meta_path):
            return f"{obs_path} was detected from an earlier {meta_path} (imported again since)"
        return ""
    if src.get("capture_key") != key:
        return f"{obs_path} was detected from another render of {capture_dir} (capture key {str(src.get('capture_key'))[:12]}, now {key[:12]})"
    if src.get("detector_revision") != detector_revision():
        return f"{obs_path} was made by another detector ({src.get('detector_revision')}; now {detector_revision()})"
    return ""


def observations_name(intensity_noise_gray: float, noise_seed: int) -> str:
    return "observations.json" if intensity_noise_gray == 0 else f"observations_noise{intensity_noise_gray:g}gray_seed{noise_seed}.json"


def ensure_observations(capture_dir: str | Path, progress: bool = True, *, detector: str = "auto",
                        intensity_noise_gray: float = 0.0, noise_seed: int = 0) -> Path:
    """The capture's observations file, detected again only when the capture or the detector changed."""
    return ensure_observations_many(capture_dir, [(intensity_noise_gray, noise_seed)], progress, detector=detector)[0]


# One detection of a capture at a time in a process (`uwbench run paper` detects captures in a
# background thread that the main thread may ask for too): the second caller waits, then finds the
# first's files fresh instead of detecting them again.
_DETECT_LOCKS: dict[str, threading.Lock] = {}
_DETECT_LOCKS_GUARD = threading.Lock()


def _detect_lock(capture_dir: Path) -> threading.Lock:
    with _DETECT_LOCKS_GUARD:
        return _DETECT_LOCKS.setdefault(str(capture_dir.resolve()), threading.Lock())


def ensure_observations_many(capture_dir: str | Path, levels: list[tuple[float, int]], progress: bool = True, *,
                             detector: str = "auto") -> list[Path]:
    """ensure_observations for several (intensity_noise_gray, noise_seed): the stale ones detected in one pass."""
    capture_dir = Path(capture_dir)
    lock = _detect_lock(capture_dir)
    if progress and lock.locked():
        print(f"detect {capture_dir.name}: waiting for the detection running in the background", file=sys.stderr, flush=True)
    with lock:
        return _ensure_observations_many(capture_dir, levels, progress, detector)


def _ensure_observations_many(capture_dir: Path, levels: list[tuple[float, int]], progress: bool, detector: str) -> list[Path]:
    key = _capture_key(capture_dir)
    paths, stale = [], []
    for gray, seed in levels:
        p = capture_dir / observations_name(gray, seed)
        paths.append(p)
        want = observation_source(capture_dir, key, detector, gray, seed)
        if p.is_file() and want["capture_key"] is not None:
            try:
                data = read_json(p)
            except ValueError:
                data = None  # unreadable: detected again below
            if isinstance(data, dict) and data.get("source") == want:
                continue
        if all(p.name != name for _, _, name in stale):  # one detection per file (gray 0 ignores the seed)
            stale.append((gray, seed, p.name))
    detect_capture_variants(capture_dir, stale, progress, detector=detector)
    return paths
