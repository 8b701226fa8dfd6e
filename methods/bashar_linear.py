"""bashar_linear — refraction-invariant direct linear model (Elnashef & Filin 2019, "Bashar" in Sun 2024).

This is a RECONSTRUCTION from the published descriptions (docs/methods.md#bashar_linear): no text or code of the
original was available. It keeps the method's assumption: the port is perpendicular to the
optical axis (normal (0, 0, 1)).

Stage 1 — radial alignment (refraction invariant). With the interfaces perpendicular to the axis,
refraction changes a point's radial distance from the principal point, never its azimuth, so for
undistorted normalised image coordinates (x, y) (in-air intrinsics and distortion)

    x (r21 X + r22 Y + t_y) - y (r11 X + r12 Y + t_x) = 0

is linear and homogeneous in (r11, r12, r21, r22, t_x, t_y) for a planar board (Tsai 1987). SVD
gives them up to scale; the scale is 1 / (largest singular value of the 2x2 block), the sign puts
each point on the side of its image, and orthonormality completes R up to the sign of its third
row (both candidates are kept for stage 2). This stage is exact for a perpendicular port, for
any d0, glass and indices (tests check it).

Stage 2 — the linear model of the radial equation
    r_w = d tan(theta_a) + t tan(theta_g) + (Z - d - t) tan(theta_w),   Z = r3 . P + t_z.
With n_glass, n_water and t known (the priors; t = 0 if absent), tan(theta_g) and tan(theta_w) are
known functions of tan(theta_a) = |(x, y)|, so the equation is linear in (t_z of every view, d):
one least-squares solve. ``radial_model`` says how those tangents are computed:
- ``exact`` (default): by Snell's law, tan(theta) = s / sqrt(1 - s^2), s = m sin(theta_a), m = n_air / n;
- ``series``: a third-order truncation, tan(theta) ~ m tan(theta_a) (1 - (1 - m^2) tan^2(theta_a) / 2)
  (to first order d is inseparable from every view's t_z). The published text calls its model an
  approximation without printing it; this truncation is our reading, kept as its own row. It is
  about 2.7 % wrong at the corners of the sun2024 images, which biases d by tens of mm.
The R candidate with the smaller stage-2 residual is kept per view.
"""

from __future__ import annotations

import numpy as np

from uwbench.methods import zhang
from uwbench.methods.base import Calibration, CameraModel, MethodError, Observations, Option, method_entry
from uwbench.methods.camera import invert
from uwbench.methods.flatport import Port

NAME = "bashar_linear"
SUMMARY = "radial-alignment linear pose + linear radial model for t_z and d0 (exact or series tangents); perpendicular port"
ASSUMPTIONS = "port perpendicular to the optical axis; indices and glass thickness from the priors"
OPTIONS = {
    "dist_terms": Option(5, "distortion terms of the in-air zhang prior: 0, 1, 2, 4 or 5", choices=(0, 1, 2, 4, 5)),
    "radial_model": Option("exact", "stage 2's tan(theta_g), tan(theta_w): 'exact' (known indices keep it linear) or "
                                    "'series' (a third-order truncation in tan(theta_a), our reading of the approximation)",
                           choices=("series", "exact")),
}


