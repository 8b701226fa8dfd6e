import os

import pytest

# The integrity and capture tests render at this fraction of each preset's resolution.
REDUCED_SCALE = 0.5


def slow_reduced() -> bool:
    """CI runs the slow tests in a reduced form (fewer views) when UWBENCH_SLOW_REDUCED=1."""
    return os.environ.get("UWBENCH_SLOW_REDUCED", "") == "1"


@pytest.fixture(scope="session")
def variant():
    from scenes.render import select_variant

    return select_variant()
