"""A capture folder's files as detection reads them: images as linear floats, checked against
capture.json's camera sizes, and a render verified against its manifest."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from uwbench.bench.rig.detection import CaptureError
from uwbench.core.files import sha256_file
from uwbench.scenes.capture import CACHE_FILE, read_manifest


def imread_or_raise(path: str | Path) -> np.ndarray | None:
    """cv2.imread (None where it cannot decode), with OpenCV's refusals as a CaptureError naming the file:
    a header claiming more pixels than OpenCV decodes (CV_IO_MAX_IMAGE_PIXELS) raises rather than allocating."""
    try:
        return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise CaptureError(f"{path}: OpenCV refuses to decode it ({(exc.err or str(exc)).strip()}: its header claims "
                           "more pixels than an image can have, or it is corrupt); re-export it or remove it") from None


def read_linear(path: str | Path) -> np.ndarray:
    """A stored image as float32 in [0, 1] (16-bit or 8-bit PNG, single channel or RGB)."""
    img = imread_or_raise(path)
    if img is None:
        why = "missing" if not Path(path).is_file() else "not an image OpenCV can decode"
        raise CaptureError(f"{path}: cannot read the image ({why}); restore it or re-render the capture")
    if img.ndim == 3:
        img = img[..., :3].mean(axis=2)
    scale = 65535.0 if img.dtype == np.uint16 else 255.0 if img.dtype == np.uint8 else 1.0
    return img.astype(np.float32) / scale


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


def read_checked(path: Path, cam: dict) -> np.ndarray:
    """read_linear, refused unless the image has the size capture.json gives its camera."""
    img = read_linear(path)
    w, h = cam["image_size"]
    if img.shape != (h, w):
        raise CaptureError(
            f"{path}: image is {img.shape[1]} x {img.shape[0]} px but capture.json gives camera {cam['name']!r} "
            f"{w} x {h}; replace the image or correct cameras[].image_size"
        )
    return img


def manifest_key(capture_dir: Path) -> str | None:
    """The manifest's key (None without one); CaptureError naming the manifest when it is corrupt."""
    try:
        manifest = read_manifest(capture_dir)
    except ValueError as exc:
        raise CaptureError(f"{exc}; re-render with `uwbench render SPEC --out {capture_dir}`") from None
    return None if manifest is None else manifest.get("key")
