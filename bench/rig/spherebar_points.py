"""Sphere-bar measurement from stereo point clouds (Liu et al. 2022's way), beside the outline fit of
bench.rig.spherebar.

1. Seed features (image space, the same for every calibration): each sphere's region is its
   outline's ellipse (bench.rig.spherebar.find_outlines) shrunk by REGION_INSET: near the outline
   the speckle is foreshortened to slivers that do not match across views. SIFT keypoints and
   descriptors are found in each region (enlarged UPSAMPLE times, 8 bits scaled to its brightness).
2. Seed matches: refraction at the flat ports bends the rays, so there is no epipolar line to
   search along. The descriptors of the first camera's spheres are matched against those of the
   second camera's, both ways: a match is kept if it passes Lowe's ratio test (best distance below
   RATIO x the second best) in both directions and is mutual. Which sphere of the second image is
   which of the first is the pair the most matches link; a match linking the other pair is dropped.
   The seeds are few (~50 a sphere) and their keypoints move with the view (~1 mm off the sphere at
   3 m), so they only guide:
3. Dense matches (dense_matches): a quadratic map fitted to the seeds resamples the second image
   onto the first's pixels; corners of the first (DENSE_INSET of the outline, TRACK_SPACING_PX
   apart) are tracked into it by pyramidal Lucas-Kanade and back (kept within TRACK_ROUND_TRIP_PX),
   ~150 a sphere, ~0.2 mm rms off the true sphere with the truth's rays.
4. Points: every match is triangulated with the calibration's own ``triangulate`` (refractive,
   non-central rays included), so the cloud is what that calibration makes of the images.
5. Fit: an algebraic sphere fit inside a RANSAC loop (seeded) finds the points within
   RANSAC_INLIER_MM of a sphere; the sphere is then refined on all points by least squares on the
   radial residuals |X - C| - R with a soft-L1 loss (scale FIT_LOSS_SCALE_MM), and the points within
   FIT_INLIER_MM of it are the inliers the form value is taken over.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uwbench.bench.rig.spherebar import MeasureError, labelled_like_truth

REGION_INSET = 0.85  # the feature region: the outline's ellipse scaled by this about its centre
RATIO = 0.8  # Lowe's ratio test
UPSAMPLE = 2  # each sphere's region is enlarged this much before SIFT
SIFT_CONTRAST = 0.02  # SIFT's contrast threshold (OpenCV's default 0.04 drops the fainter dots)
MIN_SEEDS = 8  # SIFT matches on a sphere needed to fit the map that guides the dense matches
SEED_KEEP_PX = 2.0  # seeds this far off the fitted quadratic map are mismatches
DENSE_INSET = 0.92  # the dense matches' region: nearer the outline than the SIFT features'
TRACK_SPACING_PX = 2  # corners to track at least this far apart
# Lucas-Kanade window: a larger one averages over the sphere's curvature; measured with the truth on
# liu2022-sim (2 postures): the diameter comes out short by 0.4-0.9 mm at 7 px, 0.6-2.8 at 11, 1.5-4.4 at 17.
TRACK_WINDOW_PX = 7
TRACK_ROUND_TRIP_PX = 0.2  # a tank's 8-bit noise needs 0.2 (0.05 keeps ~30 points a sphere there)
MIN_POINTS = 12  # fewer matched points on a sphere than this: not measured
RANSAC_TRIALS = 200
RANSAC_INLIER_MM = 5.0  # a mismatch lands tens of mm off the sphere; triangulation noise is ~1 mm at 3 m
FIT_LOSS_SCALE_MM = 1.0
FIT_INLIER_MM = 5.0


@dataclass
class SphereFeatures:
    """One sphere's SIFT keypoints in one image: pixel positions (N, 2) and descriptors (N, 128)."""

    uv: np.ndarray
    descriptors: np.ndarray


# --------------------------------------------------------------------------- features and matches


def _ellipse_mask(shape: tuple[int, int], outline, inset: float) -> np.ndarray:
    import cv2

    mask = np.zeros(shape, np.uint8)
    (a, b), c = outline.axes, outline.centre
    cv2.ellipse(mask, (int(round(c[0])), int(round(c[1]))), (max(1, int(a * inset)), max(1, int(b * inset))),
                math.degrees(outline.angle_rad), 0, 360, 255, -1)
    return mask


