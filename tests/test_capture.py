import dataclasses
import json
import os


from bench.cli import main
from bench.detect import detect_capture
from scenes.capture import CACHE_FILE, render_capture
from scenes.spec import load_spec, scaled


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
