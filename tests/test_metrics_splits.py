"""bench.harness.metrics: the train_refit split and the 3D points' common frame."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from tests.synth import observations, spec_with
from uwbench.bench.harness.metrics import points3d_errors, score, summary
from uwbench.bench.harness.oracle import truth_calibration
from uwbench.methods.observations import load_observations


def _stereo(water=6):
    truth, obs = observations(spec_with("liu2022-sim", tilt_deg=1.0, water=water, air=4))
    return truth, obs


def test_train_refit_sees_a_rig_the_own_poses_hide():
    truth, obs = _stereo()
    calib = truth_calibration(truth)
    calib.views = {"water": calib.views["water"]}
    R, t = calib.cameras[1].rig_from_camera
    calib.cameras[1].rig_from_camera = (R, t + np.array([2.0, 0.0, 0.0]))  # a rig 2 mm off, per-camera poses still exact
    df = score(calib, obs, truth, scene="s", method="m")
    own = float(summary(df, "reprojection_px", "water", "train").iloc[0])
    refit = float(summary(df, "reprojection_px", "water", "train_refit").iloc[0])
    assert own < 1e-6  # each camera's own true pose hides the wrong rig
    assert refit > 0.2  # one rigid board pose for both cameras cannot
    per_view = df[(df["split"] == "train_refit") & (df["metric"] == "reprojection_px") & (df["view"] != "all")]
    assert len(per_view) == len(truth["sets"]["water"])


def test_points3d_are_compared_in_the_first_cameras_frame():
    truth, obs = _stereo()
    o = load_observations(obs)
    calib = truth_calibration(truth)
    pairs = [(o.views("water")[k], truth["sets"]["water"][k]) for k in range(3)]
    base = points3d_errors(calib, pairs, o.board.points())
    assert base.max() < 1e-6
    # The same rig in another rig frame (a rig is defined up to a rigid motion): the errors must not change.
    G_R, G_t = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix(), np.array([100.0, -50.0, 20.0])
    for cam in calib.cameras:
        R, t = cam.rig_from_camera
        cam.rig_from_camera = (G_R @ R, G_R @ t + G_t)
    moved = points3d_errors(calib, pairs, o.board.points())
    np.testing.assert_allclose(moved, base, atol=1e-6)
