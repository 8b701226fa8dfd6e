"""Task bundles (`uwbench export`): what they hold, and that nothing in them gives the answer away."""

from __future__ import annotations

import json
import re
import shutil
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.bundle_scenes import BASELINE_MM, PORT_LEFT, PORT_RIGHT
from uwbench.bench.cli import main
from uwbench.bench.harness.bundle import MANIFEST, SUITE_VERSION, export_bundle, strip_png_metadata
from uwbench.bench.rig.capture_meta import load_capture_meta
from uwbench.core.errors import UsageError
from uwbench.core.files import sha256_file
from uwbench.scenes.capture import load_truth


def _bundle_files(bundle):
    return sorted(p for p in bundle.rglob("*") if p.is_file())


def _spellings(value: float) -> set[str]:
    """How a number may be printed: its repr and fixed/general formats to 4-12 digits, also in metres."""
    out = set()
    for v in (value, value / 1000.0):
        out |= {repr(v), f"{v:.4f}", f"{v:.6f}", f"{v:.8f}", f"{v:.10f}", f"{v:.12f}", f"{v:.6g}", f"{v:.8g}", f"{v:.12g}"}
    return {s for s in out if len(s.lstrip("-").replace("0", "").replace(".", "")) >= 4}  # no '0.0000'-like spellings


def _keys(obj) -> set[str]:
    if isinstance(obj, dict):
        return set(obj) | set().union(*(_keys(v) for v in obj.values()))
    if isinstance(obj, list):
        return set().union(*(_keys(v) for v in obj)) if obj else set()
    return set()


def _png_chunks(data: bytes) -> list[bytes]:
    kinds, i = [], 8
    while i < len(data):
        (n,) = struct.unpack(">I", data[i:i + 4])
        kinds.append(data[i + 4:i + 8])
        i += 12 + n
    return kinds


def test_bundle_holds_no_truth(stereo_bundle):
    """Every byte of every file (text, JSON and the PNGs with their metadata) is searched for the true
    port values, the baseline and the keys only truth.json has; none is there, nor the scene's name."""
    bundle = stereo_bundle["path"]
    truth = load_truth(stereo_bundle["truth"])
    cams = {c["name"]: c for c in truth["cameras"]}
    values = [PORT_LEFT["d0_mm"], PORT_RIGHT["d0_mm"], PORT_LEFT["t_mm"], BASELINE_MM,
              *cams["left"]["port"]["normal"][:2], *cams["right"]["port"]["normal"][:2]]
    assert cams["left"]["port"]["d0_mm"] == PORT_LEFT["d0_mm"] and cams["right"]["rig_from_camera"]["t"][0] == BASELINE_MM
    patterns = [re.compile(rb"(?<![0-9.])" + re.escape(s.encode())) for v in values for s in _spellings(v)]
    capture = json.loads((stereo_bundle["truth"] / "record.json").read_text())["capture"]
    obs = json.loads((Path(capture) / "observations.json").read_text())
    meta = json.loads((Path(capture) / "capture.json").read_text())
    # Keys a user of the rig legitimately has (capture.json, observations.json) are allowed; truth.json's others are not.
    truth_only = _keys(truth) - _keys(meta) - _keys(obs)
    assert {"camera_from_board", "corners", "port", "normal", "d0_mm", "rig_from_camera", "K"} <= truth_only | {"corners"}
    truth_only.discard("corners")  # observations.json's corners are the detections, not the exact projections
    secrets = [truth["scene"], "bundle-stereo", obs["source"]["capture_key"]]
    files = _bundle_files(bundle)
    assert len(files) == 5 * 2 + 3 * 2 + 5
    for p in files:
        data = p.read_bytes()
        for pat in patterns:
            assert not pat.search(data), f"{p}: holds a true value ({pat.pattern!r})"
        for key in truth_only:
            assert f'"{key}":'.encode() not in data, f"{p}: holds truth.json's key {key!r}"
        for s in secrets:
            assert s.encode() not in data, f"{p}: holds {s!r}"
        if p.suffix == ".png":
            assert set(_png_chunks(data)) <= {b"IHDR", b"IDAT", b"IEND"}, p
    # The priors the bundle states are the capture's (a user's beliefs: t 6 mm where it is 6.4213).
    assert json.loads((bundle / "capture.json").read_text())["priors"] == meta["priors"]
    assert 6.4213 not in json.loads((bundle / "capture.json").read_text())["priors"].values()


