"""Chessboard corner finding: one image -> the inner corners in board order.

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
A symmetric board (cols + rows even), whose colours the turn keeps, is read as bench.rig.board_symmetry says.
"""

from __future__ import annotations

import cv2
import numpy as np

from uwbench.bench.rig.board_symmetry import canonical_reading, is_symmetric
from uwbench.bench.rig.detection import (
    DEFAULT_FIRST_SQUARE,
    DETECTORS,
    MAX_HALF_WINDOW,
    SUBPIX_CRITERIA,
    WINDOW_FRACTION,
    Detection,
)
from uwbench.core.errors import DataError

DETECT_BLUR_SIGMA_PX = 2.0  # measured: sigma 2 px brings a 256-spp render to ~0.01 px
_FIND_MAX_WIDTH = 1024
_OFF_GRID_FRACTION = 0.3  # of a square: a wrong saddle is ~1 square off, distortion bends the grid by a few %


def _square_contrast(grid: np.ndarray, blurred: np.ndarray, cols: int, rows: int) -> float:
    """Mean of the squares with (a + b) odd minus those with (a + b) even, for one grid order.

    Positive when the even squares are black: square (0, 0) black, the renderer's board.
    """
    centres = 0.25 * (grid[:-1, :-1] + grid[1:, :-1] + grid[:-1, 1:] + grid[1:, 1:])  # squares a = 1..cols-1, b = 1..rows-1
    b, a = np.mgrid[1:rows, 1:cols]
    vals = cv2.remap(blurred, centres[..., 0].astype(np.float32), centres[..., 1].astype(np.float32), cv2.INTER_LINEAR)
    return float(vals[(a + b) % 2 == 1].mean() - vals[(a + b) % 2 == 0].mean())


def _grid_order(grid: np.ndarray, img: np.ndarray, cols: int, rows: int) -> tuple[np.ndarray | None, str, str]:
    """Board order with square (0, 0) black from OpenCV's grid (rows, cols, 2): handedness, then colours.

    Of the four readings of the grid two are right-handed (board x, y and z, away from the camera,
    appear right-handed in the image: x right, y down); they differ by the 180-degree turn, which
    with cols + rows odd swaps the square colours. The one whose even squares are dark is returned;
    a board printed the other way round is the same order turned (turn_board). A symmetric board
    (cols + rows even) has both readings' colours alike: the reading with corner 0 nearest the
    image's top-left is returned (board_symmetry.canonical_reading), with the colour of its square
    (0, 0) as seen. Returns (corners, why none, colour seen).
    """
    blurred = cv2.GaussianBlur(img, (0, 0), 1.0)
    symmetric = is_symmetric(cols, rows)
    best, best_contrast, sign = None, 0.0, 0.0
    for g in (grid, grid[::-1, ::-1], grid[:, ::-1], grid[::-1, :]):
        ex = g[0, 1] - g[0, 0]
        ey = g[1, 0] - g[0, 0]
        if ex[0] * ey[1] - ex[1] * ey[0] <= 0:
            continue
        contrast = _square_contrast(g, blurred, cols, rows)
        if (abs(contrast) if symmetric else contrast) > best_contrast:
            best, best_contrast, sign = g, abs(contrast) if symmetric else contrast, contrast
    if best is None:
        return None, "no orientation of the detected grid has the board's colour pattern", ""
    if symmetric:
        return canonical_reading(best.reshape(-1, 2), cols, rows), "", "black" if sign > 0 else "white"
    return best.reshape(-1, 2), "", ""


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
    halves = np.clip(np.minimum(WINDOW_FRACTION * square, border - 2 * blur_sigma_px - 1), 2, MAX_HALF_WINDOW)
    refined = np.empty_like(ordered)
    for half in np.unique(halves.astype(int)):
        sel = halves.astype(int) == half
        pts = ordered[sel].astype(np.float32).reshape(-1, 1, 2).copy()
        refined[sel] = cv2.cornerSubPix(blurred, pts, (int(half), int(half)), (-1, -1), SUBPIX_CRITERIA).reshape(-1, 2)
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
        ordered, why, seen = _grid_order(grid, img, cols, rows)
        if ordered is not None:
            corners, why = (ordered, "") if detector == "sb" else _refine(ordered, img, cols, rows, blur_sigma_px)
            if corners is not None:
                if seen:  # a symmetric board: its colours order nothing, and its reading is already chosen
                    return Detection(corners, "", finder, seen)
                return Detection(corners if first_square == "black" else turn_board(corners, cols, rows), "", finder)
        if f"{finder}: {why}" not in failures:  # the full search often refinds the fast check's grid
            failures.append(f"{finder}: {why}")
    if failures:
        return Detection(None, "; ".join(failures))
    return Detection(None, _why_not_found(img, cols, rows, " then ".join(dict.fromkeys(f.removesuffix("-fast") for f in finders))))
