"""Levenberg-Marquardt for the calibration's bundle problems, in numpy.

A calibration's unknowns are a few global parameters (the camera's intrinsics, n_i of them) and
one block of ``b`` unknowns per view (a board's pose, b = 6). Every residual row depends on the
intrinsics and on its own view's block only, so the Jacobian is stored by rows
(:class:`BlockJacobian`: each row's n_i intrinsic values, then its b block values) and each step
solves the normal equations through the Schur complement on the intrinsics: the cost of a step
grows linearly with the views. This replaces scipy's ``least_squares`` (trust-region reflective
with LSMR on a sparse matrix): it is 3 to 10 times faster on these problems and needs neither
``scipy.optimize`` nor ``scipy.sparse``, whose import alone took 0.5 to 0.9 s of every
``panocal calibrate``.

What it solves (docs/maths.md §9's fit):

    minimise   cost(x) = 0.5 f² sum_k rho((r_k(x) / f)²)   subject to   lo <= x <= hi

with scipy's names for the loss ``rho`` (``linear``, ``soft_l1``, ``huber``, ``cauchy``,
``arctan``) and its scale ``f``. Each step is a Gauss-Newton step of the reweighted problem (the
weights rho'(z), iteratively reweighted least squares, whose fixed points are the stationary
points of the robust cost), damped by Marquardt's diagonal with Nielsen's update of the damping,
and accepted only when the robust cost goes down. Bounds: a parameter at a bound whose gradient
points out of the box is held for the step (an active set), and the step is cut to the box.

>>> import numpy as np
>>> t = np.linspace(0.0, 1.0, 20)
>>> y = 2.0 * np.exp(-1.5 * t)
>>> fun = lambda x: x[0] * np.exp(-x[1] * t) - y
>>> def jac(x):
...     e = np.exp(-x[1] * t)
...     return BlockJacobian(np.stack([e, -x[0] * t * e], axis=1), np.zeros(20, int), n_i=2, n_blocks=0, b=0)
>>> sol = solve(fun, jac, np.array([1.0, 1.0]))
>>> np.round(sol.x, 6).tolist(), sol.success
([2.0, 1.5], True)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = ["LOSSES", "BlockJacobian", "Rounds", "RoundsProblem", "Solution", "difference_jacobian", "fit_rounds",
           "lsq_covariance", "outlier_threshold", "solve"]


def _rho(loss: str, z: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """(rho(z), rho'(z), rho''(z)) of scipy's loss ``loss`` at z = (r / f)² >= 0."""
    if loss == "linear":
        return z, np.ones_like(z), np.zeros_like(z)
    if loss == "soft_l1":
        s = np.sqrt(1.0 + z)
        return 2.0 * (s - 1.0), 1.0 / s, -0.5 / (s * s * s)
    if loss == "huber":
        big = z > 1.0
        sq = np.sqrt(np.where(big, z, 1.0))
        return (np.where(big, 2.0 * sq - 1.0, z), np.where(big, 1.0 / sq, 1.0),
                np.where(big, -0.5 / (sq * sq * sq), 0.0))
    if loss == "cauchy":
        return np.log1p(z), 1.0 / (1.0 + z), -1.0 / (1.0 + z) ** 2
    if loss == "arctan":
        return np.arctan(z), 1.0 / (1.0 + z * z), -2.0 * z / (1.0 + z * z) ** 2
    raise ValueError(f"unknown loss {loss!r}: one of {', '.join(LOSSES)}")


#: the robust losses :func:`solve` knows (scipy's names and definitions)
LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")


@dataclass
class BlockJacobian:
    """A Jacobian (M, n_i + n_blocks b) stored by rows: row k holds ``data[k, :n_i]`` in the
    global columns and ``data[k, n_i:]`` in the b columns of its block ``block[k]``.

    data : (M, n_i + b) the nonzero values, row by row.
    block : (M,) int, each row's block (view), in 0 .. n_blocks - 1.
    """

    data: NDArray
    block: NDArray
    n_i: int
    n_blocks: int
    b: int = 6

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.data), self.n_i + self.n_blocks * self.b

    def toarray(self) -> NDArray:
        """The dense (M, n) matrix."""
        M = np.zeros(self.shape)
        M[:, : self.n_i] = self.data[:, : self.n_i]
        cols = self.n_i + self.b * self.block[:, None] + np.arange(self.b)[None, :]
        np.put_along_axis(M, cols, self.data[:, self.n_i:], axis=1)
        return M

    def normal(self, w: NDArray | None = None) -> tuple[NDArray, NDArray, NDArray]:
        """The blocks of Jᵀ W J (W = diag(w), (M,) weights; None: 1): the global block
        (n_i, n_i), the global-by-block blocks (n_blocks, n_i, b) and the block diagonal
        (n_blocks, b, b)."""
        D = self.data if w is None else self.data * np.sqrt(w)[:, None]
        n_i, b = self.n_i, self.b
        D_i, D_p = D[:, :n_i], D[:, n_i:]
        A_ii = D_i.T @ D_i
        if self.n_blocks == 0:
            return A_ii, np.zeros((0, n_i, b)), np.zeros((0, b, b))
        A_ip = np.zeros((self.n_blocks, n_i, b))
        A_pp = np.zeros((self.n_blocks, b, b))
        if len(D):
            order = np.argsort(self.block, kind="stable")
            blk = self.block[order]
            starts = np.flatnonzero(np.r_[True, blk[1:] != blk[:-1]])
            Di, Dp = D_i[order], D_p[order]
            # per block: sums of the rows' outer products, (M, n_i, b) and (M, b, b) at most
            A_ip[blk[starts]] = np.add.reduceat(Di[:, :, None] * Dp[:, None, :], starts, axis=0)
            A_pp[blk[starts]] = np.add.reduceat(Dp[:, :, None] * Dp[:, None, :], starts, axis=0)
        return A_ii, A_ip, A_pp

    def rmatvec(self, r: NDArray) -> tuple[NDArray, NDArray]:
        """Jᵀ r for (M,) ``r``: the global part (n_i,) and the blocks' (n_blocks, b)."""
        g_i = self.data[:, : self.n_i].T @ r
        g_p = np.zeros((self.n_blocks, self.b))
        if self.n_blocks:
            np.add.at(g_p, self.block, self.data[:, self.n_i:] * r[:, None])
        return g_i, g_p

    def matvec(self, x: NDArray) -> NDArray:
        """J x for (n,) ``x``: (M,)."""
        x_i, x_p = x[: self.n_i], x[self.n_i:].reshape(self.n_blocks, self.b)
        if not self.n_blocks:
            return self.data[:, : self.n_i] @ x_i
        return self.data[:, : self.n_i] @ x_i + np.einsum("mk,mk->m", self.data[:, self.n_i:], x_p[self.block])

    @property
    def T(self) -> "_Transposed":
        return _Transposed(self)


class _Transposed:
    """Jᵀ, for ``J.T @ J`` (dense (n, n)) and ``J.T @ r``."""

    def __init__(self, J: BlockJacobian):
        self.J = J

    def __matmul__(self, other):
        if isinstance(other, BlockJacobian):
            A_ii, A_ip, A_pp = self.J.normal()
            return _assemble(A_ii, A_ip, A_pp)
        g_i, g_p = self.J.rmatvec(np.asarray(other, dtype=float))
        return np.concatenate([g_i, g_p.ravel()])


def _assemble(A_ii: NDArray, A_ip: NDArray, A_pp: NDArray) -> NDArray:
    """The dense normal matrix (n, n) from its blocks."""
    n_i, (nb, b) = len(A_ii), A_pp.shape[:2]
    n = n_i + nb * b
    A = np.zeros((n, n))
    A[:n_i, :n_i] = A_ii
    for v in range(nb):
        s = slice(n_i + v * b, n_i + (v + 1) * b)
        A[:n_i, s] = A_ip[v]
        A[s, :n_i] = A_ip[v].T
        A[s, s] = A_pp[v]
    return A


@dataclass
class Solution:
    """The answer of :func:`solve`, with scipy's ``OptimizeResult`` names.

    x : (n,) the solution; fun : (M,) its residuals; jac : its :class:`BlockJacobian`;
    cost : the robust cost there; success : converged (not stopped by ``max_nfev``);
    status : 1 gradient, 2 cost, 3 step small enough, 0 evaluations exhausted; nfev, njev :
    residual and Jacobian evaluations; message : why it stopped."""

    x: NDArray
    fun: NDArray
    jac: BlockJacobian
    cost: float
    success: bool
    status: int
    nfev: int
    njev: int
    message: str


def _step(A_ii, A_ip, A_pp, g_i, g_p, lam, free):
    """The damped Gauss-Newton step (dx_i (n_i,), dx_p (nb, b)) by the Schur complement on the
    global unknowns; the global unknowns not ``free`` stay (their step is 0)."""
    nb, b = A_pp.shape[0], A_pp.shape[1]
    n_i = len(g_i)
    if nb:
        d_p = np.einsum("vkk->vk", A_pp)
        B = A_pp + (lam * np.maximum(d_p, 1e-12 * (d_p.max(axis=1, keepdims=True) + 1e-300)))[:, :, None] * np.eye(b)
        Binv_gp = np.linalg.solve(B, g_p[:, :, None])[:, :, 0]         # (nb, b)
        Binv_CT = np.linalg.solve(B, np.swapaxes(A_ip, 1, 2))            # (nb, b, n_i)
    dx_i = np.zeros(n_i)
    f = np.flatnonzero(free)
    if f.size:
        d_i = np.diag(A_ii)
        S = A_ii + lam * np.diag(np.maximum(d_i, 1e-12 * (d_i.max() + 1e-300)))
        rhs = -g_i.copy()
        if nb:
            S = S - np.einsum("vik,vkj->ij", A_ip, Binv_CT)
            rhs = rhs + np.einsum("vik,vk->i", A_ip, Binv_gp)
        Sf = S[np.ix_(f, f)]
        try:
            dx_i[f] = np.linalg.solve(Sf, rhs[f])
        except np.linalg.LinAlgError:
            dx_i[f] = np.linalg.lstsq(Sf, rhs[f], rcond=None)[0]
    dx_p = -(Binv_gp + np.einsum("vki,i->vk", Binv_CT, dx_i)) if nb else np.zeros((0, b))
    return dx_i, dx_p


def solve(fun: Callable[[NDArray], NDArray], jac: Callable[[NDArray], BlockJacobian], x0: NDArray,
          lo: NDArray | None = None, hi: NDArray | None = None, loss: str = "linear", f_scale: float = 1.0,
          max_nfev: int | None = None, ftol: float = 1e-8, xtol: float = 1e-8, gtol: float = 1e-8) -> Solution:
    """Minimise the robust cost of the residuals ``fun(x)`` (M,) within the box [lo, hi].

    Parameters
    ----------
    fun : x (n,) -> residuals (M,), finite.
    jac : x (n,) -> :class:`BlockJacobian` of ``fun`` at x.
    x0 : (n,) the start (moved into the box).
    lo, hi : (n,) bounds (-inf/inf: none); default unbounded.
    loss, f_scale : the robust loss (:data:`LOSSES`) and its scale (the residuals' unit).
    max_nfev : residual evaluations at most (default 100 + 10 n, at most 1000).
    ftol, xtol, gtol : stop when the cost falls by less than ``ftol`` of itself in an accepted
        step, the step is below ``xtol`` (|x| + xtol), or the free gradient's largest entry is
        below ``gtol`` times the cost (+1e-300).
    """
    x = np.array(x0, dtype=float)
    n = len(x)
    lo = np.full(n, -np.inf) if lo is None else np.asarray(lo, dtype=float)
    hi = np.full(n, np.inf) if hi is None else np.asarray(hi, dtype=float)
    x = np.clip(x, lo, hi)
    max_nfev = max_nfev or min(1000, 100 + 10 * n)
    f2 = float(f_scale) ** 2

    def cost_of(r):
        """The robust cost and the weights rho' of the gradient and of the normal matrix (the
        reweighted problem: Triggs et al.'s second-order term rho'' makes the normal matrix
        singular where the loss is flat, as for Huber's beyond its scale)."""
        z = r * r / f2
        rho, rho1 = _rho(loss, z)[:2]
        return 0.5 * f2 * float(np.sum(rho)), rho1, rho1

    r = fun(x)
    J = jac(x)
    nfev, njev = 1, 1
    cost, w, w_A = cost_of(r)
    lam, nu = 1e-3, 2.0
    status, message = 0, "the evaluations ran out (max_nfev)"
    while nfev < max_nfev:
        A_ii, A_ip, A_pp = J.normal(w_A)
        g_i, g_p = J.rmatvec(w * r)
        n_i = J.n_i
        at_lo = x[:n_i] <= lo[:n_i] + 1e-12 * (1.0 + np.abs(np.nan_to_num(lo[:n_i])))
        at_hi = x[:n_i] >= hi[:n_i] - 1e-12 * (1.0 + np.abs(np.nan_to_num(hi[:n_i])))
        free = ~((at_lo & (g_i > 0)) | (at_hi & (g_i < 0)))
        g_free = np.concatenate([g_i[free], g_p.ravel()])
        if g_free.size == 0 or np.max(np.abs(g_free)) <= gtol * (cost + 1e-300):
            status, message = 1, "the gradient vanished (gtol)"
            break
        dx_i, dx_p = _step(A_ii, A_ip, A_pp, g_i, g_p, lam, free)
        dx = np.concatenate([dx_i, dx_p.ravel()])
        x_new = np.clip(x + dx, lo, hi)
        dx = x_new - x
        if np.linalg.norm(dx) <= xtol * (np.linalg.norm(x) + xtol):
            status, message = 3, "the step became negligible (xtol)"
            break
        r_new = fun(x_new)
        nfev += 1
        cost_new, w_new, w_A_new = cost_of(r_new)
        # the reduction the quadratic model predicts for the (cut) step
        Jdx = J.matvec(dx)
        predicted = -(float(np.concatenate([g_i, g_p.ravel()]) @ dx) + 0.5 * float(np.sum(w_A * Jdx * Jdx)))
        gain = (cost - cost_new) / predicted if predicted > 0 else -1.0
        if np.isfinite(cost_new) and cost_new < cost and gain > 0:
            small = cost - cost_new <= ftol * cost
            x, r, cost, w, w_A = x_new, r_new, cost_new, w_new, w_A_new
            J = jac(x)
            njev += 1
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
            nu = 2.0
            if small:
                status, message = 2, "the cost stopped falling (ftol)"
                break
        else:
            lam *= nu
            nu *= 2.0
            if lam > 1e16:
                status, message = 3, "no step lowers the cost any more (xtol)"
                break
    return Solution(x=x, fun=r, jac=J, cost=cost, success=status > 0, status=status, nfev=nfev, njev=njev,
                    message=message)


def difference_jacobian(fun: Callable[[NDArray], NDArray], x: NDArray, r0: NDArray, *, n_i: int, n_blocks: int, b: int,
                        row_block: NDArray, row_owner: NDArray, owner_columns: NDArray,
                        step: NDArray | float = 1e-6) -> BlockJacobian:
    """The :class:`BlockJacobian` of ``fun`` at ``x`` by forward differences, a few evaluations for
    any number of blocks and owners.

    The structure it relies on (the rig problem's): the unknowns are n_i global ones, then
    ``n_blocks`` blocks of ``b``; residual row k depends on its block ``row_block[k]`` and, of the
    global unknowns, only on those of its owner ``row_owner[k]`` (a camera), listed in row
    ``owner_columns[row_owner[k]]`` (-1 pads). So one evaluation moves the j-th unknown of every
    block at once (their rows are disjoint), and one the j-th global unknown of every owner at once:
    ``b + owner_columns.shape[1]`` evaluations in all.

    Parameters
    ----------
    fun : x (n,) -> residuals (M,).
    x, r0 : (n,) the point and ``fun(x)`` (M,).
    row_block, row_owner : (M,) int.
    owner_columns : (n_owners, c) int, each owner's global columns (-1: none).
    step : the difference step, a scalar or (n,) per unknown.
    """
    x = np.asarray(x, dtype=float)
    h = np.broadcast_to(np.asarray(step, dtype=float), x.shape)
    M = len(r0)
    data = np.zeros((M, n_i + b))
    base = n_i + b * np.arange(n_blocks)
    for j in range(b):                          # the j-th unknown of every block
        cols = base + j
        xp = x.copy()
        xp[cols] += h[cols]
        data[:, n_i + j] = (fun(xp) - r0) / h[cols][row_block]
    for j in range(owner_columns.shape[1]):     # the j-th global unknown of every owner
        cols = owner_columns[:, j]
        live = cols >= 0
        if not live.any():
            continue
        xp = x.copy()
        xp[cols[live]] += h[cols[live]]
        d = fun(xp) - r0
        col_of_row = cols[row_owner]
        ok = col_of_row >= 0
        data[np.flatnonzero(ok), col_of_row[ok]] = d[ok] / h[col_of_row[ok]]
    return BlockJacobian(data, np.asarray(row_block), n_i=n_i, n_blocks=n_blocks, b=b)


def outlier_threshold(r: NDArray, outlier_px: float | None = None) -> float:
    """The residual (px) above which a corner is an outlier, after a robust round: ``outlier_px``
    when given, else max(1 px, 5 robust sigmas), sigma = 1.4826 median |r| over the finite
    residual components ``r`` (any shape, px). The single-camera fit and the rig fit use it alike."""
    if outlier_px:
        return float(outlier_px)
    r = np.asarray(r, dtype=float)
    fin = r[np.isfinite(r)]
    sigma = 1.4826 * float(np.median(np.abs(fin))) if fin.size else 1.0
    return max(1.0, 5.0 * sigma)


def lsq_covariance(jac, r: NDArray) -> NDArray:
    """(n, n) covariance of a least-squares estimate: s² (JᵀJ)⁻¹ with s² = |r|² / (m - n), from the
    Jacobian (m, n) (a :class:`BlockJacobian`, a scipy sparse matrix or a dense array) and the
    residuals (m,) at the optimum; NaN where singular (docs/maths.md §11)."""
    m, n = jac.shape
    if isinstance(jac, BlockJacobian):
        JtJ = jac.T @ jac
    elif hasattr(jac, "toarray"):  # scipy sparse
        JtJ = (jac.T @ jac).toarray()
    else:
        JtJ = np.asarray(jac).T @ np.asarray(jac)
    s2 = float(np.sum(np.square(r)) / max(m - n, 1))
    try:
        return s2 * np.linalg.inv(JtJ)
    except np.linalg.LinAlgError:
        return np.full((n, n), np.nan)


class RoundsProblem(Protocol):
    """A bundle problem as :func:`fit_rounds` drives it (the single-camera fit's views, the rig's sets).

    ``solve(x0, loss)`` minimises from ``x0`` with the robust ``loss`` (or ``"linear"``) and returns
    a :class:`Solution`; ``residuals(x)`` are its (2M,) residuals (px) of the observations in use;
    ``all_residuals(x)`` (N, 2) those of every observation it could use, also the ones left out
    (NaN where not projected), so that a corner can come back; ``restricted(x, inlier, threshold)``
    the problem on the observations ``inlier`` (N,) bool marks (and whatever else the problem drops
    with them: a view with too few left), with ``x`` carried over to it and whether anything
    changed: ``(problem, x, changed)``.
    """

    def solve(self, x0: NDArray, loss: str) -> Solution: ...

    def residuals(self, x: NDArray) -> NDArray: ...

    def all_residuals(self, x: NDArray) -> NDArray: ...

    def restricted(self, x: NDArray, inlier: NDArray, threshold: float) -> tuple[Any, NDArray, bool]: ...


@dataclass
class Rounds:
    """The answer of :func:`fit_rounds`: the last ``problem`` and its solution ``x`` (``solution``
    holds its Jacobian), the outlier ``threshold`` (px) of the last round, the ``rounds`` taken, the
    final ``residuals`` (2M,) px and their ``covariance`` (n, n) ``s² (JᵀJ)⁻¹``."""

    problem: Any
    x: NDArray
    solution: Solution
    threshold: float
    rounds: int
    residuals: NDArray
    covariance: NDArray


def fit_rounds(problem: RoundsProblem, x0: NDArray, *, loss: str = "soft_l1", outlier_px: float | None = None,
               max_rounds: int = 3, robust: bool = True) -> Rounds:
    """The calibration's one solve loop, for the single-camera fit and the rig fit alike
    (docs/maths.md §11).

    1. A robust round from ``x0`` (``loss``; skipped with ``robust=False``, when ``x0`` is already the
       answer of the caller's own robust round, as the single-camera fit's staged multi-start).
    2. Up to ``max_rounds`` times: every observation against the current estimate, those above
       :func:`outlier_threshold` (``outlier_px``, else max(1 px, 5 robust sigmas)) out
       (``problem.restricted``), then plain least squares on the rest; until nothing changes.
    3. The covariance at the final plain solution (:func:`lsq_covariance`).
    """
    x = problem.solve(x0, loss).x if robust else np.asarray(x0, dtype=float)
    for k in range(max(1, int(max_rounds))):
        r_all = problem.all_residuals(x)
        threshold = outlier_threshold(r_all, outlier_px)
        e = np.linalg.norm(r_all, axis=-1)
        with np.errstate(invalid="ignore"):
            inlier = np.isfinite(e) & (e <= threshold)
        problem, x, changed = problem.restricted(x, inlier, threshold)
        # the outliers are out: plain least squares from here on (the robust loss found them)
        solution = problem.solve(x, "linear")
        x = solution.x
        if not changed:
            break
    r = problem.residuals(x)
    return Rounds(problem, x, solution, threshold, k + 1, r, lsq_covariance(solution.jac, r))
