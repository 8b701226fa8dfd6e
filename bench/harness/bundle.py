"""Task bundles for other tools: `uwbench export SCENE_OR_SPEC --out DIR` renders a scene (cached) and
writes what any calibrator can read — the images in the photo layout, capture.json, the detected
corners of every view, a README, bundle.json and a SHA-256 manifest — and nothing of the truth.

The truth stays in the captures cache, under the bundle's checksum (the SHA-256 of its manifest):
``CAPTURES/.bundles/CHECKSUM/truth.json`` beside a record of it, which `uwbench score`
(bench.harness.submission) reads to score a calibration made on the bundle. The same spec and code
give the same bytes, so exporting again gives the same checksum and finds its truth again.

What may leak the answer is kept out: the scene's name (a preset's name is a public file with the
port in it), the render's cache key and the detection record (``source``), the truth's poses and
exact corners, and any text chunk of the PNGs (only the chunks that decode the pixels are copied).
"""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

from uwbench.core.errors import DataError, UsageError
from uwbench.core.files import atomic_write_bytes, atomic_write_json, json_text, sha256_bytes

BUNDLE_SCHEMA = "uwbench.bundle/1"
SUITE_VERSION = "uwbench-suite/1"
TRUTH_RECORD_SCHEMA = "uwbench.bundle-truth/1"
MANIFEST = "MANIFEST.sha256"
BUNDLES_DIR = ".bundles"
SCORED_SET = "water"
# Submission formats `uwbench score` reads (bench.harness.submission_formats); listed in bundle.json.
SUBMISSION_FORMATS = ("uwbench", "opencv", "colmap", "aquacal")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# The chunks a decoder needs for the pixels; text (tEXt, zTXt, iTXt), time, EXIF, ICC profiles and
# private chunks are dropped, so no metadata of the renderer travels with an image.
_PNG_KEPT = {b"IHDR", b"PLTE", b"IDAT", b"IEND", b"tRNS", b"sBIT", b"gAMA"}


def strip_png_metadata(data: bytes, where: str = "image") -> bytes:
    """The PNG ``data`` with only the chunks that decode its pixels (the pixels are unchanged)."""
    if not data.startswith(_PNG_SIGNATURE):
        raise DataError(f"{where}: not a PNG file (the renders are PNGs; render the capture again)")
    out, i = [_PNG_SIGNATURE], len(_PNG_SIGNATURE)
    while i < len(data):
        if i + 8 > len(data):
            raise DataError(f"{where}: truncated PNG chunk at byte {i}; render the capture again")
        (length,) = struct.unpack(">I", data[i:i + 4])
        kind = data[i + 4:i + 8]
        end = i + 12 + length
        if end > len(data):
            raise DataError(f"{where}: truncated PNG chunk {kind!r} at byte {i}; render the capture again")
        if kind in _PNG_KEPT:
            out.append(data[i:end])
        i = end
        if kind == b"IEND":
            break
    return b"".join(out)


