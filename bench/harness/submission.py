"""`uwbench score BUNDLE CALIBRATION`: a calibration made by another tool on a task bundle
(bench.harness.bundle), scored with the metrics of the built-in calibrators (bench.harness.metrics).

The bundle is verified first (every file against MANIFEST.sha256), its truth found in the captures
cache by the manifest's checksum, the calibration read (bench.harness.submission_formats, the format
detected from the content) and checked against the bundle's cameras. Every view of the scored set then
gets its board pose re-estimated with the submitted cameras fixed and the rig rigid
(methods.residuals.estimate_rig_pose, the held-out protocol of the built-ins), whatever the format:
one file with poses and one without are scored alike. The bundle's held-out views are the
calibration's held-out views, so the rows are the built-ins' rows: train and held-out reprojection,
the truth-based intrinsics, port, pose, baseline and 3D-point errors.
"""

from __future__ import annotations

import json
from pathlib import Path

from uwbench.bench.harness.bundle import BUNDLE_SCHEMA, MANIFEST, SUITE_VERSION, TRUTH_RECORD_SCHEMA, truth_dir
from uwbench.bench.harness.submission_formats import (
    COLMAP_MODEL_NAMES,
    SubmissionError,
    from_aquacal,
    from_calibmar,
    from_colmap_cameras,
    from_opencv,
    from_uwbench,
    opencv_nodes,
    parse_calibmar_yaml,
)
from uwbench.core.errors import DataError, UsageError
from uwbench.core.files import sha256_bytes, sha256_file
from uwbench.methods.calibration import Calibration

FORMATS = ("uwbench", "opencv", "colmap", "aquacal")


class BundleError(DataError):
    """A bundle that is not whole, not a bundle, or whose truth is not in this captures cache."""


def read_manifest(bundle: Path) -> tuple[dict[str, str], str]:
    """({relative path: SHA-256}, the manifest's own SHA-256: the bundle's checksum)."""
    path = bundle / MANIFEST
    if not path.is_file():
        raise BundleError(f"{bundle}: no {MANIFEST}: not a task bundle (uwbench export writes one)")
    data = path.read_bytes()
    files = {}
    for i, line in enumerate(data.decode("utf-8", errors="replace").splitlines()):
        digest, sep, rel = line.partition("  ")
        if not sep or len(digest) != 64 or Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise BundleError(f"{path}: line {i + 1} is not 'SHA256  relative/path'; export the bundle again")
        files[rel] = digest
    return files, sha256_bytes(data)


def verify_bundle(bundle: str | Path) -> tuple[dict, str]:
    """(bundle.json, checksum) of a bundle whose every listed file has its recorded SHA-256."""
    bundle = Path(bundle)
    if not bundle.is_dir():
        raise UsageError(f"{bundle}: no such bundle folder; give the folder `uwbench export` wrote")
    files, checksum = read_manifest(bundle)
    for rel, digest in sorted(files.items()):
        p = bundle / rel
        if not p.is_file():
            raise BundleError(f"{p}: missing from the bundle ({MANIFEST} lists it); restore it or export the bundle again")
        if sha256_file(p) != digest:
            raise BundleError(f"{p}: changed since the bundle was exported (its SHA-256 is not the one in {MANIFEST}); "
                              "restore it or export the bundle again")
    if "bundle.json" not in files:
        raise BundleError(f"{bundle}: {MANIFEST} does not list bundle.json: not a task bundle")
    meta = json.loads((bundle / "bundle.json").read_text())
    if meta.get("schema") != BUNDLE_SCHEMA:
        raise BundleError(f"{bundle / 'bundle.json'}: schema: expected {BUNDLE_SCHEMA!r}, got {meta.get('schema')!r}")
    if meta.get("suite_version") != SUITE_VERSION:
        raise BundleError(f"{bundle / 'bundle.json'}: suite_version {meta.get('suite_version')!r}: this uwbench scores "
                          f"{SUITE_VERSION} bundles; score it with the uwbench that exported it")
    return meta, checksum


def bundle_truth(captures: str | Path, checksum: str, task: str) -> dict:
    """The truth.json kept for the bundle with this checksum (bench.harness.bundle.store_truth)."""
    d = truth_dir(captures, checksum)
    fix = f"run `uwbench export SCENE --out DIR --captures {captures}` again for the same scene, or pass the --captures it was exported with"
    try:
        record = json.loads((d / "record.json").read_text())
        data = (d / "truth.json").read_bytes()
    except (OSError, ValueError):
        raise BundleError(f"bundle {task!r} (checksum {checksum[:16]}…): its truth is not in {captures}; {fix}") from None
    if record.get("schema") != TRUTH_RECORD_SCHEMA or record.get("checksum") != checksum \
            or record.get("truth_sha256") != sha256_bytes(data):
        raise BundleError(f"{d}: the truth kept for bundle {task!r} is damaged; {fix}")
    return json.loads(data)


def _text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise SubmissionError(f"{path}: not a text file; a calibration is JSON, YAML or text") from None


