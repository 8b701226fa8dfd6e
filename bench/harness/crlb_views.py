"""Which view would help: the bound's worst-known port quantity with one more underwater view.

The candidates are drawn by the spec's own pose sampler (scenes.poses.sample_poses: its distance
range, strata and tilt limit) from a random stream other than the spec's views', so they are
views this setup could have had. The target is the quantity with the largest sigma relative to
the accuracy refractive_ba calls useful (methods.refractive_ba.POORLY_OBSERVED: normal 0.5 deg,
d0 2 mm, ...). A view adds its own Schur complement to the marginal information (views share no
pose), so each candidate costs one view's Jacobian. The median candidate's gain is reported beside
the best one's: when they are close, any further view helps about as much (more data, not a
better geometry).
"""

from __future__ import annotations

import math

import numpy as np

from uwbench.bench.harness.crlb import Bound, Setup, invert_information, linearise, port_sigmas, views_in_first_camera_frame
from uwbench.methods import refractive_ba
from uwbench.methods.observations import Observations

# The candidates' random stream: the spec's own views use [seed, 0] (water) and [seed, 1] (air).
_STREAM = 7


def candidate_views(spec, n: int) -> list[dict]:
    """``n`` underwater views from the spec's pose sampler on another stream: truth.json-style view records."""
    from uwbench.scenes.capture import truth_views
    from uwbench.scenes.poses import sample_poses

    poses = sample_poses(spec, "water", n, rng=np.random.default_rng([spec.seed, _STREAM]))
    return truth_views(spec, {"water": poses})["water"]


def pose_summary(R: np.ndarray, t: np.ndarray, board) -> dict:
    """Distance (mm) of the board centre from the first camera, its tilt from the line of sight and the
    line of sight's angle off the optical axis (deg); R, t: first-camera_from_board."""
    centre = R @ np.array([(board.cols - 1) * board.square_mm / 2, (board.rows - 1) * board.square_mm / 2, 0.0]) + t
    dist = float(np.linalg.norm(centre))
    sight = centre / dist
    return {"distance_mm": dist, "board_tilt_deg": math.degrees(math.acos(min(1.0, abs(float(R[:, 2] @ sight))))),
            "off_axis_deg": math.degrees(math.acos(min(1.0, float(sight[2]))))}


def suggest_view(spec, bound: Bound, n: int) -> dict:
    """The best of ``n`` candidate views for ``bound``'s worst-known quantity: its pose and the sigma it leaves."""
    setup, problem, x = bound.linearisation
    L, info, noise_px = problem.layout, bound.information, bound.noise_px
    cov = bound.covariance
    before = port_sigmas(problem, x, cov)
    worst = max(before, key=lambda k: before[k] / refractive_ba.POORLY_OBSERVED[k.split(".", 1)[1]])
    free, dist_terms = tuple(sorted(L.free)), len(L.dist_idx)
    obs = setup.obs
    results = []
    for view in candidate_views(spec, n):
        pose = views_in_first_camera_frame({"water": [view]}, setup.cameras)[("water", 0)]
        corners = {c: np.asarray(view["corners"][c], float) for c in obs.camera_names}
        one = Observations(obs.board, obs.cameras, obs.priors, {"water": [corners]}, "candidate view")
        one_setup = Setup(one, setup.cameras, {("water", 0): pose}, [])
        _, _, info_view, _ = linearise(one_setup, free, dist_terms)
        sigma = port_sigmas(problem, x, invert_information(info + info_view / noise_px**2).covariance)[worst]
        results.append((sigma, pose))
    gains = [100.0 * (1.0 - s / before[worst]) for s, _ in results]
    best = int(np.argmin([s for s, _ in results]))
    R, t = results[best][1]
    return {"target": worst, "limit": refractive_ba.POORLY_OBSERVED[worst.split(".", 1)[1]], "sigma": before[worst],
            "candidates": len(results), "median_gain_pct": float(np.median(gains)),
            "best": {"sigma": results[best][0], "gain_pct": gains[best], **pose_summary(R, t, obs.board),
                     "rig_from_board": {"R": R.tolist(), "t": t.tolist()}}}