def _stretch_range(img: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    inside = img[mask > 0] if (mask > 0).any() else img.ravel()
    lo, hi = (float(v) for v in np.percentile(inside, (0.5, 99.5)))
    return lo, max(hi, lo + 1e-6)


def _stretched(img: np.ndarray, mask: np.ndarray, span: tuple[float, float] | None = None) -> np.ndarray:
    """8 bits spanning the sphere region's own brightness (0.5-99.5th percentiles inside ``mask``): SIFT's
    contrast threshold and the tracker's thresholds are relative to 255, and a lamp-lit sphere at 3 m
    fills a few grey levels above the water's veil."""
    lo, hi = span or _stretch_range(img, mask)
    return np.clip((img - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)


def _sift():
    import cv2

    return cv2.SIFT_create(contrastThreshold=SIFT_CONTRAST)


def sphere_features(img: np.ndarray, outlines: list, inset: float = REGION_INSET) -> list[SphereFeatures]:
    """SIFT features inside each sphere's region (the outline's ellipse scaled by ``inset``) of a linear image.

    Each region is cut out with a margin and enlarged UPSAMPLE times (cubic) before SIFT: the dots
    are only a few pixels across, and SIFT's own first octave alone finds too few of them.
    """
    import cv2

    sift = _sift()
    h, w = img.shape
    out = []
    for o in outlines:
        a = max(o.axes) + 8.0
        x0, y0 = max(0, int(o.centre[0] - a)), max(0, int(o.centre[1] - a))
        x1, y1 = min(w, int(o.centre[0] + a) + 1), min(h, int(o.centre[1] + a) + 1)
        crop = img[y0:y1, x0:x1].astype(np.float32)
        mask = _ellipse_mask(img.shape, o, inset)[y0:y1, x0:x1]
        crop8 = _stretched(crop, mask).astype(np.float32)
        big = cv2.resize(crop8, None, fx=UPSAMPLE, fy=UPSAMPLE, interpolation=cv2.INTER_CUBIC)
        big_mask = cv2.resize(mask, None, fx=UPSAMPLE, fy=UPSAMPLE, interpolation=cv2.INTER_NEAREST)
        kp, desc = sift.detectAndCompute(np.clip(big, 0, 255).astype(np.uint8), big_mask)
        # cv2.resize maps pixel centres: x_big + 0.5 = UPSAMPLE (x + 0.5).
        uv = (np.array([k.pt for k in kp], float).reshape(-1, 2) + 0.5) / UPSAMPLE - 0.5 + [x0, y0]
        out.append(SphereFeatures(uv, desc if desc is not None else np.zeros((0, 128), np.float32)))
    return out


def mutual_ratio_matches(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = RATIO) -> np.ndarray:
    """(M, 2) index pairs (i in a, j in b): mutual nearest neighbours (L2) that pass the ratio test both ways."""
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), int)
    a, b = np.asarray(desc_a, np.float64), np.asarray(desc_b, np.float64)
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    d = np.sqrt(np.maximum(d2, 0.0))
    best_b = np.argmin(d, axis=1)
    best_a = np.argmin(d, axis=0)
    part_b = np.partition(d, 1, axis=1)[:, :2]
    part_a = np.partition(d, 1, axis=0)[:2, :]
    ok_a = part_b[:, 0] < ratio * part_b[:, 1]
    ok_b = part_a[0, :] < ratio * part_a[1, :]
    i = np.arange(len(a))
    keep = ok_a & (best_a[best_b] == i) & ok_b[best_b]
    return np.stack([i[keep], best_b[keep]], axis=1)


