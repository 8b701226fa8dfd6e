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
- the Newton step and the distortion to pixels are sun_ga.newton_step and sun_ga.distorted_pixels,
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
        raise ValueError(f"{_ENV}={choice!r}: must be 'numpy' or 'drjit' (or unset: drjit when its LLVM backend is there)")
    if choice == "numpy":
        return "numpy"
    if _llvm_ready():
        return "drjit"
    if choice == "drjit":
        raise RuntimeError(f"{_ENV}=drjit: drjit's LLVM backend is not available (needs libLLVM >= {MIN_LLVM_MAJOR}); "
                           "install libllvm19 or unset it")
    return "numpy"


def _sole_drjit_thread() -> bool:
    """True when no other thread of this process can be launching drjit kernels: the only thread, or
    the task thread of a one-thread Dask worker (uwbench's workers; the others are Dask's own)."""
    if threading.active_count() == 1:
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


def fitness_fn(P: np.ndarray, UV: np.ndarray, K: np.ndarray, dist, n_views_in_genes: int, *, euler, newton_step, pixels,
               invalid_px2: float, iters: int, tol_mm: float):
    """Eq. 23 for a population (genes = [6 per view..., h, t, n_g, n_w]); P (V, N, 3), UV (V, N, 2) as in sun_ga;
    ``euler``, ``newton_step`` and ``pixels`` are sun_ga's rotation matrix, Newton step and distortion
    to pixels (the last two run here on drjit arrays)."""
    import drjit as dr
    from drjit.llvm import Float

    f32 = np.float32
    V, N = P.shape[:2]
    K32, d32 = K.astype(f32), np.asarray(dist, f32)
    intrinsics = [dr.opaque(Float, float(v)) for v in (K32[0, 0], K32[0, 1], K32[0, 2], K32[1, 1], K32[1, 2], *d32)]
    tol_mm32, eps8 = dr.opaque(Float, float(f32(tol_mm))), dr.opaque(Float, float(8 * np.finfo(f32).eps))
    invalid32 = dr.opaque(Float, float(f32(invalid_px2)))
    corners = {}  # population size -> the board and observed corners repeated per individual (kernel inputs)
    last_steps = FIRST_NEWTON_STEPS  # Newton steps the last generation took

    def tiled(M):
        if M not in corners:
            corners[M] = [Float(np.ascontiguousarray(np.broadcast_to(a.astype(f32).reshape(1, V * N), (M, V * N)).ravel()))
                          for a in (P[..., 0], P[..., 1], UV[..., 0], UV[..., 1])]
        return corners[M]

    def fitness(pop: np.ndarray) -> np.ndarray:
        nonlocal last_steps
        M, Vg = len(pop), n_views_in_genes
        pop = pop.astype(f32)
        ext = pop[:, : 6 * Vg].reshape(M, Vg, 6)
        R = euler(ext[..., 0], ext[..., 1], ext[..., 2])  # (M, V, 3, 3), numpy's float32 sines and cosines
        per_view = np.empty((13, M, Vg), f32)
        per_view[0:6] = R[..., (0, 0, 1, 1, 2, 2), (0, 1, 0, 1, 0, 1)].transpose(2, 0, 1)
        per_view[6:9] = ext[..., 3:6].transpose(2, 0, 1)
        per_view[9:13] = pop[:, 6 * Vg : 6 * Vg + 4].T[:, :, None]
        # Every gene repeated over its view's corners: the kernels then read their inputs without gathers
        # (a gather per gene costs more than this copy). drjit maps these rows without copying and keeps
        # genes_np alive until its kernels have run.
        genes_np = np.repeat(per_view.reshape(13, M * Vg), N, axis=1)
        board_x, board_y, u_obs, v_obs = tiled(M)
        # Newton: as many steps in the first kernel as the last generation needed, then MORE_NEWTON_STEPS
        # per kernel until numpy's loop would break (no corner pending) or reach ``iters`` steps.
        first_steps = min(last_steps, iters)
        state, roots, steps, pending = _start([Float(g) for g in genes_np], board_x, board_y, tol_mm32, eps8, first_steps,
                                              newton_step)
        dr.eval(state, roots, steps, pending)  # one kernel; the host then reads the mask
        done = 0
        while True:
            mask = int(np.bitwise_or.reduce(pending.numpy()))
            first = next((j for j in range(len(roots)) if not (mask >> j) & 1), None)
            if first is not None or done + len(roots) == iters:
                last = len(roots) - 1 if first is None else first
                r_a, step = roots[last], steps[last]
                last_steps = min(done + last + 1, MAX_FIRST_NEWTON_STEPS)
                break
            done += len(roots)
            x_w, y_w, z, r_w, water, h, t, n_g, n_w, tol, wet = state
            more = min(MORE_NEWTON_STEPS, iters - done)
            roots, steps, pending = _newton(roots[-1], r_w, water, h, t, n_g, n_w, tol, wet, more, newton_step)
            dr.eval(roots, steps, pending)
        e2 = _finish(state, r_a, step, u_obs, v_obs, intrinsics, invalid32, pixels).numpy()
        return e2.reshape(M, V, N).mean(axis=(1, 2), dtype=np.float64)

    return fitness
