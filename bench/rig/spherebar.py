"""Sphere-bar measurement: ``uwbench measure CAPTURE --calibration CAL.json`` -> ``uwbench.spherebar/1``.

Method-agnostic: whatever the calibration's camera model, the spheres are measured through the
calibration's own ``backproject`` (refractive, non-central rays included; no rectification, no
pinhole shortcut).

1. Outlines (image space, the same for every calibration): each image, smoothed with a Gaussian
   of _MASK_BLUR_SIGMA_PX, is thresholded halfway between background and sphere; the two largest
   blobs are the spheres; an ellipse fitted to each blob's contour starts the sub-pixel edge search.
   Along the ellipse's normal, at one point per pixel of perimeter, the edge is the maximum of the
   intensity derivative of the image blurred with a Gaussian of EDGE_BLUR_SIGMA_PX (cubic
   interpolation, parabolic peak), done twice (the second time along the normals of the ellipse
   refitted to the first edges). Edges that move the ellipse further than those two searches can
   followed another edge: that outline is refused (Outline.failure) and its posture not measured.
2. Curvature correction: a blurred curved edge's derivative maximum lies inside the true edge, by
   about s^2 / (2 rho) (s^2 = blur variance + 1/12, the box-filtered pixel's own; rho: the local
   radius of curvature, from the refitted ellipse): each edge point is moved out by that much.
   Measured on box-filtered discs (tests/test_spherebar.py): without it the radius is short by
   about 0.02 px at r = 30-40 px, ~0.04 mm of diameter for a 150 mm sphere at 3 m.
3. Fit: every edge pixel of every camera is back-projected to a ray (rig frame); the sphere's
   centre C and radius R minimise sum rho(dist(C, ray_i) - R) (scipy least_squares, soft-L1
   loss), started from the triangulated ellipse centres. Outline rays graze the sphere, so at the
   truth every residual is 0, central or not.

The spheres are matched across cameras by the pairing whose ellipse-centre rays meet best, and
labelled 1 and 2 to match the truth's (nearest true centre), else by their order in the first
camera.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uwbench.core.errors import DataError

SCHEMA = "uwbench.spherebar/1"
EDGE_BLUR_SIGMA_PX = 1.0
_PROFILE_HALF_PX = 4.0  # search +-4 px along the normal around the ellipse: the blob's contour is within 1 px
_PROFILE_STEP_PX = 0.05
_MIN_BLOB_PX = 50  # smaller blobs are noise, not a sphere
_MASK_BLUR_SIGMA_PX = 2.0
_FIT_LOSS_SCALE_MM = 0.2  # soft-L1 scale: outline residuals are ~0.01 mm noise-free, a stray edge is mm


class MeasureError(DataError):
    """A sphere-bar capture or calibration that cannot be measured; the message says which and why."""


@dataclass
class Outline:
    """One sphere's outline in one image: sub-pixel edge points (N, 2) and the ellipse fitted to them."""

    edges: np.ndarray
    centre: np.ndarray  # ellipse centre, px
    axes: tuple[float, float]  # semi-axes, px
    angle_rad: float
    # Why the sub-pixel edges could not be found ("" when they were): the ellipse is then the blob's
    # own, good enough to say where the sphere is (the point-cloud mode's region), not to fit it.
    failure: str = ""


# --------------------------------------------------------------------------- outlines


def _ellipse_geometry(t: np.ndarray, centre, a: float, b: float, angle: float):
    """Points, unit outward normals and radii of curvature of an ellipse at parameters t."""
    c, s = math.cos(angle), math.sin(angle)
    u, v = np.array([c, s]), np.array([-s, c])
    ct, st = np.cos(t), np.sin(t)
    pts = centre + (a * ct)[:, None] * u + (b * st)[:, None] * v
    nrm = (ct / a)[:, None] * u + (st / b)[:, None] * v
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    rho = (a * a * st * st + b * b * ct * ct) ** 1.5 / (a * b)
    return pts, nrm, rho


