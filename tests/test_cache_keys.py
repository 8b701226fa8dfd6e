"""Cache keys follow what determines a result: code (not its comments), library versions, the ISA."""

from __future__ import annotations

from scenes.io import code_fingerprint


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

    from bench import detect, pipeline

    rev = detect.detector_revision()
    assert isinstance(rev, str) and len(rev) == 16
    obs = tmp_path / "obs.json"
    obs.write_text(json.dumps({"x": 1}))
    k1 = pipeline.cache_key(obs, "zhang", {})
    assert k1 != pipeline.cache_key(obs, "zhang", {"set": "air"})
    import methods.fileio as fileio

    real = fileio.versions
    try:
        fileio.versions = lambda: {**real(), "numpy": "0.0-other"}
        assert pipeline.cache_key(obs, "zhang", {}) != k1  # another numpy: another key
    finally:
        fileio.versions = real
