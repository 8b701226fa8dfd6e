"""liu_4d — Liu et al. 2022: 4D-ray modelling and calibration of an underwater stereo rig.

The linear stage (4D rays, Eq. 5-7; the one-image initial values, Eq. 11-19) is methods/liu_4d_linear.py.

Following the paper (Liu et al. 2022, Acta Photonica Sinica 51(12), 1211002; docs/methods.md#liu_4d) and Agrawal et al. 2012:
- A ray is 4D, (u, v, s, t): its position on the plane z = 0 of the refraction frame and its
  direction per unit length along the normal (Eq. 5). Propagation T(d) adds d (s, t) to the
  position; refraction R(s, t, mu, mu') scales (s, t) by tan(theta') / tan(theta) (Eq. 6-7).
- Refraction frame (Eq. 1): z = n, x = n x z_cam (normalised), y = z x x. Stereo frame (Eq. 8):
  x along the baseline, y = n_left x x, z = x x y.
- In air: zhang per camera (intrinsics, distortion) and the stereo extrinsics (cv2.stereoCalibrate
  with the intrinsics fixed).
- Under water, per camera, with the glass neglected (two media, as the paper):
  (1) coplanarity (Eq. 11-14): v0^T E P + v0^T s = 0, solved linearly from one image; E's third
      column is unobservable from a planar board, so R is completed from E's first two columns by
      the orthonormality constraints (a quadratic in the scale, Agrawal's two solutions, each with
      a sign); n is E's left null vector.
  (2) d0 from the linear system of Eq. 17-19: every corner's ray reaches the board after d0 in air
      and its own d_n in water; with R and t_perp (from s) known the unknowns are d0 and every d_n.
      Solved (ours, a numerical guard) as least squares bounded to the model's feasible set:
      d0 > 0 and every corner beyond the interface (a thin air layer seen from afar leaves d0 so
      poorly determined that noise puts the plain solution below zero or past the board).
      The candidate (R, sign) with det R = +1, the board in front and the smallest residual of
      this system (the point-to-ray error) is kept.
      By default (init=one_view) one image gives the initial values, as the paper. That is fragile
      on noisy data (0.1 px, ports tilted 2°: some starts refine into a wrong minimum), so
      init=every_view (ours) takes every training view's initial values, refines each briefly on
      4 views, and refines the one with the smallest mean reprojection error on all (candidates within
      SCREEN_TIE of the smallest are ties: the earliest view wins).
  (3) nonlinear refinement of n, d0 (as log d0: a housing's air layer is positive) and every
      training image's pose on the forward (object-space) error of Eq. 24-25.
- Stereo (rig=water, default): Liu's Table 3 reports underwater extrinsics R_w, T_w beside the
  in-air R_a, T_a; here every camera's n, d0, the rig and one board pose per view are refined
  jointly on Eq. 25, from the per-camera results and the in-air rig (rig=air keeps the in-air rig).
- The glass, neglected, is absorbed into d0: ``glass_coefficient`` gives the air layer
  d0 + c t the model implies for d0 of air and t of glass (extra.glass_equivalent).
- Stereo 3D points (Eq. 9-10): stack [a]x P = [a]x q for the water ray (origin q on the port,
  direction a) of each camera and solve by SVD (least squares). Any calibration does this the
  same way, so it is shared: ``Calibration.triangulate`` (``methods.numerics.intersect_rays``).
Protocol default (``held_out=last:4``): 16 views, 12 to calibrate, 4 held out (the paper's).
The initial values (Table 1's "Initial value" column) are kept under ``extra.initial``, every
candidate under ``extra.candidates``.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from uwbench.methods import zhang
from uwbench.methods.base import COMMON_OPTIONS, Calibration, CameraModel, MethodError, Observations, Option, estimate_rig_pose, method_entry
from uwbench.methods.camera import invert
from uwbench.methods.flatport import ModelError, Port, unit_normal_from_chart
from uwbench.methods.liu_4d_linear import D0_MIN_MM, initial_values
from uwbench.methods.numerics import grouped_jacobian
from uwbench.methods.residuals import initial_pose

NAME = "liu_4d"
SUMMARY = "Liu 2022: 4D rays, linear coplanarity normal + linear d0, forward-error refinement; stereo triangulation"
ASSUMPTIONS = "flat port (any tilt), glass neglected (air layer d0 then water), n_water from the priors"
OPTIONS = {
    # Liu's protocol: 12 views to calibrate, the last 4 held out.
    "held_out": Option("last:4", COMMON_OPTIONS["held_out"].help),
    "init": Option("one_view", "linear initial values from init_view alone, as the paper (one_view), or, ours, from every "
                   "training view, each screened by a short refinement and the best kept (every_view)",
                   choices=("one_view", "every_view")),
    "init_view": Option(0, "init=one_view: the training view whose corners give the linear initial values", lo=0),
    "rig": Option("water", "stereo extrinsics: re-estimated under water with both ports from the in-air ones (water, the "
                  "paper's R_w, T_w) or kept from cv2.stereoCalibrate in air (air)", choices=("water", "air")),
    "dist_terms": Option(5, "distortion terms of the in-air zhang prior", choices=(0, 1, 2, 4, 5)),
}


# --------------------------------------------------------------------------- 4D rays (Eq. 5-7)


def forward_error(dirs_cam: np.ndarray, Pc: np.ndarray, n: np.ndarray, d0: float, n_air: float, n_water: float) -> np.ndarray:
    """Eq. 24 per corner (mm, 3-vectors): where the ray is at the point's depth minus the point (perp. to n).

    Any leading axes broadcast (views x corners x 3 evaluates every view at once).
    """
    cos_a = dirs_cam @ n
    sin_a = np.sqrt(np.maximum(1 - cos_a**2, 0.0))
    tan_a = sin_a / cos_a
    sin_w = n_air / n_water * sin_a
    tan_w = sin_w / np.sqrt(1 - sin_w**2)
    radial = dirs_cam - cos_a[..., None] * n
    norm = np.linalg.norm(radial, axis=-1, keepdims=True)
    B = radial / np.where(norm > 0, norm, 1.0)
    depth = Pc @ n
    ray_perp = (d0 * tan_a + (depth - d0) * tan_w)[..., None] * B
    return ray_perp - (Pc - depth[..., None] * n)


def _board_in_cameras(x_poses: np.ndarray, board_pts: np.ndarray) -> np.ndarray:
    """(k, N, 3) camera-frame corners of k views from their (k, 6) [rotvec, t] poses."""
    R = Rotation.from_rotvec(x_poses[:, :3]).as_matrix()
    return np.einsum("kij,nj->kni", R, board_pts) + x_poses[:, None, 3:]


def _pose_vector(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.r_[Rotation.from_matrix(R).as_rotvec(), t]


def _pose_of(x6: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return Rotation.from_rotvec(x6[:3]).as_matrix(), np.array(x6[3:])


def _least_squares(residual, x0, groups, rows_of, max_nfev=200):
    return least_squares(residual, x0, jac=lambda x: grouped_jacobian(residual, x, residual(x), groups, rows_of),
                         method="lm", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=max_nfev)


D0_COLLAPSED_MM = 1e-9  # an air layer refined to zero is reported here: the model cannot tell it from 0, a Port needs > 0


def air_layer(log_d0: float) -> float:
    """d0 (mm) of the refinement's log d0: where the data want no (or a negative) air layer, log d0
    runs off towards -inf and exp underflows to 0; such a layer is reported at D0_COLLAPSED_MM
    (``calibrate`` warns of any below D0_MIN_MM)."""
    return max(float(np.exp(log_d0)), D0_COLLAPSED_MM)


def refine(views: list[tuple[np.ndarray, np.ndarray, np.ndarray]], board_pts: np.ndarray, n0: np.ndarray, d0: float,
           n_air: float, n_water: float, max_nfev: int = 200):
    """Least squares of Eq. 25 over images [(dirs_cam, R0, t0)]: (n, d0, poses, solver result).

    d0 is refined as log d0: an air layer of zero or negative thickness is not a housing, and an
    unconstrained d0 walks through zero on noisy real data (the forward error stays finite there).
    """
    if not d0 > 0:
        raise MethodError(f"{NAME}: the refinement needs a start with d0 > 0 (got {d0:.3g} mm)")
    k = len(views)
    dirs = np.stack([v[0] for v in views])
    x0 = np.concatenate([[0.0, 0.0, np.log(d0)]] + [_pose_vector(R, t) for _, R, t in views])

    def residual(x):
        n = unit_normal_from_chart(n0, x[:2])
        Pc = _board_in_cameras(x[3:].reshape(k, 6), board_pts)
        return forward_error(dirs, Pc, n, np.exp(x[2]), n_air, n_water).ravel()

    m = 3 * len(board_pts)
    rows_of = [np.arange(m * k)] * 3 + [np.arange(i * m, (i + 1) * m) for i in range(k) for _ in range(6)]
    groups = [[0], [1], [2]] + [[3 + 6 * i + j for i in range(k)] for j in range(6)]
    sol = _least_squares(residual, x0, groups, rows_of, max_nfev)
    n = unit_normal_from_chart(n0, sol.x[:2])
    poses = [_pose_of(sol.x[3 + 6 * i : 9 + 6 * i]) for i in range(k)]
    return n, air_layer(sol.x[2]), poses, sol


def refine_rig(ports: list[tuple[np.ndarray, float]], cam_from_ref: list[tuple[np.ndarray, np.ndarray]],
               views: list[dict[int, np.ndarray]], ref_poses: list[tuple[np.ndarray, np.ndarray]], board_pts: np.ndarray,
               n_air: float, n_water: float):
    """Every camera's (n, d0), the rig and the board poses jointly on Eq. 25 (the underwater stereo extrinsics).

    ports[c] = (n, d0) start of camera c; cam_from_ref[c] its camera_from_camera0 start (identity for
    camera 0, in air from cv2.stereoCalibrate); views[k] = {c: air directions of camera c's corners};
    ref_poses[k] = camera0_from_board start. The board is one rigid object seen by the whole rig, so
    each view has one pose, in camera 0's frame. Returns (ports, cam_from_ref, ref_poses, solver result).
    """
    nc, k = len(ports), len(views)
    n_glob = 3 * nc + 6 * (nc - 1)
    x0 = np.concatenate([[0.0, 0.0, np.log(d0)] for _, d0 in ports] + [_pose_vector(*cam_from_ref[c]) for c in range(1, nc)]
                        + [_pose_vector(*p) for p in ref_poses])
    # Residual blocks: one per (camera, view it saw), each 3 N rows.
    blocks = [(c, i) for c in range(nc) for i in range(k) if c in views[i]]
    dirs = {c: np.stack([views[i][c] for cc, i in blocks if cc == c]) for c in range(nc)}
    seen = {c: [i for cc, i in blocks if cc == c] for c in range(nc)}

    def residual(x):
        P0 = _board_in_cameras(x[n_glob:].reshape(k, 6), board_pts)
        out = []
        for c in range(nc):
            n = unit_normal_from_chart(ports[c][0], x[3 * c : 3 * c + 2])
            Pc = P0[seen[c]]
            if c > 0:
                R, t = _pose_of(x[3 * nc + 6 * (c - 1) : 3 * nc + 6 * c])
                Pc = Pc @ R.T + t
            out.append(forward_error(dirs[c], Pc, n, np.exp(x[3 * c + 2]), n_air, n_water).ravel())
        return np.concatenate(out)

    m = 3 * len(board_pts)
    block_rows = {}
    for b, key in enumerate(blocks):
        block_rows[key] = np.arange(b * m, (b + 1) * m)
    cam_rows = {c: np.concatenate([block_rows[(c, i)] for i in seen[c]]) for c in range(nc)}
    rows_of = [cam_rows[c] for c in range(nc) for _ in range(3)] + [cam_rows[c] for c in range(1, nc) for _ in range(6)]
    rows_of += [np.concatenate([block_rows[(c, i)] for c in range(nc) if c in views[i]]) for i in range(k) for _ in range(6)]
    groups = [[j] for j in range(n_glob)] + [[n_glob + 6 * i + j for i in range(k)] for j in range(6)]
    sol = _least_squares(residual, x0, groups, rows_of)
    ports_out = [(unit_normal_from_chart(ports[c][0], sol.x[3 * c : 3 * c + 2]), air_layer(sol.x[3 * c + 2])) for c in range(nc)]
    rig_out = [(np.eye(3), np.zeros(3))] + [_pose_of(sol.x[3 * nc + 6 * (c - 1) : 3 * nc + 6 * c]) for c in range(1, nc)]
    poses_out = [_pose_of(sol.x[n_glob + 6 * i : n_glob + 6 * i + 6]) for i in range(k)]
    return ports_out, rig_out, poses_out, sol


# --------------------------------------------------------------------------- the glass Liu neglects


def glass_coefficient(sin_air: np.ndarray, n_air: float, n_glass: float, n_water: float) -> float:
    """c in D = d0 + c t: the air layer D of Liu's two-media model that replaces d0 of air + t of glass.

    A ray leaving the centre at angle a to the normal is, at depth z beyond the glass, at radius
    d0 tan a + t tan g + (z - d0 - t) tan w in the true housing, and D tan a + (z + dz - D) tan w
    in Liu's model, whose fitted board may sit dz deeper along n. The difference,
    (D - d0) A + dz W - t G with A = tan a - tan w, W = tan w, G = tan g - tan w, does not depend
    on z: it is the whole of Eq. 24's forward error. Least squares over the rays in (D - d0, dz)
    gives D - d0 = c t, c the A-coefficient of G regressed on [A, W]. Paraxially A, W and G are
    all proportional to sin a, so D and dz are degenerate there (the small-angle rule "glass of
    thickness t acts as air of thickness t n_a/n_g" cannot fix D): c comes from the rays' higher-order
    terms, about -0.15 for n_g 1.49, n_w 1.333 and a 70° field (the air layer shrinks).
    This holds with exact intrinsics; an in-air calibration through the same glass biases them and
    moves d0 further (docs/methods.md#liu_4d).
    """
    s = np.asarray(sin_air, float).ravel()
    tan = lambda x: x / np.sqrt(1 - x**2)  # noqa: E731
    ta, tg, tw = tan(s), tan(n_air / n_glass * s), tan(n_air / n_water * s)
    A = np.stack([ta - tw, tw], axis=1)
    if len(s) < 2 or np.linalg.matrix_rank(A, tol=1e-12 * max(np.abs(A).max(), 1e-300)) < 2:
        raise MethodError(f"{NAME}: the glass equivalent needs rays at two or more angles to the normal")
    return float(np.linalg.lstsq(A, tg - tw, rcond=None)[0][0])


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


def compose(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """a after b: X -> Ra (Rb X + tb) + ta."""
    return a[0] @ b[0], a[0] @ b[1] + a[1]


def _rig_record(camera_from_ref: tuple[np.ndarray, np.ndarray]) -> dict:
    """A further camera's pose relative to camera 0 as Liu's Tables 2-3 print it: rotation vector (rad) and T (mm)."""
    R, t = camera_from_ref
    return {"rvec": Rotation.from_matrix(R).as_rotvec().tolist(), "T_mm": np.asarray(t, float).tolist()}


def _model(cam: CameraModel, n: np.ndarray, d0: float, pr: dict, rig=None) -> CameraModel:
    port = Port(tuple(n), d0, 0.0, pr["n_air"], pr["n_glass"], pr["n_water"])
    return CameraModel(cam.name, cam.image_size, cam.K, cam.dist, port, cam.rig_from_camera if rig is None else rig)


SCREEN_VIEWS = 4  # views each candidate is refined on before the winner is refined on all
SCREEN_NFEV = 60
# Screen candidates within this fraction of the best screened error are ties, and the earliest view
# among them wins: candidates that head for the same minimum end the short screen a hair apart, and
# which is a hair lower depends on the corners' last bits (another CPU picked another view).
SCREEN_TIE = 0.01


def _mean_reprojection(model: CameraModel, poses, corners: dict, idx: list[int], pts: np.ndarray) -> float:
    """Mean ||e|| (px) of a camera model with its fitted poses over the views idx (inf where it cannot map a corner)."""
    try:
        e = [np.linalg.norm(model.project(pts @ R.T + t) - corners[k], axis=1) for k, (R, t) in zip(idx, poses)]
    except ModelError:
        return float("inf")
    return float(np.mean(np.concatenate(e)))


def _start_pose(model: CameraModel, uv: np.ndarray, pts: np.ndarray):
    """camera_from_board of one view for the refinement's start: pose-only under ``model``, or the
    pinhole PnP of the air rays where ``model`` cannot image the board (its air layer reaches a
    corner): Eq. 25 is defined for any pose, so a rough one only costs iterations."""
    try:
        return estimate_rig_pose([model], {model.name: uv}, pts, "water", tol=1e-8)[model.name]
    except ModelError:
        return initial_pose(model, uv, pts, "air")


def _initial_reprojection(model: CameraModel, corners: dict, idx: list[int], pts: np.ndarray) -> float | None:
    """Mean ||e|| (px) over the views idx of the initial model, poses re-estimated (Table 1's initial
    column); None where that model cannot image the board (its air layer reaches a corner)."""
    try:
        e = [np.linalg.norm(model.project(pts @ R.T + t) - corners[k], axis=1) for k in idx for R, t in
             [estimate_rig_pose([model], {model.name: corners[k]}, pts, "water", tol=1e-6)[model.name]]]
    except ModelError:
        return None
    return float(np.concatenate(e).mean())


def _check_feasible(cam_name: str, n: np.ndarray, d0: float, poses: dict, pts: np.ndarray, from_view: int,
                    init_views: list[int]) -> None:
    """A refined model must hold every train corner beyond its air layer (n.X > d0), or it cannot image them."""
    depth = {k: float((pts @ R.T + t).dot(n).min()) for k, (R, t) in poses.items()}
    k_min = min(depth, key=depth.get)
    if depth[k_min] > d0:
        return
    hint = ("init=every_view (every train view a candidate)" if len(init_views) == 1 else
            "views nearer the housing, or refractive_ba, which models the glass")
    raise MethodError(f"{NAME}: camera {cam_name}: the refinement from view {from_view}'s initial values ended with an air "
                      f"layer d0 = {d0:.1f} mm that reaches the board of view {k_min} ({depth[k_min]:.1f} mm along the normal): "
                      f"the linear d0 of a thin air layer is poorly determined at this range; try {hint}")


def _calibrate_camera(obs: Observations, cam: CameraModel, idx: list[int], init_views: list[int]) -> dict:
    """Steps (1)-(3) for one camera: every candidate view's linear initial values, refined; the best kept.

    The one-image linear solution is fragile (with 0.1 px of corner noise and a port tilted 2°,
    some views give a d0 far outside the feasible range, others a start that refines into a wrong
    minimum), so with init=every_view every view in ``init_views`` is a candidate and the one whose
    refinement ends with the smallest mean reprojection error over the training views is kept. Not
    the smallest forward error: Eq. 25 is in mm at the board, and a far too thick air layer (d0
    ~ 600 mm) can end with a smaller one than the right minimum while missing by pixels.
    """
    pr, pts = obs.priors, obs.board.points()
    corners = {k: obs.views("water")[k][cam.name] for k in idx}
    dirs = {k: cam.backproject(corners[k], "air")[1] for k in idx}  # air rays, K and dist
    inits, rejected = {}, {}
    for k in init_views:
        try:
            inits[k] = initial_values(dirs[k], pts, pr["n_air"], pr["n_water"])
        except (MethodError, np.linalg.LinAlgError) as exc:
            rejected[k] = str(exc).removeprefix(f"{NAME}: ")
    if not inits:
        raise MethodError(f"{NAME}: camera {cam.name}: no training view gives linear initial values "
                          f"({len(rejected)} tried: {next(iter(rejected.values()), 'none')}); capture views with the board tilted")
    # Start poses from one model for all candidates, the median of the candidates' (n, d0): a view's
    # own linear pose fits its own (n, d0), and mixing them leaves the refinement in a wrong minimum.
    n_med = np.median([v["normal"] for v in inits.values()], axis=0)
    start_model = _model(cam, n_med / np.linalg.norm(n_med), float(np.median([v["d0_mm"] for v in inits.values()])), pr)
    start = {k: _start_pose(start_model, corners[k], pts) for k in idx}
    # Screening: every candidate is refined on the same few views spread over the training set (a
    # full refinement per candidate would cost as much as the rest of the method together); the
    # winner is then refined on every training view.
    screen = [idx[i] for i in np.unique(np.linspace(0, len(idx) - 1, min(SCREEN_VIEWS, len(idx))).round().astype(int))]
    candidates, screened, best = [], [], None
    for k, init in inits.items():
        n, d0, poses, sol = refine([(dirs[j], *start[j]) for j in screen], pts, init["normal"], init["d0_mm"], pr["n_air"],
                                   pr["n_water"], max_nfev=SCREEN_NFEV)
        px = _mean_reprojection(_model(cam, n, d0, pr), poses, corners, screen, pts)
        candidates.append({"view": k, "normal": init["normal"], "d0_mm": init["d0_mm"], "point_to_ray_mm": init["point_to_ray_mm"],
                           "unbounded_d0_mm": init["unbounded_d0_mm"], "d0_bounded": init["d0_bounded"],
                           "screened_normal": n, "screened_d0_mm": d0, "screen_reprojection_px": px})
        if np.isfinite(px):
            screened.append({"view": k, "init": init, "px": px, "normal": n, "d0_mm": d0})
    if screened:
        lowest = min(c["px"] for c in screened)
        best = next(c for c in screened if c["px"] <= lowest * (1 + SCREEN_TIE))  # inits are in view order
    if best is None:
        raise MethodError(f"{NAME}: camera {cam.name}: the refinement failed from every one of {len(inits)} initial values")
    n, d0, poses, sol = refine([(dirs[j], *start[j]) for j in idx], pts, best["normal"], best["d0_mm"], pr["n_air"], pr["n_water"])
    if sol.status <= 0:
        raise MethodError(f"{NAME}: camera {cam.name}: the refinement did not converge ({sol.message})")
    best.update(normal=n, d0_mm=d0, poses=dict(zip(idx, poses)), sol=sol,
                forward_rms_mm=float(np.sqrt(np.mean(np.sum(sol.fun.reshape(-1, 3) ** 2, 1)))))
    _check_feasible(cam.name, n, d0, best["poses"], pts, best["view"], init_views)
    init = best["init"]
    init_px = _initial_reprojection(_model(cam, init["normal"], init["d0_mm"], pr), corners, idx, pts)
    sin_air = np.sqrt(np.maximum(1 - np.concatenate([dirs[k] @ best["normal"] for k in idx]) ** 2, 0.0))
    return {
        "best": best, "dirs": dirs,
        "initial": {"normal": init["normal"], "d0_mm": init["d0_mm"], "from_view": best["view"],
                    "point_to_ray_mm": init["point_to_ray_mm"], "mean_reprojection_px": init_px,
                    "unbounded_d0_mm": init["unbounded_d0_mm"], "d0_bounded": init["d0_bounded"],
                    "candidates_tried": len(init_views), "candidates_admissible": len(inits)},
        "candidates": candidates, "rejected": {str(k): v for k, v in rejected.items()},
        "glass_coefficient": glass_coefficient(sin_air, pr["n_air"], pr["n_glass"], pr["n_water"]),
    }


@method_entry(NAME, OPTIONS)
def calibrate(obs: Observations, *, init: str = "one_view", init_view: int = 0, rig: str = "water",
              dist_terms: int = 5) -> Calibration:
    pr = obs.priors
    obs.require_full_views(NAME)  # Liu's linear 4D-ray solve and the stereo prior stack every view's full grid
    air_cams, _, _, _ = zhang.calibrate_rig(obs, "air", dist_terms, method=NAME)
    if len(air_cams) > 1:
        _stereo_air(obs, air_cams)
    pts = obs.board.points()
    per_cam, idx_of = {}, {}
    for cam in air_cams:
        idx = obs.require_views("water", cam.name, 2, NAME)
        if init == "one_view" and init_view not in idx:
            raise MethodError(f"{NAME}: init_view={init_view} has no corners for {cam.name} (usable water views: {idx})")
        idx_of[cam.name] = idx
        per_cam[cam.name] = _calibrate_camera(obs, cam, idx, [init_view] if init == "one_view" else idx)
    ports = [(per_cam[c.name]["best"]["normal"], per_cam[c.name]["best"]["d0_mm"]) for c in air_cams]
    n_views = len(obs.views("water"))
    poses_out: list[dict] = [{} for _ in range(n_views)]
    extra_rig: dict = {}
    if len(air_cams) > 1 and rig == "water":
        # Liu's Table 3 (R_w, T_w): the stereo extrinsics re-estimated under water, from the in-air ones.
        ref = air_cams[0]
        cam_from_ref = [(np.eye(3), np.zeros(3))] + [compose(c.camera_from_rig, ref.rig_from_camera) for c in air_cams[1:]]
        ks = [k for k in range(n_views) if any(k in idx_of[c.name] for c in air_cams)]
        views, ref_poses = [], []
        for k in ks:
            views.append({c: per_cam[cam.name]["dirs"][k] for c, cam in enumerate(air_cams) if k in idx_of[cam.name]})
            c = min(views[-1])  # the first camera that saw view k gives its starting pose, moved to camera 0
            ref_poses.append(compose(invert(cam_from_ref[c]), per_cam[air_cams[c].name]["best"]["poses"][k]))
        ports, rig_w, ref_poses, sol = refine_rig(ports, cam_from_ref, views, ref_poses, pts, pr["n_air"], pr["n_water"])
        if sol.status <= 0:
            raise MethodError(f"{NAME}: the underwater stereo refinement did not converge ({sol.message})")
        for c, cam in enumerate(air_cams):
            _check_feasible(cam.name, *ports[c], {k: compose(rig_w[c], p) for k, p in zip(ks, ref_poses) if k in idx_of[cam.name]},
                            pts, per_cam[cam.name]["best"]["view"], [init_view] if init == "one_view" else idx_of[cam.name])
        rigs = [compose(ref.rig_from_camera, invert(cr)) for cr in rig_w]
        for k, p in zip(ks, ref_poses):
            for c, cam in enumerate(air_cams):
                if k in idx_of[cam.name]:
                    poses_out[k][cam.name] = compose(rig_w[c], p)
        fe = sol.fun.reshape(-1, 3)
        extra_rig = {"rig_solver": {"status": int(sol.status), "nfev": int(sol.nfev), "message": sol.message,
                                    "forward_rms_mm": float(np.sqrt(np.mean(np.sum(fe**2, 1))))},
                     "stereo_water": _rig_record(rig_w[1]), "stereo_air": _rig_record(cam_from_ref[1])}
    else:
        rigs = [c.rig_from_camera for c in air_cams]
        for cam in air_cams:
            for k, pose in per_cam[cam.name]["best"]["poses"].items():
                poses_out[k][cam.name] = pose
    out_cams = [_model(cam, n, d0, pr, rig_c) for cam, (n, d0), rig_c in zip(air_cams, ports, rigs)]
    solver = {}
    for cam in air_cams:
        b = per_cam[cam.name]["best"]
        solver[cam.name] = {"status": int(b["sol"].status), "nfev": int(b["sol"].nfev), "message": b["sol"].message,
                            "forward_rms_mm": b["forward_rms_mm"]}
    t_prior = pr.get("t_mm")
    glass = {c.name: {"coefficient": per_cam[c.name]["glass_coefficient"]}
             | ({"t_mm": float(t_prior), "inner_face_d0_mm": c.port.d0_mm - per_cam[c.name]["glass_coefficient"] * float(t_prior)}
                if t_prior is not None else {}) for c in out_cams}
    extra = {"initial": {c: per_cam[c]["initial"] for c in per_cam}, "candidates": {c: per_cam[c]["candidates"] for c in per_cam},
             "rejected_views": {c: per_cam[c]["rejected"] for c in per_cam}, "solver": solver, **extra_rig,
             "glass": "neglected (t_mm = 0): air layer d0, then water", "glass_equivalent": glass,
             "protocol_default": "held_out=last:4", "init": init, "rig": rig if len(air_cams) > 1 else "single camera"}
    thin = [f"{c.name} {c.port.d0_mm:.2g} mm" for c in out_cams if c.port.d0_mm < D0_MIN_MM]
    if thin:
        extra["warnings"] = [f"the air layer collapsed to zero ({', '.join(thin)}): with the glass neglected these views fit "
                             "best with no air layer: d0 is not identified here and the normal may be off by a degree (a thin air "
                             "layer behind glass; the glass and the in-air intrinsics' bias move d0 by mm); refractive_ba "
                             "models the glass"]
    if len(out_cams) > 1:
        R0, t0 = out_cams[0].camera_from_rig
        baseline = R0 @ out_cams[1].rig_from_camera[1] + t0  # the right centre in the left camera's frame
        extra["baseline_mm"] = float(np.linalg.norm(baseline))
        extra["stereo_frame"] = stereo_frame(out_cams[0].port.normal_array, baseline).tolist()
    return Calibration(NAME, {}, out_cams, {"water": poses_out}, extra=extra)
