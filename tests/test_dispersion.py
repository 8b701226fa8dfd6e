"""Chromatic dispersion: the indices per band follow their cited fits, a spec without
dispersion is unchanged, the image is the response-weighted sum of full per-band renders, and the
detected corners sit on the response-weighted per-band truth, not on the reference wavelength's."""

import dataclasses
import json
import tomllib

import numpy as np
import pytest

from uwbench.bench.rig.detect import detect_capture, detect_corners
from uwbench.scenes import dispersion
from uwbench.scenes.capture import expected_corners, render_capture
from uwbench.scenes.poses import (
    camera_from_board,
    sample_poses,
    true_corners,
    true_corners_by_band,
)
from uwbench.scenes.render import Renderer
from uwbench.scenes.spec import PRESET_DIR, SpecError, parse_spec, scaled

MEAN_PX, MAX_PX = 0.02, 0.1  # the integrity thresholds (tests/test_integrity.py)


def _data(render=None, preset="sun2024"):
    data = tomllib.loads((PRESET_DIR / f"{preset}.toml").read_text())
    data["render"] = {**data.get("render", {}), **(render or {})}
    return data


# --------------------------------------------------------------------------- indices


def test_water_follows_daimon_masumura():
    # Daimon & Masumura 2007's values at 20 C, to their printed digits.
    for nm, n in ((450, 1.3396), (550, 1.3347), (650, 1.3317)):
        assert dispersion.water_index_dm2007(nm) == pytest.approx(n, abs=6e-5)
    # Through the spec's value at the reference, with the fit's slope.
    assert dispersion.water_index(550, 1.340, 550) == 1.340
    assert dispersion.water_index(450, 1.340, 550) - 1.340 == pytest.approx(
        dispersion.water_index_dm2007(450) - dispersion.water_index_dm2007(550))


def _schott_n_bk7(nm):
    """Schott's Sellmeier fit of N-BK7 (datasheet coefficients, lambda in um)."""
    l2 = (nm / 1000) ** 2
    terms = ((1.03961212, 0.00600069867), (0.231792344, 0.0200179144), (1.01046945, 103.560653))
    return np.sqrt(1 + sum(b * l2 / (l2 - c) for b, c in terms))


def test_glass_cauchy_has_the_abbe_number_and_tracks_schott_n_bk7():
    ref, vd = 550.0, 64.17
    n_ref = _schott_n_bk7(ref)
    n = lambda nm: dispersion.glass_index(nm, n_ref, ref, vd)
    assert n(ref) == n_ref
    assert (n(dispersion.LAMBDA_D_NM) - 1) / (n(dispersion.LAMBDA_F_NM) - n(dispersion.LAMBDA_C_NM)) == pytest.approx(vd, rel=1e-12)
    # Two Cauchy terms from (n_ref, V_d) against Schott's full Sellmeier over the bands: the index
    # differences that move the corners are right to 2 %.
    for nm in (450.0, 650.0):
        assert n(nm) - n_ref == pytest.approx(_schott_n_bk7(nm) - n_ref, rel=0.02), nm


# --------------------------------------------------------------------------- spec


def test_without_dispersion_the_spec_is_unchanged():
    plain = parse_spec(_data())
    assert not any(k in plain.to_dict()["render"] for k in ("dispersion", "bands_nm", "band_weights", "reference_nm", "glass_abbe"))
    assert parse_spec(_data({"dispersion": False})).to_dict() == plain.to_dict()
    on = parse_spec(_data({"dispersion": True, "bands_nm": [460, 540], "band_weights": [1, 3], "glass_abbe": 57.0}))
    d = on.to_dict()["render"]
    assert d["dispersion"] and d["bands_nm"] == [460.0, 540.0] and d["band_weights"] == [0.25, 0.75]
    assert on.content_hash() != plain.content_hash()


@pytest.mark.parametrize(
    "render, field",
    [
        ({"dispersion": 1}, "render.dispersion: must be true or false"),
        ({"bands_nm": [450, 650]}, "render.bands_nm: only used with render.dispersion = true"),
        ({"dispersion": True, "bands_nm": [650, 450], "band_weights": [1, 1]}, "render.bands_nm: wavelengths must be increasing"),
        ({"dispersion": True, "bands_nm": [300, 450], "band_weights": [1, 1]}, "render.bands_nm: wavelengths must be increasing and within"),
        ({"dispersion": True, "bands_nm": [450, 650]}, "render.band_weights: required"),
        ({"dispersion": True, "band_weights": [1, 1]}, "render.band_weights: must be 3"),
        ({"dispersion": True, "band_weights": [0, 0, 0]}, "render.band_weights: must be 3"),
        ({"dispersion": True, "reference_nm": 900}, "render.reference_nm: must be <= 780"),
        ({"dispersion": True, "glass_abbe": 5}, "render.glass_abbe: must be >= 15"),
        ({"dispersion": True, "colour": 1}, "render: unknown key"),
    ],
)
def test_bad_dispersion_keys_name_their_field(render, field):
    with pytest.raises(SpecError, match=field):
        parse_spec(_data(render))