def _fit_ellipse(points: np.ndarray) -> tuple[np.ndarray, tuple[float, float], float]:
    import cv2

    (cx, cy), (w, h), deg = cv2.fitEllipseDirect(points.astype(np.float32).reshape(-1, 1, 2))
    # Refit in float64 around the first estimate: cv2 works in float32, ~1e-4 px at these sizes.
    return np.array([cx, cy], float), (w / 2.0, h / 2.0), math.radians(deg)


# map_coordinates' own prefilter (order 3, mode "nearest") pads the image by 12 px of edge values and
# spline-filters the whole of it on every call. Done once per image here, with the same padding, it
# gives the same coefficients and so the same samples bit for bit (tests/test_spherebar.py).
_SPLINE_PAD_PX = 12


def _spline_coefficients(blurred: np.ndarray) -> np.ndarray:
    """Cubic-spline coefficients of ``blurred`` for map_coordinates(prefilter=False), padded by _SPLINE_PAD_PX."""
    from scipy.ndimage import spline_filter

    return spline_filter(np.pad(blurred, _SPLINE_PAD_PX, mode="edge"), 3, output=np.float64, mode="nearest")


def _blurred_coefficients(img: np.ndarray, blur_sigma_px: float) -> np.ndarray:
    import cv2

    return _spline_coefficients(cv2.GaussianBlur(img.astype(np.float64), (0, 0), blur_sigma_px, borderType=cv2.BORDER_REPLICATE))


