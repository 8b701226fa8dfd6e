import dataclasses
import json
import os
from pathlib import Path

from uwbench.bench.cli import main
from uwbench.bench.rig.detect import detect_capture
from uwbench.scenes.capture import CACHE_FILE, render_capture
from uwbench.scenes.spec import load_spec, scaled


def tiny_spec():
    spec = scaled(load_spec("sun2024"), 0.25)
    return dataclasses.replace(spec, views=dataclasses.replace(spec.views, water=2, air=1))


def test_repeat_is_a_cache_hit_and_damage_is_rebuilt(tmp_path, variant):
    spec = tiny_spec()
    first = render_capture(spec, tmp_path, progress=False)
    assert not first["cached"] and first["images"] == 3
    assert render_capture(spec, tmp_path, progress=False)["cached"]

    # A truncated image is detected and only that image is rendered again.
    img = tmp_path / "water" / "cam0_001.png"
    img.write_bytes(img.read_bytes()[:100])
    again = render_capture(spec, tmp_path, progress=False)
    assert not again["cached"] and again["images"] == 1 and "cam0_001.png" in again["reason"]
    assert render_capture(spec, tmp_path, progress=False)["cached"]

    # An edited truth.json is rebuilt, never reused.
    truth_path = tmp_path / "truth.json"
    truth = json.loads(truth_path.read_text())
    truth["cameras"][0]["port"]["d0_mm"] = 99.0
    truth_path.write_text(json.dumps(truth))
    rebuilt = render_capture(spec, tmp_path, progress=False)
    assert not rebuilt["cached"] and "truth.json" in rebuilt["reason"]
    assert json.loads(truth_path.read_text())["cameras"][0]["port"]["d0_mm"] == 20.0


def test_changed_spec_misses_the_cache(tmp_path, variant):
    spec = tiny_spec()
    render_capture(spec, tmp_path, progress=False)
    other = dataclasses.replace(spec, seed=spec.seed + 1)
    assert not render_capture(other, tmp_path, progress=False)["cached"]


def test_interrupted_render_is_not_reused(tmp_path, variant):
    spec = tiny_spec()
    render_capture(spec, tmp_path, progress=False)
    manifest = json.loads((tmp_path / CACHE_FILE).read_text())
    manifest["complete"] = False
    (tmp_path / CACHE_FILE).write_text(json.dumps(manifest))
    out = render_capture(spec, tmp_path, progress=False)
    assert not out["cached"] and out["images"] == 0  # verified images kept, files rewritten
    assert render_capture(spec, tmp_path, progress=False)["cached"]


def test_detection_never_reads_truth(tmp_path, variant):
    spec = tiny_spec()
    render_capture(spec, tmp_path, progress=False)
    os.rename(tmp_path / "truth.json", tmp_path / "truth.hidden")
    obs = detect_capture(tmp_path, progress=False)
    assert obs["schema"] == "uwbench.observations/1"
    assert all(c is not None for views in obs["sets"].values() for v in views for c in v["corners"].values())
    assert obs["priors"]["n_water"] == 1.333 and obs["board"]["cols"] == 9


def test_cli_render_and_bad_spec(tmp_path, capsys, variant):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[board]\ncols = 9\nrows = 6\nsquare_mm = -1\n')
    assert main(["render", str(bad), "--out", str(tmp_path / "c")]) == 1  # a bad file: a data error
    assert "board.square_mm" in capsys.readouterr().err
    assert main(["presets"]) == 0
    assert "sun2024" in capsys.readouterr().out
    assert main(["render"]) == 2  # a missing argument is a usage error


