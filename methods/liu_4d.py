"""liu_4d — Liu et al. 2022: 4D-ray modelling and calibration of an underwater stereo rig.

Following the paper (Liu et al. 2022, Acta Photonica Sinica 51(12), 1211002; docs/methods.md#liu_4d) and Agrawal et al. 2012:
- A ray is 4D, (u, v, s, t): its position on the plane z = 0 of the refraction frame and its
  direction per unit length along the normal (Eq. 5). Propagation T(d) adds d (s, t) to the
  position; refraction R(s, t, mu, mu') scales (s, t) by tan(theta') / tan(theta) (Eq. 6-7).
- Refraction frame (Eq. 1): z = n, x = n x z_cam (normalised), y = z x x. Stereo frame (Eq. 8):
  x along the baseline, y = n_left x x, z = x x y.
- In air: zhang per camera (intrinsics, distortion) and the stereo extrinsics (cv2.stereoCalibrate
  with the intrinsics fixed).
- Under water, per camera, with the glass neglected (two media, as the paper):
  (1) coplanarity (Eq. 11-14): v0^T E P + v0^T s = 0, solved linearly from ONE image (the paper's
      initial values come from one board image); E's third column is unobservable from a planar
      board, so R is completed from E's first two columns by the orthonormality constraints (a
      quadratic in the scale, Agrawal's two solutions, each with a sign); n is E's left null vector.
  (2) d0 from the linear system of Eq. 17-19: every corner's ray reaches the board after d0 in air
      and its own d_n in water; with R and t_perp (from s) known the unknowns are d0 and every d_n.
      The candidate (R, sign) with det R = +1, d0 > 0, the board in front and the smallest
      residual of this system (the point-to-ray error) is kept.
  (3) nonlinear refinement of n, d0 and every training image's pose on the forward (object-space)
      error of Eq. 24-25, least squares over the training images.
- Stereo 3D points (Eq. 9-10): stack [a]x P = [a]x q for the water ray (origin q on the port,
  direction a) of each camera and solve by SVD (least squares). Any calibration does this the
  same way, so it is shared: ``Calibration.triangulate`` (``methods.numerics.intersect_rays``).
Protocol default (``held_out=last:4``): 16 views, 12 to calibrate, 4 held out (the paper's).
The initial values (Table 1's "Initial value" column) are kept under ``extra.initial``.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from . import coplanarity, zhang
from .base import COMMON_OPTIONS, Calibration, CameraModel, MethodError, Observations, Option, estimate_rig_pose, method_entry
from .camera import invert
from .numerics import grouped_jacobian
from .flatport import Port, unit_normal_from_chart

NAME = "liu_4d"
SUMMARY = "Liu 2022: 4D rays, linear coplanarity normal + linear d0, forward-error refinement; stereo triangulation"
ASSUMPTIONS = "flat port (any tilt), glass neglected (air layer d0 then water), n_water from the priors"
OPTIONS = {
    # Liu's protocol: 12 views to calibrate, the last 4 held out.
    "held_out": Option("last:4", COMMON_OPTIONS["held_out"].help),
    "init_view": Option(0, "the training view whose corners give the linear initial values", lo=0),
    "dist_terms": Option(5, "distortion terms of the in-air zhang prior", choices=(0, 1, 2, 4, 5)),
}


# --------------------------------------------------------------------------- 4D rays (Eq. 5-7)


def refraction_frame(n: np.ndarray) -> np.ndarray:
    """cam_R_ref (Eq. 1): columns x = n x z_cam (normalised), y = n x x, z = n."""
    x = np.cross(n, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-12:  # n on the optical axis: any x perpendicular to it
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(n, x), n], axis=1)


def ray4d(dirs_ref: np.ndarray) -> np.ndarray:
    """L_ref (Eq. 5) of rays through the origin: (u, v, s, t) = (0, 0, dx/dz, dy/dz)."""
    d = np.asarray(dirs_ref, float)
    return np.stack([np.zeros(len(d)), np.zeros(len(d)), d[:, 0] / d[:, 2], d[:, 1] / d[:, 2]], axis=1)


def propagate(L: np.ndarray, d) -> np.ndarray:
    """T(d) (Eq. 6): move a distance d along the normal."""
    out = L.copy()
    out[:, 0] += np.asarray(d) * L[:, 2]
    out[:, 1] += np.asarray(d) * L[:, 3]
    return out


def refract4d(L: np.ndarray, mu: float, mu2: float) -> np.ndarray:
    """R(s, t, mu, mu') (Eq. 6): Snell at a plane normal to the frame's z scales (s, t)."""
    tan_in = np.hypot(L[:, 2], L[:, 3])
    sin_in = tan_in / np.sqrt(1 + tan_in**2)
    sin_out = mu / mu2 * sin_in
    if np.any(sin_out >= 1):
        raise MethodError(f"{NAME}: total internal reflection from index {mu} to {mu2}")
    tan_out = sin_out / np.sqrt(1 - sin_out**2)
    scale = np.where(tan_in > 0, tan_out / np.where(tan_in > 0, tan_in, 1.0), mu / mu2)
    out = L.copy()
    out[:, 2:] *= scale[:, None]
    return out


# --------------------------------------------------------------------------- initial values


def _complete_rotations(e1: np.ndarray, e2: np.ndarray, n: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """Rotations R with n x r1 ~ e1, n x r2 ~ e2 (common scale lam): [(R, lam)], all candidates."""
    p1, p2 = np.cross(e1, n), np.cross(e2, n)  # r_perp / lam
    a, b, c = p1 @ p1, p2 @ p2, p1 @ p2
    # (1 - lam^2 a)(1 - lam^2 b) = lam^4 c^2  ->  (ab - c^2) x^2 - (a + b) x + 1 = 0, x = lam^2
    A, Bq = a * b - c * c, -(a + b)
    roots = np.roots([A, Bq, 1.0]) if abs(A) > 1e-15 else np.array([1.0 / (a + b)])
    out = []
    for x in roots:
        if abs(np.imag(x)) > 1e-9 or np.real(x) <= 0:
            continue
        x = float(np.real(x))
        a1sq, a2sq = 1 - x * a, 1 - x * b
        if a1sq < -1e-9 or a2sq < -1e-9:
            continue
        for lam in (np.sqrt(x), -np.sqrt(x)):
            for sgn in (1.0, -1.0):
                al1 = sgn * np.sqrt(max(a1sq, 0.0))
                al2 = -x * c / al1 if abs(al1) > 1e-12 else np.sqrt(max(a2sq, 0.0))
                r1 = lam * p1 + al1 * n
                r2 = lam * p2 + al2 * n
                r1 /= np.linalg.norm(r1)
                r2 -= (r2 @ r1) * r1
                r2 /= np.linalg.norm(r2)
                out.append((np.stack([r1, r2, np.cross(r1, r2)], axis=1), lam))
    return out


def linear_d0(R_ref_obj: np.ndarray, t_perp_ref: np.ndarray, L0: np.ndarray, board_pts: np.ndarray,
              n_air: float, n_water: float) -> tuple[float, float, np.ndarray]:
    """Eq. 17-19: (d0, t_axial, residual) from the rays L0 (4D, at the centre) and the board pose.

    A corner's ray reaches the board at (u, v) = d0 (s0, t0) + d_n (s1, t1), which must equal the
    corner's xy in the refraction frame (ref_R_obj P + t_perp). Written with a free d_n per corner,
    as Eq. 19 is printed, the system is rank-deficient: refraction keeps a ray's azimuth, so each
    corner's two rows are parallel. d_n is the corner's depth beyond the interface,
    d_n = z_ref + t_axial - d0, which leaves two unknowns (d0, t_axial) and an overdetermined
    linear system; t_axial completes the translation along n.
    """
    L1 = refract4d(L0, n_air, n_water)
    Pr = board_pts @ R_ref_obj.T
    target = Pr[:, :2] + t_perp_ref[:2]
    s0, s1 = L0[:, 2:], L1[:, 2:]
    # d0 (s0 - s1) + t_axial s1 = xy - z_ref s1
    A = np.stack([(s0 - s1).ravel(), s1.ravel()], axis=1)
    b = (target - Pr[:, 2:3] * s1).ravel()
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    return float(sol[0]), float(sol[1]), A @ sol - b


def initial_values(dirs_cam: np.ndarray, board_pts: np.ndarray, n_air: float, n_water: float) -> dict:
    """Steps (1) and (2) from one image: normal, d0 and the board pose, linear throughout."""
    scale = max(np.abs(board_pts).max(), 1e-12)
    P = board_pts / scale
    A = coplanarity.coplanarity_system(dirs_cam, P)  # Eq. 13 rows, planar board
    h = np.linalg.svd(A)[2][-1]
    e1, e2, s = h[0:3] / scale, h[3:6] / scale, h[6:9]  # undo the board scaling
    rows = np.stack([e1, e2, s])
    _, _, vt2 = np.linalg.svd(rows / np.linalg.norm(rows, axis=1, keepdims=True))
    n = vt2[-1]
    n = n if n[2] > 0 else -n
    best = None
    for R, lam in _complete_rotations(e1, e2, n):
        t_perp = lam * np.cross(s, n)  # (n x t) x n = t_perp, with E's scale
        F = refraction_frame(n)
        R_ref = F.T @ R
        L0 = ray4d(dirs_cam @ F)
        try:
            d0, t_axial, res = linear_d0(R_ref, F.T @ t_perp, L0, board_pts, n_air, n_water)
        except MethodError:
            continue
        if not d0 > 0:
            continue
        t = t_perp + t_axial * n
        if np.any((board_pts @ R.T + t)[:, 2] <= 0) or np.linalg.det(R) < 0:
            continue
        err = float(np.sqrt(np.mean(res**2)))
        if best is None or err < best["point_to_ray_mm"]:
            best = {"normal": n, "d0_mm": d0, "R": R, "t": t, "point_to_ray_mm": err}
    if best is None:
        raise MethodError(f"{NAME}: no rotation from the coplanarity solution puts the board in front with d0 > 0")
    return best


# --------------------------------------------------------------------------- refinement (Eq. 20-26)


def forward_error(dirs_cam: np.ndarray, Pc: np.ndarray, n: np.ndarray, d0: float, n_air: float, n_water: float) -> np.ndarray:
    """Eq. 24 per corner (mm, 3-vectors): where the ray is at the point's depth minus the point (perp. to n)."""
    cos_a = dirs_cam @ n
    sin_a = np.sqrt(np.maximum(1 - cos_a**2, 0.0))
    tan_a = sin_a / cos_a
    sin_w = n_air / n_water * sin_a
    tan_w = sin_w / np.sqrt(1 - sin_w**2)
    radial = dirs_cam - cos_a[:, None] * n
    norm = np.linalg.norm(radial, axis=1, keepdims=True)
    B = radial / np.where(norm > 0, norm, 1.0)
    depth = Pc @ n
    ray_perp = (d0 * tan_a + (depth - d0) * tan_w)[:, None] * B
    return ray_perp - (Pc - depth[:, None] * n)


def refine(views: list[tuple[np.ndarray, np.ndarray, np.ndarray]], board_pts: np.ndarray, n0: np.ndarray, d0: float,
           n_air: float, n_water: float):
    """Least squares of Eq. 25 over images [(dirs_cam, R0, t0)]: (n, d0, poses, solver result)."""
    k = len(views)
    x0 = np.concatenate([[0.0, 0.0, d0]] + [np.r_[Rotation.from_matrix(R).as_rotvec(), t] for _, R, t in views])

    def residual(x):
        n = unit_normal_from_chart(n0, x[:2])
        out = []
        for i, (dirs, _, _) in enumerate(views):
            p = x[3 + 6 * i : 9 + 6 * i]
            Pc = board_pts @ Rotation.from_rotvec(p[:3]).as_matrix().T + p[3:]
            out.append(forward_error(dirs, Pc, n, x[2], n_air, n_water).ravel())
        return np.concatenate(out)

    m = 3 * len(board_pts)
    rows_of = [np.arange(m * k)] * 3 + [np.arange(i * m, (i + 1) * m) for i in range(k) for _ in range(6)]
    groups = [[0], [1], [2]] + [[3 + 6 * i + j for i in range(k)] for j in range(6)]
    sol = least_squares(residual, x0, jac=lambda x: grouped_jacobian(residual, x, residual(x), groups, rows_of),
                        method="lm", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=200)
    n = unit_normal_from_chart(n0, sol.x[:2])
    poses = [(Rotation.from_rotvec(sol.x[3 + 6 * i : 6 + 6 * i]).as_matrix(), sol.x[6 + 6 * i : 9 + 6 * i]) for i in range(k)]
    return n, float(sol.x[2]), poses, sol


# --------------------------------------------------------------------------- stereo


def stereo_frame(n_left: np.ndarray, baseline_dir: np.ndarray) -> np.ndarray:
    """left_R_ste (Eq. 8): x along the baseline, y = n_left x x, z = x x y."""
    x = baseline_dir / np.linalg.norm(baseline_dir)
    y = np.cross(n_left, x)
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


# --------------------------------------------------------------------------- the method


def _stereo_air(obs: Observations, cams: list[CameraModel]) -> None:
    """Refine each further camera's rig transform with cv2.stereoCalibrate (intrinsics fixed)."""
    ref = cams[0]
    pts = obs.board.points().astype(np.float32)
    for cam in cams[1:]:
        common = [k for k, v in enumerate(obs.views("air")) if v[ref.name] is not None and v[cam.name] is not None]
        if len(common) < 1:
            raise MethodError(f"{NAME}: no air view shows the board in both {ref.name} and {cam.name}")
        ret = cv2.stereoCalibrate(
            [pts] * len(common), [obs.views("air")[k][ref.name].astype(np.float32) for k in common],
            [obs.views("air")[k][cam.name].astype(np.float32) for k in common], ref.K, ref.dist, cam.K, cam.dist,
            obs.image_size(ref.name), flags=cv2.CALIB_FIX_INTRINSIC,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12),
        )
        R, T = ret[5], ret[6].ravel()  # camera_from_ref
        cam.rig_from_camera = invert((R, T))


