"""sun_ga's fitness (Eq. 23) compiled by drjit: the same float32 arithmetic as the numpy one, bit for bit.

``sun_ga._fitness_fn`` scores a population with about 140 numpy operations on arrays of
individuals x corners (5-90k float32 entries), so the GA spends its time in numpy's per-call
overhead and in memory traffic. Here drjit's LLVM backend fuses the same operations into
machine code: one kernel up to Newton's first check, one after it (drjit caches the compiled
kernels, so a generation only traces them again; ``drjit.freeze`` was measured slower here).

It returns the numpy fitness bit for bit (tests/test_sun_ga.py compares the two on feasible and
infeasible populations), so every sun_ga result is the same with either:
- every operation is an IEEE float32 add, subtract, multiply, divide, square root, compare or
  select, written in numpy's order (no fused multiply-add, no reassociation; LLVM keeps both
  without fast-math flags);
- the rotations' sines and cosines and the float64 mean over the corners stay in numpy;
- the Newton step and the distortion to pixels are sun_model.newton_step and sun_model.distorted_pixels,
  run on drjit arrays (one function each for both);
- Newton's loop on Eq. 10 keeps numpy's rule: every corner steps until no corner is pending.
  A kernel takes a few steps, keeps each step's result and a bit mask of the corners still pending
  after it; the host picks the first step after which none is (or runs more steps from the last, up
  to ``iters``): exactly the step at which numpy's loop breaks. The first kernel takes as many steps
  as the previous generation needed (Newton's steps cost as much in a kernel as in numpy; only the
  per-operation overhead is saved, so steps past the break are not free).

Only element-wise operations run in drjit, so the vector width and the thread count do not change
a bit. ``backend()`` picks it when drjit's LLVM backend is there with the libLLVM this project is
tested with; else, or with UWBENCH_SUN_FITNESS=numpy, sun_ga scores with numpy (same results, slower).
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading

import numpy as np

from uwbench.core.errors import DataError, RunError

FIRST_NEWTON_STEPS = 4  # Newton from the paraxial start takes 3-5 steps in most generations
MAX_FIRST_NEWTON_STEPS = 8  # a generation that ran to ``iters`` (a corner that never converges) does not set the next one's
MORE_NEWTON_STEPS = 2  # the steps of each further kernel when a generation needs more
MIN_LLVM_MAJOR = 19  # drjit 1.5 aborts on libLLVM 15's first kernel; 19 is what the README installs
_ENV = "UWBENCH_SUN_FITNESS"


@functools.cache
def _llvm_ready() -> bool:
    try:
        import drjit as dr
    except ImportError:
        return False
    if not dr.has_backend(dr.JitBackend.LLVM):
        return False
    return tuple(dr.detail.llvm_version())[:1] >= (MIN_LLVM_MAJOR,)


def backend() -> str:
    """'drjit' or 'numpy': the fitness sun_ga uses (UWBENCH_SUN_FITNESS overrides; 'drjit' needs the backend)."""
    choice = os.environ.get(_ENV, "").strip().lower()
    if choice not in ("", "numpy", "drjit"):
        raise DataError(f"{_ENV}={choice!r}: must be 'numpy' or 'drjit' (or unset: drjit when its LLVM backend is there)")
    if choice == "numpy":
        return "numpy"
    if _llvm_ready():
        return "drjit"
    if choice == "drjit":
        raise RunError(f"{_ENV}=drjit: drjit's LLVM backend is not available (needs libLLVM >= {MIN_LLVM_MAJOR}); "
                           "install libllvm19 or unset it")
    return "numpy"


# Threads (by name prefix) that never launch drjit kernels: tqdm's monitor (started by the first progress
# bar, even a disabled one) and Dask's offload thread (it unpickles large messages for a client, and
# outlives the client's cluster) would otherwise keep every in-process run (--workers 1, or a process's
# runs after its cluster closed: `uwbench bench sweep`'s 1-worker baselines) on the whole pool.
_NON_KERNEL_THREADS = ("tqdm_monitor", "Dask-Offload")


def _sole_drjit_thread() -> bool:
    """True when no other thread of this process can be launching drjit kernels: the only thread (tqdm's
    monitor aside), or the task thread of a one-thread Dask worker (uwbench's workers; the others are Dask's own)."""
    me = threading.current_thread()
    if all(t is me or t.name.startswith(_NON_KERNEL_THREADS) for t in threading.enumerate()):
        return True
    try:
        from distributed import get_worker

        return get_worker().state.nthreads == 1
    except (ImportError, ValueError, AttributeError):  # not in a worker (ValueError), or another distributed
        return False


@contextlib.contextmanager
def one_thread():
    """drjit's LLVM thread pool at one thread inside the block (restored after), when the kernels are used.

    The fitness kernels are a few thousand corners each. On the pool's threads they cost about twice
    the CPU time of one thread (measured on 2 cores), and uwbench runs one worker per core already.
    The pool's size is the process's, so it changes only where no other thread can be rendering
    (paper's background renders share the main process): elsewhere the pool stays as it is, with the
    same results. Set per GA run, not per generation (a change of the pool's size costs about 40 us).
    """
    if backend() != "drjit" or not _sole_drjit_thread():
        yield
        return
    import drjit as dr

    before = dr.thread_count()
    dr.set_thread_count(1)
    try:
        yield
    finally:
        dr.set_thread_count(before)


def _newton(r_a, r_w, water, h, t, n_g, n_w, tol, wet, n_steps: int, step_fn):
    """``n_steps`` of sun_ga's Newton step (``step_fn``, with drjit's sqrt): each step's root and step,
    and a mask whose bit j says the corner is still pending after step j + 1."""
    import drjit as dr
    from drjit.llvm import UInt32

    # solve_r_a's coefficients, in its order.
    ng2h2, nw2h2 = n_g * n_g * h * h, n_w * n_w * h * h
    cg, cw = n_g * n_g - 1, n_w * n_w - 1
    roots, steps, pending = [], [], UInt32(0)
    for j in range(n_steps):
        r_a, step = step_fn(r_a, r_w, water, t, ng2h2, nw2h2, cg, cw, sqrt=dr.sqrt)
        pending = pending | dr.select((dr.abs(step) > tol) & wet, UInt32(1 << j), UInt32(0))
        roots.append(r_a)
        steps.append(step)
    return roots, steps, pending


def _start(genes, board_x, board_y, tol_mm, eps8, n_steps: int, step_fn):
    """_fitness_fn's board -> camera transform, solve_r_a's paraxial start and its first ``n_steps``."""
    import drjit as dr

    r00, r01, r10, r11, r20, r21, t0, t1, t2, h, t, n_g, n_w = genes
    x_w = r00 * board_x + r01 * board_y + t0
    y_w = r10 * board_x + r11 * board_y + t1
    z = r20 * board_x + r21 * board_y + t2
    r_w = dr.sqrt(x_w * x_w + y_w * y_w)
    water = z - t - h
    r_a = r_w / (1 + t / (n_g * h) + water / (n_w * h))
    tol = tol_mm + eps8 * dr.abs(r_w)
    wet = water > 0
    state = (x_w, y_w, z, r_w, water, h, t, n_g, n_w, tol, wet)
    return state, *_newton(r_a, r_w, water, h, t, n_g, n_w, tol, wet, n_steps, step_fn)


def _finish(state, r_a, step, u_obs, v_obs, intrinsics, invalid_px2, pixels_fn):
    """sun_pixels_xyz after Newton (strict=False; ``pixels_fn`` its distortion and pixels) and
    _fitness_fn's squared error with its penalty."""
    import drjit as dr

    x_w, y_w, z, r_w, water, h, t, n_g, n_w, tol, wet = state
    bad = ~(dr.abs(step) <= tol) | ~wet
    r_a = dr.select(bad, dr.nan, r_a)
    on_axis = r_w == 0
    ratio = dr.select(on_axis, 1.0 / z, r_a / (dr.select(on_axis, 1.0, r_w) * h))
    u, v = pixels_fn(x_w * ratio, y_w * ratio, intrinsics)
    du, dv = u - u_obs, v - v_obs
    e2 = du * du + dv * dv
    violation = (t + h + 1.0) - z
    invalid = (violation > 0) | ~dr.isfinite(e2)
    excess = dr.maximum(violation, 0.0)
    return dr.select(invalid, invalid_px2 + 1e3 * (excess * excess), e2)


class Problem:
    """One fitness (Eq. 23 on given views): its board and observed corners in float32, its
    intrinsics, and sun_ga's functions. :func:`score` scores populations of several at once."""

    def __init__(self, P: np.ndarray, UV: np.ndarray, K: np.ndarray, dist, n_views_in_genes: int, *, euler, newton_step,
                 pixels, invalid_px2: float, iters: int, tol_mm: float):
        f32 = np.float32
        self.V, self.N = P.shape[:2]
        self.n_views_in_genes = n_views_in_genes
        self.rows = [np.ascontiguousarray(a.astype(f32).reshape(self.V * self.N)) for a in (P[..., 0], P[..., 1], UV[..., 0], UV[..., 1])]
        K32, d32 = K.astype(f32), np.asarray(dist, f32)
        self.intrinsics = tuple(float(v) for v in (K32[0, 0], K32[0, 1], K32[0, 2], K32[1, 1], K32[1, 2], *d32))
        self.euler, self.newton_step, self.pixels = euler, newton_step, pixels
        self.constants = (float(f32(tol_mm)), float(f32(invalid_px2)), int(iters))

    def genes(self, pop: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Write into ``out`` (13, M x V x N) float32, a slice of the batch's rows, each individual's
        rotation entries, translation and refraction genes repeated over its view's corners (the
        kernels then read their inputs without gathers, which cost more than this copy); a broadcast
        copy, which costs less than np.repeat and the batch's concatenation after it."""
        f32 = np.float32
        M, Vg = len(pop), self.n_views_in_genes
        pop = pop.astype(f32)
        ext = pop[:, : 6 * Vg].reshape(M, Vg, 6)
        per_view = np.empty((13, M, Vg), f32)
        per_view[0:6] = self.euler(ext[..., 0], ext[..., 1], ext[..., 2])  # R's first two columns, numpy's float32 sin, cos
        per_view[6:9] = ext[..., 3:6].transpose(2, 0, 1)
        per_view[9:13] = pop[:, 6 * Vg : 6 * Vg + 4].T[:, :, None]
        blocks = out.view()
        blocks.shape = (13, M * Vg, self.N)  # a view of out (raises rather than copy)
        blocks[...] = per_view.reshape(13, M * Vg, 1)
        return out

    def __call__(self, pop: np.ndarray) -> np.ndarray:
        return score([(self, pop)])[0]


class _Batch:
    """The kernel inputs of one list of (problem, population size): corners and intrinsics per lane."""

    def __init__(self, key):
        import drjit as dr
        from drjit.llvm import Float

        problems = [p for p, _ in key]
        self.lanes = [M * p.V * p.N for p, M in key]
        self.starts = np.cumsum([0] + self.lanes[:-1])
        self.corners = [Float(np.concatenate([np.tile(p.rows[i], M) for p, M in key])) for i in range(4)]
        first = problems[0]
        if any(p.intrinsics != first.intrinsics for p in problems):
            # Per-lane values: the same float32 operands as the scalars, so the same results.
            self.intrinsics = [Float(np.repeat(np.array([p.intrinsics[i] for p in problems], np.float32), self.lanes))
                               for i in range(len(first.intrinsics))]
        else:
            self.intrinsics = [dr.opaque(Float, v) for v in first.intrinsics]
        tol_mm, invalid_px2, _ = first.constants
        self.tol_mm, self.invalid = dr.opaque(Float, tol_mm), dr.opaque(Float, invalid_px2)
        self.eps8 = dr.opaque(Float, float(8 * np.finfo(np.float32).eps))
        self.last_steps = FIRST_NEWTON_STEPS  # Newton steps the last call took


@functools.lru_cache(maxsize=4)
def _batch(key) -> _Batch:
    """The batch of ``key`` (a tuple of (problem, population size); problems hash by identity, and the
    cache holds them): a run's batch repeats for every generation of an image."""
    return _Batch(key)


def score(requests: list) -> list[np.ndarray]:
    """Eq. 23 of each (problem, population) in ``requests``, in one set of kernels: a list of (M,) float64.

    Each population's fitness is bit for bit what it gets scored alone: every lane's arithmetic is
    its own, and Newton's step count follows each population's rule (below), not the batch's.
    """
    import drjit as dr
    from drjit.llvm import Float, UInt32

    problems = [p for p, _ in requests]
    first = problems[0]
    if any(p.constants != first.constants or p.newton_step is not first.newton_step or p.pixels is not first.pixels
           for p in problems):
        raise ValueError("sun_ga_kernel.score: the problems of one batch must share their constants and functions")
    b = _batch(tuple((p, len(pop)) for p, pop in requests))
    # drjit maps these rows without copying and keeps genes_np alive until its kernels have run.
    genes_np = np.empty((13, sum(b.lanes)), np.float32)
    for (p, pop), s, n in zip(requests, b.starts, b.lanes):
        p.genes(pop, genes_np[:, s : s + n])
    board_x, board_y, u_obs, v_obs = b.corners
    _, _, iters = first.constants
    # Newton. Each population takes the root of the first step after which none of its corners is
    # pending (or of step ``iters``): exactly where numpy's loop over that population alone breaks.
    # The first kernel takes as many steps as most populations needed last time; the populations
    # still pending after it go on alone (their lanes gathered), MORE_NEWTON_STEPS per kernel, so a
    # slow population does not make the whole batch take its steps.
    first_steps = min(b.last_steps, iters)
    state, roots, steps, pending = _start([Float(g) for g in genes_np], board_x, board_y, b.tol_mm, b.eps8, first_steps,
                                          first.newton_step)
    # One kernel; the host then reads the mask. The state (board -> camera transform, r_w, ...) is not
    # stored: the last kernel recomputes it from the genes, the same arithmetic, so the same bits.
    # Storing it cost seven arrays' writes and reads (measured: 10 populations in lockstep, 3 % less
    # CPU alone and 7 % less with a second worker beside it, whose memory traffic it shares).
    dr.eval(roots, steps, pending)
    x_w, y_w, z, r_w, water, h, t, n_g, n_w, tol, wet = state
    live = list(range(len(requests)))  # the populations still pending, in lane order
    starts = list(b.starts)  # their first lanes in the current round's arrays
    picked: dict[int, tuple] = {}  # population -> (root, step, its first lane in them, step count)
    done, rest = 0, None  # rest: (r_w, water, h, t, n_g, n_w, tol, wet) of the live lanes when gathered
    while True:
        pend = pending.numpy()
        masks = np.bitwise_or.reduceat(pend, starts) if len(live) > 1 else [np.bitwise_or.reduce(pend)]
        still = []
        for i, s0, mask in zip(live, starts, masks):
            free = next((j for j in range(len(roots)) if not (int(mask) >> j) & 1), None)
            if free is not None:
                picked[i] = (roots[free], steps[free], s0, done + free + 1)
            elif done + len(roots) == iters:
                picked[i] = (roots[-1], steps[-1], s0, iters)
            else:
                still.append((i, s0))
        done += len(roots)
        if not still:
            break
        last_root = roots[-1]
        if len(still) < len(live):
            # Gather the live populations' lanes (a copy: the same bits).
            index = UInt32(np.concatenate([np.arange(s0, s0 + b.lanes[i], dtype=np.uint32) for i, s0 in still]))
            src = rest if rest is not None else (r_w, water, h, t, n_g, n_w, tol, wet)
            rest = tuple(dr.gather(type(a), a, index) for a in src)
            last_root = dr.gather(Float, last_root, index)
            live = [i for i, _ in still]
            starts = list(np.cumsum([0] + [b.lanes[i] for i in live[:-1]]))
        args = rest if rest is not None else (r_w, water, h, t, n_g, n_w, tol, wet)
        more = min(MORE_NEWTON_STEPS, iters - done)
        roots, steps, pending = _newton(last_root, *args, more, first.newton_step)
        dr.eval(roots, steps, pending)
    b.last_steps = min(max(c for *_, c in picked.values()), MAX_FIRST_NEWTON_STEPS)  # as many as the slowest population took
    whole = {id(v[0]) for v in picked.values()}
    if len(whole) == 1:  # every population took the same step of the first kernel
        r_a, step = next(iter(picked.values()))[:2]
    else:
        r_np, s_np = np.empty(len(genes_np[0]), np.float32), np.empty(len(genes_np[0]), np.float32)
        cache: dict = {}
        for i, (root, stp, s0, _) in picked.items():
            if id(root) not in cache:
                cache[id(root)] = (root.numpy(), stp.numpy())
            rn, sn = cache[id(root)]
            a, n = b.starts[i], b.lanes[i]
            r_np[a : a + n], s_np[a : a + n] = rn[s0 : s0 + n], sn[s0 : s0 + n]
        r_a, step = Float(r_np), Float(s_np)
    e2 = _finish(state, r_a, step, u_obs, v_obs, b.intrinsics, b.invalid, first.pixels).numpy()
    return [e2[s : s + n].reshape(len(pop), p.V, p.N).mean(axis=(1, 2), dtype=np.float64)
            for (p, pop), s, n in zip(requests, b.starts, b.lanes)]


def fitness_fn(P: np.ndarray, UV: np.ndarray, K: np.ndarray, dist, n_views_in_genes: int, *, euler, newton_step, pixels,
               invalid_px2: float, iters: int, tol_mm: float) -> Problem:
    """Eq. 23 for a population (genes = [6 per view..., h, t, n_g, n_w]); P (V, N, 3), UV (V, N, 2) as in sun_ga;
    ``euler``, ``newton_step`` and ``pixels`` are sun_ga's rotation entries (euler_zyx_rows), Newton
    step and distortion to pixels (the last two run here on drjit arrays). Call it on a population,
    or hand it to :func:`score` with other problems' populations."""
    if P.shape[0] != n_views_in_genes:
        raise ValueError(f"sun_ga_kernel: {P.shape[0]} views of corners for {n_views_in_genes} views of genes")
    return Problem(P, UV, K, dist, n_views_in_genes, euler=euler, newton_step=newton_step, pixels=pixels,
                   invalid_px2=invalid_px2, iters=iters, tol_mm=tol_mm)
