"""sun_ga — Sun et al. 2024: the double-refraction model calibrated by an elitist genetic algorithm.

The model (paper Section 2, Eq. 1-15) is in :mod:`uwbench.methods.sun_model`.

Fitness, Eq. 23: mean over the corners of (du^2 + dv^2), px^2 (lower is better).

GA (Table 2, elitist reservation): a population of N; each generation records the best and mean
fitness, selects N - 1 parents, crosses them over, mutates them, and re-inserts the current best
at the first position. The paper leaves the operators open; ``operators`` picks a preset
(OPERATOR_PRESETS), and ``tournament_k``, ``crossover_prob``, ``mutation_prob`` override its values:
- ``paper`` (the default): the operators of geatpy's soea_EGA_templet, of which Table 2 is the
  algorithm description, for real-valued genes: tournament selection of 2; two-point crossover
  (Xovdp) of row i with row i + (N - 1)/2 with probability 0.7; breeder-GA mutation (Mutbga) of
  each gene with probability 1/genes, a step of +-0.5 MutShrink (bound width) sum_i alpha_i 2^-i
  (BGA_SHRINK, BGA_GRADIENT); the prior knowledge (strategy 3's zhang extrinsics, the previous
  image's refraction genes) seeded as one individual of the first population;
- ``tuned`` (ours): tournament of 8; BLX-alpha (``blx_alpha``) on consecutive parent pairs with
  probability 0.9; each gene mutated with probability 0.2 by Gaussian noise of standard deviation
  ``mutation_scale`` x (bound width), decaying geometrically to ``mutation_scale_end`` by the last
  generation; the carried refraction genes also spread over the whole first population
  (REFRACTION_CARRY_SPREAD of their bound widths).
Under both, everything is clipped to the bounds, the whole population is evaluated at once
(individuals x corners), and one seeded numpy Generator drives it, so a run repeats exactly.

Strategies (``strategy``, default 3), with the paper's settings as defaults:
1. all images at once, 6 m + 4 genes, angles in [-pi, pi], translations in [-L, L] mm
   (translation_limit: the paper's 500 mm, widened to 1.25 x the largest in-air zhang translation
   component when the boards are farther, unless ``translation_limit_mm`` sets it), ``generations``
   (default 2000 for strategy 1, 500 otherwise);
2. one image at a time (6 + 4 genes), translations in [-L, L] as in 1, each image's population
   started from the previous image's best refraction genes (as the operators preset seeds them);
3. as 2, but each image's extrinsics are initialised from zhang on the underwater images and
   bounded by x(1 +- ``bound_fraction``): [v - f|v|, v + f|v|], with a minimum half-width of
   ``min_half_width_rad`` / ``min_half_width_mm`` so that a value near 0 still has room.
Refraction bounds: h in [h_min_mm, h_max_mm], t in [0, t_max_mm], n_g in [1.40, 1.90],
n_w in [1.30, 1.40] (documented defaults; options). Strategies 2 and 3 end with the last image's
refraction parameters, as the paper does; every image is then scored with them.
"""

from __future__ import annotations

import numpy as np

from uwbench.methods import sun_ga_kernel, zhang
from uwbench.methods.base import Calibration, CameraModel, MethodError, ModelError, Observations, Option, OptionError, estimate_rig_pose, method_entry
from uwbench.methods.flatport import Port
from uwbench.methods.observations import load_observations
from uwbench.methods.sun_model import (
    NEWTON_ITERS,
    distorted_pixels,
    euler_zyx_matrix,
    euler_zyx_rows,
    matrix_to_euler_zyx,
    newton_step,
    sun_pixels_xyz,
    sun_project,
)

NAME = "sun_ga"
SUMMARY = "Sun 2024: double refraction (perpendicular port) + elitist genetic algorithm, strategies 1/2/3"
ASSUMPTIONS = "port perpendicular to the optical axis; in-air intrinsics and distortion hold under water"
OPERATOR_PRESETS = {
    # geatpy's soea_EGA_templet for real-valued genes: tournament of 2, two-point crossover (Xovdp, XOVR 0.7),
    # breeder-GA mutation (Mutbga, Pm = 1/genes, MutShrink 0.5, Gradient 20).
    "paper": {"tournament_k": 2, "crossover_prob": 0.7, "mutation_prob": None},
    # Ours, tuned on noise-free sun2024: tournament of 8, BLX-alpha, decaying Gaussian mutation.
    "tuned": {"tournament_k": 8, "crossover_prob": 0.9, "mutation_prob": 0.2},
}
BGA_SHRINK = 0.5  # geatpy's Mutbga MutShrink default
BGA_GRADIENT = 20  # geatpy's Mutbga Gradient default: steps down to 2^-19 of the mutation range