def _edges_along_normals(coefficients: np.ndarray, pts: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    """Signed offset (px) of the derivative maximum along each normal (bright inside: derivative < 0), on the
    blurred image whose _spline_coefficients are given."""
    from scipy.ndimage import map_coordinates

    s = np.arange(-_PROFILE_HALF_PX, _PROFILE_HALF_PX + 1e-9, _PROFILE_STEP_PX)
    xy = pts[:, None, :] + s[None, :, None] * nrm[:, None, :]
    pad = _SPLINE_PAD_PX
    prof = map_coordinates(coefficients, [xy[..., 1].ravel() + pad, xy[..., 0].ravel() + pad], order=3, mode="nearest",
                           prefilter=False).reshape(xy.shape[:2])
    d = -(prof[:, 2:] - prof[:, :-2])  # central differences at s[1:-1]: brightness falls going out
    i = np.clip(np.argmax(d, axis=1), 1, d.shape[1] - 2)
    rows = np.arange(len(d))
    y0, y1, y2 = d[rows, i - 1], d[rows, i], d[rows, i + 1]
    denom = y0 - 2 * y1 + y2
    frac = np.where(denom < 0, 0.5 * (y0 - y2) / np.where(denom < 0, denom, -1.0), 0.0)
    return s[1:-1][i] + frac * _PROFILE_STEP_PX


def outline_edges(img: np.ndarray, start_points: np.ndarray, blur_sigma_px: float = EDGE_BLUR_SIGMA_PX,
                  curvature_correction: bool = True, *, coefficients: np.ndarray | None = None) -> Outline:
    """Sub-pixel outline of one bright blob whose contour pixels are ``start_points`` (curvature-corrected unless told).

    ``coefficients``: _blurred_coefficients(img, blur_sigma_px), when the caller has them (one image, several blobs).
    """
    if coefficients is None:
        coefficients = _blurred_coefficients(img, blur_sigma_px)
    centre, (a, b), ang = _fit_ellipse(start_points)
    seed = (centre, a, b)
    for _ in range(2):
        n = max(64, int(math.ceil(math.pi * (a + b))))  # about one point per pixel of perimeter
        t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
        pts, nrm, _ = _ellipse_geometry(t, centre, a, b, ang)
        edges = pts + _edges_along_normals(coefficients, pts, nrm)[:, None] * nrm
        centre, (a, b), ang = _fit_ellipse(edges)
    # Two searches of +-_PROFILE_HALF_PX move the ellipse at most twice that: more, and the edges
    # followed some other edge (a tank wall's tiles behind a sphere whose limb fades from the lamps).
    reach = 2 * _PROFILE_HALF_PX
    if np.linalg.norm(centre - seed[0]) > reach or max(abs(a - seed[1]), abs(b - seed[2])) > reach:
        raise MeasureError(f"the outline's edges left the blob (its ellipse {2 * seed[1]:.0f} x {2 * seed[2]:.0f} px became "
                           f"{2 * a:.0f} x {2 * b:.0f} px): another edge is nearer than the sphere's")
    if not curvature_correction:
        return Outline(edges, centre, (a, b), ang)
    # Curvature correction along the refitted ellipse's normals (see the module docstring).
    var = blur_sigma_px**2 + 1.0 / 12.0
    rel = edges - centre
    c, s = math.cos(ang), math.sin(ang)
    t = np.arctan2((-s * rel[:, 0] + c * rel[:, 1]) / b, (c * rel[:, 0] + s * rel[:, 1]) / a)
    _, nrm, rho = _ellipse_geometry(t, centre, a, b, ang)
    edges = edges + (var / (2.0 * rho))[:, None] * nrm
    return Outline(edges, centre, (a, b), ang)


def find_outlines(img: np.ndarray, n: int = 2, where: str = "image", curvature_correction: bool = True) -> list[Outline]:
    """The ``n`` largest bright blobs' outlines, ordered by blob size (largest first); one whose sub-pixel edges
    cannot be found carries the reason (Outline.failure) and the blob's own ellipse."""
    import cv2

    # The blob mask only seeds the edge search: thresholded on a smoothed copy, so that sensor noise on a
    # lit background (a tank's wall under the veil) does not join into blobs.
    smooth = cv2.GaussianBlur(img.astype(np.float32), (0, 0), _MASK_BLUR_SIGMA_PX, borderType=cv2.BORDER_REPLICATE)
    lo, hi = float(np.percentile(img, 1)), float(smooth.max())
    if hi - lo <= 0.05:
        raise MeasureError(f"{where}: no bright sphere against the background (contrast {hi - lo:.3f} of full scale)")
    mask = (smooth > 0.5 * (lo + hi)).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    blobs = sorted(range(1, count), key=lambda i: -stats[i, cv2.CC_STAT_AREA])
    blobs = [i for i in blobs if stats[i, cv2.CC_STAT_AREA] >= _MIN_BLOB_PX][:n]
    if len(blobs) < n:
        raise MeasureError(f"{where}: found {len(blobs)} sphere outline(s), expected {n}; both spheres must be in the image, apart")
    h, w = img.shape
    out = []
    coefficients = _blurred_coefficients(img, EDGE_BLUR_SIGMA_PX)
    for i in blobs:
        x, y, bw, bh = (stats[i, k] for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
        if x <= 2 or y <= 2 or x + bw >= w - 2 or y + bh >= h - 2:
            raise MeasureError(f"{where}: a sphere touches the image border; its outline is cut off")
        contours, _ = cv2.findContours((labels == i).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        pts = max(contours, key=len).reshape(-1, 2).astype(float)
        try:
            out.append(outline_edges(img, pts, curvature_correction=curvature_correction, coefficients=coefficients))
        except MeasureError as exc:
            centre, axes, ang = _fit_ellipse(pts)
            out.append(Outline(np.zeros((0, 2)), centre, axes, ang, failure=f"{where}: {exc}"))
    return out


# --------------------------------------------------------------------------- the sphere fit


def fit_sphere(origins: np.ndarray, dirs: np.ndarray, C0: np.ndarray, R0: float | None = None,
               loss: str = "soft_l1", f_scale: float = _FIT_LOSS_SCALE_MM) -> dict:
    """Centre and radius minimising sum loss(dist(C, ray_i) - R) over rays tangent to a sphere.

    Returns {"centre", "radius", "residuals" (dist - R per ray), "converged", "nfev"}.
    """
    from scipy.optimize import least_squares

    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)

    def perp(C):
        w = C - origins
        return w - np.einsum("ij,ij->i", w, dirs)[:, None] * dirs

    def fun(x):
        return np.linalg.norm(perp(x[:3]), axis=1) - x[3]

    def jac(x):
        v = perp(x[:3])
        n = np.linalg.norm(v, axis=1, keepdims=True)
        return np.concatenate([v / np.where(n > 0, n, 1.0), -np.ones((len(v), 1))], axis=1)

    if R0 is None:
        R0 = float(np.median(np.linalg.norm(perp(np.asarray(C0, float)), axis=1)))
    res = least_squares(fun, np.r_[np.asarray(C0, float), R0], jac=jac, loss=loss, f_scale=f_scale,
                        x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    return {"centre": res.x[:3], "radius": float(res.x[3]), "residuals": fun(res.x), "converged": bool(res.success),
            "nfev": int(res.nfev)}


def _closest_point_of_rays(o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares meeting point of rays (k, 3) and the rms distance of the rays from it."""
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    X = np.linalg.solve(P.sum(axis=0), np.einsum("kij,kj->i", P, o))
    w = X - o
    gap = np.linalg.norm(w - np.einsum("ij,ij->i", w, d)[:, None] * d, axis=1)
    return X, float(np.sqrt(np.mean(gap**2)))


# --------------------------------------------------------------------------- measurement


def _rig_rays(calib, cam: str, uv: np.ndarray, medium: str) -> tuple[np.ndarray, np.ndarray]:
    o, d = calib.backproject(cam, uv, medium)
    R, t = calib.camera(cam).rig_from_camera
    return o @ R.T + t, d @ R.T


def measure_posture(calib, outlines: dict[str, list[Outline]], medium: str = "water",
                    true_centres: np.ndarray | None = None) -> dict:
    """Both spheres of one posture from their outlines {camera: [Outline, Outline]}, in the calibration's rig frame."""
    failed = [v if isinstance(v, str) else next((o.failure for o in v if o.failure), "") for v in outlines.values()]
    if any(failed):
        raise MeasureError(next(f for f in failed if f))
    cams = [c for c in outlines if c in {m.name for m in calib.cameras}]
    if len(cams) < 2:
        raise MeasureError(f"the calibration has cameras {[m.name for m in calib.cameras]}, the images {list(outlines)}: "
                           "a sphere bar needs two of them in both")
    # Which blob is which sphere in each camera: the pairing whose ellipse-centre rays meet best.
    centre_rays = {c: _rig_rays(calib, c, np.array([o.centre for o in outlines[c]]), medium) for c in cams}
    best = None
    for perm in itertools.product(*[itertools.permutations(range(2)) for _ in cams[1:]]):
        order = {cams[0]: (0, 1), **{c: p for c, p in zip(cams[1:], perm)}}
        gaps, starts = 0.0, []
        for s in range(2):
            o = np.array([centre_rays[c][0][order[c][s]] for c in cams])
            d = np.array([centre_rays[c][1][order[c][s]] for c in cams])
            X, gap = _closest_point_of_rays(o, d)
            gaps += gap
            starts.append(X)
        if best is None or gaps < best[0]:
            best = (gaps, order, starts)
    _, order, starts = best
    spheres = []
    for s in range(2):
        rays = [_rig_rays(calib, c, outlines[c][order[c][s]].edges, medium) for c in cams]
        o = np.concatenate([r[0] for r in rays])
        d = np.concatenate([r[1] for r in rays])
        fit = fit_sphere(o, d, starts[s])
        spheres.append(fit)
    return labelled_like_truth(spheres, true_centres)


def labelled_like_truth(spheres: list[dict], true_centres: np.ndarray | None) -> dict:
    """{"spheres", "spacing_mm"} of two fitted spheres, in the truth's order (the pairing with the nearer true
    centres) when the true centres are known."""
    if true_centres is not None:
        swap = (np.linalg.norm(spheres[0]["centre"] - true_centres[1]) + np.linalg.norm(spheres[1]["centre"] - true_centres[0])
                < np.linalg.norm(spheres[0]["centre"] - true_centres[0]) + np.linalg.norm(spheres[1]["centre"] - true_centres[1]))
        if swap:
            spheres = spheres[::-1]
    return {"spheres": spheres, "spacing_mm": float(np.linalg.norm(spheres[1]["centre"] - spheres[0]["centre"]))}


def _spherebar_meta(capture_dir: Path) -> tuple[dict, dict | None]:
    """capture.json's spherebar postures (images verified against the render's manifest) and truth.json's, if any."""
    from uwbench.bench.rig.capture_files import verify_capture
    from uwbench.bench.rig.capture_meta import load_capture_meta
    from uwbench.core.files import sha256_file
    from uwbench.scenes.capture import CACHE_FILE, load_truth

    meta = load_capture_meta(capture_dir)
    key = verify_capture(capture_dir, meta)
    bar = meta.get("spherebar")
    if not isinstance(bar, dict) or not isinstance(bar.get("postures"), list) or not bar["postures"]:
        raise MeasureError(f"{capture_dir / 'capture.json'}: spherebar: no sphere-bar postures in this capture; render a spec "
                           "with a [sphere_bar] table (the presets liu2022, liu2022-sim have one)")
    root = capture_dir.resolve()
    files = {}
    if key is not None:
        from uwbench.scenes.capture import read_manifest

        files = read_manifest(capture_dir).get("files", {})
    names = {c["name"] for c in meta["cameras"]}
    for k, p in enumerate(bar["postures"]):
        imgs = p.get("images") if isinstance(p, dict) else None
        if not isinstance(imgs, dict) or len(imgs) < 2:
            raise MeasureError(f"{capture_dir / 'capture.json'}: spherebar.postures[{k}].images: needs an image per camera of the rig")
        for cam, rel in imgs.items():
            where = f"{capture_dir / 'capture.json'}: spherebar.postures[{k}].images.{cam}"
            if cam not in names:
                raise MeasureError(f"{where}: camera {cam!r} is not in cameras ({sorted(names)})")
            if not isinstance(rel, str) or Path(rel).is_absolute() or not (root / rel).resolve().is_relative_to(root):
                raise MeasureError(f"{where}: must be a path relative to the capture folder, inside it (got {rel!r})")
            if key is not None and (rel not in files or not (capture_dir / rel).is_file() or sha256_file(capture_dir / rel) != files[rel]):
                raise MeasureError(f"{capture_dir / rel}: missing or changed since it was rendered (not as in {CACHE_FILE}); "
                                   "re-render the capture with `uwbench render`")
    truth = None
    if (capture_dir / "truth.json").is_file():
        truth = load_truth(capture_dir).get("spherebar")
    return meta, truth


def check_calibration_fits(calib, capture_dir: str | Path, calibration: str) -> None:
    """Refuse a calibration of another rig or image size for this capture: its rays would measure nonsense."""
    from uwbench.bench.rig.capture_meta import load_capture_meta
    from uwbench.bench.rig.show import camera_mismatch

    capture_dir = Path(capture_dir)
    cameras = {c["name"]: tuple(c["image_size"]) for c in load_capture_meta(capture_dir)["cameras"]}
    why = camera_mismatch(calib, cameras)
    if why:
        raise MeasureError(f"{calibration}: not a calibration of this rig: {capture_dir / 'capture.json'} {why}; "
                           "calibrate this rig (`uwbench calibrate`) or give --calibration truth")
    if len([c for c in calib.cameras if c.name in cameras]) < 2:
        raise MeasureError(f"{calibration}: has cameras {[c.name for c in calib.cameras]}; a sphere bar is measured with "
                           f"two cameras of the rig ({', '.join(cameras)}): give a stereo calibration")


def measured_or_raise(result: dict, calibration: str) -> None:
    """Raise a one-line MeasureError when no posture of ``result`` (measure's record) was measured."""
    rows = result["postures"]
    if rows and any(r.get("ok") for r in rows):
        return
    first = next((r["reason"] for r in rows if not r.get("ok")), "the capture has no postures")
    raise MeasureError(f"{result.get('capture') or 'capture'}: none of its {len(rows)} sphere-bar postures could be measured "
                       f"with {calibration} (posture 1: {first}); check that the calibration is of this rig")


def detect_capture_outlines(capture_dir: str | Path) -> dict:
    """{"postures": [{camera: [Outline, Outline]}], "truth": truth.json's spherebar or None} of a capture; an image
    whose outlines cannot be found holds the reason instead (its posture is then not measured)."""
    from uwbench.bench.rig.capture_files import read_linear

    capture_dir = Path(capture_dir)
    meta, truth = _spherebar_meta(capture_dir)
    sizes = {c["name"]: tuple(c["image_size"]) for c in meta["cameras"]}
    postures = []
    for p in meta["spherebar"]["postures"]:
        per_cam = {}
        for cam, rel in p["images"].items():
            img = read_linear(capture_dir / rel)
            if img.shape[::-1] != sizes[cam]:
                raise MeasureError(f"{capture_dir / rel}: {img.shape[1]} x {img.shape[0]} px, capture.json says {sizes[cam]}")
            try:
                # Named by the capture's folder and the image in it: the reason goes into reports read on other machines.
                per_cam[cam] = find_outlines(img, 2, f"{Path(capture_dir).name}/{rel}")
            except MeasureError as exc:  # this posture is not measured; the others may be
                per_cam[cam] = str(exc)
        postures.append(per_cam)
    if truth is not None and len(truth.get("postures", [])) != len(postures):
        raise MeasureError(f"{capture_dir}: truth.json has {len(truth.get('postures', []))} sphere-bar postures, capture.json "
                           f"{len(postures)}; re-render the capture")
    return {"postures": postures, "truth": truth, "capture": str(capture_dir)}


def measure(calib, outlines: dict, *, scene: str = "", calibration: str = "") -> dict:
    """The ``uwbench.spherebar/1`` record of one calibration on a capture's outlines (detect_capture_outlines)."""
    return spherebar_record(calib, outlines, measure_posture, scene=scene, calibration=calibration,
                            measurement={"mode": "silhouette"},
                            extra={"edge_detector": {"blur_sigma_px": EDGE_BLUR_SIGMA_PX, "curvature_corrected": True}})


def spherebar_record(calib, detected: dict, measure_one, *, scene: str, calibration: str, measurement: dict,
                     extra: dict | None = None) -> dict:
    """The ``uwbench.spherebar/1`` record of one calibration: ``measure_one(calib, posture, "water", true_centres)``
    (a posture of ``detected["postures"]``) gives each posture's {"spheres": [fit, fit], "spacing_mm"}, each fit with
    "centre", "radius", "residuals" (its samples' distances from the sphere) and "converged"."""
    from uwbench.methods.flatport import ModelError

    truth = detected["truth"]
    if truth is not None:
        d_true = [float(v) for v in truth["diameters_mm"]]
        s_true = float(truth["spacing_mm"])
    samples = measurement.get("samples", "rays")
    rows = []
    for k, per_cam in enumerate(detected["postures"]):
        tc = np.array(truth["postures"][k]["centres_rig_mm"]) if truth is not None else None
        entry = {"posture": k + 1}
        try:
            m = measure_one(calib, per_cam, "water", tc)
        except (ModelError, MeasureError, np.linalg.LinAlgError, ValueError) as exc:
            entry.update(ok=False, reason=f"{type(exc).__name__}: {exc}")
            rows.append(entry)
            continue
        s1, s2 = m["spheres"]
        entry.update(ok=True, d1_mm=2 * s1["radius"], d2_mm=2 * s2["radius"], spacing_mm=m["spacing_mm"])
        if truth is not None:
            entry.update(d1_error_mm=entry["d1_mm"] - d_true[0], d2_error_mm=entry["d2_mm"] - d_true[1],
                         spacing_error_mm=entry["spacing_mm"] - s_true)
        entry["centres_mm"] = [s1["centre"].tolist(), s2["centre"].tolist()]
        if tc is not None:
            entry["centre_errors_mm"] = [float(np.linalg.norm(s["centre"] - c)) for s, c in zip((s1, s2), tc)]
        entry["fit"] = [{samples: int(len(s["residuals"])), "rms_mm": float(np.sqrt(np.mean(s["residuals"] ** 2))),
                         "max_abs_mm": float(np.abs(s["residuals"]).max()),
                         "form_mm": float(s["residuals"].max() - s["residuals"].min()), "converged": s["converged"],
                         **s.get("counts", {})}
                        for s in (s1, s2)]
        rows.append(entry)
    out = {"schema": SCHEMA, "scene": scene, "capture": detected.get("capture", ""), "method": calib.method,
           "calibration": calibration, "medium": "water", "frame": "the calibration's rig frame (its first camera's)",
           "measurement": measurement, **(extra or {}), "postures": rows}
    if truth is not None:
        out["true"] = {"diameters_mm": d_true, "spacing_mm": s_true}
        ok = [r for r in rows if r.get("ok")]
        if ok:
            de = np.array([[r["d1_error_mm"], r["d2_error_mm"]] for r in ok])
            se = np.array([r["spacing_error_mm"] for r in ok])
            out["summary"] = {
                "postures_measured": len(ok),
                "d1_error_sd_mm": float(np.std(de[:, 0], ddof=1)) if len(ok) > 1 else None,
                "d2_error_sd_mm": float(np.std(de[:, 1], ddof=1)) if len(ok) > 1 else None,
                "spacing_error_sd_mm": float(np.std(se, ddof=1)) if len(ok) > 1 else None,
                "diameter_error_mean_abs_mm": float(np.abs(de).mean()),
                "spacing_error_mean_abs_mm": float(np.abs(se).mean()),
                "diameter_error_max_abs_mm": float(np.abs(de).max()),
                "spacing_error_max_abs_mm": float(np.abs(se).max()),
            }
    return out


def table_text(result: dict) -> str:
    """A plain-text table of one measurement (the CLI prints it)."""
    lines = [f"{result['method']}: sphere bar, {len(result['postures'])} postures (mm; error = measured - true)"]
    hdr = f"{'posture':>7} {'d1':>9} {'err':>7} {'d2':>9} {'err':>7} {'d_is':>9} {'err':>7} {'form':>6}"
    lines.append(hdr)
    for r in result["postures"]:
        if not r.get("ok"):
            lines.append(f"{r['posture']:>7} not measured: {r['reason']}")
            continue
        e = lambda key: f"{r[key]:7.3f}" if key in r else "      —"  # noqa: B023, E731
        form = max(f["form_mm"] for f in r["fit"])
        lines.append(f"{r['posture']:>7} {r['d1_mm']:9.3f} {e('d1_error_mm')} {r['d2_mm']:9.3f} {e('d2_error_mm')} "
                     f"{r['spacing_mm']:9.3f} {e('spacing_error_mm')} {form:6.3f}")
    s = result.get("summary")
    if s:
        sd = lambda v: "—" if v is None else f"{v:.3f}"  # noqa: E731
        ok = [r for r in result["postures"] if r.get("ok")]
        rms = lambda key: float(np.sqrt(np.mean([r[key] ** 2 for r in ok])))  # noqa: E731
        lines.append(f"sample SD (n - 1) of errors: d1 {sd(s['d1_error_sd_mm'])}, d2 {sd(s['d2_error_sd_mm'])}, "
                     f"d_is {sd(s['spacing_error_sd_mm'])}; RMS (Liu's 'SD'): d1 {rms('d1_error_mm'):.3f}, "
                     f"d2 {rms('d2_error_mm'):.3f}, d_is {rms('spacing_error_mm'):.3f}")
        lines.append(f"VDI/VDE 2634-2 SD (the spacing error; accepted on its largest |value|): {s['spacing_error_max_abs_mm']:.3f}; "
                     f"mean |error|: diameter {s['diameter_error_mean_abs_mm']:.3f}, spacing {s['spacing_error_mean_abs_mm']:.3f}")
    return "\n".join(lines) + "\n"


def compose_rig(mono: dict, stereo_air, method: str):
    """A stereo Calibration from per-camera mono calibrations placed by in-air stereo extrinsics.

    ``mono`` maps each camera name to a one-camera Calibration (the mono method on that camera's
    views alone); ``stereo_air`` is zhang's in-air rig: its rig_from_camera places each camera. This
    is how a user of a mono method would measure with a stereo rig.
    """
    import copy

    from uwbench.methods.calibration import Calibration

    failed = [f"{c}: {m.reason}" for c, m in mono.items() if not m.converged]
    if not stereo_air.converged:
        failed.append(f"in-air stereo extrinsics: {stereo_air.reason}")
    if failed:
        return Calibration.failed(method, {}, "; ".join(failed))
    cams = []
    for name in [c.name for c in stereo_air.cameras]:
        cam = copy.deepcopy(mono[name].camera(name))
        cam.rig_from_camera = stereo_air.camera(name).rig_from_camera
        cams.append(cam)
    return Calibration(method, {"composed": "mono per camera + zhang in-air stereo extrinsics"}, cams, {},
                       extra={"composed_from": {c: m.method for c, m in mono.items()}})
