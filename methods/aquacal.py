"""aquacal — a peer calibrator: the AquaCal package (PyPI ``aquacal``, optional extra ``[peers]``).

AquaCal models cameras in air above one flat air|water plane (no glass) shared by all of them:
the world is the reference camera's frame tilted so that z is the plane's normal (pointing into
the water), one ``water_z`` for every camera. This module adapts our observations to its stage-2/3
functions and its results back to calibration.json; the model and the solver are AquaCal's.

- Stage 1 (intrinsics): AquaCal calibrates them from in-air video with cv2.calibrateCamera (5
  coefficients); the same call on our in-air views (methods.zhang.calibrate_camera).
- Stage 2: ``build_pose_graph`` and ``estimate_extrinsics`` on the underwater views.
- Stage 3: ``optimize_interface`` with ``normal_fixed=False`` (the plane's tilt estimated, as
  AquaCal's configuration default; its ``calibrate_from_detections`` would fix it to the reference
  camera's axis), then optionally ``joint_refinement`` with the intrinsics unlocked.

Conversions: corners k = j * cols + i are AquaCal's corner ids (a partial view passes the ids seen) (its board frame is ours: corner k
at (i, j, 0) * square); millimetres <-> metres. Per camera: the port normal in the camera frame is
R_cam (0, 0, 1) (world -> camera), d0 = water_z - C_z, rig_from_camera relative to the reference.
Refused with the reason: one camera, glass (priors.t_mm unknown or > 0), or observations whose
priors do not say the cameras share one plane (priors.shared_interface).
"""

from __future__ import annotations

import contextlib
import io
import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from uwbench.methods import zhang
from uwbench.methods.base import Calibration, CameraModel, MethodError, Observations, Option, method_entry
from uwbench.methods.camera import invert
from uwbench.methods.flatport import Port
from uwbench.methods.observations import seen

NAME = "aquacal"
SUMMARY = "AquaCal (PyPI aquacal): one air|water plane shared by the rig, refractive BA of extrinsics, water_z, plane tilt"
ASSUMPTIONS = ("cameras in air above one flat air|water plane shared by all of them (no glass, priors.shared_interface); "
               "intrinsics from the in-air views, fixed unless refine_intrinsics; n_water known")
OPTIONS = {
    "loss": Option("huber", "AquaCal's robust loss in stage 3", choices=("huber", "soft_l1", "cauchy", "linear")),
    "loss_scale_px": Option(1.0, "scale of the robust loss (pixels)", lo=1e-6),
    "refine_intrinsics": Option(False, "run AquaCal's second stage-3 pass with fx, fy, cx, cy free"),
    "min_corners": Option(8, "corners a detection needs to be used (AquaCal's min_corners_per_frame)", lo=4),
}
MIN_AIR_VIEWS = 3


def _refuse(obs: Observations) -> None:
    """What AquaCal's model cannot represent, as a MethodError naming the reason."""
    if len(obs.cameras) < 2:
        raise MethodError(f"{NAME}: AquaCal calibrates arrays of two or more cameras; {obs.source} has one camera")
    t = obs.priors.get("t_mm")
    if t is None or t > 0:
        raise MethodError(f"{NAME}: AquaCal models a bare air|water plane, no glass; the priors give t_mm = {t} "
                          "(it needs priors.t_mm = 0): use refractive_ba for a port with glass")
    if obs.priors.get("shared_interface") is not True:
        raise MethodError(f"{NAME}: AquaCal assumes every camera looks through one shared air|water plane; the priors do "
                          "not say so (priors.shared_interface = true): use refractive_ba for cameras with ports of their own")


def _detections(obs: Observations, set_name: str):
    from aquacal.config.schema import Detection, DetectionResult, FrameDetections

    frames = {}
    for k, view in enumerate(obs.views(set_name)):
        # A partial view gives AquaCal the ids it saw, as its own ChArUco detection does.
        dets = {c: Detection(np.flatnonzero(seen(uv)).astype(np.int32), np.asarray(uv, float)[seen(uv)])
                for c, uv in view.items() if uv is not None}
        if dets:
            frames[k] = FrameDetections(k, dets)
    return DetectionResult(frames, obs.camera_names, len(obs.views(set_name)))


def _intrinsics(obs: Observations):
    from aquacal.config.schema import CameraIntrinsics

    out, air_poses = {}, {}
    for c in obs.cameras:
        if len(obs.usable("air", c["name"])) < MIN_AIR_VIEWS:
            raise MethodError(f"{NAME}: AquaCal's stage 1 calibrates the intrinsics in air; camera {c['name']!r} has "
                              f"{len(obs.usable('air', c['name']))} in-air views with corners, it needs {MIN_AIR_VIEWS}")
        K, dist, poses, _, _ = zhang.calibrate_camera(obs, "air", c["name"], method=NAME)
        out[c["name"]] = CameraIntrinsics(K=K, dist_coeffs=np.asarray(dist, float), image_size=tuple(c["image_size"]))
        air_poses[c["name"]] = poses
    return out, air_poses


