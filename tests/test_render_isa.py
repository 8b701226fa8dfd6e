"""The LLVM target pin (scenes.render_backend): recorded, keyed, validated. Milliseconds after the variant is set."""

import os

import pytest

from uwbench.scenes import render_backend


def test_isa_is_recorded_in_the_versions(variant):
    isa = render_backend.mitsuba_versions()["isa"]
    if not variant.startswith("llvm"):
        assert isa == {"backend": variant.split("_")[0]}
        return
    assert isa["backend"] == "llvm" and isa["vector_width"] in render_backend.LLVM_WIDTHS and isa["target_cpu"]
    if "UWBENCH_LLVM_TARGET" not in os.environ and "UWBENCH_LLVM_WIDTH" not in os.environ and isa["mode"] == "portable":
        assert (isa["target_cpu"], isa["target_features"], isa["vector_width"]) == (render_backend.PORTABLE_CPU, "", render_backend.PORTABLE_WIDTH)


def test_capture_cache_key_depends_on_the_isa(variant, monkeypatch):
    from uwbench.scenes import capture
    from uwbench.scenes.spec import load_spec, scaled

    spec = scaled(load_spec("sun2024-tilted"), 0.25)
    key = capture.cache_key(spec)
    real = render_backend.mitsuba_versions()
    other = {**real, "isa": {**real["isa"], "vector_width": 4 if real["isa"].get("vector_width") != 4 else 8}}
    monkeypatch.setattr(render_backend, "mitsuba_versions", lambda: other)
    assert capture.cache_key(spec) != key


@pytest.mark.parametrize("env, fragment", [
    ({"UWBENCH_LLVM_TARGET": "skylake"}, "UWBENCH_LLVM_TARGET='skylake': must be 'portable'"),
    ({"UWBENCH_LLVM_WIDTH": "6"}, "UWBENCH_LLVM_WIDTH='6': must be one of 4, 8, 16"),
    ({"UWBENCH_LLVM_WIDTH": "64"}, "UWBENCH_LLVM_WIDTH='64'"),
])
def test_bad_target_settings_are_refused_before_any_kernel(variant, monkeypatch, env, fragment):
    if not variant.startswith("llvm"):
        pytest.skip("the LLVM target applies to the llvm variants")
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(render_backend.RenderError, match=fragment.replace("(", r"\(")):
        render_backend._pin_llvm_target()