OPTIONS = {
    "strategy": Option(3, "1: all images at once; 2: one image at a time; 3: as 2 from zhang's underwater extrinsics",
                       choices=(1, 2, 3)),
    "population": Option(100, "individuals per generation (N)", lo=4, hi=100_000),
    "generations": Option(0, "generations per run (0: the paper's 2000 for strategy 1, 500 for 2 and 3)", lo=0, hi=1_000_000),
    "seed": Option(0, "seed of the GA's random generator", lo=0),
    "operators": Option("paper", "GA operators: 'paper' (geatpy's elitist template: tournament 2, two-point crossover "
                                 "0.7, breeder-GA mutation 1/genes) or 'tuned' (ours: tournament 8, BLX-alpha 0.9, "
                                 "decaying Gaussian 0.2)", choices=tuple(OPERATOR_PRESETS)),
    "tournament_k": Option(0, "tournament size of the selection (0: the operators preset's, 2 or 8)", lo=0),
    "crossover_prob": Option(-1.0, "probability that a parent pair is crossed over (-1: the preset's, 0.7 or 0.9)",
                             lo=-1.0, hi=1.0),
    "mutation_prob": Option(-1.0, "probability that a gene is mutated (-1: the preset's, 1/genes or 0.2)", lo=-1.0, hi=1.0),
    "blx_alpha": Option(0.5, "tuned operators: BLX-alpha's alpha", lo=0.0, hi=10.0),
    "mutation_scale": Option(0.1, "tuned operators: initial mutation std as a fraction of the gene's bound width", lo=0.0, hi=10.0),
    "mutation_scale_end": Option(1e-4, "tuned operators: final mutation std fraction (geometric decay)", lo=0.0, hi=10.0),
    "bound_fraction": Option(0.5, "strategy 3: extrinsic bounds x(1 +- f) around zhang's values", lo=0.0, hi=10.0),
    "min_half_width_rad": Option(0.2, "strategy 3: smallest half-width of an angle's bounds", lo=0.0, hi=3.2),
    "min_half_width_mm": Option(50.0, "strategy 3: smallest half-width of a translation's bounds", lo=0.0),
    "translation_limit_mm": Option(0.0, "strategies 1, 2: translations in [-L, L] (the paper: 500); 0: derived from the "
                                        "in-air zhang poses, max(500, 1.25 x their largest |t| component)", lo=0.0),
    "h_min_mm": Option(1.0, "lower bound of h (d0)", lo=1e-3),
    "h_max_mm": Option(100.0, "upper bound of h (d0)", lo=1e-3),
    "t_max_mm": Option(30.0, "upper bound of the glass thickness", lo=0.0),
    "n_glass_range": Option("1.40,1.90", "bounds of n_g"),
    "n_water_range": Option("1.30,1.40", "bounds of n_w"),
    "dist_terms": Option(5, "distortion terms of the in-air zhang prior", choices=(0, 1, 2, 4, 5)),
    "final_extrinsics": Option("none", "strategies 2, 3: 'none' = the paper's protocol (each image scored with its own GA "
                                       "extrinsics and the last image's refraction); ours: re-fit each image's extrinsics "
                                       "with the final refraction fixed, 'ga' (same GA, 6 genes) or 'lsq' (least squares)",
                               choices=("none", "ga", "lsq")),
    "final_generations": Option(100, "generations of the final 'ga' extrinsics re-fit", lo=0, hi=1_000_000),
}

# A derived translation bound covers the farthest in-air board with this margin, and never shrinks
# below the paper's 500 mm.
TRANSLATION_MARGIN = 1.25
PAPER_TRANSLATION_LIMIT_MM = 500.0


def check_options(o: dict) -> None:
    """Constraints between options (each option's own range is declared above)."""
    for name in ("crossover_prob", "mutation_prob"):
        if -1.0 < o[name] < 0.0:
            raise OptionError(f"option {name}: must be in [0, 1], or -1 for the operators preset's value (got {o[name]:g})")
    k = ga_settings(o)["tournament_k"]
    if k > o["population"]:
        raise OptionError(f"option tournament_k: {k} is larger than the population ({o['population']}); "
                          "a tournament draws from the population")
    if not o["h_min_mm"] < o["h_max_mm"]:
        raise OptionError(f"options h_min_mm, h_max_mm: need h_min_mm < h_max_mm (got {o['h_min_mm']:g}, {o['h_max_mm']:g})")
    if o["mutation_scale_end"] > o["mutation_scale"]:
        raise OptionError("option mutation_scale_end: must not exceed mutation_scale (the mutation std decays from one to the other)")
    for name in ("n_glass_range", "n_water_range"):
        _range(o[name], name)