def detect_format(path: str | Path) -> str:
    """The format of one calibration file, by its content."""
    path = Path(path)
    text = _text(path)
    try:
        data = json.loads(text)
    except ValueError:
        data = None
    if isinstance(data, dict):
        if str(data.get("schema", "")).startswith("uwbench.calibration/"):
            return "uwbench"
        if isinstance(data.get("cameras"), dict) and "interface" in data:
            return "aquacal"
        return "opencv"  # FileStorage's JSON
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if lines and lines[0].startswith("%YAML"):
        return "opencv"
    keys = {ln.split(":", 1)[0] for ln in lines if ":" in ln and not ln.startswith("#")}
    if {"model", "parameters"} <= keys:
        return "colmap"  # Calibmar's calibration.yaml
    rows = [ln.split() for ln in lines if not ln.startswith("#")]
    if rows and all(len(r) >= 4 and r[1] in COLMAP_MODEL_NAMES for r in rows):
        return "colmap"  # cameras.txt
    if keys & {"camera_matrix", "K1", "cameraMatrix", "cameraMatrix1", "M1"}:
        return "opencv"
    raise SubmissionError(f"{path}: not a calibration format uwbench reads ({', '.join(FORMATS)}); see the bundle's README")


def read_submission(paths: list[str | Path], bundle: dict, fmt: str = "auto") -> Calibration:
    """The calibration in ``paths`` (one file, or one per camera / a stereo pair's two OpenCV files) as a
    Calibration of the bundle's cameras."""
    paths = [Path(p) for p in paths]
    if not paths:
        raise UsageError("give the calibration file(s) to score")
    for p in paths:
        if not p.is_file():
            raise UsageError(f"{p}: no such calibration file")
    if fmt not in ("auto", *FORMATS):
        raise UsageError(f"--format {fmt}: choose auto or one of {', '.join(FORMATS)}")
    found = {str(p): detect_format(p) if fmt == "auto" else fmt for p in paths}
    kinds = set(found.values())
    if len(kinds) > 1:
        raise SubmissionError(f"the calibration files are of different formats ({', '.join(f'{p}: {k}' for p, k in found.items())}); "
                              "give the files of one calibration")
    (kind,) = kinds
    cams = bundle["cameras"]
    source = ", ".join(str(p) for p in paths)
    if kind in ("uwbench", "aquacal"):
        if len(paths) != 1:
            raise UsageError(f"a {kind} calibration is one file; got {len(paths)} ({source})")
        try:
            data = json.loads(_text(paths[0]))
        except ValueError as exc:
            raise SubmissionError(f"{paths[0]}: not valid JSON ({exc})") from None
        if kind == "uwbench":
            return from_uwbench(data, cams, source)
        return from_aquacal(data, cams, bundle["priors"], source)
    if kind == "opencv":
        nodes: dict = {}
        for p in paths:
            for key, value in opencv_nodes(p).items():
                if key in nodes and not _same(nodes[key], value):
                    raise SubmissionError(f"{source}: {key} is in two files with different values; give one calibration")
                nodes[key] = value
        return from_opencv(nodes, cams, source)
    texts = [(p, _text(p)) for p in paths]
    if all(any(ln.strip().startswith("model:") for ln in t.splitlines()) for _, t in texts):
        docs = [(parse_calibmar_yaml(t, str(p)), str(p)) for p, t in texts]
        return from_calibmar(docs, cams, float(bundle["board"]["square_mm"]), bundle["priors"])
    if len(texts) != 1:
        raise UsageError(f"COLMAP's cameras.txt holds every camera; give one file, got {len(texts)} ({source})")
    return from_colmap_cameras(texts[0][1], cams, source)


def _same(a, b) -> bool:
    import numpy as np

    try:
        return bool(np.array_equal(np.asarray(a), np.asarray(b)))
    except (TypeError, ValueError):
        return a == b


def with_estimated_poses(calib: Calibration, obs, set_name: str, held_out: list[int]) -> Calibration:
    """``calib`` with every view of ``set_name`` posed by the cameras alone (one rigid board pose per view,
    the cameras fixed) and the bundle's held-out views marked held out; views it cannot pose stay empty,
    with a warning."""
    import cv2

    from uwbench.methods.errors import MethodError
    from uwbench.methods.flatport import ModelError
    from uwbench.methods.residuals import estimate_rig_pose

    pts = obs.board.points()
    views, warnings = [], []
    for k, view in enumerate(obs.views(set_name)):
        if not any(v is not None for v in view.values()):
            views.append({})
            continue
        try:
            views.append(estimate_rig_pose(calib.cameras, view, pts, set_name))
        except (MethodError, ModelError, ValueError, RuntimeError, cv2.error) as exc:
            views.append({})
            warnings.append(f"{set_name}[{k}]: no pose ({exc})")
    calib.views = {set_name: views}
    calib.held_out = {set_name: list(held_out)}
    calib.extra.setdefault("warnings", []).extend(warnings)
    return calib


def score_submission(bundle_dir: str | Path, calibration: str | Path | list, *, fmt: str = "auto",
                     captures: str | Path = "captures", label: str | None = None) -> list[dict]:
    """The metric rows (bench.harness.metrics.score_rows's records) of a calibration made on a bundle."""
    from uwbench.bench.harness.metrics import score_rows
    from uwbench.methods.observations import load_observations

    bundle_dir = Path(bundle_dir)
    meta, checksum = verify_bundle(bundle_dir)
    truth = bundle_truth(captures, checksum, meta["task"])
    paths = calibration if isinstance(calibration, list) else [calibration]
    calib = read_submission(paths, meta, fmt)
    obs = load_observations(bundle_dir / meta["files"]["observations"])
    s = meta["scored_set"]
    calib = with_estimated_poses(calib, obs, s, meta["held_out"][s])
    if label is None:
        fmt_used = calib.extra["submission"]["format"]
        label = calib.method if fmt_used == "uwbench" else f"{fmt_used}:{Path(paths[0]).stem}"
    return score_rows(calib, obs, truth, scene=meta["task"], method=label)