def test_png_text_chunks_are_dropped_pixels_kept():
    img = (np.arange(64, dtype=np.uint16).reshape(8, 8) * 1000)
    ok, buf = cv2.imencode(".png", img)
    data = buf.tobytes()
    text = b"tEXt" + b"Comment\x00d0_mm=23.7189"
    chunk = struct.pack(">I", len(text) - 4) + text + struct.pack(">I", zlib.crc32(text))
    tagged = data[:33] + chunk + data[33:]  # after IHDR (8 + 25 bytes)
    assert b"23.7189" in tagged and cv2.imdecode(np.frombuffer(tagged, np.uint8), cv2.IMREAD_UNCHANGED) is not None
    clean = strip_png_metadata(tagged)
    assert b"23.7189" not in clean and b"tEXt" not in clean
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(clean, np.uint8), cv2.IMREAD_UNCHANGED), img)


def test_bundle_layout_manifest_and_split(stereo_bundle):
    bundle = stereo_bundle["path"]
    meta = json.loads((bundle / "bundle.json").read_text())
    assert meta["suite_version"] == SUITE_VERSION and meta["task"] == "stereo-task"
    # The harness's split: the last quarter of the water views held out (5 views: the last one).
    assert meta["held_out"] == {"water": [4]} and meta["train"] == {"water": [0, 1, 2, 3]}
    listed = {line.split("  ", 1)[1]: line.split("  ", 1)[0] for line in (bundle / MANIFEST).read_text().splitlines()}
    assert set(listed) == {str(p.relative_to(bundle)) for p in _bundle_files(bundle)} - {MANIFEST}
    assert all(sha256_file(bundle / rel) == digest for rel, digest in listed.items())
    # capture.json is a photo capture (`uwbench detect` reads it), its images the photo layout.
    cap = load_capture_meta(bundle)
    assert cap["sets"]["water"][4]["images"] == {"left": "water/left/004.png", "right": "water/right/004.png"}
    obs = json.loads((bundle / "observations.json").read_text())
    assert "source" not in obs and len(obs["sets"]["water"]) == 5 and len(obs["sets"]["air"]) == 3
    assert obs["sets"]["water"][4]["images"]["right"] == "water/right/004.png"
    assert all(v["corners"]["left"] is not None for v in obs["sets"]["water"])  # held-out views have corners too
    readme = (bundle / "README.md").read_text()
    assert "keep the held-out water views 4 (`water/<camera>/004.png`) out of the fit" in " ".join(readme.split())


def test_export_again_gives_the_same_checksum_and_refuses_other_folders(stereo_bundle, tmp_path):
    again = export_bundle(stereo_bundle["spec"], tmp_path / "stereo-task", captures=stereo_bundle["captures"])
    assert again["checksum"] == stereo_bundle["checksum"]
    # Exported over an earlier bundle: replaced; over a folder with anything else: refused.
    assert export_bundle(stereo_bundle["spec"], tmp_path / "stereo-task", captures=stereo_bundle["captures"])["checksum"] \
        == stereo_bundle["checksum"]
    (tmp_path / "stereo-task" / "my_calibration.yaml").write_text("x")
    with pytest.raises(UsageError, match="also holds other files .*my_calibration.yaml"):
        export_bundle(stereo_bundle["spec"], tmp_path / "stereo-task", captures=stereo_bundle["captures"])
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("x")
    with pytest.raises(UsageError, match="neither empty nor a bundle"):
        export_bundle(stereo_bundle["spec"], tmp_path / "notes", captures=stereo_bundle["captures"])
    shutil.rmtree(tmp_path / "notes")


def test_export_command_refuses_bad_flags_before_rendering(tmp_path, capsys):
    assert main(["export", "no-such-preset", "--out", str(tmp_path / "b")]) == 2
    assert "neither a spec file nor a preset" in capsys.readouterr().err
    assert main(["export", "sun2024", "--held-out", "last:0", "--out", str(tmp_path / "b"), "--captures", str(tmp_path)]) == 2
    assert "--held-out" in capsys.readouterr().err
    assert main(["export", "sun2024", "--task", "../up", "--out", str(tmp_path / "b"), "--captures", str(tmp_path)]) == 2
    assert not any(tmp_path.iterdir())  # nothing rendered, nothing written