REFRACTION_CARRY_SPREAD = 0.05
_INVALID_PX2 = 1e8
FITNESS_TOL_MM = 1e-5  # Newton's tolerance on r_a in the GA's float32 fitness


# --------------------------------------------------------------------------- the GA


class GA:
    """Elitist-reservation GA (Table 2) minimising ``fitness(pop) -> (N,)`` within [lo, hi].

    ``operators`` 'paper': tournament selection, two-point crossover, breeder-GA mutation (the
    geatpy template); 'tuned': tournament selection, BLX-alpha, decaying Gaussian mutation.
    ``mutation_prob=None`` is 1 / genes (geatpy's default for Mutbga).
    """

    def __init__(self, lo, hi, *, population, generations, rng, operators="tuned", tournament_k, crossover_prob,
                 mutation_prob, blx_alpha=0.5, mutation_scale=0.1, mutation_scale_end=1e-4,
                 bga_shrink=BGA_SHRINK, bga_gradient=BGA_GRADIENT):
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        if np.any(self.hi < self.lo):
            raise MethodError(f"{NAME}: a gene has upper bound < lower bound")
        if operators not in OPERATOR_PRESETS:
            raise MethodError(f"{NAME}: operators must be one of {', '.join(OPERATOR_PRESETS)} (got {operators!r})")
        self.n, self.generations, self.rng, self.operators = population, generations, rng, operators
        self.k, self.pc, self.alpha = tournament_k, crossover_prob, blx_alpha
        self.pm = 1.0 / len(self.lo) if mutation_prob is None else mutation_prob
        self.s0, self.s1 = mutation_scale, mutation_scale_end
        self.bga_shrink, self.bga_gradient = bga_shrink, bga_gradient

    def _select(self, finite: np.ndarray, pop: np.ndarray, m: int) -> np.ndarray:
        cand = self.rng.integers(0, len(pop), size=(m, self.k))
        if self.k == 2:  # argmin of two, cheaper (finite holds no NaN; a tie keeps the first, as argmin)
            a, b = cand[:, 0], cand[:, 1]
            return pop[np.where(finite[b] < finite[a], b, a)]
        return pop[cand[np.arange(m), np.argmin(finite[cand], axis=1)]]

    def _blx(self, parents: np.ndarray) -> np.ndarray:
        rng, children = self.rng, parents.copy()
        pairs = len(parents) // 2
        a, b = parents[0 : 2 * pairs : 2], parents[1 : 2 * pairs : 2]
        do = rng.random(pairs) < self.pc
        lo_ab, hi_ab = np.minimum(a, b), np.maximum(a, b)
        span = hi_ab - lo_ab
        u1 = rng.uniform(lo_ab - self.alpha * span, hi_ab + self.alpha * span)
        u2 = rng.uniform(lo_ab - self.alpha * span, hi_ab + self.alpha * span)
        children[0 : 2 * pairs : 2] = np.where(do[:, None], u1, a)
        children[1 : 2 * pairs : 2] = np.where(do[:, None], u2, b)
        return children

    def _two_point(self, parents: np.ndarray) -> np.ndarray:
        """Xovdp: row i pairs with row i + m/2 (geatpy pairs the halves); with probability pc the pair
        swaps the genes between two cut points. An odd last row passes unchanged."""
        rng, children = self.rng, parents.copy()
        half = len(parents) // 2
        genes = parents.shape[1]
        a, b = parents[:half], parents[half : 2 * half]
        cuts = rng.integers(0, genes + 1, size=(half, 2))
        col = np.arange(genes)
        swap = (col >= np.minimum(cuts[:, :1], cuts[:, 1:])) & (col < np.maximum(cuts[:, :1], cuts[:, 1:]))
        swap &= (rng.random(half) < self.pc)[:, None]
        np.copyto(children[:half], b, where=swap)  # children start as the parents: only the swapped genes change
        np.copyto(children[half : 2 * half], a, where=swap)
        return children

    def _bga_mutation(self, children: np.ndarray) -> np.ndarray:
        """Breeder-GA mutation: x + s * (0.5 * shrink * width) * sum_i alpha_i 2^-i, s = +-1, alpha_i ~ B(1/m)."""
        rng, m = self.rng, self.bga_gradient
        mask = rng.random(children.shape) < self.pm
        sign = np.where(rng.random(children.shape) < 0.5, -1.0, 1.0)
        alpha = rng.random(children.shape + (m,)) < 1.0 / m
        # sum_i alpha_i 2^-i as a dot product of the bits as bytes (cheaper than a bool matmul); exact
        # either way: at most m distinct powers of two, m < 53.
        delta = np.dot(alpha.view(np.uint8).reshape(-1, m), 2.0 ** -np.arange(m)).reshape(children.shape)
        return children + mask * sign * delta * (0.5 * self.bga_shrink * (self.hi - self.lo))

    def run(self, fitness, init: np.ndarray):
        """(best individual, its fitness, {"best": [...], "mean": [...]} per generation)."""
        return drive(self.steps(init), fitness)

    def steps(self, init: np.ndarray):
        """:meth:`run` as a generator: yields each population to score, takes its fitness back
        (``send``) and returns what run returns, so several GAs can be scored together (lockstep)."""
        rng, lo, hi = self.rng, self.lo, self.hi
        pop = np.clip(init, lo, hi)
        width = hi - lo
        best_hist, mean_hist = [], []
        f = yield pop
        decay = (self.s1 / self.s0) ** (1.0 / max(self.generations - 1, 1)) if self.s0 > 0 else 1.0
        for g in range(self.generations):
            finite = np.where(np.isfinite(f), f, np.inf)
            ib = int(np.argmin(finite))
            best, best_f = pop[ib].copy(), finite[ib]
            best_hist.append(float(best_f))
            ok = np.isfinite(finite)
            mean_hist.append(float(np.mean(finite[ok])) if ok.any() else float("inf"))
            parents = self._select(finite, pop, self.n - 1)
            if self.operators == "paper":
                children = self._bga_mutation(self._two_point(parents))
            else:
                children = self._blx(parents)
                mask = rng.random(children.shape) < self.pm
                children = children + mask * rng.normal(0.0, 1.0, children.shape) * (self.s0 * decay**g * width)
            children = np.clip(children, lo, hi)
            # Elitism: the best individual at the first position.
            pop = np.concatenate([best[None], children])
            f = yield pop
        finite = np.where(np.isfinite(f), f, np.inf)
        ib = int(np.argmin(finite))
        return pop[ib].copy(), float(finite[ib]), {"best": best_hist, "mean": mean_hist}


