"""li_efl — equivalent focal length (Li, Xie, Zhuang 2018; Lavest et al. 2000).

A reconstruction from how the seed papers describe the method (docs/methods.md#li_efl: no public text or
code was found). The underwater camera is treated as a pinhole whose focal length and distortion
absorb the refraction: Zhang's calibration on the underwater corners, started from the in-air
intrinsics with fx, fy scaled by n_water / n_air (the paraxial magnification of a flat port) and
the in-air distortion. Exact only near the calibration range: the virtual centre moves back by
about (n_w - 1) d0 and the apparent scale depends on depth, which the held-out views expose.
"""

from __future__ import annotations

from . import zhang
from .base import Calibration, Observations, Option, method_entry

NAME = "li_efl"
SUMMARY = "pinhole with an equivalent focal length under water, started from in-air K x n_water"
ASSUMPTIONS = "refraction absorbed into focal length and radial distortion (paraxial, perpendicular port)"
OPTIONS = {
    "dist_terms": Option(5, "distortion terms estimated under water: 0, 1, 2, 4 or 5", choices=(0, 1, 2, 4, 5)),
}


@method_entry(NAME, OPTIONS)
def calibrate(obs: Observations, *, dist_terms: int = 5) -> Calibration:
    pr = obs.priors
    scale = pr["n_water"] / pr["n_air"]
    starts, initial = {}, {}
    for name in obs.camera_names:
        K_air, dist_air, _, _, _ = zhang.calibrate_camera(obs, "air", name, dist_terms=dist_terms, method=NAME)
        K0 = K_air.copy()
        K0[0, 0] *= scale
        K0[1, 1] *= scale
        starts[name] = (K0, dist_air)
        initial[name] = {"K_air": K_air, "K_initial": K0, "n_water_over_n_air": scale}
    cams, views, std, rms = zhang.calibrate_rig(obs, "water", dist_terms, method=NAME, starts=starts)
    return Calibration(NAME, {}, cams, {"water": views}, std=std, extra={"initial": initial, "opencv_rms_px": rms})