def test_noise_levels_in_one_pass_match_each_alone(tmp_path, variant):
    """detect_capture_variants reads each image once for all levels; every level's observations are
    what detect_capture gives for it alone, and its noise is numpy's normal(0, sigma / 255) seeded
    per image (the documented image-noise model)."""
    import numpy as np

    from uwbench.bench.rig.detect import detect_capture_variants, detect_corners, read_linear
    from uwbench.methods.observations import SETS

    spec = tiny_spec()
    render_capture(spec, tmp_path, progress=False)
    variants = [(0.0, 0, "a.json"), (2.0, 0, "b.json"), (4.0, 0, "c.json"), (4.0, 1, "d.json")]
    together = detect_capture_variants(tmp_path, variants, progress=False)
    for (gray, seed, name), obs in zip(variants, together):
        alone = detect_capture(tmp_path, progress=False, intensity_noise_gray=gray, noise_seed=seed, out_name=f"alone-{name}")
        assert obs == alone == json.loads((tmp_path / name).read_text())
    corners = [np.array(o["sets"]["water"][1]["corners"]["cam0"], float) for o in together]
    assert all(not np.array_equal(corners[0], c) for c in corners[1:])  # the noise reached the detector
    assert not np.array_equal(corners[2], corners[3])  # another seed, other noise

    img = read_linear(tmp_path / "water" / "cam0_001.png")
    rng = np.random.default_rng([0, SETS.index("water"), 1, 0])
    det = detect_corners((img + rng.normal(0.0, 4.0 / 255.0, img.shape)).astype(np.float32), 9, 6)
    np.testing.assert_array_equal(det.corners, corners[2])


def test_two_threads_asking_for_one_capture_detect_it_once(tmp_path, variant, monkeypatch):
    """`uwbench run paper` detects in a background thread what the main thread may ask for too: the
    second caller waits for the first's detection and takes its file instead of detecting again."""
    import threading

    import uwbench.bench.rig.observations_cache as cache

    render_capture(tiny_spec(), tmp_path, progress=False)
    detected, lock_was_held = [], []
    first_detecting, second_at_the_lock = threading.Event(), threading.Event()
    real_detect, real_lock = cache.detect_capture_variants, cache._detect_lock

    class WatchedLock:
        """The capture's lock, noting for each caller whether another held it when it came."""

        def __init__(self, lock):
            self.lock = lock

        def locked(self):
            return self.lock.locked()

        def __enter__(self):
            lock_was_held.append(self.lock.locked())
            if len(lock_was_held) == 2:
                second_at_the_lock.set()
            self.lock.acquire()

        def __exit__(self, *exc):
            self.lock.release()

    def detect_holding_on(capture_dir, stale, *args, **kwargs):
        if stale:
            detected.append([name for _, _, name in stale])
            first_detecting.set()
            second_at_the_lock.wait(timeout=10)  # finish only once the other caller is at the lock
        return real_detect(capture_dir, stale, *args, **kwargs)

    monkeypatch.setattr(cache, "detect_capture_variants", detect_holding_on)
    monkeypatch.setattr(cache, "_detect_lock", lambda capture_dir: WatchedLock(real_lock(capture_dir)))
    paths = []

    def ask():
        paths.append(cache.ensure_observations(tmp_path, progress=False))

    first = threading.Thread(target=ask)
    first.start()
    assert first_detecting.wait(timeout=60)
    second = threading.Thread(target=ask)  # arrives while the first is detecting
    second.start()
    first.join()
    second.join()
    assert lock_was_held == [False, True]  # the second caller found the first's detection running and waited
    assert detected == [["observations.json"]] and paths == [tmp_path / "observations.json"] * 2


def _rig_modules_detection_imports() -> set[str]:
    """The bench/rig files that uwbench.bench.rig.detect imports, directly or through one another
    (module level and inside functions), itself included."""
    import ast

    from uwbench.bench.rig import detect

    rig = Path(detect.__file__).parent
    seen, todo = set(), ["detect"]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        for node in ast.walk(ast.parse((rig / f"{name}.py").read_text())):
            modules = [node.module or ""] if isinstance(node, ast.ImportFrom) else [a.name for a in getattr(node, "names", [])]
            for module in modules if isinstance(node, (ast.Import, ast.ImportFrom)) else []:
                if module.startswith("uwbench.bench.rig."):
                    todo.append(module.split(".")[3])
    return {f"{name}.py" for name in seen}