@method_entry(NAME, OPTIONS)
def calibrate(obs: Observations, *, init_view: int = 0, dist_terms: int = 5) -> Calibration:
    pr = obs.priors
    air_cams, _, _, _ = zhang.calibrate_rig(obs, "air", dist_terms, method=NAME)
    if len(air_cams) > 1:
        _stereo_air(obs, air_cams)
    pts = obs.board.points()
    out_cams, initial, solver = [], {}, {}
    poses_out = [{} for _ in obs.views("water")]
    for cam in air_cams:
        idx = obs.require_views("water", cam.name, 2, NAME)
        if init_view not in idx:
            raise MethodError(f"{NAME}: init_view={init_view} has no corners for {cam.name} (usable water views: {idx})")
        dirs = {k: cam.backproject(obs.views("water")[k][cam.name], "air")[1] for k in idx}  # air rays, K and dist
        init = initial_values(dirs[init_view], pts, pr["n_air"], pr["n_water"])
        init_port = Port(tuple(init["normal"]), init["d0_mm"], 0.0, pr["n_air"], pr["n_glass"], pr["n_water"])
        init_model = CameraModel(cam.name, cam.image_size, cam.K, cam.dist, init_port)
        # Every training image's starting pose from the initial model (pose-only), as the harness does.
        start = {}
        for k in idx:
            start[k] = (init["R"], init["t"]) if k == init_view else estimate_rig_pose(
                [init_model], {cam.name: obs.views("water")[k][cam.name]}, pts, "water", tol=1e-8)[cam.name]
        init_err = [np.linalg.norm(init_model.project(pts @ start[k][0].T + start[k][1]) - obs.views("water")[k][cam.name], axis=1)
                    for k in idx]
        n, d0, poses, sol = refine([(dirs[k], *start[k]) for k in idx], pts, init["normal"], init["d0_mm"], pr["n_air"], pr["n_water"])
        if not d0 > 0:
            raise MethodError(f"{NAME}: refinement gave d0 = {d0:.3g} mm for {cam.name}")
        port = Port(tuple(n), d0, 0.0, pr["n_air"], pr["n_glass"], pr["n_water"])
        out_cams.append(CameraModel(cam.name, cam.image_size, cam.K, cam.dist, port, cam.rig_from_camera))
        for k, pose in zip(idx, poses):
            poses_out[k][cam.name] = pose
        initial[cam.name] = {
            "normal": init["normal"], "d0_mm": init["d0_mm"], "from_view": init_view,
            "point_to_ray_mm": init["point_to_ray_mm"],
            "mean_reprojection_px": float(np.concatenate(init_err).mean()),
        }
        fe = sol.fun.reshape(-1, 3)
        solver[cam.name] = {"status": int(sol.status), "nfev": int(sol.nfev), "message": sol.message,
                            "forward_rms_mm": float(np.sqrt(np.mean(np.sum(fe**2, 1))))}
    if len(out_cams) > 1:
        R, t = out_cams[1].rig_from_camera
        extra_stereo = {"baseline_mm": float(np.linalg.norm(t)),
                        "stereo_frame": stereo_frame(out_cams[0].port.normal_array, t).tolist()}
    else:
        extra_stereo = {}
    extra = {"initial": initial, "solver": solver, **extra_stereo,
             "glass": "neglected (t_mm = 0): air layer d0, then water", "protocol_default": "held_out=last:4"}
    return Calibration(NAME, {}, out_cams, {"water": poses_out}, extra=extra)

