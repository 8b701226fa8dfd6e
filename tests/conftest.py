import importlib.util
import os

import pytest

# The integrity and capture tests render at this fraction of each preset's resolution.
REDUCED_SCALE = 0.5


def slow_reduced() -> bool:
    """CI runs the slow tests in a reduced form (fewer views) when UWBENCH_SLOW_REDUCED=1."""
    return os.environ.get("UWBENCH_SLOW_REDUCED", "") == "1"


@pytest.fixture(scope="session")
def variant():
    from uwbench.scenes.render import select_variant

    return select_variant()


def pytest_collection_modifyitems(config, items):
    """Tests marked ``peers`` need the optional peer packages (the ``[peers]`` extra): skipped, with
    the install command as the reason, where they are missing."""
    if importlib.util.find_spec("aquacal") is not None:
        return
    skip = pytest.mark.skip(reason="needs the peers extra (aquacal): pip install -e '.[test,peers]'")
    for item in items:
        if "peers" in item.keywords:
            item.add_marker(skip)


def _exported(tmp_path_factory, spec, name):
    from uwbench.bench.harness.bundle import export_bundle

    root = tmp_path_factory.mktemp(name)
    captures = tmp_path_factory.getbasetemp() / "bundle-captures"  # one cache: tests/test_suite.py exports the same scenes
    result = export_bundle(spec, root / name, captures=captures)
    return {**result, "captures": captures, "spec": spec}


@pytest.fixture(scope="session")
def stereo_bundle(tmp_path_factory, variant):
    """A task bundle of tests.bundle_scenes.stereo_spec (rendered once per session)."""
    from tests.bundle_scenes import stereo_spec

    return _exported(tmp_path_factory, stereo_spec(), "stereo-task")


@pytest.fixture(scope="session")
def mono_bundle(tmp_path_factory, variant):
    """A task bundle of tests.bundle_scenes.mono_spec (rendered once per session)."""
    from tests.bundle_scenes import mono_spec

    return _exported(tmp_path_factory, mono_spec(), "mono-task")
