"""Detection of a whole capture: every image of capture.json, with optional image noise, written
as observations.json (or a noise variant's file)."""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from uwbench.bench.rig.board_symmetry import is_symmetric, resolve_rig_readings
from uwbench.bench.rig.capture_files import read_checked, verify_capture
from uwbench.bench.rig.capture_meta import load_capture_meta
from uwbench.bench.rig.charuco import charuco_board_of, detect_charuco
from uwbench.bench.rig.chessboard import detect_corners, turn_board
from uwbench.bench.rig.detection import DEFAULT_FIRST_SQUARE, DETECTORS, Detection
from uwbench.bench.rig.source_record import observation_source
from uwbench.core.errors import DataError
from uwbench.core.files import atomic_write_json
from uwbench.methods.observations import OBS_SCHEMA, SETS, corners_to_json, schema_for

log = logging.getLogger("uwbench.detect")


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
        img = read_checked(capture_dir / rel, cams_by_name[cam])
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
    symmetric = charuco is None and is_symmetric(cols, rows)
    if symmetric and len(meta["cameras"]) > 1:
        results = _resolve_symmetric_rig(meta, results, cols, rows, float(board["square_mm"]))
    for set_name, views in meta["sets"].items():
        for i, v in enumerate(views):
            for cam, rel in v["images"].items():
                det = results[(set_name, i, cam)]
                if det.corners is None:
                    log.warning("%s: %s", rel, det.reason)
                    obs["failures"].append({"set": set_name, "view": i, "camera": cam, "image": rel, "reason": det.reason})
    if symmetric:  # the colours order nothing: record the colour seen in most images
        seen = [d.square00 for d in results.values() if d.corners is not None]
        obs["board"]["first_square"] = "white" if 2 * seen.count("white") > len(seen) else "black"
        obs["board"]["symmetric"] = True
    elif charuco is None:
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


def _resolve_symmetric_rig(meta: dict, results: dict, cols: int, rows: int, square_mm: float) -> dict:
    """A symmetric board's detections with every camera of a view naming the same corner 0 (board_symmetry);
    the views it cannot resolve become that camera's failures, with the reason."""
    names = [c["name"] for c in meta["cameras"]]
    sizes = {c["name"]: tuple(c["image_size"]) for c in meta["cameras"]}
    out = dict(results)
    for set_name, views in meta["sets"].items():
        corners = [{cam: results[(set_name, i, cam)].corners for cam in v["images"]} for i, v in enumerate(views)]
        reread, unresolved = resolve_rig_readings(corners, names, sizes, cols, rows, square_mm)
        for i, v in enumerate(reread):
            for cam, uv in v.items():
                d = results[(set_name, i, cam)]
                if uv is not None:
                    out[(set_name, i, cam)] = Detection(uv, d.reason, d.found_by, d.square00)
        for i, cam, why in unresolved:
            out[(set_name, i, cam)] = Detection(None, why)
    return out