def default_held_out(n_views: int) -> list[int]:
    """The last quarter of the views (at least one, and one view left to calibrate on): the split the
    harness uses (ci holds out the last 2 of 8 water views, Liu's experiments the last 4 of 16)."""
    n = min(max(1, n_views // 4), n_views - 1)
    return list(range(n_views - n, n_views))


def resolve_spec(scene_or_spec: str, condition: str = "clean", scale: float = 1.0):
    """The SceneSpec of a preset name or a spec .toml under an imaging condition, at ``scale``."""
    import tomllib

    from uwbench.bench.harness.conditions import check_conditions, with_condition
    from uwbench.scenes.spec import load_spec, parse_spec, preset_names, scaled

    check_conditions([condition])
    path = Path(scene_or_spec)
    if path.is_file():
        if condition == "clean":
            spec = load_spec(path)
        else:
            try:
                data = tomllib.loads(path.read_text())
            except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
                raise DataError(f"{path}: not a readable TOML scene spec ({exc})") from None
            spec = parse_spec(with_condition(data, condition), f"{path} ({condition})")
    elif scene_or_spec in preset_names():
        from uwbench.bench.harness.conditions import condition_spec

        spec = load_spec(scene_or_spec) if condition == "clean" else condition_spec(scene_or_spec, condition)
    else:
        raise UsageError(f"{scene_or_spec!r} is neither a spec file nor a preset; presets: {', '.join(preset_names())}")
    return scaled(spec, scale) if scale != 1.0 else spec


def _image_path(set_name: str, camera: str, k: int) -> str:
    """A view's image in the photo layout (bench.rig.importer): SET/CAMERA/KKK.png, one stem per view."""
    return f"{set_name}/{camera}/{k:03d}.png"


def _bundle_observations(obs: dict, rename: dict[str, str]) -> dict:
    """The detected observations with the bundle's image paths, without the detection record (``source``:
    the render's cache key and the detector's revision belong to this machine, not to the task)."""
    out = {k: v for k, v in obs.items() if k not in ("source", "sets", "failures")}
    out["sets"] = {}
    for s, views in obs["sets"].items():
        out["sets"][s] = []
        for v in views:
            view = dict(v)
            if "images" in view:
                view["images"] = {c: rename[p] for c, p in view["images"].items() if p is not None}
            out["sets"][s].append(view)
    out["failures"] = [{**f, "image": rename.get(f["image"], f["image"])} for f in obs.get("failures", [])]
    return out


def _check_out(out: Path) -> bool:
    """Whether ``out`` holds an earlier bundle to replace (False: it does not exist or is empty); refused when
    it holds anything else, so no file of the user's is ever deleted."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: is an existing file; give a folder (new, empty, or an earlier bundle)")
    if not out.exists() or not any(out.iterdir()):
        return False
    try:
        is_bundle = json.loads((out / "bundle.json").read_text()).get("schema") == BUNDLE_SCHEMA
        listed = {line.split("  ", 1)[1] for line in (out / MANIFEST).read_text().splitlines() if "  " in line}
    except (OSError, ValueError, AttributeError):
        is_bundle = False
    if not is_bundle:
        raise UsageError(f"--out {out}: is a folder that is neither empty nor a bundle; give a new folder")
    extra = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file() and str(p.relative_to(out)) not in listed | {MANIFEST})
    if extra:
        raise UsageError(f"--out {out}: an earlier bundle that also holds other files ({', '.join(extra[:3])}"
                         f"{', ...' if len(extra) > 3 else ''}); move them out or give a new folder")
    return True


def _write_folder(out: Path, files: dict[str, bytes], replace: bool) -> None:
    """Write ``files`` into a new folder beside ``out`` and move it into place: a bundle is whole or absent."""
    import os

    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    for rel, data in files.items():
        atomic_write_bytes(tmp / rel, data)
    if replace:
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old)
    else:
        if out.exists():
            out.rmdir()  # empty (checked)
        tmp.rename(out)


def export_bundle(spec, out: str | Path, *, captures: str | Path = "captures", held_out: list[int] | None = None,
                  task: str | None = None, condition: str = "clean", progress: bool = False) -> dict:
    """Render (cached) and detect ``spec`` under ``captures``, write its task bundle to ``out``, keep its
    truth under CAPTURES/.bundles/CHECKSUM. Returns {path, checksum, task, held_out, files, truth}."""
    from uwbench.bench.harness.pipeline import prepare
    from uwbench.scenes.capture import load_truth
    from uwbench.scenes.spec import SpecError, check_scene_name

    out = Path(out)
    task = task or out.resolve().name
    try:
        check_scene_name(task, "--task")
    except SpecError as exc:
        raise UsageError(str(exc)) from None
    n_water = spec.views.water
    if n_water < 2:
        raise DataError(f"{spec.name}: a bundle needs at least 2 {SCORED_SET} views (some to calibrate on, one held out); "
                        f"the spec has {n_water}: raise views.{SCORED_SET}")
    held = sorted(set(held_out)) if held_out is not None else default_held_out(n_water)
    if not held or held[0] < 0 or held[-1] >= n_water or len(held) >= n_water:
        raise UsageError(f"--held-out: {held} is not a split of the {n_water} {SCORED_SET} views (0..{n_water - 1}, "
                         "at least one held out and one left to calibrate on)")
    replace = _check_out(out)

    cap, obs_path = prepare(spec, captures, progress)
    truth = load_truth(cap)
    meta = json.loads((cap / "capture.json").read_text())
    obs = json.loads(Path(obs_path).read_text())
    files: dict[str, bytes] = {}
    rename: dict[str, str] = {}
    sets = {}
    for s, views in meta["sets"].items():
        sets[s] = []
        for k, view in enumerate(views):
            images = {}
            for cam, rel in view["images"].items():
                new = _image_path(s, cam, k)
                files[new] = strip_png_metadata((cap / rel).read_bytes(), str(cap / rel))
                rename[rel] = new
                images[cam] = new
            sets[s].append({"images": images})
    cameras = [{"name": c["name"], "image_size": list(c["image_size"])} for c in meta["cameras"]]
    capture_json = {"schema": meta["schema"], "scene": task, "board": meta["board"], "cameras": cameras,
                    "priors": meta["priors"], "sets": sets}
    train = [k for k in range(n_water) if k not in held]
    bundle_json = {
        "schema": BUNDLE_SCHEMA, "suite_version": SUITE_VERSION, "task": task, "condition": condition,
        "board": meta["board"], "cameras": cameras, "priors": meta["priors"],
        "n_views": {s: len(v) for s, v in sets.items()},
        "scored_set": SCORED_SET, "train": {SCORED_SET: train}, "held_out": {SCORED_SET: held},
        "files": {"capture": "capture.json", "observations": "observations.json", "readme": "README.md",
                  "manifest": MANIFEST},
        "submission_formats": list(SUBMISSION_FORMATS),
    }
    files["capture.json"] = json_text(capture_json).encode()
    files["observations.json"] = json_text(_bundle_observations(obs, rename)).encode()
    files["bundle.json"] = json_text(bundle_json).encode()
    files["README.md"] = readme_text(bundle_json, sets).encode()
    manifest = "".join(f"{sha256_bytes(data)}  {rel}\n" for rel, data in sorted(files.items())).encode()
    checksum = sha256_bytes(manifest)
    # The truth first: a bundle on disk can always be scored here.
    kept = store_truth(captures, checksum, (cap / "truth.json").read_bytes(), scene=truth["scene"], capture=str(cap), task=task)
    out.parent.mkdir(parents=True, exist_ok=True)
    _write_folder(out, {**files, MANIFEST: manifest}, replace)
    return {"path": out, "checksum": checksum, "task": task, "held_out": {SCORED_SET: held}, "files": len(files) + 1,
            "truth": kept}


def truth_dir(captures: str | Path, checksum: str) -> Path:
    """Where the truth of the bundle with this checksum is kept."""
    return Path(captures) / BUNDLES_DIR / checksum


def store_truth(captures: str | Path, checksum: str, data: bytes, *, scene: str, capture: str, task: str) -> Path:
    """A bundle's truth.json (the capture's bytes) and its record (scene, capture, the truth's SHA-256), atomically."""
    d = truth_dir(captures, checksum)
    atomic_write_bytes(d / "truth.json", data)
    atomic_write_json(d / "record.json", {"schema": TRUTH_RECORD_SCHEMA, "checksum": checksum, "task": task, "scene": scene,
                                          "capture": capture, "truth_sha256": sha256_bytes(data)})
    return d


def readme_text(bundle: dict, sets: dict) -> str:
    """The bundle's README.md: what is in it, the formats, the split, how to submit."""
    cams = ", ".join(f"`{c['name']}` ({c['image_size'][0]} x {c['image_size'][1]} px)" for c in bundle["cameras"])
    board = bundle["board"]
    priors = ", ".join(f"{k} = {v}" for k, v in bundle["priors"].items())
    s = bundle["scored_set"]
    held = bundle["held_out"][s]
    held_files = ", ".join(f"`{_image_path(s, '<camera>', k)}`" for k in held)
    views = ", ".join(f"{n} {name} views" for name, n in bundle["n_views"].items())
    return f"""# uwbench task bundle `{bundle['task']}` ({bundle['suite_version']})

A calibration task from uwbench, a rendered benchmark for underwater (flat-port) camera calibration:
images of a checkerboard seen by {len(bundle['cameras'])} camera(s) in housings (air inside, a glass port,
water outside), rendered with Mitsuba 3 from a scene whose every parameter is known to the scorer and
to nobody else: nothing in this folder holds the true port, intrinsics, rig or board poses.

Calibrate the cameras with any tool, then score the result with the same metrics as uwbench's own
calibrators: `uwbench score THIS_FOLDER YOUR_CALIBRATION` (on the machine that exported this bundle,
or one with the same captures cache).

## What is here

- `water/<camera>/KKK.png`, `air/<camera>/KKK.png`: {views}; cameras {cams}. The images with the
  same name KKK were taken together (one view); the `air` views are taken through the same housing
  with air outside (for an in-air intrinsics step). PNG, single channel, linear in radiance.
- `capture.json` (`uwbench.capture/1`): the board, the cameras' image sizes and what a user of the
  rig would know of the housing (the priors: {priors}). `uwbench detect` reads it.
- `observations.json` (`uwbench.observations/1`): the checkerboard corners detected in every image,
  train and held-out views alike; `null` where detection failed.
- `bundle.json` (`uwbench.bundle/1`): the task's name, suite version, cameras, views and split.
- `MANIFEST.sha256`: the SHA-256 of every other file (`sha256sum -c MANIFEST.sha256`). `uwbench score`
  refuses a bundle whose files changed: do not write into this folder.

The board has {board['cols']} x {board['rows']} inner corners spaced {board['square_mm']} mm; corner
k = j * {board['cols']} + i is at (i * {board['square_mm']}, j * {board['square_mm']}, 0) mm on the board, and
observations.json lists them in that order.

Conventions: millimetres; OpenCV camera frame (x right, y down, z forward); the centre of pixel
(0, 0) is at (0.0, 0.0) (COLMAP and Calibmar put it at (0.5, 0.5): `uwbench score` converts their
files); distortion in OpenCV's order k1, k2, p1, p2, k3; the first camera is the rig's reference.

## The split

Calibrate on the {s} views {', '.join(str(k) for k in bundle['train'][s])} (and any {', '.join(n for n in bundle['n_views'] if n != s) or 'other'} views);
keep the held-out {s} views {', '.join(str(k) for k in held)} ({held_files}) out of the fit. The score
re-estimates every {s} view's board pose with your cameras fixed (one rigid pose per view for the
rig) and reports the reprojection error of the train and of the held-out views, beside the errors
of your intrinsics, port, baseline and of the held-out corners triangulated in 3D, against the truth.

## How to submit

`uwbench score BUNDLE CALIBRATION [--format auto|uwbench|opencv|colmap|aquacal] [--out FILE.csv]`
reads, by content:

- uwbench's calibration.json (`uwbench calibrate` writes it);
- an OpenCV FileStorage file (YAML or JSON): camera_matrix and distortion_coefficients for one
  camera; K1, D1, K2, D2, R, T (or cameraMatrix1, distCoeffs1, ..., or M1, D1, M2, D2 with R, T
  in a second file) for a stereo pair, R and T mapping camera 1's frame to camera 2's, T in mm.
  A pinhole model: no port;
- Calibmar's calibration.yaml (for colmap-underwater too): model, parameters, non_svp_model FLATPORT,
  non_svp_parameters (Nx, Ny, Nz, int_dist, int_thick, na, ng, nw), width, height; one file per
  camera (a stereo pair: calibration.yaml and calibration_stereo.yaml), lengths in the unit of its
  target's square size; or, for one camera, COLMAP's cameras.txt (a pinhole model);
- AquaCal's calibration JSON (its save_calibration).

Cameras are matched by name where the file has names, else in the order of capture.json; a file
with other cameras, image sizes or another number of cameras is refused.
"""