def drive(steps, score_one):
    """Run a generator that yields requests and takes their answers back, with ``score_one(request)``;
    its return value."""
    try:
        request = next(steps)
        while True:
            request = steps.send(score_one(request))
    except StopIteration as stop:
        return stop.value


def _scored(fitness, populations, extend=None):
    """A GA's populations (:meth:`GA.steps`) as (fitness, population) requests, each population
    passed through ``extend`` first; returns what the GA returns."""
    try:
        pop = next(populations)
        while True:
            pop = populations.send((yield (fitness, pop if extend is None else extend(pop))))
    except StopIteration as stop:
        return stop.value


def score_requests(requests: list) -> list[np.ndarray]:
    """The fitness of each (fitness, population) request; the compiled fitnesses in one set of kernels
    (sun_ga_kernel.score: each gets what it gets scored alone, bit for bit)."""
    out: list = [None] * len(requests)
    jit = [i for i, (f, _) in enumerate(requests) if isinstance(f, sun_ga_kernel.Problem)]
    if jit:
        for i, v in zip(jit, sun_ga_kernel.score([requests[i] for i in jit])):
            out[i] = v
    for i, (f, pop) in enumerate(requests):
        if out[i] is None:
            out[i] = f(pop)
    return out


def ga_settings(o: dict) -> dict:
    """The operator preset with the options that override it (-1 / 0: the preset's value)."""
    preset = OPERATOR_PRESETS[o["operators"]]
    return {
        "operators": o["operators"],
        "tournament_k": o["tournament_k"] or preset["tournament_k"],
        "crossover_prob": preset["crossover_prob"] if o["crossover_prob"] < 0 else o["crossover_prob"],
        "mutation_prob": preset["mutation_prob"] if o["mutation_prob"] < 0 else o["mutation_prob"],
        "blx_alpha": o["blx_alpha"], "mutation_scale": o["mutation_scale"], "mutation_scale_end": o["mutation_scale_end"],
    }


def _ga_from(opts, lo, hi, generations, rng) -> GA:
    return GA(lo, hi, population=opts["population"], generations=generations, rng=rng, **ga_settings(opts))


