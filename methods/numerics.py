"""Numerics shared by the calibrators and the harness (no camera model here): rotation-vector
derivatives, a block-sparse Levenberg-Marquardt (Schur complement) for bundle adjustments, a
grouped finite-difference Jacobian, and the least-squares intersection of rays.

A bundle adjustment's parameters are a few dozen *global* ones (intrinsics, port, rig) and one
small *local* block per view (its 6-vector pose); every residual row touches the globals of its
camera and exactly one local block. The normal matrix J^T J is then

    [ U    W ]     U: global x global (dense, small)    V = diag(V_1 .. V_k): 6 x 6 blocks
    [ W^T  V ]     W: global x local, one column block per view

and eliminating the local blocks (Schur complement S = U - sum_v W_v V_v^-1 W_v^T) leaves a
small dense system: one iteration costs O(residuals) instead of the O(residuals x parameters^2)
of a dense factorisation, so the run time grows linearly with the number of views.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from scipy.sparse.linalg import LinearOperator, eigsh


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x for every row of v (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, float)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1), np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], axis=-2)


def rotvec_left_jacobian(w: np.ndarray) -> np.ndarray:
    """J_l(w) (..., 3, 3) with exp(w + dw) = exp(J_l dw) exp(w): d(R(w) p)/dw = -[R(w) p]x J_l(w)."""
    w = np.asarray(w, float)
    th2 = np.sum(w * w, axis=-1)
    th = np.sqrt(th2)
    small = th < 1e-5
    safe = np.where(small, 1.0, th)
    # Series below 1e-5 rad: the closed forms lose all digits to cancellation there.
    a = np.where(small, 0.5 - th2 / 24.0, (1 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - th2 / 120.0, (safe - np.sin(safe)) / safe**3)
    W = skew(w)
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


@dataclass
class Chunk:
    """k local blocks' residual rows sharing one set of global columns: rows of view i are res[i]."""

    res: np.ndarray  # (k, q)
    J_global: np.ndarray  # (k, q, g)
    global_cols: np.ndarray  # (g,) indices into the global parameters
    J_local: np.ndarray  # (k, q, b)
    blocks: np.ndarray  # (k,) distinct local block indices


@dataclass
class NormalEquations:
    """J^T J and J^T r of a block Jacobian, in Schur form (see the module docstring)."""

    U: np.ndarray  # (n_g, n_g)
    W: np.ndarray  # (n_l, n_g, b)
    V: np.ndarray  # (n_l, b, b)
    g_global: np.ndarray  # (n_g,)
    g_local: np.ndarray  # (n_l, b)

    @classmethod
    def assemble(cls, chunks: list[Chunk], n_global: int, n_local: int, block: int) -> NormalEquations:
        U = np.zeros((n_global, n_global))
        W = np.zeros((n_local, n_global, block))
        V = np.zeros((n_local, block, block))
        gg = np.zeros(n_global)
        gl = np.zeros((n_local, block))
        for c in chunks:
            cols = c.global_cols
            Jg_t = c.J_global.transpose(0, 2, 1)
            Jl_t = c.J_local.transpose(0, 2, 1)
            flat = c.J_global.reshape(c.res.size, len(cols))
            U[np.ix_(cols, cols)] += flat.T @ flat
            gg[cols] += flat.T @ c.res.ravel()
            # A chunk's blocks are distinct, so plain fancy-index accumulation is exact here.
            W[c.blocks[:, None], cols[None, :]] += Jg_t @ c.J_local
            V[c.blocks] += Jl_t @ c.J_local
            gl[c.blocks] += (Jl_t @ c.res[:, :, None])[:, :, 0]
        return cls(U, W, V, gg, gl)

    @property
    def diagonal(self) -> tuple[np.ndarray, np.ndarray]:
        return np.diag(self.U).copy(), np.diagonal(self.V, axis1=1, axis2=2).copy()

    def schur(self, damp_global: np.ndarray | None = None, damp_local: np.ndarray | None = None):
        """(S, V^-1, W V^-1) of the system with diag(damp) added."""
        V = self.V if damp_local is None else self.V + damp_local[:, :, None] * np.eye(self.V.shape[1])
        Vinv = np.linalg.inv(V)
        WVinv = self.W @ Vinv
        S = self.U - np.einsum("kib,kjb->ij", WVinv, self.W)
        if damp_global is not None:
            S = S + np.diag(damp_global)
        return S, Vinv, WVinv

    def solve(self, rhs_global, rhs_local, damp_global=None, damp_local=None, factors=None):
        """(x_global, x_local) of (J^T J + diag(damp)) x = rhs via the Schur complement."""
        S, Vinv, WVinv = factors if factors is not None else self.schur(damp_global, damp_local)
        reduced = rhs_global - np.einsum("kib,kb->i", WVinv, rhs_local)
        xg = solve_spd(S, reduced)
        xl = np.einsum("kab,kb->ka", Vinv, rhs_local - np.einsum("kib,i->kb", self.W, xg))
        return xg, xl

    def matvec(self, xg, xl):
        """(J^T J) x, block by block."""
        return self.U @ xg + np.einsum("kib,kb->i", self.W, xl), np.einsum("kib,i->kb", self.W, xg) + np.einsum("kab,kb->ka", self.V, xl)