@method_entry(NAME, OPTIONS)
def calibrate(obs: Observations, *, loss: str = "huber", loss_scale_px: float = 1.0, refine_intrinsics: bool = False,
              min_corners: int = 8) -> Calibration:
    from aquacal.calibration.extrinsics import build_pose_graph, estimate_extrinsics
    from aquacal.calibration.interface_estimation import optimize_interface
    from aquacal.calibration.refinement import joint_refinement
    from aquacal.config.schema import BoardConfig, CalibrationError
    from aquacal.core.board import BoardGeometry

    _refuse(obs)
    b = obs.board
    # The markers only matter to ChArUco detection, which our corners have already been through.
    board = BoardGeometry(BoardConfig(b.cols + 1, b.rows + 1, b.square_mm / 1000.0, 0.7 * b.square_mm / 1000.0, "DICT_4X4_50"))
    intrinsics, air_poses = _intrinsics(obs)
    detections = _detections(obs, "water")
    ref = obs.camera_names[0]
    d0_prior = obs.priors.get("d0_mm")
    water_z0 = None if not d0_prior else {c: d0_prior / 1000.0 for c in obs.camera_names}
    common = dict(detections=detections, intrinsics=intrinsics, board=board, reference_camera=ref,
                  n_air=obs.priors["n_air"], n_water=obs.priors["n_water"], loss=loss, loss_scale=loss_scale_px,
                  min_corners=min_corners, verbose=0, normal_fixed=False)
    log = io.StringIO()
    try:
        with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stdout(log):
            warnings.simplefilter("always")
            graph = build_pose_graph(detections, min_cameras=2)
            ext0 = estimate_extrinsics(graph, intrinsics, board, ref, n_air=obs.priors["n_air"], n_water=obs.priors["n_water"])
            stage3 = optimize_interface(initial_extrinsics=ext0, initial_water_zs=water_z0, **common)
            extrinsics, water_zs, board_poses, rms = stage3
            if refine_intrinsics:
                extrinsics, water_zs, board_poses, intrinsics, rms = joint_refinement(stage3, refine_intrinsics=True, **common)
    except (CalibrationError, ValueError, np.linalg.LinAlgError) as exc:
        raise MethodError(f"{NAME}: AquaCal failed: {type(exc).__name__}: {exc}") from None

    def camera_from_world(c):
        return np.asarray(extrinsics[c].R, float), np.asarray(extrinsics[c].t, float).reshape(3) * 1000.0

    R_ref, t_ref = camera_from_world(ref)
    world_from_ref = invert((R_ref, t_ref))
    cams = []
    for c in obs.cameras:
        name = c["name"]
        R, t = camera_from_world(name)
        normal = R @ np.array([0.0, 0.0, 1.0])  # AquaCal's world z points into the water
        centre_z = (-R.T @ t)[2]
        d0 = float(water_zs[name]) * 1000.0 - centre_z
        port = Port(tuple(normal), d0, 0.0, obs.priors["n_air"], obs.priors["n_glass"], obs.priors["n_water"])
        cam_from_ref = (R @ world_from_ref[0], R @ world_from_ref[1] + t)
        intr = intrinsics[name]
        cams.append(CameraModel(name, tuple(c["image_size"]), np.asarray(intr.K, float), np.asarray(intr.dist_coeffs, float)[:5],
                                port, invert(cam_from_ref)))
    water_views = []
    poses_by_frame = {bp.frame_idx: bp for bp in board_poses}
    for k in range(len(obs.views("water"))):
        bp = poses_by_frame.get(k)
        if bp is None:
            water_views.append({})
            continue
        Rb = Rotation.from_rotvec(np.asarray(bp.rvec, float).reshape(3)).as_matrix()
        tb = np.asarray(bp.tvec, float).reshape(3) * 1000.0
        water_views.append({c: (camera_from_world(c)[0] @ Rb, camera_from_world(c)[0] @ tb + camera_from_world(c)[1])
                            for c in obs.camera_names if obs.views("water")[k].get(c) is not None})
    # The in-air views are AquaCal's stage 1 only: each camera's own board poses from it.
    air_views = [{c: air_poses[c][k] for c in air_poses if k in air_poses[c]} for k in range(len(obs.views("air")))]
    tilt = float(np.degrees(Rotation.from_matrix(R_ref).magnitude()))
    extra = {
        "aquacal": {"version": _version(), "water_z_m": float(water_zs[ref]), "stage3_rms_px": float(rms),
                    "reference_tilt_deg": tilt, "frames_used": len(board_poses)},
        "warnings": sorted({f"AquaCal: {w.message}" for w in caught}),
    }
    return Calibration(NAME, {}, cams, {"water": water_views, "air": air_views}, extra=extra)


def _version() -> str:
    from importlib.metadata import version

    return version("aquacal")
