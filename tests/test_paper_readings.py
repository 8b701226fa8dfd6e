"""The paper tables' rows: every reading names an installed method with options it accepts, each label once."""

from __future__ import annotations

import numpy as np
import pytest

from uwbench import methods
from uwbench.bench.harness import paper_readings as pr
from uwbench.methods.entry import resolve_options


@pytest.mark.parametrize("reading", pr.MONO_READINGS + pr.STEREO_READINGS, ids=lambda r: r.label)
def test_each_reading_runs_an_installed_method_with_valid_options(reading):
    mod = methods.get(reading.method)
    resolved = resolve_options(reading.method, mod.calibrate.OPTIONS, dict(reading.options))
    for k, v in reading.options.items():
        assert resolved[k] == v
    assert reading.what


def test_labels_are_unique_and_readings_of_one_method_differ_in_their_options():
    for rows in (pr.MONO_READINGS, pr.STEREO_READINGS):
        labels = [r.label for r in rows]
        assert len(labels) == len(set(labels))
        by_method: dict = {}
        for r in rows:
            by_method.setdefault(r.method, []).append(tuple(sorted(r.options.items())))
        for opts in by_method.values():
            assert len(opts) == len(set(opts))


def test_the_published_reading_of_each_method_is_marked():
    published = {r.label for r in pr.MONO_READINGS if r.as_published}
    assert {"lavest", "li_efl", "bashar_linear", "liu_4d"} <= published
    assert not pr.BASHAR_SERIES.as_published and not pr.LIU_4D_SCREENED.as_published


def test_a_fit_that_does_not_image_the_board_is_not_converged():
    """The strategy-1 GA can end on an individual that puts the board where no corner lands near its
    detection (scored at 1e8 px): that is a failure with a reason, whatever the solver reported."""
    from tests.synth import observations, spec_with
    from uwbench.methods import zhang
    from uwbench.methods.entry import _refuse_off_image
    from uwbench.methods.observations import load_observations

    _, obs = observations(spec_with("sun2024", water=3, air=3))
    c = zhang.calibrate(obs, set="water")
    assert c.converged
    o = load_observations(obs)
    _refuse_off_image(c, o)
    assert c.converged  # a good fit stays converged
    far = c.cameras[0]
    far.K = far.K * np.array([[50.0, 1, 1], [1, 50.0, 1], [1, 1, 1]])
    from uwbench.methods.residuals import compute_residuals

    c.residuals = compute_residuals(c, o)
    _refuse_off_image(c, o)
    assert not c.converged and "does not image the board" in c.reason and "diagonal" in c.reason
