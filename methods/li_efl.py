"""li_efl — equivalent focal length (Li, Xie, Zhuang 2018; Lavest et al. 2000).

A reconstruction from how the seed papers describe the method (METHODS.md: no public text or
code was found). The underwater camera is treated as a pinhole whose focal length and distortion
absorb the refraction: Zhang's calibration on the underwater corners, started from the in-air
intrinsics with fx, fy scaled by n_water / n_air (the paraxial magnification of a flat port) and
the in-air distortion. Exact only near the calibration range: the virtual centre moves back by
about (n_w - 1) d0 and the apparent scale depends on depth, which the held-out views expose.
"""

from __future__ import annotations

import numpy as np

from . import zhang
from .base import Calibration, CameraModel, Observations, Option, method_entry

NAME = "li_efl"
SUMMARY = "pinhole with an equivalent focal length under water, started from in-air K x n_water"
ASSUMPTIONS = "refraction absorbed into focal length and radial distortion (paraxial, perpendicular port)"
OPTIONS = {
    "dist_terms": Option(5, "distortion terms estimated under water: 0, 1, 2, 4 or 5"),
}


@method_entry(NAME, OPTIONS)
def calibrate(obs: Observations, *, dist_terms: int = 5) -> Calibration:
    pr = obs.priors
    scale = pr["n_water"] / pr["n_air"]
    cams, std, air_K, rms = [], {}, {}, {}
    per_cam = {}
    for c in obs.cameras:
        K_air, dist_air, _, _, _ = zhang.calibrate_camera(obs, "air", c["name"], dist_terms=dist_terms, method=NAME)
        K0 = K_air.copy()
        K0[0, 0] *= scale
        K0[1, 1] *= scale
        K, dist, poses, r, s = zhang.calibrate_camera(
            obs, "water", c["name"], dist_terms=dist_terms, K0=K0, dist0=dist_air, method=NAME
        )
        cams.append(CameraModel(c["name"], c["image_size"], K, dist))
        per_cam[c["name"]] = poses
        air_K[c["name"]] = {"K_air": K_air, "K_initial": K0, "n_water_over_n_air": scale}
        std[c["name"]] = dict(zip(("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"), np.asarray(s).tolist()))
        rms[c["name"]] = r
    ref = cams[0].name
    for cam in cams[1:]:
        R, t = zhang.rig_from_views(per_cam[ref], per_cam[cam.name])
        cam.rig_from_camera = (R.T, -R.T @ t)
    views = [{c: per_cam[c][k] for c in per_cam if k in per_cam[c]} for k in range(len(obs.views("water")))]
    return Calibration(NAME, {}, cams, {"water": views}, std=std, extra={"initial": air_K, "opencv_rms_px": rms})