def solve_spd(S: np.ndarray, b: np.ndarray) -> np.ndarray:
    """S x = b for a symmetric positive (semi)definite S of mixed units: Cholesky on the unit-diagonal scaling."""
    if not len(b):
        return np.zeros(0)
    d = np.sqrt(np.maximum(np.diag(S), 1e-300))
    Sn = S / np.outer(d, d)
    try:
        y = scipy.linalg.cho_solve(scipy.linalg.cho_factor(Sn), b / d)
    except np.linalg.LinAlgError:
        y = np.linalg.lstsq(Sn, b / d, rcond=1e-15)[0]
    return y / d


@dataclass
class LMResult:
    x: np.ndarray
    fun: np.ndarray
    normal: NormalEquations
    status: int  # scipy.optimize.least_squares' codes: 0 max_nfev, 1 gtol, 2 ftol, 3 xtol, 4 ftol and xtol
    message: str
    nfev: int
    njev: int
    iterations: int
    success: bool = field(init=False)

    def __post_init__(self):
        self.success = self.status > 0


_MESSAGES = {
    0: "The maximum number of function evaluations is exceeded.",
    1: "`gtol` termination condition is satisfied.",
    2: "`ftol` termination condition is satisfied.",
    3: "`xtol` termination condition is satisfied.",
    4: "Both `ftol` and `xtol` termination conditions are satisfied.",
}


def schur_lm(evaluate, x0: np.ndarray, n_global: int, n_local: int, block: int = 6, *, ftol: float = 1e-12,
             xtol: float = 1e-12, gtol: float = 1e-12, max_nfev: int = 200, errors: tuple = (),
             lambda0: float = 1e-6) -> LMResult:
    """Levenberg-Marquardt on a block Jacobian: x = (globals, local block 0, block 1, ...).

    ``evaluate(x)`` returns the list of :class:`Chunk` at x (residuals and exact derivatives); an
    exception in ``errors`` there (a model that cannot map a point) rejects the step. The damping
    is Marquardt's, lambda diag(J^T J) with the diagonal kept at its running maximum (MINPACK's
    scaling, what ``least_squares(method='lm', x_scale='jac')`` does); lambda follows Nielsen's
    update. Stopping tests and status codes follow MINPACK's lmder.
    """
    x = np.asarray(x0, float).copy()
    chunks = evaluate(x)
    nfev = njev = 1

    def residual_of(ch):
        return np.concatenate([c.res.ravel() for c in ch]) if ch else np.zeros(0)

    r = residual_of(chunks)
    cost = 0.5 * float(r @ r)
    ne = NormalEquations.assemble(chunks, n_global, n_local, block)
    dg, dl = ne.diagonal
    scale_g, scale_l = np.maximum(dg, 1e-300), np.maximum(dl, 1e-300)
    lam, nu = lambda0, 2.0
    status, iterations = 0, 0
    while nfev < max_nfev:
        iterations += 1
        # Scaled gradient test (MINPACK's gnorm): cosine between the residual and each column.
        col = np.sqrt(np.concatenate([dg, dl.ravel()]))
        grad = np.concatenate([ne.g_global, ne.g_local.ravel()])
        if cost == 0 or np.max(np.abs(grad) / np.maximum(col * np.sqrt(2 * cost), 1e-300)) <= gtol:
            status = 1
            break
        xg, xl = ne.solve(-ne.g_global, -ne.g_local, lam * scale_g, lam * scale_l)
        step = np.concatenate([xg, xl.ravel()])
        dnorm_step = np.sqrt(float(np.concatenate([scale_g * xg**2, (scale_l * xl**2).ravel()]).sum()))
        dnorm_x = np.sqrt(float(np.concatenate([scale_g, scale_l.ravel()]) @ (x**2)))
        predicted = 0.5 * (-float(grad @ step) + lam * dnorm_step**2)
        x_new = x + step
        try:
            chunks_new = evaluate(x_new)
            r_new = residual_of(chunks_new)
            cost_new = 0.5 * float(r_new @ r_new)
        except errors:
            chunks_new, cost_new = None, np.inf
        nfev += 1
        if not np.isfinite(cost_new):
            cost_new = np.inf
        actual = cost - cost_new
        rho = actual / predicted if predicted > 0 else -1.0
        small_x = dnorm_step <= xtol * (xtol + dnorm_x)
        if rho > 1e-4:
            f_conv = abs(actual) <= ftol * cost and predicted <= ftol * cost
            x, r, cost, chunks = x_new, r_new, cost_new, chunks_new
            ne = NormalEquations.assemble(chunks, n_global, n_local, block)
            njev += 1
            dg, dl = ne.diagonal
            scale_g, scale_l = np.maximum(scale_g, dg), np.maximum(scale_l, dl)
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            if f_conv or small_x:
                status = 4 if f_conv and small_x else (2 if f_conv else 3)
                break
        else:
            if predicted <= ftol * cost and abs(actual) <= ftol * cost:
                status = 2
                break
            if small_x:
                status = 3
                break
            lam *= nu
            nu *= 2.0
    return LMResult(x, r, ne, status, _MESSAGES[status], nfev, njev, iterations)


