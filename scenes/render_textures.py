"""Textures the renderer maps onto its shapes: the chessboard, the ChArUco board, the seeded background, the
ball bar's speckled spheres."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from uwbench.scenes.spec_model import BackgroundSpec, BoardSpec


def board_texture(board: BoardSpec, black_level: float) -> np.ndarray:
    """One texel per square, margin included; square (a, b) covering x in [(a-1)s, a s] is black iff a+b even.

    Rows run along board y. Square (0, 0), diagonally outside corner 0, is black; with cols + rows
    odd the 180-degree rotation swaps the colours, which is what orders the corners. A ChArUco
    board: charuco_texture.
    """
    if board.is_charuco:
        return charuco_texture(board, black_level)
    m = board.margin_squares
    H, W = board.rows + 1 + 2 * m, board.cols + 1 + 2 * m
    tex = np.ones((H, W), dtype=np.float32)
    b, a = np.mgrid[0 : board.rows + 1, 0 : board.cols + 1]
    tex[m : m + board.rows + 1, m : m + board.cols + 1] = np.where((a + b) % 2 == 0, black_level, 1.0)
    return tex


# Texels per square of a ChArUco texture are searched up to this; the texture stays under ~64 MB.
_CHARUCO_MAX_TEXELS_PER_SQUARE = 480


def charuco_texels_per_square(board: BoardSpec) -> int:
    """The fewest texels per square that put every square and marker-cell edge on a texel edge.

    With nearest filtering an edge on a texel boundary is as exact as the chessboard's one texel
    per square: the square corners are (any integer count keeps those exact), and so are the
    markers' cells when the marker side and its white inset are whole multiples of a texel.
    Ratios no count up to _CHARUCO_MAX_TEXELS_PER_SQUARE aligns get that many (markers then
    within 1/480 of a square; the corners stay exact).
    """
    import cv2

    cells = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary)).markerSize + 2  # + the black border
    for p in range(cells, _CHARUCO_MAX_TEXELS_PER_SQUARE + 1):
        marker = board.marker_ratio * p
        inset = (p - marker) / 2
        if abs(marker / cells - round(marker / cells)) < 1e-9 and abs(inset - round(inset)) < 1e-9:
            return p
    return _CHARUCO_MAX_TEXELS_PER_SQUARE


def charuco_texture(board: BoardSpec, black_level: float) -> np.ndarray:
    """OpenCV's own image of the ChArUco board (CharucoBoard.generateImage), white margin added.

    Rows run along board y, like board_texture's; square (0, 0) is black as there, so the corners
    (the chessboard's) are where a chessboard of the same size has them.
    """
    p = charuco_texels_per_square(board)
    sx, sy = board.cols + 1, board.rows + 1
    img = board.opencv_charuco().generateImage((sx * p, sy * p), marginSize=0, borderBits=1)
    m = board.margin_squares * p
    tex = np.ones((sy * p + 2 * m, sx * p + 2 * m), dtype=np.float32)
    tex[m : m + sy * p, m : m + sx * p] = np.where(img < 128, black_level, 1.0)
    return tex


_BACKGROUND_TILE_TEXELS = 64  # texels per feature (tile side, pebble): ~2 mm for 150 mm features
_BACKGROUND_PERIOD = 8  # features per texture period (the texture repeats beyond it)


def background_texture(bg: BackgroundSpec, seed: int) -> np.ndarray:
    """The background's albedo, one period (square, float32, values in [0, 1]), seeded.

    A wall: square tiles with per-tile albedo (uniform +- contrast / 2), 5 % of the side dark grout,
    and a fine mottle. A floor: sand noise at three scales plus pebbles (discs of 0.3-1 feature,
    lighter or darker). Both wrap seamlessly, so the repeat has no seam edge.
    """
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng([seed, 0xBAC6])
    p, n = _BACKGROUND_TILE_TEXELS, _BACKGROUND_PERIOD
    size = p * n
    c = bg.contrast
    if bg.kind == "wall":
        tiles = 1.0 + c * rng.uniform(-0.5, 0.5, (n, n))
        rel = np.kron(tiles, np.ones((p, p)))
        grout = max(1, round(0.05 * p))
        idx = np.arange(size) % p
        line = (idx < grout)
        rel[line, :] = 1.0 - c
        rel[:, line] = 1.0 - c
        mottle = gaussian_filter(rng.standard_normal((size, size)), 2.0, mode="wrap")
        rel = rel + 0.1 * c * mottle / mottle.std()
    else:
        rel = np.zeros((size, size))
        for sigma, weight in ((2.0, 0.25), (8.0, 0.35), (32.0, 0.4)):
            octave = gaussian_filter(rng.standard_normal((size, size)), sigma, mode="wrap")
            rel += weight * octave / octave.std()
        rel = 1.0 + 0.25 * c * rel
        v, u = np.mgrid[0:size, 0:size]
        for _ in range(3 * n):
            cu, cv = rng.uniform(0, size, 2)
            radius = rng.uniform(0.15, 0.5) * p
            du = (u - cu + size / 2) % size - size / 2  # wrapped distance: pebbles cross the seam whole
            dv = (v - cv + size / 2) % size - size / 2
            rel[du * du + dv * dv < radius * radius] = 1.0 + c * rng.choice([-0.6, 0.6])
    return np.clip(bg.albedo * rel, 0.0, 1.0).astype(np.float32)


# The ball bar's speckle: dark dots on a light matte sphere, for stereo matching on its surface.
# The albedo stays within [_SPHERE_DOT_ALBEDO, 1]: every sphere pixel is brighter than halfway
# to a black background, and a dot's own edge (a step of 1 - 0.55) is weaker than the outline's
# (>= 0.55), so the outline's derivative maximum stays the outline (bench.rig.spherebar).
_SPHERE_DOT_ALBEDO = 0.55
_SPHERE_DOT_RADIUS_MM = (3.0, 6.0)  # 2-4 px at 3 m behind a flat port: blobs a SIFT detector finds
_SPHERE_DOT_COVER = 0.35  # fraction of the surface inside dots (before overlaps)
_SPHERE_TEXELS = (512, 1024)  # (theta, phi) texels: ~0.46 mm at the equator of a 150 mm sphere


def sphere_texture(radius_mm: float, seed: int, index: int, rotation: np.ndarray | None = None) -> np.ndarray:
    """Sphere ``index``'s albedo in Mitsuba's sphere parametrisation, (theta rows, phi columns), float32.

    Dots are placed on the sphere itself (uniform random centres in the rig frame, radii uniform in
    _SPHERE_DOT_RADIUS_MM, measured along the surface), then sampled at each texel's direction, so
    they stay round on the sphere however the (theta, phi) grid squeezes them near the poles. Texel
    (row i, column j) is theta = pi (i + 0.5) / rows, phi = 2 pi (j + 0.5) / columns, local
    direction (sin theta cos phi, sin theta sin phi, cos theta); ``rotation`` (camera_from_rig's R)
    turns the rig-frame dots into the camera frame the sphere is placed in, so every camera of the
    rig sees the same dot at the same point.
    """
    rng = np.random.default_rng([seed, 0x5B1E, index])
    lo, hi = (r / radius_mm for r in _SPHERE_DOT_RADIUS_MM)  # angular radii, rad
    mean_cap = np.pi * (lo * lo + lo * hi + hi * hi) / 3.0  # mean of pi a^2 over a uniform in [lo, hi]
    n = max(1, round(_SPHERE_DOT_COVER * 4.0 * np.pi / mean_cap))
    centres = rng.normal(size=(n, 3))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    radii = rng.uniform(lo, hi, n)
    if rotation is not None:
        centres = centres @ np.asarray(rotation, float).T
    rows, cols = _SPHERE_TEXELS
    theta = np.pi * (np.arange(rows) + 0.5) / rows
    phi = 2.0 * np.pi * (np.arange(cols) + 0.5) / cols
    tex = np.ones((rows, cols), dtype=np.float32)
    c_theta = np.arccos(np.clip(centres[:, 2], -1.0, 1.0))
    c_phi = np.arctan2(centres[:, 1], centres[:, 0]) % (2.0 * np.pi)
    for c, ct, cp, a in zip(centres, c_theta, c_phi, radii):
        # The dot's band of rows, and its columns (all of them where the band reaches a pole).
        r0, r1 = np.searchsorted(theta, ct - a), np.searchsorted(theta, ct + a)
        if r0 >= r1:
            continue
        reach = np.sin(a) / max(np.sin(theta[r0:r1]).min(), 1e-12)
        if reach >= 1.0:
            js = np.arange(cols)
        else:
            half = np.arcsin(reach)
            js = np.arange(int(np.floor((cp - half) / (2 * np.pi) * cols - 0.5)),
                           int(np.ceil((cp + half) / (2 * np.pi) * cols - 0.5)) + 1) % cols
        st = np.sin(theta[r0:r1])[:, None]
        d = np.stack([st * np.cos(phi[js])[None], st * np.sin(phi[js])[None],
                      np.broadcast_to(np.cos(theta[r0:r1])[:, None], (r1 - r0, len(js)))], axis=-1)
        inside = d @ c > np.cos(a)
        patch = tex[r0:r1, js]
        patch[inside] = _SPHERE_DOT_ALBEDO
        tex[r0:r1, js] = patch
    return tex