def match_spheres(feats_a: list[SphereFeatures], feats_b: list[SphereFeatures]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Matched pixels (uv_a, uv_b) per sphere of camera a, the spheres of b paired by the most matches.

    All of a's features are matched against all of b's, so a sphere's features may match the
    other sphere's; the pairing the matches vote for wins and the other pair's matches are dropped.
    """
    da = np.concatenate([f.descriptors for f in feats_a])
    db = np.concatenate([f.descriptors for f in feats_b])
    ua = np.concatenate([f.uv for f in feats_a])
    ub = np.concatenate([f.uv for f in feats_b])
    sa = np.concatenate([np.full(len(f.uv), k) for k, f in enumerate(feats_a)])
    sb = np.concatenate([np.full(len(f.uv), k) for k, f in enumerate(feats_b)])
    m = mutual_ratio_matches(da, db)
    votes = np.zeros((len(feats_a), len(feats_b)), int)
    np.add.at(votes, (sa[m[:, 0]], sb[m[:, 1]]), 1)
    straight = votes[0, 0] + votes[1, 1]
    crossed = votes[0, 1] + votes[1, 0]
    pair = (0, 1) if straight >= crossed else (1, 0)
    out = []
    for s in range(len(feats_a)):
        k = m[(sa[m[:, 0]] == s) & (sb[m[:, 1]] == pair[s])]
        out.append((ua[k[:, 0]], ub[k[:, 1]]))
    return out


def _quadratic_terms(uv: np.ndarray) -> np.ndarray:
    x, y = uv[:, 0], uv[:, 1]
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1)


def fit_quadratic_map(uv_a: np.ndarray, uv_b: np.ndarray, keep_px: float = SEED_KEEP_PX) -> tuple[np.ndarray, np.ndarray]:
    """A quadratic map a -> b (coefficients (6, 2), in coordinates relative to a's mean) fitted to seed matches,
    refitted without the seeds more than ``keep_px`` off it; and the kept seeds' mask."""
    mu = uv_a.mean(axis=0)
    A = _quadratic_terms(uv_a - mu)
    keep = np.ones(len(uv_a), bool)
    for _ in range(4):
        if keep.sum() < 6:
            break
        coef, *_ = np.linalg.lstsq(A[keep], uv_b[keep], rcond=None)
        err = np.linalg.norm(A @ coef - uv_b, axis=1)
        # Drop the worst until every seed is within keep_px (mismatches are tens of px off).
        new = err < max(keep_px, float(np.median(err[keep])) * 3.0)
        if np.array_equal(new, keep):
            break
        keep = new
    coef, *_ = np.linalg.lstsq(A[keep], uv_b[keep], rcond=None)
    return np.vstack([coef, mu[None, :]]), keep


def apply_quadratic_map(model: np.ndarray, uv: np.ndarray) -> np.ndarray:
    coef, mu = model[:6], model[6]
    return _quadratic_terms(np.asarray(uv, float) - mu) @ coef


def dense_matches(img_a: np.ndarray, img_b: np.ndarray, outline_a, seeds: tuple[np.ndarray, np.ndarray],
                  inset: float = DENSE_INSET) -> tuple[np.ndarray, np.ndarray]:
    """Dense sub-pixel matches on one sphere: corners of image a's region tracked into b (pyramidal Lucas-Kanade).

    The seed matches (SIFT) fit a quadratic map a -> b; image b is resampled through it onto a's
    pixels, so the remaining displacement is small and nearly a translation over a tracking window;
    each corner of a is tracked into the resampled b and back, and kept where the round trip
    returns within TRACK_ROUND_TRIP_PX. Its match in b is the map at the tracked position.
    """
    import cv2

    ua, ub = seeds
    if len(ua) < MIN_SEEDS:
        return np.zeros((0, 2)), np.zeros((0, 2))
    model, keep = fit_quadratic_map(ua, ub)
    if keep.sum() < MIN_SEEDS:
        return np.zeros((0, 2)), np.zeros((0, 2))
    h, w = img_a.shape
    a = max(outline_a.axes) + 8.0
    x0, y0 = max(0, int(outline_a.centre[0] - a)), max(0, int(outline_a.centre[1] - a))
    x1, y1 = min(w, int(outline_a.centre[0] + a) + 1), min(h, int(outline_a.centre[1] + a) + 1)
    gy, gx = np.mgrid[y0:y1, x0:x1]
    mapped = apply_quadratic_map(model, np.stack([gx.ravel(), gy.ravel()], 1).astype(float)).reshape(y1 - y0, x1 - x0, 2)
    crop_a = img_a[y0:y1, x0:x1].astype(np.float32)
    warped_b = cv2.remap(img_b.astype(np.float32), mapped[..., 0].astype(np.float32), mapped[..., 1].astype(np.float32),
                         cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    mask = _ellipse_mask(img_a.shape, outline_a, inset)[y0:y1, x0:x1]
    lo, hi = _stretch_range(crop_a, mask)
    a8, b8 = _stretched(crop_a, mask, (lo, hi)), _stretched(warped_b, mask, (lo, hi))
    corners = cv2.goodFeaturesToTrack(a8, maxCorners=2000, qualityLevel=0.01, minDistance=TRACK_SPACING_PX, mask=mask)
    if corners is None:
        return np.zeros((0, 2)), np.zeros((0, 2))
    p0 = corners.reshape(-1, 2).astype(np.float32)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 0.001)
    lk = {"winSize": (TRACK_WINDOW_PX, TRACK_WINDOW_PX), "maxLevel": 1, "criteria": crit}
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(a8, b8, p0, None, **lk)
    p2, st2, _ = cv2.calcOpticalFlowPyrLK(b8, a8, p1, None, **lk)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(p2 - p0, axis=1) < TRACK_ROUND_TRIP_PX)
    pa = p0[ok].astype(float) + [x0, y0]
    pb = apply_quadratic_map(model, p1[ok].astype(float) + [x0, y0])
    return pa, pb


# --------------------------------------------------------------------------- the sphere fit


def algebraic_sphere(X: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the least-squares sphere |X|^2 = 2 C.X + (R^2 - |C|^2) (linear; >= 4 points)."""
    X = np.asarray(X, float)
    mu = X.mean(axis=0)  # centred: the normal equations stay well conditioned at 3 m
    Y = X - mu
    A = np.c_[2.0 * Y, np.ones(len(Y))]
    sol, *_ = np.linalg.lstsq(A, (Y * Y).sum(axis=1), rcond=None)
    c = sol[:3]
    return c + mu, float(math.sqrt(max(sol[3] + c @ c, 0.0)))


def fit_sphere_points(X: np.ndarray, *, seed: int = 0, trials: int = RANSAC_TRIALS, ransac_mm: float = RANSAC_INLIER_MM,
                      loss_scale_mm: float = FIT_LOSS_SCALE_MM, inlier_mm: float = FIT_INLIER_MM) -> dict:
    """A sphere robustly fitted to points (N, 3): RANSAC over algebraic 4-point fits, then a soft-L1 refinement.

    Returns {"centre", "radius", "residuals" (|X - C| - R of the inliers), "converged", "counts" ({"points",
    "inliers"})}.
    """
    from scipy.optimize import least_squares

    X = np.asarray(X, float)
    X = X[np.all(np.isfinite(X), axis=1)]
    if len(X) < MIN_POINTS:
        raise MeasureError(f"{len(X)} matched points on a sphere, at least {MIN_POINTS} are needed")
    rng = np.random.default_rng(seed)
    # Every trial's sphere through 4 random points at once: |x|^2 = 2 C.x + k is linear in (C, k).
    mu = X.mean(axis=0)
    Y = X - mu
    picks = np.stack([rng.choice(len(X), 4, replace=False) for _ in range(trials)])
    P = Y[picks]  # (trials, 4, 3)
    A = np.concatenate([2.0 * P, np.ones((trials, 4, 1))], axis=2)
    b = (P * P).sum(axis=2)
    solvable = np.abs(np.linalg.det(A)) > 1e-9 * np.abs(P).max() ** 3
    sol = np.linalg.solve(A[solvable], b[solvable][..., None])[..., 0]
    C = sol[:, :3]
    R = np.sqrt(np.maximum(sol[:, 3] + (C * C).sum(axis=1), 0.0))
    counts = (np.abs(np.linalg.norm(Y[None] - C[:, None], axis=2) - R[:, None]) < ransac_mm).sum(axis=1)
    if not len(counts) or counts.max() < MIN_POINTS:
        raise MeasureError(f"no sphere fits {MIN_POINTS} of the {len(X)} matched points within {ransac_mm:g} mm")
    k = int(np.argmax(counts))
    best = np.abs(np.linalg.norm(Y - C[k], axis=1) - R[k]) < ransac_mm
    C0, R0 = algebraic_sphere(X[best])

    def fun(x):
        return np.linalg.norm(X - x[:3], axis=1) - x[3]

    def jac(x):
        v = x[:3] - X
        return np.c_[v / np.linalg.norm(v, axis=1, keepdims=True), -np.ones(len(X))]

    res = least_squares(fun, np.r_[C0, R0], jac=jac, loss="soft_l1", f_scale=loss_scale_mm, x_scale="jac",
                        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    r = fun(res.x)
    inl = np.abs(r) < inlier_mm
    return {"centre": res.x[:3], "radius": float(res.x[3]), "residuals": r[inl], "converged": bool(res.success),
            "counts": {"points": int(len(X)), "inliers": int(inl.sum())}}


# --------------------------------------------------------------------------- measurement


def sphere_points(calib, matches: dict, medium: str = "water") -> list[np.ndarray]:
    """Each sphere's triangulated points (N, 3) in the calibration's rig frame, from {"cameras": (a, b), "uv": [(uv_a,
    uv_b), ...]}."""
    a, b = matches["cameras"]
    return [calib.triangulate({a: ua, b: ub}, medium) if len(ua) else np.zeros((0, 3)) for ua, ub in matches["uv"]]


def measure_posture_points(calib, matches: dict, medium: str = "water", true_centres: np.ndarray | None = None) -> dict:
    """Both spheres of one posture from their matched pixels (match_spheres), in the calibration's rig frame."""
    if "error" in matches:
        raise MeasureError(matches["error"])
    names = {c.name for c in calib.cameras}
    missing = [c for c in matches["cameras"] if c not in names]
    if missing:
        raise MeasureError(f"the calibration has cameras {sorted(names)}, the images {list(matches['cameras'])}: "
                           "a point cloud needs both in it")
    spheres = [fit_sphere_points(X, seed=k) for k, X in enumerate(sphere_points(calib, matches, medium))]
    return labelled_like_truth(spheres, true_centres)


def stereo_matches(images: dict[str, np.ndarray], outlines: dict[str, list]) -> dict:
    """{"cameras": (a, b), "uv": [(uv_a, uv_b) per sphere of a], "seeds": [SIFT matches per sphere]}: the dense
    matches on both spheres between two images {camera: linear image} with their outlines {camera: [Outline, ...]}."""
    a, b = list(images)[:2]
    feats = {c: sphere_features(images[c], outlines[c]) for c in (a, b)}
    seeds = match_spheres(feats[a], feats[b])
    uv = [dense_matches(images[a], images[b], outlines[a][s], seeds[s]) for s in range(len(seeds))]
    return {"cameras": (a, b), "uv": uv, "seeds": [len(x[0]) for x in seeds]}


def detect_capture_matches(capture_dir: str | Path, outlines: dict | None = None) -> dict:
    """{"postures": [{"cameras": (a, b), "uv": [(uv_a, uv_b) per sphere]}], "truth", "capture"}: the stereo matches on
    every posture's spheres, between the capture's first two cameras (calibration-independent).

    ``outlines``: detect_capture_outlines(capture_dir), when the caller has it (the regions come from it).
    """
    from uwbench.bench.rig.capture_files import read_linear
    from uwbench.bench.rig.capture_meta import load_capture_meta
    from uwbench.bench.rig.spherebar import detect_capture_outlines

    capture_dir = Path(capture_dir)
    outlines = outlines or detect_capture_outlines(capture_dir)
    meta = load_capture_meta(capture_dir)
    postures = []
    for p, per_cam in zip(meta["spherebar"]["postures"], outlines["postures"]):
        cams = [c for c in p["images"] if c in per_cam][:2]
        if len(cams) < 2:
            raise MeasureError(f"{capture_dir / 'capture.json'}: a sphere-bar posture needs images of two cameras")
        failed = [per_cam[c] for c in cams if isinstance(per_cam[c], str)]
        if failed:
            postures.append({"cameras": tuple(cams), "error": failed[0]})
            continue
        imgs = {c: read_linear(capture_dir / p["images"][c]) for c in cams}
        postures.append(stereo_matches(imgs, {c: per_cam[c] for c in cams}))
    return {"postures": postures, "truth": outlines["truth"], "capture": outlines.get("capture", str(capture_dir))}


def measure_points(calib, matches: dict, *, scene: str = "", calibration: str = "") -> dict:
    """The ``uwbench.spherebar/1`` record (measurement mode "point_cloud") of one calibration on a capture's matches."""
    from uwbench.bench.rig.spherebar import spherebar_record

    return spherebar_record(calib, matches, measure_posture_points, scene=scene, calibration=calibration,
                            measurement={"mode": "point_cloud", "samples": "points",
                                         "features": "SIFT, mutual, ratio test " + f"{RATIO:g}",
                                         "fit": f"RANSAC {RANSAC_INLIER_MM:g} mm + soft-L1 ({FIT_LOSS_SCALE_MM:g} mm)"})