# --------------------------------------------------------------------------- render and truth


def test_image_is_the_weighted_sum_of_full_band_renders(variant):
    spec = scaled(parse_spec(_data({"dispersion": True})), 0.25)
    cam = spec.cameras[0]
    R, t = camera_from_board(spec, 0, sample_poses(spec, "water", 1)[0])
    combined = Renderer(cam, "water", spec.board, spec.render).render(R, t, seed=5)
    bands = []
    for nm in spec.render.bands_nm:
        one = dataclasses.replace(spec.render, bands_nm=(nm,), band_weights=(1.0,))
        bands.append(Renderer(cam, "water", spec.board, one).render(R, t, seed=5).astype(np.float64))
    np.testing.assert_allclose(combined, sum(w * b for w, b in zip(spec.render.band_weights, bands)), atol=1e-6)
    # The bands are different images: blue and red edges sit apart.
    assert np.abs(bands[0] - bands[2]).max() > 0.05


def test_one_band_corners_sit_on_that_band_not_the_reference(variant):
    """All the light at 450 nm: the corners are the 450 nm truth's (integrity thresholds), and the
    reference (550 nm) truth misses them by the port's lateral colour."""
    spec = scaled(parse_spec(_data({"dispersion": True, "bands_nm": [450], "band_weights": [1]})), 0.5)
    R, t = camera_from_board(spec, 0, sample_poses(spec, "water", 1)[0])
    det = detect_corners(Renderer(spec.cameras[0], "water", spec.board, spec.render).render(R, t), spec.board.cols, spec.board.rows)
    assert det.corners is not None, det.reason
    e_band = np.linalg.norm(det.corners - true_corners_by_band(spec, 0, "water", R, t)["450"], axis=1)
    e_ref = np.linalg.norm(det.corners - true_corners(spec, 0, "water", R, t), axis=1)
    assert e_band.mean() <= MEAN_PX and e_band.max() <= MAX_PX, (e_band.mean(), e_band.max())
    assert e_ref.max() > 0.3, e_ref.max()


def test_capture_truth_has_bands_and_detections_match_their_combination(tmp_path, variant):
    data = _data({"dispersion": True})
    data["views"] = {**data["views"], "water": 1, "air": 1}
    spec = scaled(parse_spec(data), 0.25)
    render_capture(spec, tmp_path, progress=False)
    detect_capture(tmp_path, progress=False)
    truth = json.loads((tmp_path / "truth.json").read_text())
    obs = json.loads((tmp_path / "observations.json").read_text())
    disp = truth["dispersion"]
    assert disp["reference_nm"] == 550.0 and list(disp["weights"]) == ["450", "550", "650"]
    water = disp["ports_by_band"]["cam0"]
    assert water["450"]["n_water"] > water["550"]["n_water"] > water["650"]["n_water"]
    assert water["550"]["n_glass"] == spec.cameras[0].port.n_glass  # the spec's index is the reference's
    for set_name, views in truth["sets"].items():
        view = views[0]
        assert set(view["corners_by_band"]) == {"450", "550", "650"}
        assert view["corners_by_band"]["550"]["cam0"] == view["corners"]["cam0"]
        found = np.array(obs["sets"][set_name][0]["corners"]["cam0"])
        e = np.linalg.norm(found - expected_corners(truth, view, "cam0"), axis=1)
        assert e.mean() <= MEAN_PX and e.max() <= MAX_PX, (set_name, e.mean(), e.max())
    # Without dispersion the expected corners are the reference ones.
    plain = {"corners": {"cam0": [[1.0, 2.0]]}}
    np.testing.assert_array_equal(expected_corners({}, plain, "cam0"), [[1.0, 2.0]])


def test_realism_states_the_bias_against_both_truths(variant):
    """The realism rows measure dispersion against the reference truth (the bias it causes) and
    against the band truth (the detector's own, held to the 0.02 px limit)."""
    from uwbench.bench.harness.realism import BIAS_LIMIT_PX, effect_sweeps, measure_condition

    tank = scaled(parse_spec(_data(preset="sun2024-tank")), 0.25)
    sweep = dict(effect_sweeps(tank)["dispersion_band_halfwidth_nm"])
    widest = max(sweep)
    assert not sweep[0.0].render.dispersion and sweep[widest].render.dispersion
    assert sweep[widest].render.bands_nm == (550.0 - widest, 550.0, 550.0 + widest)
    # All the light in one blue band: the offset from the 550 nm truth is large and known.
    blue = dataclasses.replace(sweep[0.0], render=dataclasses.replace(sweep[0.0].render, dispersion=True,
                                                                       bands_nm=(450.0,), band_weights=(1.0,)))
    row = measure_condition(blue, 1, detectors=("classic",))[0]
    assert row["failed_images"] == 0
    assert row["bias_vs_bands_px"] <= BIAS_LIMIT_PX, row
    assert row["mean_abs_offset_px"] > 0.1 and row["mean_abs_offset_px"] > 5 * row["bias_vs_bands_px"], row
