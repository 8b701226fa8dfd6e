"""The observations files of a capture, detected again only when the capture or the detector changed.

A file is fresh when its ``source`` record (source_record.observation_source) is the one the
capture and the detector would write now.
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path

from uwbench.bench.rig.capture_detection import detect_capture_variants
from uwbench.bench.rig.capture_files import manifest_key, verify_capture
from uwbench.bench.rig.capture_meta import load_capture_meta
from uwbench.bench.rig.source_record import detector_revision, observation_source, photo_digests
from uwbench.core.files import read_json, sha256_file
from uwbench.core.locks import entry_lock


def stale_reason(capture_dir: str | Path, obs_path: str | Path) -> str:
    """Why ``obs_path`` no longer describes the capture's images ("" when it still does).

    A rendered capture's manifest key changes with every re-render; a user's own photos have no
    key, and their observations are stale when capture.json changed (``uwbench import`` again),
    when a photo changed (its SHA-256 is recorded at detection), or when the detector did.
    """
    capture_dir = Path(capture_dir)
    key = manifest_key(capture_dir)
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
        if not meta_path.is_file():
            return ""
        if src.get("detector_revision") != detector_revision():
            return f"{obs_path} was made by another detector ({src.get('detector_revision')}; now {detector_revision()})"
        before, now = src.get("images"), photo_digests(capture_dir)
        if not isinstance(before, dict):
            return f"{obs_path} does not record its photos' digests (detected by an older uwbench)"
        changed = next((rel for rel in sorted(set(before) | set(now)) if before.get(rel) != now.get(rel)), None)
        if changed is not None:
            return f"{obs_path}: the photo {changed} changed since its corners were detected"
        return ""
    if src.get("capture_key") != key:
        return f"{obs_path} was detected from another render of {capture_dir} (capture key {str(src.get('capture_key'))[:12]}, now {key[:12]})"
    if src.get("detector_revision") != detector_revision():
        return f"{obs_path} was made by another detector ({src.get('detector_revision')}; now {detector_revision()})"
    # The key is the render's; an image edited, truncated or removed since is caught by its digest
    # (CaptureError naming it): its corners in obs_path no longer describe the folder.
    verify_capture(capture_dir, load_capture_meta(capture_dir))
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
    # Another process detecting the same capture (two runs sharing --captures): wait, then find its files fresh.
    with lock, entry_lock(capture_dir, f"detect {capture_dir.name}"):
        return _ensure_observations_many(capture_dir, levels, progress, detector)


def _ensure_observations_many(capture_dir: Path, levels: list[tuple[float, int]], progress: bool, detector: str) -> list[Path]:
    key = manifest_key(capture_dir)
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
