"""The AquaCal peer: the adapter's conversions, its refusals, and AquaCal on our renders."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytestmark = pytest.mark.peers
pytest.importorskip("aquacal", reason="needs the peers extra: pip install -e '.[test,peers]'")

from uwbench import methods  # noqa: E402
from uwbench.bench.harness.metrics import score  # noqa: E402
from uwbench.bench.rig.detect import detect_capture  # noqa: E402
from uwbench.methods import aquacal  # noqa: E402
from uwbench.scenes.capture import load_truth, render_capture  # noqa: E402
from uwbench.scenes.spec import load_spec  # noqa: E402
from uwbench.scenes.synthetic import synthetic_capture  # noqa: E402


def _spec(preset: str = "aquacal-2cam", water: int = 4, air: int = 3):
    spec = load_spec(preset)
    return dataclasses.replace(spec, views=dataclasses.replace(spec.views, water=water, air=air))


def _per_camera(df, metric):
    q = (df["metric"] == metric) & (df["view"] == "all")
    return df[q].set_index("camera")["value"]


def test_aquacal_is_listed_when_its_package_is_installed():
    assert "aquacal" in methods.available()
    assert methods.get("aquacal") is aquacal


# Four cameras take AquaCal ~12 s on 2 cores: slow (the reduced slow run is this same test).
@pytest.mark.parametrize("preset", ["aquacal-2cam", pytest.param("aquacal-4cam", marks=pytest.mark.slow)])
def test_exact_corners_give_the_true_rig_through_the_adapter(preset):
    # Every conversion (ids, mm <-> m, the tilted world, water_z -> d0, rig_from_camera, board poses)
    # is on this path: a wrong one leaves a millimetre or a degree, not 1e-3.
    # Two train views keep AquaCal's finite-difference solver to seconds.
    truth, obs = synthetic_capture(_spec(preset, water=3))
    calib = aquacal.calibrate(obs, held_out="last:1")
    assert calib.converged, calib.reason
    df = score(calib, obs, truth, scene=preset)
    assert np.all(_per_camera(df, "normal_angle_deg") < 1e-3)
    assert np.all(np.abs(_per_camera(df, "d0_error_mm")) < 0.01)
    assert np.all(np.abs(_per_camera(df, "baseline_error_mm")) < 0.01)
    assert _per_camera(df, "reprojection_px").max() < 1e-3  # every split, the method's own board poses included
    assert _per_camera(df, "points3d_max_mm").iloc[0] < 0.01
    assert calib.extra["aquacal"]["reference_tilt_deg"] == pytest.approx(3.0, abs=1e-3)


@pytest.mark.parametrize("edit, fragment", [
    (lambda o: o.update(cameras=o["cameras"][:1], sets={s: [{"corners": {"left": v["corners"]["left"]}} for v in vs]
                                                         for s, vs in o["sets"].items()}), "has one camera"),
    (lambda o: o["priors"].update(t_mm=5.0), "no glass; the priors give t_mm = 5.0"),
    (lambda o: o["priors"].pop("t_mm"), "no glass; the priors give t_mm = None"),
    (lambda o: o["priors"].pop("shared_interface"), "one shared air|water plane"),
])
def test_scenes_aquacal_cannot_model_are_refused_with_the_reason(edit, fragment):
    _, obs = synthetic_capture(_spec(water=2, air=3))
    edit(obs)
    calib = aquacal.calibrate(obs)
    assert not calib.converged and fragment in calib.reason


@pytest.mark.slow
def test_aquacal_recovers_the_rendered_shared_plane(tmp_path, variant):
    """The peer's acceptance: normal error <= 0.1 deg and d0 error <= 0.5 mm from detected corners.

    Full resolution, 6 underwater + 8 in-air views, ~30 s, the same in CI's reduced slow run: AquaCal
    takes its intrinsics from the in-air views alone, and with fewer of them, or at half resolution,
    its d0 and normal miss these limits (measured: 5 air views, d0 -0.42 mm; half resolution, 8 + 6
    views, normal 0.12 deg), while the limits were set before measuring, not tuned to pass.
    """
    spec = _spec("aquacal-2cam", water=6, air=8)
    render_capture(spec, tmp_path, progress=False)
    detect_capture(tmp_path, progress=False)
    calib = aquacal.calibrate(tmp_path)
    assert calib.converged, calib.reason
    df = score(calib, tmp_path, load_truth(tmp_path), scene=spec.name)
    assert np.all(_per_camera(df, "normal_angle_deg") <= 0.1)
    assert np.all(np.abs(_per_camera(df, "d0_error_mm")) <= 0.5)


def test_priors_from_uwbench_import_are_accepted():
    # `uwbench import --prior shared_interface=true` is how a user's own rig says its cameras share
    # one plane: those priors let AquaCal run; t_mm = 0 alone (ports of their own) is refused.
    from uwbench.bench.rig.importer import parse_priors

    truth, obs = synthetic_capture(_spec(water=3))
    obs["priors"] = parse_priors(["shared_interface=true", "n_water=1.333"])
    calib = aquacal.calibrate(obs, held_out="last:1")
    assert calib.converged, calib.reason
    assert np.all(np.abs(_per_camera(score(calib, obs, truth, scene="imported"), "d0_error_mm")) < 0.01)
    obs["priors"] = parse_priors(["t_mm=0"])
    assert "one shared air|water plane" in aquacal.calibrate(obs).reason