def test_the_detector_revision_covers_every_module_detection_imports():
    from uwbench.bench.rig import source_record

    fingerprinted = {p.name for p in source_record.detection_sources()}
    imported = _rig_modules_detection_imports()
    assert {"detect.py", "chessboard.py", "charuco.py", "capture_detection.py", "observations_cache.py"} <= imported
    assert imported <= fingerprinted, imported - fingerprinted
    assert not fingerprinted & set(source_record.NOT_DETECTION)


def _count_sampling(monkeypatch, synthetic) -> list:
    """The names of the specs scenes.synthetic samples poses for from now on (its memory emptied)."""
    sampled = []
    real = synthetic.sample_all_poses

    def counting(s):
        sampled.append(s.name)
        return real(s)

    monkeypatch.setattr(synthetic, "sample_all_poses", counting)
    monkeypatch.setattr(synthetic, "_VIEWS_CACHE", {})
    return sampled


def test_synthetic_views_are_sampled_once_per_spec_and_copied_each_time(monkeypatch):
    """synthetic_capture remembers a spec's exact views (by content): the same capture as sampling
    anew, each call its own copy, and a changed spec samples its own."""
    import uwbench.scenes.synthetic as synthetic
    from uwbench.scenes.capture import sample_all_poses, truth_views

    spec = scaled(load_spec("sun2024"), 0.25)
    fresh = truth_views(spec, sample_all_poses(spec))
    sampled = _count_sampling(monkeypatch, synthetic)
    first = synthetic.exact_views(spec)
    assert first == fresh
    first["water"][0]["corners"][spec.cameras[0].name][0][0] += 1.0  # a caller's edit stays its own
    truth, obs = synthetic.synthetic_capture(spec, 0.0)
    assert truth["sets"]["water"][0]["corners"] == fresh["water"][0]["corners"] and sampled == [spec.name]
    synthetic.synthetic_capture(spec, 0.5, seed=3)
    assert sampled == [spec.name]
    other = dataclasses.replace(spec, seed=spec.seed + 1)
    assert synthetic.exact_views(other) != fresh and sampled == [spec.name, other.name]


def test_synthetic_views_on_disk_are_read_bit_for_bit_and_a_damaged_file_is_sampled_again(monkeypatch, tmp_path):
    """exact_views(spec, cache_dir): the first process samples and writes .views/KEY.json, a later one
    reads the very same views without sampling; a file whose checksum, key or JSON is wrong is
    sampled again and rewritten, never read."""
    import uwbench.scenes.synthetic as synthetic

    spec = scaled(load_spec("sun2024"), 0.25)
    sampled = _count_sampling(monkeypatch, synthetic)
    first = synthetic.exact_views(spec, tmp_path)
    path = synthetic.views_path(spec, tmp_path)
    assert sampled == [spec.name] and path.is_file() and not list(path.parent.glob(".*.tmp"))
    assert synthetic.exact_views(spec, tmp_path / "elsewhere") == first  # held in memory: written to that folder too
    assert sampled == [spec.name] and synthetic._read_views(synthetic.views_path(spec, tmp_path / "elsewhere"),
                                                            synthetic.views_key(spec)) == first
    monkeypatch.setattr(synthetic, "_VIEWS_CACHE", {})  # another process: nothing in memory
    again = synthetic.exact_views(spec, tmp_path)
    assert sampled == [spec.name] and again == first
    assert json.dumps(again) == json.dumps(first)  # every float bit for bit
    record = json.loads(path.read_text())
    edited = json.loads(path.read_text())
    edited["payload"]["water"][0]["corners"][spec.cameras[0].name][0][0] += 1e-9
    for damaged in (json.dumps(edited), json.dumps({**record, "key": "0" * 32}), path.read_text()[:-40]):
        path.write_text(damaged)
        monkeypatch.setattr(synthetic, "_VIEWS_CACHE", {})
        n = len(sampled)
        assert synthetic.exact_views(spec, tmp_path) == first and len(sampled) == n + 1
        assert json.loads(path.read_text()) == record  # rewritten whole
    other = dataclasses.replace(spec, seed=spec.seed + 1)
    assert synthetic.views_path(other, tmp_path) != path
