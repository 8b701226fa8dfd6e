"""Cache keys follow what determines a result: code (not its comments), library versions, the ISA."""

from __future__ import annotations

from uwbench.core.cache import code_fingerprint


def test_code_fingerprint_ignores_comments_and_docstrings_but_not_code(tmp_path):
    a = tmp_path / "a.py"
    a.write_text('"""Module doc."""\n\ndef f(x):\n    """Doc."""\n    return x + 1  # add one\n')
    base = code_fingerprint([a])
    a.write_text('"""Another doc."""\n\n# a comment\ndef f(x):\n    """Changed doc."""\n    return x + 1\n')
    assert code_fingerprint([a]) == base
    a.write_text('"""Module doc."""\n\ndef f(x):\n    """Doc."""\n    return x + 2\n')
    assert code_fingerprint([a]) != base
    a.write_text('def f(x):\n    return x + 1\n')
    assert code_fingerprint([a]) == base  # docstrings removed entirely: same code


def test_detector_and_method_keys_are_fingerprints_with_library_versions(tmp_path):
    import json

    from uwbench.bench.harness import pipeline
    from uwbench.bench.rig import detect

    rev = detect.detector_revision()
    assert isinstance(rev, str) and len(rev) == 16
    obs = tmp_path / "obs.json"
    obs.write_text(json.dumps({"x": 1}))
    k1 = pipeline.cache_key(obs, "zhang", {})
    assert k1 != pipeline.cache_key(obs, "zhang", {"set": "air"})
    import uwbench.methods.versions as versions_module

    real = versions_module.versions
    try:
        versions_module.versions = lambda: {**real(), "numpy": "0.0-other"}
        assert pipeline.cache_key(obs, "zhang", {}) != k1  # another numpy: another key
    finally:
        versions_module.versions = real


def test_lockstep_calibrations_are_cached_one_by_one_and_an_experiment_deals_them(tmp_path, monkeypatch):
    """calibrate_cached_many stores each calibration under its own key (what calibrate_cached
    would store), and Context.calibrate reads the cached ones and runs the rest together."""
    from tests.synth import observations, spec_with
    from uwbench.bench.harness import experiment_context, pipeline
    from uwbench.bench.runtime import executor
    from uwbench.methods import sun_ga

    obs = tmp_path / "obs.json"
    pipeline.write_observations(observations(spec_with("sun2024"), noise_px=0.2)[1], obs)
    cache = tmp_path / "cache"
    opts = [{"strategy": 3, "seed": s, "generations": 10} for s in (0, 1, 2)]
    together = pipeline.calibrate_cached_many("sun_ga", [obs] * 3, opts, cache)
    assert len(list(cache.glob("sun_ga-*.json"))) == 3
    assert all(d["extra"]["lockstep"]["runs"] == 3 for d in together)
    for d, o in zip(together, opts):
        assert pipeline.cached_calibration("sun_ga", obs, o, cache) == d
    alone = sun_ga.calibrate(str(obs), **opts[1])
    assert alone.extra["sun_parameters"] == together[1]["extra"]["sun_parameters"]
    # The costliest first, each to the least loaded group; each group in the given order.
    assert executor.deal(list("abcde"), [3.0, 1.0, 1.0, 2.0, 3.0], 2) == [["a", "d"], ["b", "c", "e"]]
    assert executor.deal(list("ab"), [1.0, 1.0], 4) == [["a"], ["b"]]

    ran = []
    real = pipeline.calibrate_cached_many

    def spy(method, paths, options, cache_dir):
        if method == "sun_ga":
            ran.append([o["seed"] for o in options])
        return real(method, paths, options, cache_dir)

    monkeypatch.setattr(experiment_context, "calibrate_cached_many", spy)
    ctx = experiment_context.Context(out=tmp_path / "out", root=tmp_path, workers=1, progress=False)
    monkeypatch.setattr(experiment_context.Context, "cache", property(lambda self: cache))
    jobs = {f"s{s}": ("sun_ga", obs, {"strategy": 3, "seed": s, "generations": 10}) for s in (0, 1, 3, 4)}
    jobs["zhang"] = ("zhang", obs, {"set": "air"})
    got = ctx.calibrate(jobs, "test")
    assert ran == [[3, 4]]  # seeds 0 and 1 came from the cache; one worker: one lockstep job
    assert got["s1"].extra["sun_parameters"] == together[1]["extra"]["sun_parameters"]
    assert got["zhang"].method == "zhang" and got["s4"].extra["lockstep"]["runs"] == 2