def _range(text: str, name: str) -> tuple[float, float]:
    """'low,high' of a refractive index's bounds: finite, 1 <= low < high."""
    try:
        a, b = (float(v) for v in str(text).split(","))
    except ValueError:
        raise OptionError(f"option {name}={text!r}: expected 'low,high', e.g. 1.40,1.90") from None
    if not (np.isfinite(a) and np.isfinite(b) and 1.0 <= a < b):
        raise OptionError(f"option {name}={text!r}: need finite indices with 1 <= low < high")
    return a, b


def _fitness_fn(views_pts: list[np.ndarray], views_uv: list[np.ndarray], K, dist, n_views_in_genes: int,
                backend: str | None = None):
    """Eq. 23 for a population: genes = [6 per view..., h, t, n_g, n_w].

    ``backend``: 'numpy' (below) or 'drjit' (sun_ga_kernel: the same arithmetic compiled, the same
    numbers bit for bit); default sun_ga_kernel.backend().
    """
    P = np.stack(views_pts)  # (V, N, 3)
    UV = np.stack(views_uv)  # (V, N, 2)
    if np.any(P[..., 2] != 0):
        raise MethodError(f"{NAME}: board points must be planar (z = 0)")
    if (backend or sun_ga_kernel.backend()) == "drjit":
        return sun_ga_kernel.fitness_fn(P, UV, K, dist, n_views_in_genes, euler=euler_zyx_rows, newton_step=newton_step,
                                        pixels=distorted_pixels,
                                        invalid_px2=_INVALID_PX2, iters=NEWTON_ITERS, tol_mm=FITNESS_TOL_MM)

    # The population is scored in float32 (half the memory traffic, ~2x faster; 1e-4 px resolution,
    # far below what the GA reaches); the final calibration is evaluated in float64.
    f32 = np.float32
    Px, Py = P[None, ..., 0].astype(f32), P[None, ..., 1].astype(f32)
    U, Vv = UV[None, ..., 0].astype(f32), UV[None, ..., 1].astype(f32)
    K32 = K.astype(f32)
    dist32 = np.asarray(dist, f32)

    def fitness(pop: np.ndarray) -> np.ndarray:
        V = n_views_in_genes
        pop = pop.astype(f32)
        ext = pop[:, : 6 * V].reshape(len(pop), V, 6)
        h, t, n_g, n_w = (pop[:, 6 * V + i][:, None, None] for i in range(4))
        R = euler_zyx_matrix(ext[..., 0], ext[..., 1], ext[..., 2])[..., None]  # (M, V, 3, 3, 1)
        tr = ext[..., 3:6, None]  # (M, V, 3, 1)
        x_w = R[:, :, 0, 0] * Px + R[:, :, 0, 1] * Py + tr[:, :, 0]
        y_w = R[:, :, 1, 0] * Px + R[:, :, 1, 1] * Py + tr[:, :, 1]
        z = R[:, :, 2, 0] * Px + R[:, :, 2, 1] * Py + tr[:, :, 2]
        with np.errstate(all="ignore"):
            u, v = sun_pixels_xyz(x_w, y_w, z, h, t, n_g, n_w, K32, dist32, tol_mm=FITNESS_TOL_MM, strict=False)
            du, dv = u - U, v - Vv
            e2 = du * du + dv * dv
            # A corner the model cannot image (not beyond the glass, z <= t + h) counts (1e4 px)^2 plus a
            # penalty growing with its depth violation, so a population that starts infeasible (strategy 1's
            # random poses) can climb out instead of seeing a flat landscape.
            violation = (t + h + 1.0) - z
            invalid = (violation > 0) | ~np.isfinite(e2)
            e2 = np.where(invalid, _INVALID_PX2 + 1e3 * np.maximum(violation, 0.0) ** 2, e2)
        return e2.mean(axis=(1, 2), dtype=np.float64)

    return fitness


def _image_residuals(ext6, refraction, pts, uv, K, dist) -> np.ndarray:
    """e = detected - predicted (N, 2, px) of one image with its extrinsics and the given refraction parameters."""
    R = euler_zyx_matrix(*ext6[:3])
    return uv - sun_project(pts @ R.T + ext6[3:], *refraction, K, dist)


def _image_error(ext6, refraction, pts, uv, K, dist) -> float:
    """Mean |e| (px) of one image with its extrinsics and the given refraction parameters."""
    return float(np.linalg.norm(_image_residuals(ext6, refraction, pts, uv, K, dist), axis=1).mean())


