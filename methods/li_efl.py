"""li_efl — the equivalent focal length model (Li, Xie, Zhuang 2018), as Sun et al. 2024 describe it.

A reconstruction: no public text or code of Li et al. (Measurement 122, 275-283, 2018) was found;
this follows how Sun et al. 2024 (J. Mar. Sci. Eng. 12, 842) describe it: a pinhole camera whose
focal length and radial distortion are fitted under water, the rest kept from the in-air
calibration. One fitted focal scale s (fx, fy = s x the in-air ones), radial k1_w, k2_w fitted
under water; principal point, p1, p2 and k3 kept from air; the board poses estimated jointly
(scipy least squares, started from s = n_w / n_a, the paraxial k1_w, k2_w and lavest's poses).

Its sibling reading, refraction placed exactly at the optical centre with no underwater parameter
fitted (Lavest 2000's x n rule), is the method ``lavest`` (methods/lavest.py). Both ignore d0 and
the glass: the real rays leave the port off the optical centre, a parallax that the poses absorb
only near the calibration distance. A stereo rig keeps its in-air rig transform.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from uwbench.methods import lavest
from uwbench.methods.base import Calibration, CameraModel, MethodError, ModelError, Observations, method_entry
from uwbench.methods.residuals import rig_from_board_to_cameras

NAME = "li_efl"
SUMMARY = "equivalent focal length (Li 2018 as Sun 2024 describes it): one fitted focal scale and k1, k2 under water"
ASSUMPTIONS = ("a pinhole under water: the in-air principal point and tangential terms hold, the focal length "
               "and radial terms absorb the refraction (port distance and glass ignored, perpendicular port)")
OPTIONS = lavest.OPTIONS  # the in-air prior's distortion terms, as lavest's

def _fit_scaled(cams: list[CameraModel], obs: Observations, views: list[dict], n_ratio: float):
    """Joint least squares of (s, k1_w, k2_w) per camera and one rig pose per view; rig from air fixed."""
    pts = obs.board.points()
    seen = [k for k, v in enumerate(views) if v]
    ref = cams[0].name
    g0 = []
    for c in cams:
        k1, k2 = c.dist[0], c.dist[1]
        # Paraxial water coefficients of x_a = n x (1 + (n^2 - 1)/2 x^2 + ...) through the in-air lens.
        g0.append([n_ratio, (n_ratio**2 - 1) / 2 + n_ratio**2 * k1, n_ratio**4 * k2])
    x0 = [np.ravel(g0)]
    for k in seen:
        R, t = views[k][ref]
        Rr, tr = cams[0].rig_from_camera
        x0.append(np.r_[Rotation.from_matrix(Rr @ R).as_rotvec(), Rr @ t + tr])
    x0 = np.concatenate(x0)
    ng = 3 * len(cams)

    def models(x):
        out = []
        for i, c in enumerate(cams):
            s, k1, k2 = x[3 * i : 3 * i + 3]
            K = c.K.copy()
            K[0, 0] *= s
            K[1, 1] *= s
            K[0, 1] *= s
            dist = c.dist.copy()
            dist[0], dist[1] = k1, k2
            out.append(CameraModel(c.name, c.image_size, K, dist, None, c.rig_from_camera))
        return out

    rows = []  # (view position, camera index) blocks of residual rows
    for j, k in enumerate(seen):
        for i, c in enumerate(cams):
            if obs.views("water")[k].get(c.name) is not None:
                rows.append((j, i, k))

    def residual(x):
        ms = models(x)
        res = []
        for j, i, k in rows:
            p = x[ng + 6 * j : ng + 6 * j + 6]
            Rc, tc = rig_from_board_to_cameras([ms[i]], Rotation.from_rotvec(p[:3]).as_matrix(), p[3:])[ms[i].name]
            try:
                uv = ms[i].project(pts @ Rc.T + tc, "water")
            except ModelError:
                uv = np.full((len(pts), 2), 1e6)
            res.append((uv - obs.views("water")[k][ms[i].name]).ravel())
        return np.concatenate(res)

    sparsity = lil_matrix((2 * len(pts) * len(rows), len(x0)), dtype=int)
    for r, (j, i, _) in enumerate(rows):
        block = slice(2 * len(pts) * r, 2 * len(pts) * (r + 1))
        sparsity[block, 3 * i : 3 * i + 3] = 1
        sparsity[block, ng + 6 * j : ng + 6 * j + 6] = 1
    sol = least_squares(residual, x0, jac_sparsity=sparsity, method="trf", x_scale="jac", xtol=1e-10, ftol=1e-10,
                        gtol=1e-10, max_nfev=1000)
    if not np.all(np.isfinite(sol.x)):
        raise MethodError(f"{NAME}: the least squares diverged (non-finite parameters)")
    ms = models(sol.x)
    out = [{} for _ in views]
    for j, k in enumerate(seen):
        p = sol.x[ng + 6 * j : ng + 6 * j + 6]
        out[k] = rig_from_board_to_cameras(ms, Rotation.from_rotvec(p[:3]).as_matrix(), p[3:])
    scales = {c.name: {"focal_scale": float(sol.x[3 * i]), "k1_w": float(sol.x[3 * i + 1]), "k2_w": float(sol.x[3 * i + 2])}
              for i, c in enumerate(cams)}
    return ms, out, scales, bool(sol.success), sol.message


@method_entry(NAME, OPTIONS)
def calibrate(obs: Observations, *, dist_terms: int = 5) -> Calibration:
    obs.require_full_views(NAME)  # the equivalent-focal-length fit stacks every view's full grid
    pr = obs.priors
    n_ratio = pr["n_water"] / pr["n_air"]
    air_cams, _, views = lavest.centre_model(obs, dist_terms, NAME)
    cams, views, scaled, ok, msg = _fit_scaled(air_cams, obs, views, n_ratio)
    extra = {"n_water_over_n_air": n_ratio, "K_air": {c.name: c.K for c in air_cams}, "dist_air": {c.name: c.dist for c in air_cams},
             "model": "pinhole: K = in-air K with fx, fy x focal_scale; k1, k2 fitted under water; cx, cy, p1, p2, k3 in-air",
             "scaled": scaled}
    calib = Calibration(NAME, {}, cams, {"water": views}, extra=extra)
    if not ok:
        calib.converged, calib.reason = False, f"{NAME}: least squares did not converge ({msg})"
    return calib