def test_the_renderer_fingerprint_covers_every_scenes_module_but_the_listed_exclusions():
    """Every scenes/**/*.py is fingerprinted or excluded by name, never both, and no exclusion is stale."""
    from pathlib import Path

    from uwbench.scenes import capture

    root = Path(capture.__file__).parent
    every = {p.relative_to(root).as_posix() for p in root.rglob("*.py")}
    fingerprinted = {p.relative_to(root).as_posix() for p in capture.renderer_sources()}
    excluded = set(capture.FINGERPRINT_EXCLUDED)
    assert excluded <= every, f"stale exclusions: {sorted(excluded - every)}"
    assert fingerprinted | excluded == every and not fingerprinted & excluded
    assert {"render.py", "render_backend.py", "render_scene.py", "render_trace.py", "render_sensor.py", "render_textures.py",
            "spec.py", "spec_model.py", "spec_parse.py", "spec_checks.py", "spec_values.py", "spec_scaling.py", "poses.py",
            "optics.py", "capture.py", "dispersion.py", "sphere_bar.py"} <= fingerprinted


def test_a_module_added_to_the_scenes_room_or_dropped_from_it_changes_the_renderer_fingerprint(tmp_path):
    """A module in a subfolder is found (a flat glob would miss it) and changes the fingerprint; so
    does one removed; an excluded module changes nothing."""
    import shutil
    from pathlib import Path

    from uwbench.scenes import capture

    room = tmp_path / "scenes"
    shutil.copytree(Path(capture.__file__).parent, room, ignore=shutil.ignore_patterns("__pycache__", "presets"))
    base = code_fingerprint(capture.renderer_sources(room))
    assert base == capture.renderer_fingerprint()
    (room / "synthetic.py").write_text("X = 1\n")
    assert code_fingerprint(capture.renderer_sources(room)) == base
    (room / "sub").mkdir()
    (room / "sub" / "new_part.py").write_text("X = 1\n")
    assert room / "sub" / "new_part.py" in capture.renderer_sources(room)
    assert code_fingerprint(capture.renderer_sources(room)) != base
    (room / "sub" / "new_part.py").unlink()
    assert code_fingerprint(capture.renderer_sources(room)) == base
    (room / "render_sensor.py").unlink()
    assert code_fingerprint(capture.renderer_sources(room)) != base


def test_an_edited_calibration_cache_entry_is_recomputed(tmp_path):
    """A cached calibration carries its checksum (uwbench.core.cache.JsonRecordCache): an entry edited on
    disk is not trusted but computed again, and the fresh entry replaces it."""
    import json

    from tests.synth import observations, spec_with
    from uwbench.bench.harness import pipeline

    obs = tmp_path / "obs.json"
    pipeline.write_observations(observations(spec_with("sun2024"), noise_px=0.2)[1], obs)
    cache = tmp_path / "cache"
    first = pipeline.calibrate_cached("zhang", obs, {"set": "air"}, cache)
    (entry,) = cache.glob("zhang-*.json")
    assert pipeline.cached_calibration("zhang", obs, {"set": "air"}, cache) == first
    record = json.loads(entry.read_text())
    record["payload"]["cameras"][0]["K"][0][0] += 1.0  # a plausible edit: the calibration still loads
    entry.write_text(json.dumps(record))
    assert pipeline.cached_calibration("zhang", obs, {"set": "air"}, cache) is None
    again = pipeline.calibrate_cached("zhang", obs, {"set": "air"}, cache)
    assert again["cameras"] == first["cameras"] and again["extra"]["cache_key"] == first["extra"]["cache_key"]
    assert pipeline.cached_calibration("zhang", obs, {"set": "air"}, cache) == again
    entry.write_bytes(entry.read_bytes()[:-10])  # a truncated entry: recomputed too
    assert pipeline.cached_calibration("zhang", obs, {"set": "air"}, cache) is None


def test_the_methods_code_fingerprint_covers_every_module_of_methods_and_core(monkeypatch):
    """The calibration and sweep keys fingerprint every .py of uwbench.methods and uwbench.core, subfolders
    included: a module left out (a hand-kept list, a flat glob) would let its change reuse stale results."""
    from pathlib import Path

    import uwbench.core.cache as cache_module
    from uwbench import core, methods
    from uwbench.bench.harness import pipeline

    seen = []
    monkeypatch.setattr(cache_module, "code_fingerprint", lambda paths: seen.extend(Path(p) for p in paths) or "fingerprint")
    assert pipeline.methods_code_hash.__wrapped__() == "fingerprint"
    want = {p for pkg in (methods, core) for p in Path(pkg.__file__).parent.rglob("*.py")}
    assert {"calibration.py", "cache.py", "sun_ga.py"} <= {p.name for p in want}
    assert set(seen) == want
