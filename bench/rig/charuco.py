"""ChArUco corner finding: one image -> the chessboard corners the markers identify, by id."""

from __future__ import annotations

import cv2
import numpy as np

from uwbench.bench.rig.detection import MAX_HALF_WINDOW, SUBPIX_CRITERIA, WINDOW_FRACTION, Detection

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
    half = int(np.clip(WINDOW_FRACTION * square, 2, MAX_HALF_WINDOW))
    border = np.minimum.reduce([uv[:, 0], uv[:, 1], w - 1 - uv[:, 0], h - 1 - uv[:, 1]])
    inside = (border >= half + 2 * sigma + 1) & clean
    out = np.full_like(uv, np.nan)
    if inside.any():
        pts = uv[inside].astype(np.float32).reshape(-1, 1, 2).copy()
        out[inside] = cv2.cornerSubPix(blurred, pts, (half, half), (-1, -1), SUBPIX_CRITERIA).reshape(-1, 2)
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