def _image_error_or_none(ext6, refraction, pts, uv, K, dist) -> float | None:
    """_image_error, or None where that image's own refraction cannot map one of its corners (a short run)."""
    try:
        return _image_error(ext6, refraction, pts, uv, K, dist)
    except ModelError:
        return None


def own_fit_residuals(c: Calibration, obs) -> dict[int, np.ndarray]:
    """{image: e (N, 2, px)} under the own-fit reading of Sun's protocol: each image with the extrinsics
    AND the refraction parameters its own GA run ended with (strategies 2, 3; strategy 1 fits one set
    for all images, so it is the carried reading's). Empty for a run that did not converge."""
    if not c.converged:
        return {}
    obs = load_observations(obs)
    camera = c.cameras[0]
    own = {int(k): v for k, v in c.extra.get("per_image_refraction_at_own_fit", {}).items()}
    p = camera.port
    final = (p.d0_mm, p.t_mm, p.n_glass, p.n_water)
    pts = obs.board.points()
    out = {}
    for k, v in enumerate(c.views["water"]):
        if camera.name in v and obs.views("water")[k].get(camera.name) is not None:
            R, t = v[camera.name]
            ext6 = np.concatenate([matrix_to_euler_zyx(np.asarray(R, float)), np.asarray(t, float)])
            try:
                out[k] = _image_residuals(ext6, own.get(k, final), pts, obs.views("water")[k][camera.name], camera.K, camera.dist)
            except ModelError:  # its own refraction cannot map a corner: scored as unmappable, like the harness does
                out[k] = np.full((len(pts), 2), np.nan)
    return out


PROTOCOLS = {
    "none": "paper (carried reading): each image scored with its own GA extrinsics and the final (last image's) refraction "
            "parameters; the own-fit reading (each image with its own run's refraction too) is in "
            "extra.per_image_reprojection_px_own_fit",
    "ga": "refit (ours): each image's extrinsics re-fitted by the GA with the final refraction parameters fixed",
    "lsq": "refit (ours): each image's extrinsics re-fitted by least squares with the final refraction parameters fixed",
}


def translation_limit(obs: Observations, cam: str, o: dict, air_poses: dict) -> tuple[float, str]:
    """(L, how it was chosen) of strategies 1 and 2's translation bounds [-L, L] (mm)."""
    if o["translation_limit_mm"] > 0:
        return float(o["translation_limit_mm"]), "option translation_limit_mm"
    largest = max(float(np.abs(t).max()) for _, t in air_poses.values())
    L = max(PAPER_TRANSLATION_LIMIT_MM, TRANSLATION_MARGIN * largest)
    return L, (f"derived: max({PAPER_TRANSLATION_LIMIT_MM:g}, {TRANSLATION_MARGIN:g} x {largest:.1f} mm, the largest |t| "
               "component of the in-air zhang board poses)")


def lsq_extrinsics(camera: CameraModel, obs: Observations, poses: dict) -> dict:
    """final_extrinsics 'lsq': {image: Euler extrinsics (psi, theta, phi, t)} of each water image's pose
    re-fitted by least squares from ``poses[image] = (R, t)`` with ``camera`` (its refraction) fixed."""
    pts = obs.board.points()
    out = {}
    for k, (R0, t0) in poses.items():
        R, tv = estimate_rig_pose([camera], {camera.name: obs.views("water")[k][camera.name]}, pts, "water", init=(R0, t0))[camera.name]
        out[k] = np.concatenate([matrix_to_euler_zyx(R), tv])
    return out


def per_image_errors(camera: CameraModel, obs: Observations, ext: dict) -> dict[int, float]:
    """Sun's per-image error (mean |e|, px; Tables 3, 4, 6) of each water image with its extrinsics ``ext``."""
    p = camera.port
    return {int(k): _image_error(e, (p.d0_mm, p.t_mm, p.n_glass, p.n_water), obs.board.points(),
                                 obs.views("water")[k][camera.name], camera.K, camera.dist) for k, e in ext.items()}


def refit_per_image(c: Calibration, obs) -> dict[int, float]:
    """The per-image errors the same run would report with ``final_extrinsics=lsq``, without rerunning its
    GA: each image's pose re-fitted with the run's refraction fixed (the paper tables' 'S3 re-fit')."""
    if not c.converged:
        return {}
    obs = load_observations(obs)
    camera = c.cameras[0]
    poses = {k: v[camera.name] for k, v in enumerate(c.views["water"]) if camera.name in v}
    return per_image_errors(camera, obs, lsq_extrinsics(camera, obs, poses))