def radial_alignment_pose(xy: np.ndarray, board_pts: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Stage 1: candidates (R, [t_x, t_y]) of camera_from_board from normalised image points (N, 2)."""
    x, y = xy[:, 0], xy[:, 1]
    scale = max(np.abs(board_pts[:, :2]).max(), 1e-12)
    X, Y = board_pts[:, 0] / scale, board_pts[:, 1] / scale
    A = np.stack([-y * X, -y * Y, x * X, x * Y, -y, x], axis=1)
    _, sv, vt = np.linalg.svd(A, full_matrices=False)
    if sv[-2] < 1e-10 * sv[0]:
        raise MethodError(f"{NAME}: radial alignment is rank-deficient (board through the principal point or collinear corners)")
    u = vt[-1]
    C = np.array([[u[0], u[1]], [u[2], u[3]]])
    u = u / np.linalg.svd(C, compute_uv=False)[0]
    r11, r12, r21, r22, tx, ty = u
    side = x * (r11 * X + r12 * Y + tx) + y * (r21 * X + r22 * Y + ty)
    if side.sum() < 0:
        r11, r12, r21, r22, tx, ty = -u
    r31 = np.sqrt(max(0.0, 1 - r11 * r11 - r21 * r21))
    r32 = np.sqrt(max(0.0, 1 - r12 * r12 - r22 * r22))
    if r11 * r12 + r21 * r22 > 0:
        r32 = -r32
    out = []
    for sgn in (1.0, -1.0):
        c1 = np.array([r11, r21, sgn * r31])
        c2 = np.array([r12, r22, sgn * r32])
        c1 /= np.linalg.norm(c1)
        c2 = c2 - (c2 @ c1) * c1
        c2 /= np.linalg.norm(c2)
        out.append((np.stack([c1, c2, np.cross(c1, c2)], axis=1), np.array([tx, ty]) * scale))
    return out


def _series_tan(tau: np.ndarray, m: float) -> np.ndarray:
    return m * tau * (1 - 0.5 * (1 - m * m) * tau * tau)


def _exact_tan(tau: np.ndarray, m: float) -> np.ndarray:
    s = m * tau / np.sqrt(1 + tau * tau)
    return s / np.sqrt(1 - s * s)


def radial_linear_fit(
    views: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], n_air: float, n_glass: float, n_water: float, t_mm: float,
    tan_model=_exact_tan,
) -> tuple[np.ndarray, float, np.ndarray]:
    """Stage 2: (t_z per view, d, residuals) from [(R, t_xy, xy, board_pts)] by one linear solve."""
    rows, rhs = [], []
    nv = len(views)
    for v, (R, txy, xy, P) in enumerate(views):
        Xc = P[:, :2] @ R[0, :2] + txy[0]
        Yc = P[:, :2] @ R[1, :2] + txy[1]
        r_w = np.hypot(Xc, Yc)
        tau = np.linalg.norm(xy, axis=1)
        tg, tw = tan_model(tau, n_air / n_glass), tan_model(tau, n_air / n_water)
        ZP = P[:, :2] @ R[2, :2]
        # r_w = d (tau - tw) + t (tg - tw) + (ZP + tz) tw
        A = np.zeros((len(P), nv + 1))
        A[:, v] = tw
        A[:, nv] = tau - tw
        rows.append(A)
        rhs.append(r_w - t_mm * (tg - tw) - ZP * tw)
    A, b = np.concatenate(rows), np.concatenate(rhs)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    return sol[:nv], float(sol[nv]), A @ sol - b


@method_entry(NAME, OPTIONS)
def calibrate(obs: Observations, *, dist_terms: int = 5, radial_model: str = "exact") -> Calibration:
    obs.require_full_views(NAME)  # the closed-form stages use every view's full grid
    if radial_model not in ("series", "exact"):
        raise MethodError(f"{NAME}: radial_model must be 'series' or 'exact' (got {radial_model!r})")
    tan_model = _series_tan if radial_model == "series" else _exact_tan
    pr = obs.priors
    pts = obs.board.points()
    cams, views_out, extra = [], [{} for _ in obs.views("water")], {"d0_mm": {}, "stage1_candidates_kept": {}, "warnings": []}
    if pr.get("t_mm") is None:
        # The radial model needs the glass; a port without a datasheet value is taken as thin.
        extra["warnings"].append("priors.t_mm is missing: bashar_linear assumed no glass (t = 0 mm); add priors.t_mm, "
                                 "the port's glass thickness, for a port with glass")
    t_mm = float(pr.get("t_mm") or 0.0)
    for c in obs.cameras:
        name = c["name"]
        K, dist, _, _, _ = zhang.calibrate_camera(obs, "air", name, dist_terms=dist_terms, method=NAME)
        idx = obs.require_views("water", name, 2, NAME)
        air = CameraModel(name, c["image_size"], K, dist)
        per_view = []
        for k in idx:
            d = air.backproject(obs.views("water")[k][name])[1]
            xy = d[:, :2] / d[:, 2:3]
            per_view.append((xy, radial_alignment_pose(xy, pts)))
        # Each view's sign choice: fit with every view's first candidate, then flip views whose second
        # candidate lowers that view's residual (independent per view given d).
        choice = [0] * len(idx)
        for _ in range(2):
            fit_views = [(cand[choice[i]][0], cand[choice[i]][1], xy, pts) for i, (xy, cand) in enumerate(per_view)]
            tz, d0, res = radial_linear_fit(fit_views, pr["n_air"], pr["n_glass"], pr["n_water"], t_mm, tan_model)
            for i, (xy, cand) in enumerate(per_view):
                costs = []
                for j in (0, 1):
                    trial = list(fit_views)
                    trial[i] = (cand[j][0], cand[j][1], xy, pts)
                    costs.append(np.sum(radial_linear_fit(trial, pr["n_air"], pr["n_glass"], pr["n_water"], t_mm, tan_model)[2] ** 2))
                choice[i] = int(np.argmin(costs))
        fit_views = [(cand[choice[i]][0], cand[choice[i]][1], xy, pts) for i, (xy, cand) in enumerate(per_view)]
        tz, d0, res = radial_linear_fit(fit_views, pr["n_air"], pr["n_glass"], pr["n_water"], t_mm, tan_model)
        if not d0 > 0:
            raise MethodError(f"{NAME}: the linear radial model gives d0 = {d0:.3g} mm <= 0 for camera {name!r}; "
                              "the views do not separate d0 from t_z (too little depth/angle variation)")
        port = Port((0.0, 0.0, 1.0), d0, t_mm, pr["n_air"], pr["n_glass"], pr["n_water"])
        cams.append(CameraModel(name, c["image_size"], K, dist, port))
        for i, k in enumerate(idx):
            R, txy = fit_views[i][0], fit_views[i][1]
            views_out[k][name] = (R, np.array([txy[0], txy[1], tz[i]]))
        extra["d0_mm"][name] = d0
        extra["stage1_candidates_kept"][name] = choice
        extra.setdefault("stage2_rms_mm", {})[name] = float(np.sqrt(np.mean(res**2)))
    if len(cams) > 1:
        ref = cams[0].name
        for cam in cams[1:]:
            pc = {k: v[cam.name] for k, v in enumerate(views_out) if cam.name in v and ref in v}
            pr_ = {k: v[ref] for k, v in enumerate(views_out) if ref in v}
            R, t = zhang.rig_from_views(pr_, pc)
            cam.rig_from_camera = invert((R, t))
    return Calibration(NAME, {}, cams, {"water": views_out}, extra=extra)