def block_covariance(ne: NormalEquations, sigma2: float):
    """The covariance blocks of sigma^2 (J^T J)^-1 that uncertainty reports need, through the Schur complement.

    Returns (cov_global (n_g, n_g), cov_local_global (n_l, b, n_g), var_local (n_l, b)); the
    inverse is taken on the unit-diagonal scaling (pseudo-inverse, so a rank-deficient global
    block gives finite numbers rather than an exception), and the full matrix is never formed.
    """
    S, Vinv, WVinv = ne.schur()
    d = np.sqrt(np.maximum(np.diag(S), 1e-300))
    S_inv = np.linalg.pinv(S / np.outer(d, d), rcond=1e-15, hermitian=True) / np.outer(d, d)
    cov_g = sigma2 * S_inv
    # Block inverse: (J^T J)^-1_lg = -V^-1 W^T S^-1, (J^T J)^-1_ll = V^-1 + V^-1 W^T S^-1 W V^-1.
    cov_lg = -np.einsum("kib,ij->kbj", WVinv, cov_g)
    var_l = sigma2 * np.diagonal(Vinv, axis1=1, axis2=2) + np.einsum("kib,ij,kjb->kb", WVinv, cov_g, WVinv)
    return cov_g, cov_lg, var_l


def condition_number(ne: NormalEquations, tol: float = 1e-8) -> float:
    """2-norm condition number of J^T J scaled to a unit diagonal, from its extreme eigenvalues.

    The largest eigenvalue comes from products with the block matrix, the smallest as the
    reciprocal of the largest of the inverse, applied through the Schur complement: the full
    matrix is never formed or factored.
    """
    dg, dl = ne.diagonal
    sg, sl = np.sqrt(np.maximum(dg, 1e-300)), np.sqrt(np.maximum(dl, 1e-300))
    n_g, (n_l, b) = len(dg), dl.shape
    n = n_g + n_l * b
    if n <= 2:
        return 1.0

    def split(v):
        return v[:n_g], v[n_g:].reshape(n_l, b)

    def forward(v):
        xg, xl = split(np.asarray(v).ravel())
        yg, yl = ne.matvec(xg / sg, xl / sl)
        return np.concatenate([yg / sg, (yl / sl).ravel()])

    factors = ne.schur()

    def inverse(v):
        xg, xl = split(np.asarray(v).ravel())
        yg, yl = ne.solve(xg * sg, xl * sl, factors=factors)
        return np.concatenate([yg * sg, (yl * sl).ravel()])

    v0 = np.ones(n)
    hi = eigsh(LinearOperator((n, n), matvec=forward, dtype=float), k=1, which="LA", v0=v0, tol=tol,
               return_eigenvectors=False)[0]
    inv_hi = eigsh(LinearOperator((n, n), matvec=inverse, dtype=float), k=1, which="LA", v0=v0, tol=tol,
                   return_eigenvectors=False)[0]
    return float(hi * inv_hi)


def grouped_jacobian(fun: Callable[[np.ndarray], np.ndarray], x: np.ndarray, f0: np.ndarray,
                     groups: list[list[int]], rows_of: list[np.ndarray], rel_step: float = 1e-7) -> np.ndarray:
    """Dense forward-difference Jacobian with one evaluation per column group (Curtis-Powell-Reid).

    Columns in one group must never share a residual row; ``rows_of[col]`` are the rows column col
    touches. A bundle adjustment's 6-column pose blocks all fit in 6 groups, so a Jacobian costs
    (global parameters + 6) evaluations instead of one per parameter.
    """
    J = np.zeros((len(f0), len(x)))
    for group in groups:
        h = rel_step * np.maximum(1.0, np.abs(x[group]))
        xp = x.copy()
        xp[group] += h
        df = fun(xp) - f0
        for col, hc in zip(group, h):
            rows = rows_of[col]
            J[rows, col] = df[rows] / hc
    return J


def intersect_rays(origins: list[np.ndarray], dirs: list[np.ndarray]) -> np.ndarray:
    """The least-squares meeting point of k rays per point: stack [a]x P = [a]x q (a: direction, q: origin), solve by SVD.

    origins, dirs: lists (one per camera) of (N, 3) arrays; returns (N, 3).
    """
    A = np.concatenate([skew(d) for d in dirs], axis=1)  # (N, 3k, 3)
    b = np.concatenate([np.einsum("nij,nj->ni", skew(d), q) for q, d in zip(origins, dirs)], axis=1)
    return np.einsum("nij,nj->ni", np.linalg.pinv(A), b)  # batched SVD least squares
