"""Checkerboard corner detection: ``uwbench detect DIR`` -> DIR/observations.json.

It reads the images and DIR/capture.json (board geometry, camera names and sizes, the user's
priors: what a user knows about their own rig), never truth.json.

Finding uses OpenCV's findChessboardCorners on a downscaled 8-bit copy (speed and robustness);
refinement uses cornerSubPix on the full-resolution *linear* image after a Gaussian pre-blur
(sharp renders alias at edges; the blur turns that into a smooth saddle, see DETECT_BLUR_SIGMA_PX).
OpenCV's row-major order may start at either end of the board; the checker colours decide:
the squares with (a + b) even are black (scenes.render.board_texture), which the 180-degree
turn would make white.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from scenes.io import atomic_write_json

log = logging.getLogger("uwbench.detect")

# Bump when a change to detection changes the corners it returns (invalidates cached observations).
DETECTOR_REVISION = 1
DETECT_BLUR_SIGMA_PX = 2.0  # measured: sigma 2 px brings a 256-spp render to ~0.01 px
_FIND_MAX_WIDTH = 1024
_WINDOW_FRACTION = 0.5
_MAX_HALF_WINDOW = 25
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200, 1e-5)


@dataclass
class Detection:
    corners: np.ndarray | None  # (cols*rows, 2) in board order, or None
    reason: str = ""


def read_linear(path: str | Path) -> np.ndarray:
    """A stored image as float32 in [0, 1] (16-bit or 8-bit PNG, single channel or RGB)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    if img.ndim == 3:
        img = img[..., :3].mean(axis=2)
    scale = 65535.0 if img.dtype == np.uint16 else 255.0 if img.dtype == np.uint8 else 1.0
    return img.astype(np.float32) / scale


def _grid_order(grid: np.ndarray, img: np.ndarray, cols: int, rows: int) -> tuple[np.ndarray | None, str]:
    """Board order from OpenCV's grid (rows, cols, 2): handedness first, then the square colours."""
    candidates = [grid, grid[::-1, ::-1], grid[:, ::-1], grid[::-1, :]]
    blurred = cv2.GaussianBlur(img, (0, 0), 1.0)
    best, best_contrast = None, 0.0
    for g in candidates:
        ex = g[0, 1] - g[0, 0]
        ey = g[1, 0] - g[0, 0]
        # Board x, y and z (away from the camera) appear right-handed in the image (x right, y down).
        if ex[0] * ey[1] - ex[1] * ey[0] <= 0:
            continue
        centres = 0.25 * (g[:-1, :-1] + g[1:, :-1] + g[:-1, 1:] + g[1:, 1:])  # squares a = 1..cols-1, b = 1..rows-1
        b, a = np.mgrid[1:rows, 1:cols]
        vals = cv2.remap(
            blurred,
            centres[..., 0].astype(np.float32),
            centres[..., 1].astype(np.float32),
            cv2.INTER_LINEAR,
        )
        black = vals[(a + b) % 2 == 0].mean()
        white = vals[(a + b) % 2 == 1].mean()
        contrast = white - black
        if contrast > best_contrast:
            best, best_contrast = g, contrast
    if best is None:
        return None, "no orientation of the detected grid has the board's colour pattern"
    return best.reshape(-1, 2), ""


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


def _find_grid(img: np.ndarray, cols: int, rows: int) -> np.ndarray | None:
    """Coarse corners (rows, cols, 2) at full-resolution pixel coordinates, in OpenCV's order.

    findChessboardCorners fails on some boards that touch the image border; a grey frame around
    the image and a few flag sets fix most of those, and the sector-based finder is the last resort.
    """
    h, w = img.shape
    scale = min(1.0, _FIND_MAX_WIDTH / w)
    small = img if scale == 1.0 else cv2.resize(img, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    hi = float(np.percentile(small, 99.5)) or 1.0
    # Display gamma for the finder only: it thresholds, and dark squares need the contrast.
    small8 = np.clip(255.0 * (np.clip(small, 0, None) / hi) ** (1 / 2.2), 0, 255).astype(np.uint8)
    pad = 32
    padded = cv2.copyMakeBorder(small8, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=128)
    adaptive = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    attempts = [(padded, pad, adaptive), (small8, 0, adaptive), (padded, pad, 0), (small8, 0, 0)]
    for image, offset, flags in attempts:
        found, corners = cv2.findChessboardCorners(image, (cols, rows), flags=flags)
        if found:
            break
    else:
        found, corners = cv2.findChessboardCornersSB(small8, (cols, rows), flags=cv2.CALIB_CB_EXHAUSTIVE)
        offset = 0
        if not found:
            return None
    coarse = corners.reshape(rows, cols, 2).astype(np.float64) - offset
    # The finder works in the resized image's pixel centres; map back to full resolution.
    return (coarse + 0.5) / scale - 0.5


def detect_corners(img: np.ndarray, cols: int, rows: int, blur_sigma_px: float = DETECT_BLUR_SIGMA_PX) -> Detection:
    """Corners of a cols x rows inner-corner board in a linear image (h, w) float, board order."""
    h, w = img.shape
    coarse = _find_grid(img, cols, rows)
    if coarse is None:
        return Detection(None, "findChessboardCorners found no complete cols x rows grid")
    ordered, reason = _grid_order(coarse, img, cols, rows)
    if ordered is None:
        return Detection(None, reason)
    blurred = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur_sigma_px)
    # Per-corner windows: half a square (the saddle's own neighbourhood, not its neighbours'),
    # kept inside the image so the border never enters the sums.
    square = _local_square_px(ordered.reshape(rows, cols, 2))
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
        return Detection(None, f"cornerSubPix moved corner {k} by {moved[k]:.1f} px, more than its window: blurred or occluded board")
    return Detection(refined)


