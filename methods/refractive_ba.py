"""refractive_ba — the full flat-port model estimated jointly (ours: the accuracy ceiling).

Model per camera: OpenCV K and distortion, a tilted thick flat port (unit normal on the sphere,
d0_mm, t_mm, n_air, n_glass, n_water), exact forward projection (methods.flatport). For a stereo
rig, each further camera's camera_from_rig. Every view's rig_from_board.

Estimation: joint bundle adjustment on pixel reprojection error over the in-air views through the
housing (outside index n_air: they pin the intrinsics and distortion) and the underwater views.
Free by default: intrinsics, distortion, normal, d0 and all poses; ``free=normal,d0,t,n_water``
adds t and n_water. Fixed values come from the priors (n_glass, n_water, t_mm).

Solver: Levenberg-Marquardt with exact derivatives (methods.flatport.project_with_jacobian, the
implicit-function theorem through the refraction) and a Schur-complement step
(methods.numerics.schur_lm): each view's 6 x 6 pose block is eliminated and the reduced
camera/port/rig system (a few dozen parameters) is solved dense, so an iteration costs time
linear in the views. Chosen over scipy's least_squares(trf, tr_solver='lsmr') with a sparse
Jacobian because the reduced system is solved exactly: LSMR's inexact steps on this badly scaled
problem (condition ~1e5-1e6 after column scaling) stall. Measured on liu2022-sim (16 + 12 stereo
views, same start, same exact Jacobian): trf/lsmr hit max_nfev = 200 with parameters still up to
3e-3 (relative) from the optimum, the Schur step converged in 5 evaluations, as many as MINPACK's
dense LM, and reaches its optimum (tests/test_ba_derivatives.py). The same solver refines the starting
poses of all views at once (cameras fixed).

Initialisation: in-air zhang per camera (K, distortion, air poses); the normal from the
coplanarity constraint on the underwater views; d0 from the priors or a coarse scan; each
underwater pose by pose-only refinement.

Uncertainty: cov = sigma^2 (J^T J)^-1 at the optimum with sigma^2 = SSR / (m - p), its
camera/port/rig block as the inverse of the Schur complement (the full matrix is never inverted);
``std`` holds the square roots (the normal as an angle, deg); ``condition_number`` is that of the
full column-scaled J^T J, from its extreme eigenvalues. A parameter whose std exceeds a useful accuracy
(POORLY_OBSERVED) is named in ``extra.warnings`` with the parameter it trades off against, as
the known degeneracies predict (d0 vs the poses' z, t vs d0, n_water vs d0).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from uwbench.methods import coplanarity, zhang
from uwbench.methods.base import Calibration, CameraModel, MethodError, ModelError, Observations, Option, OptionError, method_entry
from uwbench.methods.camera import invert
from uwbench.methods.flatport import Port, project_with_jacobian, unit_normal_chart_jacobian, unit_normal_from_chart
from uwbench.methods.numerics import Chunk, NormalEquations, block_covariance, condition_number, rotvec_left_jacobian, schur_lm, skew
from uwbench.methods.observations import seen
from uwbench.methods.residuals import initial_pose

NAME = "refractive_ba"
SUMMARY = "exact tilted thick flat port, joint bundle adjustment of intrinsics, port and poses (air + water)"
ASSUMPTIONS = "a flat port (any tilt, any thickness); n_glass known; t and n_water known unless freed"
OPTIONS = {
    "free": Option("normal,d0", "port parameters to estimate, from normal, d0, t, n_water"),
    "dist_terms": Option(5, "distortion terms estimated: 0, 1, 2, 4 or 5 (k1, k2, p1, p2, k3)", choices=(0, 1, 2, 4, 5)),
    "d0_init_mm": Option(0.0, "initial d0 (0: the priors' d0_mm, else a coarse scan)", lo=0.0),
    "max_nfev": Option(200, "bundle adjustment iterations (function evaluations) at most", lo=1),
}
PORT_FREE = ("normal", "d0", "t", "n_water")
# Standard deviations beyond these are reported as "poorly observed" (a useful accuracy for each).
POORLY_OBSERVED = {"normal_angle_deg": 0.5, "d0_mm": 2.0, "t_mm": 2.0, "n_water": 0.01, "fx": 10.0, "fy": 10.0}
_D0_SCAN_MM = (5.0, 10.0, 20.0, 40.0, 80.0)
_DIST_IDX = {0: [], 1: [0], 2: [0, 1], 4: [0, 1, 2, 3], 5: [0, 1, 2, 3, 4]}


class _Layout:
    """Where each parameter lives in the solver's vector x, and how to turn x into models.

    Global parameters (per camera, then the rig) come first, then one 6-column pose block per
    view. ``poses=`` makes a pose-only layout over those views, every camera parameter fixed.
    """

    def __init__(self, obs: Observations, free: set[str], dist_terms: int, sets: list[str],
                 poses: list[tuple[str, int]] | None = None):
        self.names: list[str] = []
        self.cams = obs.camera_names
        self.free = free if poses is None else set()
        self.dist_idx = _DIST_IDX[dist_terms] if poses is None else []
        self.cam_cols: dict[str, list[int]] = {}
        self.rig_cols: dict[str, list[int]] = {}
        if poses is None:
            for c in self.cams:
                start = len(self.names)
                self.names += [f"{c}.{p}" for p in ("fx", "fy", "cx", "cy")]
                self.names += [f"{c}.{('k1', 'k2', 'p1', 'p2', 'k3')[i]}" for i in self.dist_idx]
                if "normal" in free:
                    self.names += [f"{c}.normal_a", f"{c}.normal_b"]
                for p in ("d0", "t", "n_water"):
                    if p in free:
                        self.names.append(f"{c}.{p}")
                self.cam_cols[c] = list(range(start, len(self.names)))
            for c in self.cams[1:]:
                start = len(self.names)
                self.names += [f"{c}.rig_{p}" for p in ("rx", "ry", "rz", "tx", "ty", "tz")]
                self.rig_cols[c] = list(range(start, len(self.names)))
            poses = [(s, k) for s in sets for k in range(len(obs.views(s)))
                     if any(obs.views(s)[k][c] is not None for c in self.cams)]
        self.n_global = len(self.names)
        self.view_cols: dict[tuple[str, int], list[int]] = {}
        for s, k in poses:
            start = len(self.names)
            self.names += [f"{s}[{k}].{p}" for p in ("rx", "ry", "rz", "tx", "ty", "tz")]
            self.view_cols[(s, k)] = list(range(start, len(self.names)))
        self.index = {n: i for i, n in enumerate(self.names)}


def _pack(layout: _Layout, cams: list[CameraModel], views: dict) -> np.ndarray:
    x = np.zeros(len(layout.names))
    for cam in cams:
        c = cam.name
        x[layout.index[f"{c}.fx"]], x[layout.index[f"{c}.fy"]] = cam.K[0, 0], cam.K[1, 1]
        x[layout.index[f"{c}.cx"]], x[layout.index[f"{c}.cy"]] = cam.K[0, 2], cam.K[1, 2]
        for i in layout.dist_idx:
            x[layout.index[f"{c}.{('k1', 'k2', 'p1', 'p2', 'k3')[i]}"]] = cam.dist[i]
        for p, v in (("d0", cam.port.d0_mm), ("t", cam.port.t_mm), ("n_water", cam.port.n_water)):
            if p in layout.free:
                x[layout.index[f"{c}.{p}"]] = v
        if c in layout.rig_cols:
            R, t = cam.camera_from_rig
            x[layout.rig_cols[c]] = np.concatenate([Rotation.from_matrix(R).as_rotvec(), t])
    for key, (R, t) in views.items():
        x[layout.view_cols[key]] = np.concatenate([Rotation.from_matrix(R).as_rotvec(), t])
    return x


def _models(layout: _Layout, x: np.ndarray, template: list[CameraModel], normal_base: dict) -> list[CameraModel]:
    out = []
    for cam in template:
        c = cam.name
        g = lambda p: x[layout.index[f"{c}.{p}"]]  # noqa: B023, E731
        K = np.array([[g("fx"), 0.0, g("cx")], [0.0, g("fy"), g("cy")], [0.0, 0.0, 1.0]]) if layout.cam_cols else cam.K
        dist = cam.dist.copy()
        for i in layout.dist_idx:
            dist[i] = g(("k1", "k2", "p1", "p2", "k3")[i])
        n = unit_normal_from_chart(normal_base[c], np.array([g("normal_a"), g("normal_b")])) if "normal" in layout.free else cam.port.normal_array
        p = cam.port
        d0 = g("d0") if "d0" in layout.free else p.d0_mm
        t = g("t") if "t" in layout.free else p.t_mm
        n_water = g("n_water") if "n_water" in layout.free else p.n_water
        if not (d0 > 0 and t >= 0 and n_water >= 1.0):
            raise ModelError(f"{c}: port parameters left the physical range")
        port = Port(tuple(n), d0, t, p.n_air, p.n_glass, n_water)
        rig = cam.rig_from_camera
        if c in layout.rig_cols:
            v = x[layout.rig_cols[c]]
            R = Rotation.from_rotvec(v[:3]).as_matrix()
            rig = invert((R, v[3:]))
        out.append(CameraModel(c, cam.image_size, K, dist, port, rig))
    return out


class _Problem:
    """Residuals and their exact Jacobian in block form: one chunk per (camera, set)."""

    def __init__(self, obs: Observations, layout: _Layout, template: list[CameraModel], normal_base: dict):
        self.layout, self.template, self.normal_base = layout, template, normal_base
        self.pts = obs.board.points()
        self.n_global = layout.n_global
        self.view_block = {key: (cols[0] - layout.n_global) // 6 for key, cols in layout.view_cols.items()}
        self.blocks = []  # (camera index, set, [view keys], observed (n, N, 2))
        for ci, c in enumerate(layout.cams):
            for s in sorted({k[0] for k in layout.view_cols}):
                keys = [(s, k) for k in range(len(obs.views(s))) if (s, k) in layout.view_cols and obs.views(s)[k][c] is not None]
                if keys:
                    uv = np.stack([obs.views(s)[k][c] for _, k in keys])
                    # A partial view's unseen corners stay in the block (one shape per block) with a
                    # weight of 0 on their residual and Jacobian rows: they add nothing to the fit.
                    weight = np.repeat(np.isfinite(uv).all(axis=2).astype(float), 2, axis=1)  # (n_views, 2 N)
                    self.blocks.append((ci, s, keys, np.nan_to_num(uv), weight))
        self.n_res = sum(2 * b[3].shape[0] * b[3].shape[1] for b in self.blocks)
        self.n_observed = int(sum(b[4].sum() for b in self.blocks))  # residuals of seen corners

    def chunks(self, x: np.ndarray) -> list[Chunk]:
        """Residuals (predicted - observed, px) and exact derivatives at x; ModelError if a corner cannot be mapped."""
        L = self.layout
        cams = _models(L, x, self.template, self.normal_base)
        out = []
        for ci, s, keys, uv, weight in self.blocks:
            cam, c = cams[ci], L.cams[ci]
            n_views, n_pts = uv.shape[:2]
            v = x[np.array([L.view_cols[k] for k in keys])]
            R = Rotation.from_rotvec(v[:, :3]).as_matrix()
            RP = np.einsum("vij,nj->vni", R, self.pts)
            X_rig = RP + v[:, None, 3:]
            Rc, tc = cam.camera_from_rig
            X = X_rig.reshape(-1, 3) @ Rc.T + tc
            pj = project_with_jacobian(X, cam.K, cam.dist, cam.port_in(s))
            res = np.where(weight > 0, (pj.uv - uv.reshape(-1, 2)).reshape(n_views, -1), 0.0)
            d_rig = pj.d_point @ Rc  # d(pixels)/d(point in the rig frame)
            # d(R(w) P)/dw = -[R P]x J_l(w): the pose's rotation vector, as the layout stores it.
            d_rot = -skew(RP) @ rotvec_left_jacobian(v[:, :3])[:, None]
            J_local = np.concatenate([np.einsum("vnij,vnjk->vnik", d_rig.reshape(n_views, n_pts, 2, 3), d_rot),
                                      d_rig.reshape(n_views, n_pts, 2, 3)], axis=3)
            cols, parts = [], []
            for q, j in (("fx", 0), ("fy", 1), ("cx", 2), ("cy", 3)) if L.cam_cols else ():
                cols.append(L.index[f"{c}.{q}"])
                parts.append(pj.d_K[:, :, j])
            for i in L.dist_idx:
                cols.append(L.index[f"{c}.{('k1', 'k2', 'p1', 'p2', 'k3')[i]}"])
                parts.append(pj.d_dist[:, :, i])
            if "normal" in L.free:
                ab = x[[L.index[f"{c}.normal_a"], L.index[f"{c}.normal_b"]]]
                dn_dab = unit_normal_chart_jacobian(self.normal_base[c], ab)[1]
                d_ab = pj.d_normal @ dn_dab
                cols += [L.index[f"{c}.normal_a"], L.index[f"{c}.normal_b"]]
                parts += [d_ab[:, :, 0], d_ab[:, :, 1]]
            for q, j in (("d0", 0), ("t", 1), ("n_water", 2)):
                if q in L.free:
                    cols.append(L.index[f"{c}.{q}"])
                    # In air the outside index is n_air: the n_water parameter does not enter.
                    parts.append(np.zeros(pj.d_port.shape[:2]) if q == "n_water" and s == "air" else pj.d_port[:, :, j])
            if c in L.rig_cols:
                R_cam = Rotation.from_rotvec(x[L.rig_cols[c][:3]]).as_matrix()
                RY = X_rig.reshape(-1, 3) @ R_cam.T
                d_rig_rot = pj.d_point @ (-skew(RY) @ rotvec_left_jacobian(x[L.rig_cols[c][:3]]))
                cols += L.rig_cols[c]
                parts += [d_rig_rot[:, :, j] for j in range(3)] + [pj.d_point[:, :, j] for j in range(3)]
            J_global = (np.stack(parts, axis=2) if parts else np.zeros((len(X), 2, 0))).reshape(n_views, 2 * n_pts, len(cols))
            keep = weight[:, :, None] > 0
            out.append(Chunk(res, np.where(keep, J_global, 0.0), np.array(cols, dtype=int),
                             np.where(keep, J_local.reshape(n_views, 2 * n_pts, 6), 0.0), np.array([self.view_block[k] for k in keys])))
        return out

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([c.res.ravel() for c in self.chunks(x)])

    def cameras(self, x: np.ndarray) -> list[CameraModel]:
        """The camera models of parameter vector x."""
        return _models(self.layout, x, self.template, self.normal_base)

    def dense_jacobian(self, x: np.ndarray) -> np.ndarray:
        """The same Jacobian as a dense matrix (tests and small problems only)."""
        chunks = self.chunks(x)
        J = np.zeros((self.n_res, len(self.layout.names)))
        row = 0
        for ch in chunks:
            for i in range(len(ch.blocks)):
                q = ch.res.shape[1]
                J[row : row + q, ch.global_cols] = ch.J_global[i]
                J[row : row + q, self.n_global + 6 * ch.blocks[i] : self.n_global + 6 * ch.blocks[i] + 6] = ch.J_local[i]
                row += q
        return J


def problem_at(obs: Observations, cams: list[CameraModel], views: dict, *, free: str = "normal,d0", dist_terms: int = 5):
    """This method's bundle adjustment of ``obs`` linearised at given cameras and poses: (problem, x).

    ``cams``: one flat-port model per camera of ``obs``, in its order, the first at the rig origin;
    ``views``: {(set, k): rig_from_board (R, t)} for every view with corners. Each normal's chart is
    centred on the given normal (normal_a = normal_b = 0 in x). ``problem.chunks(x)`` are the
    residuals and their exact derivatives, ``problem.layout.names`` the parameters and
    ``problem.cameras(x)`` the models of any x: the parameterisation the Fisher information of the
    model at the truth is computed in (bench.harness.crlb).
    """
    check_options({"free": free})
    if [c.name for c in cams] != obs.camera_names:
        raise ValueError(f"cameras {[c.name for c in cams]} are not the observations' {obs.camera_names}, in order")
    if any(c.port is None for c in cams):
        raise ValueError("every camera needs a flat port")
    R0, t0 = cams[0].rig_from_camera
    if np.abs(R0 - np.eye(3)).max() > 1e-12 or np.abs(t0).max() > 1e-9:
        raise ValueError(f"the first camera ({cams[0].name}) must be at the rig origin: this method's rig frame is its frame")
    layout = _Layout(obs, _free_set(free), dist_terms, [s for s in ("air", "water") if obs.views(s)])
    missing = sorted(set(layout.view_cols) - set(views))
    if missing:
        raise ValueError(f"no pose given for view(s) {missing}")
    problem = _Problem(obs, layout, cams, {c.name: c.port.normal_array for c in cams})
    return problem, _pack(layout, cams, {k: views[k] for k in layout.view_cols})


def _initial(obs: Observations, free: set[str], dist_terms: int, d0_init_mm: float):
    """Starting models and poses: in-air zhang, coplanarity normal, d0 (priors or scan), PnP poses."""
    pr = obs.priors
    air_cams, air_views, _, _ = zhang.calibrate_rig(obs, "air", dist_terms, method=NAME)
    pts = obs.board.points()
    if "t" not in free and pr.get("t_mm") is None:
        raise MethodError(
            f"{NAME}: the glass thickness is fixed but the observations' priors have no t_mm; "
            "add priors.t_mm (the housing datasheet) or free it with --opt free=normal,d0,t"
        )
    t0 = 5.0 if pr.get("t_mm") is None else float(pr["t_mm"])
    cams = []
    for cam in air_cams:
        water_idx = obs.require_views("water", cam.name, 2, NAME)
        views = []
        for k in water_idx:
            uv = obs.views("water")[k][cam.name]
            mask = seen(uv)
            views.append((cam.backproject(uv[mask])[1], pts[mask]))
        n = coplanarity.normal_from_views(views) if "normal" in free else np.array([0.0, 0.0, 1.0])
        port = Port(tuple(n), 20.0, t0, pr["n_air"], pr["n_glass"], pr["n_water"])
        cams.append(CameraModel(cam.name, cam.image_size, cam.K, cam.dist, port, cam.rig_from_camera))
    d0 = d0_init_mm or float(pr.get("d0_mm") or 0.0)
    if not d0:
        d0 = _scan_d0(obs, cams, pts)
    cams = [dataclasses.replace(c, port=dataclasses.replace(c.port, d0_mm=d0)) for c in cams]
    views, start = {}, {}
    ref = cams[0]
    for s in ("air", "water"):
        for k, v in enumerate(obs.views(s)):
            if not any(uv is not None for uv in v.values()):
                continue
            if s == "air" and k < len(air_views) and ref.name in air_views[k]:
                views[(s, k)] = air_views[k][ref.name]  # rig frame = reference camera frame
            else:
                start[(s, k)] = _pnp_rig_pose(cams, v, pts, s)
    views.update(_refine_poses(obs, cams, start, tol=1e-8)[0])
    return cams, views


def _pnp_rig_pose(cams: list[CameraModel], corners: dict, pts: np.ndarray, medium: str):
    """rig_from_board from PnP in the first camera that saw the board (as estimate_rig_pose starts)."""
    c0 = next(c for c in cams if corners.get(c.name) is not None)
    Rc, tc = initial_pose(c0, corners[c0.name], pts, medium)
    Rr, tr = c0.rig_from_camera
    return Rr @ Rc, Rr @ tc + tr


def _refine_poses(obs: Observations, cams: list[CameraModel], start: dict, tol: float):
    """Pose-only refinement of many views at once, every camera fixed: ({key: rig_from_board}, SSR px^2).

    The same least squares as estimate_rig_pose per view, solved jointly: the views share no
    parameter, so the Schur solver's work is one 6 x 6 system per view and iteration.
    """
    if not start:
        return {}, 0.0
    layout = _Layout(obs, set(), 0, [], poses=list(start))
    problem = _Problem(obs, layout, cams, {c.name: c.port.normal_array for c in cams})
    sol = schur_lm(problem.chunks, _pack(layout, [], start), 0, len(start), 6, ftol=tol, xtol=tol, gtol=tol,
                   max_nfev=100, errors=(ModelError,))
    poses = {key: (Rotation.from_rotvec(sol.x[cols[:3]]).as_matrix(), sol.x[cols[3:]]) for key, cols in layout.view_cols.items()}
    return poses, float(sol.fun @ sol.fun)


def _scan_d0(obs: Observations, cams: list[CameraModel], pts: np.ndarray) -> float:
    """The d0 of a coarse grid with the smallest pose-only residual on a few underwater views."""
    idx = obs.usable("water", cams[0].name)[:2]
    best, best_cost = _D0_SCAN_MM[0], np.inf
    for d0 in _D0_SCAN_MM:
        trial = [dataclasses.replace(c, port=dataclasses.replace(c.port, d0_mm=d0)) for c in cams]
        try:
            start = {("water", k): _pnp_rig_pose(trial, obs.views("water")[k], pts, "water") for k in idx}
            cost = _refine_poses(obs, trial, start, tol=1e-6)[1]
        except (ModelError, MethodError):
            continue
        if cost < best_cost:
            best, best_cost = d0, cost
    return best


def _uncertainty(layout: _Layout, ne: NormalEquations, res: np.ndarray, x: np.ndarray, cams: list[CameraModel], normal_base: dict,
                 n_observed: int | None = None):
    m, p = len(res) if n_observed is None else n_observed, len(x)
    dof = max(m - p, 1)
    sigma2 = float(res @ res) / dof
    cond = condition_number(ne)
    cov_g, cov_lg, var_l = block_covariance(ne, sigma2)
    var = np.diag(cov_g)
    var_all = np.maximum(np.concatenate([var, var_l.ravel()]), 1e-300)

    def corr_row(i: int) -> np.ndarray:
        """Correlations of global parameter i with every parameter (globals, then the poses)."""
        cov_row = np.concatenate([cov_g[i], cov_lg[:, :, i].ravel()])
        return cov_row / np.sqrt(var_all[i] * var_all)

    cov = cov_g
    std, observability, warnings = {}, {}, []
    for cam in cams:
        c = cam.name
        d = {}
        for q in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "d0", "t", "n_water"):
            key = f"{c}.{q}"
            if key in layout.index:
                d[{"d0": "d0_mm", "t": "t_mm"}.get(q, q)] = float(np.sqrt(max(var[layout.index[key]], 0.0)))
        if "normal" in layout.free:
            ia, ib = layout.index[f"{c}.normal_a"], layout.index[f"{c}.normal_b"]
            Jn_ab = unit_normal_chart_jacobian(normal_base[c], x[[ia, ib]])[1]
            cov_n = Jn_ab @ cov[np.ix_([ia, ib], [ia, ib])] @ Jn_ab.T
            d["normal"] = np.sqrt(np.maximum(np.diag(cov_n), 0)).tolist()
            # Expected RMS angle error: sqrt(trace) of the normal's covariance (rank 2, tangent plane).
            d["normal_angle_deg"] = float(np.degrees(np.sqrt(max(np.trace(cov_n), 0.0))))
        if c in layout.rig_cols:
            cols = layout.rig_cols[c]
            d["rig_angle_deg"] = float(np.degrees(np.sqrt(max(np.trace(cov[np.ix_(cols[:3], cols[:3])]), 0))))
            d["rig_t_mm"] = float(np.sqrt(max(np.trace(cov[np.ix_(cols[3:], cols[3:])]), 0)))
        std[c] = d
        for q, limit in POORLY_OBSERVED.items():
            key = {"normal_angle_deg": "normal_a", "d0_mm": "d0", "t_mm": "t"}.get(q, q)
            if q not in d or f"{c}.{key}" not in layout.index:
                continue
            i = layout.index[f"{c}.{key}"]
            corr = corr_row(i)
            row = np.abs(corr)
            row[i] = 0
            j = int(np.argmax(row))
            observability[f"{c}.{q}"] = {"std": d[q], "limit": limit, "most_correlated_with": layout.names[j], "correlation": float(corr[j])}
            if d[q] > limit:
                warnings.append(
                    f"{c}.{q} is poorly observed: std {d[q]:.3g} > {limit} (correlation {corr[j]:+.4f} with "
                    f"{layout.names[j]}); add views at more distances and tilts, or fix it from a datasheet"
                )
    return std, {"sigma_px": float(np.sqrt(sigma2)), "dof": dof, "condition_number": cond, "parameters": observability}, warnings


def _free_set(free: str) -> set[str]:
    return {f.strip() for f in str(free).split(",") if f.strip()}


def check_options(o: dict) -> None:
    bad = _free_set(o["free"]) - set(PORT_FREE)
    if bad:
        raise OptionError(f"option free={o['free']}: unknown parameter(s) {', '.join(sorted(bad))}; choose from {', '.join(PORT_FREE)}")


@method_entry(NAME, OPTIONS, check=check_options)
def calibrate(obs: Observations, *, free: str = "normal,d0", dist_terms: int = 5, d0_init_mm: float = 0.0, max_nfev: int = 200) -> Calibration:
    free_set = _free_set(free)
    cams, views = _initial(obs, free_set, dist_terms, d0_init_mm)
    normal_base = {c.name: c.port.normal_array for c in cams}
    sets = [s for s in ("air", "water") if obs.views(s)]
    layout = _Layout(obs, free_set, dist_terms, sets)
    problem = _Problem(obs, layout, cams, normal_base)
    x0 = _pack(layout, cams, views)
    try:
        r0 = problem.residuals(x0)
    except ModelError as exc:
        raise MethodError(f"{NAME}: the initial model cannot map every corner ({exc}); set --opt d0_init_mm to the housing's d0") from None
    sol = schur_lm(problem.chunks, x0, problem.n_global, len(layout.view_cols), 6, ftol=1e-12, xtol=1e-12, gtol=1e-12,
                   max_nfev=max_nfev, errors=(ModelError,))
    final = _models(layout, sol.x, cams, normal_base)
    std, diag, warnings = _uncertainty(layout, sol.normal, sol.fun, sol.x, final, normal_base, problem.n_observed)
    out_views = {}
    for s in sets:
        out_views[s] = []
        for k in range(len(obs.views(s))):
            if (s, k) in layout.view_cols:
                v = sol.x[layout.view_cols[(s, k)]]
                R = Rotation.from_rotvec(v[:3]).as_matrix()
                out_views[s].append({c.name: (c.camera_from_rig[0] @ R, c.camera_from_rig[0] @ v[3:] + c.camera_from_rig[1]) for c in final})
            else:
                out_views[s].append({})
    rms = float(np.sqrt(np.sum(sol.fun**2) / problem.n_observed * 2))
    converged = bool(sol.success) and np.isfinite(rms) and rms < 1e3
    extra = {
        "solver": {
            "status": int(sol.status), "message": sol.message, "nfev": int(sol.nfev), "njev": int(sol.njev),
            "iterations": int(sol.iterations),
            "initial_rmse_px": float(np.sqrt(np.sum(r0**2) / problem.n_observed * 2)), "final_rmse_px": rms,
            "n_parameters": len(x0), "n_residuals": problem.n_observed, **diag,
        },
        "free": sorted(free_set),
        "initial": {c.name: c.port.to_dict() for c in cams},
        "warnings": warnings,
    }
    reason = "" if converged else f"the bundle adjustment stopped without converging: {sol.message}"
    return Calibration(NAME, {}, final, out_views, converged=converged, reason=reason, std=std, extra=extra)
