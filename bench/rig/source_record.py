"""The ``source`` record of an observations file: what its corners were detected from and by.

Equal records, equal corners: the observations cache compares the record a file carries with the
one the capture and the detector would write now.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from uwbench.core.cache import code_fingerprint, content_key, package_sources
from uwbench.core.files import sha256_file

# The rig's modules that detection never imports (tests/test_capture.py checks it); every other
# module of the folder, one added later included, is part of the detector's revision.
NOT_DETECTION = ("importer.py", "show.py", "spherebar.py")


def detection_sources() -> list[Path]:
    """The Python files the detected corners depend on: bench/rig's modules less NOT_DETECTION."""
    return package_sources(Path(__file__).parent, exclude=NOT_DETECTION)


@lru_cache(maxsize=1)
def detector_revision() -> str:
    """What the detected corners depend on: the detection modules' code, OpenCV and numpy (cache key).

    Replaces a revision number bumped by hand: a change to detection re-detects cached
    observations, a comment edit does not.
    """
    return content_key({"code": code_fingerprint(detection_sources()), "opencv": cv2.__version__, "numpy": np.__version__},
                       length=16)


def observation_source(capture_dir: Path, capture_key: str | None, detector: str, intensity_noise_gray: float,
                       noise_seed: int) -> dict:
    """What observations.json's ``source`` records about how it was made; equal sources, equal corners.

    ``capture_json`` (the SHA-256 of capture.json) is what tells a user's own photos, which have no
    render key, that they were imported again (another board, priors or set of images).
    """
    path = capture_dir / "capture.json"
    record = {
        "capture_key": capture_key,
        "capture_json": sha256_file(path) if path.is_file() else None,
        "detector_revision": detector_revision(),
        "detector": detector,
        "intensity_noise_gray": intensity_noise_gray,
        "noise_seed": noise_seed if intensity_noise_gray > 0 else None,
    }
    if capture_key is None:  # a user's photos: no render manifest vouches for them, so their own digests do
        record["images"] = photo_digests(capture_dir)
    return record


def photo_digests(capture_dir: Path) -> dict[str, str | None]:
    """{relative path: SHA-256} of every image capture.json lists (None for one that is missing): a
    photo replaced under the same name changes its digest."""
    from uwbench.core.files import read_json

    try:
        meta = read_json(capture_dir / "capture.json")
        rels = sorted({rel for views in meta["sets"].values() for v in views for rel in v["images"].values()})
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}
    return {rel: sha256_file(capture_dir / rel) if (capture_dir / rel).is_file() else None for rel in rels}
