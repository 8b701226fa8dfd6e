"""lavest — Lavest, Rives, Lapresté 2000's x n rule, made exact: the in-air camera with refraction at the optical centre.

Lavest et al. (ECCV 2000) observed that a camera behind a flat port, calibrated in air, images
under water like a camera with its focal length multiplied by n_water (paraxially). This method
keeps the in-air K and distortion (in-air zhang) exactly and puts the refraction at the optical
centre: sin(theta_air) = (n_w / n_a) sin(theta_water), so the focal length grows with the viewing
angle, f_eq = f tan(theta_a) / tan(theta_w) ~ n_w f (1 + (n_w^2 - 1)/2 r^2 + ...) with r =
tan(theta_w): the x n rule without its paraxial truncation. No underwater parameter is fitted;
only the board poses are estimated. Sun et al. 2024 attribute this rule to Lavest; Li 2018's
fitted equivalent focal length is the method ``li_efl``.

The model is written in the calibration.json contract as a flat port with t = 0 and d0 =
CENTRE_D0_MM (1e-9 mm; methods.flatport needs d0 > 0): the water ray then starts 1e-9 mm x
tan(theta_a) from the optical centre, which moves a corner by ~1e-9 px at the benchmark's
distances — exact for every harness tool (project, backproject, triangulate), unlike a pinhole
whose polynomial distortion can only approximate the tan/sin mapping. It ignores d0 and the glass:
the real rays leave the port off the optical centre, a parallax that the poses absorb only near
the calibration distance. A stereo rig keeps its in-air rig transform.
"""

from __future__ import annotations

from uwbench.methods import zhang
from uwbench.methods.base import Calibration, CameraModel, Observations, Option, estimate_rig_pose, method_entry
from uwbench.methods.flatport import Port

NAME = "lavest"
SUMMARY = "Lavest 2000's x n rule made exact: the in-air camera, refraction at the optical centre, poses only"
ASSUMPTIONS = ("in-air intrinsics and distortion hold under water; refraction at the optical centre "
               "(port distance and glass ignored, perpendicular port)")
OPTIONS = {
    "dist_terms": Option(5, "distortion terms of the in-air zhang prior: 0, 1, 2, 4 or 5", choices=(0, 1, 2, 4, 5)),
}

# The flat-port model's d0 for "refraction at the optical centre": small enough that the ray's
# offset (d0 tan(theta_a)) is invisible (< 1e-8 px), large enough for float64 Newton.
CENTRE_D0_MM = 1e-9


def water_poses(cams: list[CameraModel], obs: Observations) -> list[dict]:
    """One rig pose per underwater view with the cameras fixed ({} for a view no camera saw)."""
    pts = obs.board.points()
    views = []
    for v in obs.views("water"):
        views.append(estimate_rig_pose(cams, v, pts, "water") if any(c is not None for c in v.values()) else {})
    return views


def centre_model(obs: Observations, dist_terms: int, method: str):
    """(in-air cameras, the same cameras with refraction at the optical centre, their underwater poses)."""
    pr = obs.priors
    air_cams, _, _, _ = zhang.calibrate_rig(obs, "air", dist_terms, method=method)
    obs.require_views("water", air_cams[0].name, 1, method)
    port = Port((0.0, 0.0, 1.0), CENTRE_D0_MM, 0.0, pr["n_air"], pr["n_air"], pr["n_water"])
    centre = [CameraModel(c.name, c.image_size, c.K, c.dist, port, c.rig_from_camera) for c in air_cams]
    return air_cams, centre, water_poses(centre, obs)


@method_entry(NAME, OPTIONS)
def calibrate(obs: Observations, *, dist_terms: int = 5) -> Calibration:
    pr = obs.priors
    air_cams, centre, views = centre_model(obs, dist_terms, NAME)
    extra = {"n_water_over_n_air": pr["n_water"] / pr["n_air"],
             "K_air": {c.name: c.K for c in air_cams}, "dist_air": {c.name: c.dist for c in air_cams},
             "model": (f"flat port with d0 = {CENTRE_D0_MM:g} mm, t = 0, n_water = {pr['n_water']:g}: refraction at "
                       "the optical centre; K and distortion are the in-air ones")}
    return Calibration(NAME, {}, centre, {"water": views}, extra=extra)