def request_work(request) -> float:
    """A request's share of a batched scoring call: its corners x individuals (the kernels' lanes)."""
    fitness, pop = request
    return float(len(pop) * getattr(fitness, "V", 1) * getattr(fitness, "N", 1))


def request_count(obs: Observations, o: dict) -> int:
    """How many populations _calibrate yields to be scored (a lockstep's progress): each GA yields
    its first population and one per generation; strategies 2 and 3 run one GA per image, and the
    final 'ga' extrinsics one more per image."""
    strategy = o["strategy"]
    generations = o["generations"] or (2000 if strategy == 1 else 500)
    if strategy == 1:
        return generations + 1
    images = len(obs.require_views("water", obs.camera_names[0], 1, NAME))
    count = images * (generations + 1)
    if o["final_extrinsics"] == "ga":
        count += images * (o["final_generations"] + 1)
    return count


@method_entry(NAME, OPTIONS, check=check_options, score=score_requests, context=sun_ga_kernel.one_thread,
              work=request_work, requests=request_count)
def calibrate(obs: Observations, **o):
    # A generator (its GA populations are scored by score_requests): calibrate.lockstep runs several
    # calibrations together, their populations scored in one batch per generation.
    return (yield from _calibrate(obs, o))


def _calibrate(obs: Observations, o: dict):
    """The calibration, as a generator of (fitness, population) requests (see calibrate)."""
    strategy = o["strategy"]
    obs.require_full_views(NAME)  # Sun's per-image errors and fitness are over each image's full grid
    if len(obs.cameras) != 1:
        raise MethodError(f"{NAME}: Sun's method calibrates one camera; these observations have {len(obs.cameras)} "
                          f"({', '.join(obs.camera_names)}): calibrate one of them (uwbench calibrate --camera NAME)")
    generations = o["generations"] or (2000 if strategy == 1 else 500)
    cam = obs.camera_names[0]
    K, dist, air_poses, _, _ = zhang.calibrate_camera(obs, "air", cam, dist_terms=o["dist_terms"], method=NAME)
    # The images in the order given: the paper processes its ten images in capture order (its Table 5).
    idx = obs.require_views("water", cam, 1, NAME)
    pts = obs.board.points()
    uv = {k: obs.views("water")[k][cam] for k in idx}
    ng_lo, ng_hi = _range(o["n_glass_range"], "n_glass_range")
    nw_lo, nw_hi = _range(o["n_water_range"], "n_water_range")
    ref_lo = np.array([o["h_min_mm"], 0.0, ng_lo, nw_lo])
    ref_hi = np.array([o["h_max_mm"], o["t_max_mm"], ng_hi, nw_hi])
    L, L_source = translation_limit(obs, cam, o, air_poses)
    free_lo = np.array([-np.pi] * 3 + [-L] * 3)
    free_hi = np.array([np.pi] * 3 + [L] * 3)
    rng = np.random.default_rng(o["seed"])
    N = o["population"]
    settings = ga_settings(o)
    # The paper's operators seed the prior knowledge as one individual (geatpy's prophet population);
    # the tuned set also spreads the carried refraction genes over the whole first population.
    spread_carry = o["operators"] == "tuned"
    history, per_image_at_fit, refraction_at_fit = [], [], {}

    if strategy == 3:
        # Zhang on the underwater images, refraction ignored (the paper's Table 5).
        _, _, zposes, _, _ = zhang.calibrate_camera(obs, "water", cam, dist_terms=o["dist_terms"], method=NAME)
        zhang_ext = {k: np.concatenate([matrix_to_euler_zyx(R), t]) for k, (R, t) in zposes.items()}

    def bounds_for(k):
        if strategy != 3:
            return free_lo, free_hi
        v = zhang_ext[k]
        half = np.abs(v) * o["bound_fraction"]
        half = np.maximum(half, np.r_[[o["min_half_width_rad"]] * 3, [o["min_half_width_mm"]] * 3])
        return v - half, v + half

    ext = {}
    if strategy == 1:
        lo = np.concatenate([free_lo] * len(idx) + [ref_lo])
        hi = np.concatenate([free_hi] * len(idx) + [ref_hi])
        init = rng.uniform(lo, hi, size=(N, len(lo)))
        fit = _fitness_fn([pts] * len(idx), [uv[k] for k in idx], K, dist, len(idx))
        best, best_f, hist = yield from _scored(fit, _ga_from(o, lo, hi, generations, rng).steps(init))
        for i, k in enumerate(idx):
            ext[k] = best[6 * i : 6 * i + 6]
        refraction = best[-4:]
        history.append({"images": [int(k) for k in idx], **hist})
    else:
        refraction = None
        for k in idx:
            e_lo, e_hi = bounds_for(k)
            lo, hi = np.r_[e_lo, ref_lo], np.r_[e_hi, ref_hi]
            init = rng.uniform(lo, hi, size=(N, len(lo)))
            if strategy == 3:
                init[0, :6] = zhang_ext[k]
            if refraction is not None:
                if spread_carry:
                    spread = REFRACTION_CARRY_SPREAD * (ref_hi - ref_lo)
                    init[:, 6:] = refraction + rng.normal(0.0, 1.0, (N, 4)) * spread
                init[0, 6:] = refraction
            fit = _fitness_fn([pts], [uv[k]], K, dist, 1)
            best, best_f, hist = yield from _scored(fit, _ga_from(o, lo, hi, generations, rng).steps(init))
            ext[k] = best[:6]
            refraction = best[6:]
            refraction_at_fit[int(k)] = [float(v) for v in refraction]
            per_image_at_fit.append(float(np.sqrt(best_f)))
            history.append({"images": [int(k)], **hist})

    ext_at_fit = {k: ext[k].copy() for k in idx}
    h, t, n_g, n_w = (float(v) for v in refraction)
    port = Port((0.0, 0.0, 1.0), h, t, obs.priors["n_air"], n_g, n_w)
    camera = CameraModel(cam, obs.image_size(cam), K, dist, port)
    as_fit = per_image_errors(camera, obs, ext)
    mode = o["final_extrinsics"] if strategy != 1 else "none"
    if mode == "ga":
        for k in idx:
            lo, hi = bounds_for(k)
            init = rng.uniform(lo, hi, size=(N, 6))
            init[0] = ext[k]
            fit6 = _fitness_fn([pts], [uv[k]], K, dist, 1)
            ga = _ga_from(o, lo, hi, o["final_generations"], rng)
            fixed = np.broadcast_to(refraction, (N, 4))
            best, _, hist = yield from _scored(fit6, ga.steps(init), lambda pop: np.concatenate([pop, fixed[: len(pop)]], axis=1))  # noqa: B023 - called within this iteration
            ext[k] = best
            history.append({"images": [int(k)], "final_extrinsics": True, **hist})
    elif mode == "lsq":
        ext = lsq_extrinsics(camera, obs, {k: (euler_zyx_matrix(*ext[k][:3]), ext[k][3:]) for k in idx})
    views = [{} for _ in obs.views("water")]
    for k in idx:
        views[k][cam] = (euler_zyx_matrix(*ext[k][:3]), ext[k][3:].copy())
    per_image = per_image_errors(camera, obs, ext)
    extra = {
        "strategy": strategy,
        "generations": generations,
        "protocol": PROTOCOLS[mode],
        "ga": {**settings, "mutation_prob": settings["mutation_prob"] or "1/genes", "population": N, "seed": o["seed"]},
        "image_order": "as given (the paper processes its images in capture order)",
        "translation_bounds_mm": {"limit": L if strategy != 3 else None,
                                  "source": L_source if strategy != 3 else "strategy 3: zhang's underwater t x (1 +- bound_fraction)"},
        "sun_parameters": {"h_mm": h, "t_mm": t, "n_g": n_g, "n_w": n_w},
        "per_image_reprojection_px": per_image,
        "per_image_reprojection_px_as_fit": as_fit,
        "per_image_tz_mm": {int(k): float(ext[k][5]) for k in idx},
        "final_extrinsics": mode,
        "per_image_rms_at_own_fit_px": per_image_at_fit,
        # The own-fit reading of Sun's per-image tables: each image at the end of its own GA run.
        "per_image_refraction_at_own_fit": refraction_at_fit,
        "per_image_reprojection_px_own_fit": {int(k): _image_error_or_none(ext_at_fit[k], refraction_at_fit.get(int(k), refraction),
                                                                           pts, uv[k], K, dist) for k in idx},
        "fitness_history": history,
        "fitness": "Eq. 23: mean over corners of du^2 + dv^2 (px^2)",
        "fitness_backend": sun_ga_kernel.backend(),  # drjit or numpy: the same numbers bit for bit
        "euler": "R = Rz(psi) Ry(theta) Rx(phi) (Eq. 2 as meant)",
    }
    return Calibration(NAME, {}, [camera], {"water": views}, extra=extra)