def detect_capture(capture_dir: str | Path, progress: bool = True, *, intensity_noise_gray: float = 0.0,
                   noise_seed: int = 0, out_name: str = "observations.json") -> dict:
    """Detect every image of a capture and write ``out_name`` (observations.json); returns the observations.

    ``intensity_noise_gray`` > 0 adds i.i.d. Gaussian image noise of that many 8-bit grey levels
    (sigma / 255 of full scale) to every image before detection, seeded per image from
    ``noise_seed``: the image-noise sweeps of the reports, without re-rendering.
    """
    from tqdm import tqdm

    capture_dir = Path(capture_dir)
    meta_path = capture_dir / "capture.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{capture_dir} is not a capture: capture.json is missing (run `uwbench render` first)")
    meta = json.loads(meta_path.read_text())
    board = meta["board"]
    cols, rows = int(board["cols"]), int(board["rows"])
    obs = {
        "schema": "uwbench.observations/1",
        "board": {"cols": cols, "rows": rows, "square_mm": float(board["square_mm"])},
        "cameras": [{"name": c["name"], "image_size": list(c["image_size"])} for c in meta["cameras"]],
        "priors": dict(meta["priors"]),
        "sets": {},
        "failures": [],
    }
    jobs = [(s, i, cam, rel) for s, views in meta["sets"].items() for i, v in enumerate(views) for cam, rel in v["images"].items()]
    results = {}
    for set_name, i, cam, rel in tqdm(jobs, desc="detect", unit="img", disable=not progress, leave=False):
        img = read_linear(capture_dir / rel)
        if intensity_noise_gray > 0:
            rng = np.random.default_rng([noise_seed, ("water", "air").index(set_name), i, [c["name"] for c in meta["cameras"]].index(cam)])
            img = (img + rng.normal(0.0, intensity_noise_gray / 255.0, img.shape)).astype(np.float32)
        det = detect_corners(img, cols, rows)
        results[(set_name, i, cam)] = det
        if det.corners is None:
            log.warning("%s: %s", rel, det.reason)
            obs["failures"].append({"set": set_name, "view": i, "camera": cam, "image": rel, "reason": det.reason})
    for set_name, views in meta["sets"].items():
        obs["sets"][set_name] = [
            {
                "images": dict(v["images"]),
                "corners": {
                    cam: (None if results[(set_name, i, cam)].corners is None else results[(set_name, i, cam)].corners.tolist())
                    for cam in v["images"]
                },
            }
            for i, v in enumerate(views)
        ]
    obs["source"] = {
        "capture_key": _capture_key(capture_dir),
        "detector_revision": DETECTOR_REVISION,
        "intensity_noise_gray": intensity_noise_gray,
        "noise_seed": noise_seed if intensity_noise_gray > 0 else None,
    }
    atomic_write_json(capture_dir / out_name, obs)
    return obs


def _capture_key(capture_dir: Path) -> str | None:
    try:
        return json.loads((capture_dir / ".uwbench-cache.json").read_text()).get("key")
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def ensure_observations(capture_dir: str | Path, progress: bool = True, *, intensity_noise_gray: float = 0.0,
                        noise_seed: int = 0) -> Path:
    """The capture's observations file, detected again only when the capture or the detector changed."""
    capture_dir = Path(capture_dir)
    name = "observations.json" if intensity_noise_gray == 0 else f"observations_noise{intensity_noise_gray:g}gray_seed{noise_seed}.json"
    p = capture_dir / name
    want = {"capture_key": _capture_key(capture_dir), "detector_revision": DETECTOR_REVISION,
            "intensity_noise_gray": intensity_noise_gray, "noise_seed": noise_seed if intensity_noise_gray > 0 else None}
    if p.is_file():
        try:
            if json.loads(p.read_text()).get("source") == want and want["capture_key"] is not None:
                return p
        except json.JSONDecodeError:
            pass
    detect_capture(capture_dir, progress, intensity_noise_gray=intensity_noise_gray, noise_seed=noise_seed, out_name=name)
    return p
