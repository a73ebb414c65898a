"""The calibration's residuals and Jacobian for any model family (docs/maths.md §11).

The optimiser's intrinsic unknowns are entries of the family's solver vector θ (its
``theta_names``: a chain family's ξ, γ, c, distortion and tilt; a Kannala-Brandt lens's fx, fy, c,
k1..k4), named as there, plus the family's extras (a lens offset). Two substitutions: with the
lens tilt free the optimiser moves the image of the mirror's axis (``axis_x``, ``axis_y``) instead
of the principal point, because a tilt shifts the whole image by about f·tilt (c and the tilt are
nearly collinear, the axis point and the tilt are not); and entries that are not free keep the
values of the layout's ``fixed`` or the family's template. Each view adds its board pose
``rt_mirror_board`` (6,).

:class:`_Fitter` turns a vector into the family's model (``template.with_theta``), its residuals
(pixels of the board points minus the detected corners) and its Jacobian: analytic for a central
model, from the model's own ``project_with_gradients`` (d q / d θ, d q / d p), by the implicit
function theorem for a non-central one. It knows no family by name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from panocal.calibration import lm
from panocal.calibration.boards import Board
from panocal.calibration.lm import BlockJacobian
from panocal.calibration.result import Detection
from panocal.calibration.start import pose_from_rays
from panocal.geometry import R_from_rotvec
from panocal.geometry.poses import skew
from panocal.models import CameraModel

__all__ = ["AXIS_NAMES", "_Fitter", "_Layout", "_Problem", "_initial_poses", "_poses_for", "_problem", "_rms"]

#: the optimiser's names of the mirror axis' image, which replace cx, cy when the lens tilt is free
AXIS_NAMES = ("axis_x", "axis_y")


@dataclass
class _Problem:
    """The observations of a fit: corners, their board points, and which view each belongs to."""

    files: list[str]
    q: NDArray  # (N, 2) observed pixels
    P: NDArray  # (N, 3) board points, m
    view: NDArray  # (N,) index into files
    det_index: list[int]  # detection index of each view


@dataclass
class _Layout:
    """The layout of the optimiser's intrinsic vector: the free ``names`` and the ``fixed`` values."""

    names: list[str]
    fixed: dict[str, float] = field(default_factory=dict)

    def index(self, name: str) -> int:
        return self.names.index(name)


class _Fitter:
    """Residuals, Jacobian and model building for one problem, one layout and one family.

    Parameters
    ----------
    prob : the observations.
    layout : the free intrinsic names (θ entries, the family's extras, or ``axis_x``, ``axis_y``) and
        the fixed values.
    template : a model of the family at the fit's size (``fit_template``): what θ entries that are
        neither free nor fixed are taken from, and the model's options.
    jac_mode : ``"analytic"`` or ``"finite-differences"`` (scipy's, for cross-checking).
    """

    def __init__(self, prob: _Problem, layout: _Layout, template: CameraModel, jac_mode: str = "analytic"):
        self.jac_mode = jac_mode
        self.template = template
        self.family = type(template)
        self.prob = prob
        self.layout = layout
        #: the fit's size (a hyperbola's b, a paraboloid's h; 1 for a family without one)
        self.b = float(template.scale_length)
        self.n_i = len(layout.names)
        self.n_v = len(prob.files)
        centre = self.family.centre_names
        self.canonical_names = [dict(zip(AXIS_NAMES, centre)).get(n, n) for n in layout.names]
        self._theta_index = {n: i for i, n in enumerate(self.family.theta_names)}
        self._theta0 = np.asarray(template.theta, dtype=float)
        self._cache: tuple[bytes, dict] | None = None
        self._model: tuple[bytes, CameraModel] | None = None
        self._projected: tuple[bytes, NDArray] | None = None

    # ---- the optimiser's vector -> the family's model ----------------------------------------
    def theta_of(self, v: dict[str, float]) -> NDArray:
        """(T,) θ from named values (the template's where not named)."""
        t = self._theta0.copy()
        for n, x in v.items():
            j = self._theta_index.get(n)
            if j is not None:
                t[j] = x
        return t

    def params(self, x_i: NDArray) -> dict[str, float]:
        """Every named value (θ entries, extras) of the model at the optimiser's vector ``x_i``."""
        key = np.asarray(x_i, dtype=float).tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        v = dict(self.layout.fixed)
        v.update({n: float(x) for n, x in zip(self.layout.names, x_i)})
        if AXIS_NAMES[0] in v:
            # the principal point that puts the mirror axis' image (the nadir, -z) where the optimiser says
            cx, cy = self.family.centre_names
            ax, ay = v.pop(AXIS_NAMES[0]), v.pop(AXIS_NAMES[1])
            at0 = self.template.with_theta(self.theta_of({**v, cx: 0.0, cy: 0.0}))
            shift = at0.project(np.array([[0.0, 0.0, -1.0]]), check=False)[0]
            v[cx], v[cy] = ax - float(shift[0]), ay - float(shift[1])
        self._cache = (key, v)
        return v

    def value(self, x_i: NDArray, name: str, default: float = 0.0) -> float:
        v = self.params(x_i)
        if name in v:
            return float(v[name])
        j = self._theta_index.get(name)
        return float(self._theta0[j]) if j is not None else default

    def to_canonical_jacobian(self, x_i: NDArray) -> NDArray:
        """(n_i, n_i) d(model's named values)/d(optimiser's), the identity without the axis point."""
        M = np.eye(self.n_i)
        if AXIS_NAMES[0] not in self.layout.names:
            return M
        # c = axis - shift(θ with c = 0): the shift's gradient is that of the axis' image
        cx, cy = self.family.centre_names
        at0 = self.template.with_theta(self.theta_of({**self.params(x_i), cx: 0.0, cy: 0.0}))
        with np.errstate(divide="ignore", invalid="ignore"):
            _, _, dq = at0.project_with_gradients(np.array([[0.0, 0.0, -1.0]]), check=False)
        ix, iy = (self.layout.index(n) for n in AXIS_NAMES)
        for j, n in enumerate(self.layout.names):
            t = self._theta_index.get(n)
            if t is not None and n not in (cx, cy):
                M[ix, j] -= dq[0, 0, t]
                M[iy, j] -= dq[0, 1, t]
        return M

    def model(self, x_i: NDArray) -> CameraModel:
        """The family's model at the optimiser's vector, at the fit's size (the last one is kept: the
        solver asks for it for the residuals, then the Jacobian, at the same vector)."""
        key = np.asarray(x_i, dtype=float).tobytes()
        if self._model is not None and self._model[0] == key:
            return self._model[1]
        v = self.params(x_i)
        m = self.template.with_theta(self.theta_of(v))
        if self.family.extra_names:
            m = m.with_extras({n: v[n] for n in self.family.extra_names if n in v})
        self._model = (key, m)
        return m

    # ---- residuals and Jacobian --------------------------------------------------------------
    def project(self, x: NDArray) -> NDArray:
        """(N, 2) pixels of the board points at the full vector ``x``; the last answer is kept, since
        the solver asks for the residuals and then the Jacobian (which needs them) at the same x."""
        key = np.asarray(x, dtype=float).tobytes()
        if self._projected is not None and self._projected[0] == key:
            return self._projected[1]
        x_i, poses = x[: self.n_i], x[self.n_i:].reshape(self.n_v, 6)
        model = self.model(x_i)
        R = R_from_rotvec(poses[:, :3])
        view = self.prob.view
        p = np.einsum("nij,nj->ni", R[view], self.prob.P) + poses[view, 3:]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if model.central:
                q = model.project(p, check=False)
            else:
                # non-central: start the reflection-point solver from the observed pixels, which are
                # within the residual of the answer
                q = model.project(p, check=False, q_init=self.prob.q)
        q.setflags(write=False)
        self._projected = (key, q)
        return q

    def residuals(self, x: NDArray) -> NDArray:
        r = (self.project(x) - self.prob.q).ravel()
        return np.where(np.isfinite(r), r, 1e3)

    @property
    def central(self) -> bool:
        """Whether the model is central (no extras such as a lens offset), so :meth:`jacobian` applies."""
        return not any(n in self.layout.names or self.layout.fixed.get(n) for n in self.family.extra_names)

    def jacobian(self, x: NDArray) -> BlockJacobian:
        """The (2N, n) Jacobian of :meth:`residuals`, analytic, for a central model: the model's own
        ``project_with_gradients`` (board point -> ``p = R(w) P + t`` -> pixel), its θ columns taken
        by name and mapped to the optimiser's (the axis point, :meth:`to_canonical_jacobian`)."""
        n_i = self.n_i
        x_i, poses = x[:n_i], x[n_i:].reshape(self.n_v, 6)
        view = self.prob.view
        R = R_from_rotvec(poses[:, :3])
        RP = np.einsum("nij,nj->ni", R[view], self.prob.P)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            _, dq_dp, dq_dtheta = self.model(x_i).project_with_gradients(RP + poses[view, 3:], check=False)
        cols = [self._theta_index[n] for n in self.canonical_names]
        Ji = dq_dtheta[:, :, cols] @ self.to_canonical_jacobian(x_i)
        return self._assemble(x, Ji, dq_dp, RP)

    def jacobian_noncentral(self, x: NDArray) -> BlockJacobian:
        """The Jacobian for a non-central model, by the implicit function theorem.

        The pixel q of a point p solves ``g(q, theta, p) = d(q) x unit(p - o(q)) = 0`` for the traced
        ray (o, d). Hence ``dq/dtheta = -(G_q^T G_q)^-1 G_q^T dg/dtheta`` and likewise for p, with
        ``dg/dp = [d]x (I - v v^T) / |p - o|`` exact, and G_q and dg/dtheta from finite differences of
        the tracer at fixed q: 2 + n_intrinsics traces per Jacobian, instead of a reflection-point
        solve per finite-difference column.
        """
        n_i = self.n_i
        x_i, poses = x[:n_i], x[n_i:].reshape(self.n_v, 6)
        R = R_from_rotvec(poses[:, :3])
        view = self.prob.view
        RP = np.einsum("nij,nj->ni", R[view], self.prob.P)
        p = RP + poses[view, 3:]
        model = self.model(x_i)
        q = self.project(x)

        def g(m, qq):
            o, d = m.rays(qq)
            v = p - o
            return np.cross(d, v / np.linalg.norm(v, axis=1, keepdims=True)), o, d

        g0, o, d = g(model, q)
        h = 1e-4
        Gq = np.stack([(g(model, q + [h, 0.0])[0] - g0) / h, (g(model, q + [0.0, h])[0] - g0) / h], axis=2)
        Gt = np.empty((len(q), 3, n_i))
        for j in range(n_i):
            hj = 1e-7 * max(abs(x_i[j]), 1e-3)
            xp = x_i.copy()
            xp[j] += hj
            Gt[:, :, j] = (g(self.model(xp), q)[0] - g0) / hj
        vr = p - o
        dist = np.linalg.norm(vr, axis=1)
        v = vr / dist[:, None]
        Gp = skew(d) @ ((np.eye(3) - v[:, :, None] * v[:, None, :]) / dist[:, None, None])
        with np.errstate(invalid="ignore", divide="ignore"):
            pinv = np.linalg.solve(np.swapaxes(Gq, 1, 2) @ Gq + 1e-30 * np.eye(2), np.swapaxes(Gq, 1, 2))  # (N,2,3)
        return self._assemble(x, -pinv @ Gt, -pinv @ Gp, RP)

    def _assemble(self, x: NDArray, Ji: NDArray, dq_dp: NDArray, RP: NDArray) -> BlockJacobian:
        """The sparse Jacobian from d q/d intrinsics (N,2,n_i), d q/d p (N,2,3) and R P (N,3)."""
        n_i = self.n_i
        poses = x[n_i:].reshape(self.n_v, 6)
        view = self.prob.view
        # pose columns: dq/dp dp/dw with dp/dw = -[R P]x J_l(w), and dq/dp for dp/dt = I
        w = poses[:, :3]
        th = np.linalg.norm(w, axis=1)
        K = skew(w)
        with np.errstate(divide="ignore", invalid="ignore"):
            c1 = np.where(th > 1e-8, (1 - np.cos(th)) / th**2, 0.5)
            c2 = np.where(th > 1e-8, (th - np.sin(th)) / th**3, 1.0 / 6.0)
        Jl = np.eye(3) + c1[:, None, None] * K + c2[:, None, None] * (K @ K)
        dp_dw = -skew(RP) @ Jl[view]
        Jp = np.concatenate([dq_dp @ dp_dw, dq_dp], axis=2)  # (N, 2, 6)
        # a residual replaced by a constant (NaN projection) has no gradient
        bad = ~np.isfinite(self.project(x)).all(axis=1) | ~np.isfinite(Ji).all(axis=(1, 2))
        Ji = Ji.copy()
        Ji[bad] = 0.0
        Jp[bad] = 0.0
        return self._csr(np.nan_to_num(np.concatenate([Ji, Jp], axis=2).ravel()))

    def _csr(self, data: NDArray) -> BlockJacobian:
        """The (2N, n) Jacobian from its rows' values ``data`` (2N (n_i + 6),): every row holds the
        n_i intrinsic columns, then its view's 6 pose columns."""
        view = self.prob.view
        return BlockJacobian(np.asarray(data, dtype=float).reshape(2 * len(view), self.n_i + 6), np.repeat(view, 2),
                             n_i=self.n_i, n_blocks=self.n_v, b=6)

    def sparsity(self):
        """The Jacobian's pattern as a scipy sparse matrix, for scipy's finite differences
        (``jac_sparsity``)."""
        n_i, view = self.n_i, self.prob.view
        N = len(view)
        cols = np.concatenate([np.broadcast_to(np.arange(n_i), (N, n_i)),
                               n_i + 6 * view[:, None] + np.arange(6)[None, :]], axis=1)  # (N, n_i + 6)
        indices, indptr = np.repeat(cols, 2, axis=0).ravel(), np.arange(2 * N + 1) * (n_i + 6)
        from scipy.sparse import csr_matrix  # heavy: scipy, only for the numeric cross-check

        return csr_matrix((np.ones(len(indices), dtype=np.int8), indices, indptr), shape=(2 * N, n_i + 6 * self.n_v))

    def bounds(self) -> tuple[NDArray, NDArray]:
        """The box the solver keeps the vector in: the family's bounds on its θ entries."""
        lo = np.full(self.n_i + 6 * self.n_v, -np.inf)
        hi = np.full(self.n_i + 6 * self.n_v, np.inf)
        for j, n in enumerate(self.layout.names):
            lo[j], hi[j] = self.family.theta_bounds.get(n, (-math.inf, math.inf))
        return lo, hi

    def solve(self, x0: NDArray, loss: str, f_scale: float, max_nfev: int | None = None):
        """Minimise the reprojection error (robust ``loss`` of scale ``f_scale`` px) from ``x0``
        within :meth:`bounds`: :func:`panocal.calibration.lm.solve` on the analytic Jacobian (a
        step through the Schur complement on the intrinsics), or, for the finite-difference mode,
        scipy's ``least_squares`` with the Jacobian's sparsity pattern."""
        lo, hi = self.bounds()
        x0 = np.clip(x0, lo + 1e-12, hi - 1e-12)
        if self.jac_mode != "analytic":
            from scipy.optimize import least_squares  # heavy: scipy, only for the numeric cross-check

            return least_squares(self.residuals, x0, bounds=(lo, hi), loss=loss, f_scale=f_scale, x_scale="jac",
                                 method="trf", tr_solver="lsmr", tr_options={"atol": 1e-10, "btol": 1e-10},
                                 max_nfev=max_nfev, jac_sparsity=self.sparsity())
        jac = self.jacobian if self.central else self.jacobian_noncentral
        # a robust solve only finds the outliers for the plain least squares that follows: its
        # slow reweighting tail (cost changes of 1e-7 per step) is not worth following
        ftol = 1e-8 if loss == "linear" else 1e-6
        return lm.solve(self.residuals, jac, x0, lo, hi, loss=loss, f_scale=f_scale, max_nfev=max_nfev, ftol=ftol)


def _problem(detections: list[Detection], board: Board, keep: list[int], inliers: dict[int, NDArray]) -> _Problem:
    P_all = board.object_points()
    q, P, view, files = [], [], [], []
    for v, k in enumerate(keep):
        det = detections[k]
        sel = inliers.get(k, np.ones(det.n_corners, bool))
        q.append(det.corners_px[sel])
        P.append(P_all[det.ids[sel]])
        view.append(np.full(int(sel.sum()), v))
        files.append(det.file)
    return _Problem(files, np.concatenate(q), np.concatenate(P), np.concatenate(view), list(keep))


def _initial_poses(fitter: _Fitter, x_i: NDArray, detections, board, keep) -> NDArray | None:
    """(6 V,) every kept view's board pose from the rays of its corners (None where one is degenerate)."""
    model = fitter.model(x_i)
    P_all = board.object_points()
    poses = []
    for k in keep:
        det = detections[k]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            d = model.unproject(det.corners_px)
        rt = pose_from_rays(P_all[det.ids], d)
        if rt is None:
            return None
        poses.append(rt)
    return np.concatenate(poses)


def _rms(r: NDArray) -> float:
    return float(np.sqrt(np.mean(np.sum(r.reshape(-1, 2) ** 2, axis=1)))) if r.size else float("nan")


def _poses_for(fitter: _Fitter, x: NDArray, prob: _Problem) -> NDArray:
    """The poses of ``prob``'s views taken from ``x`` (whose views are ``fitter.prob``'s)."""
    old = {k: v for v, k in enumerate(fitter.prob.det_index)}
    poses = x[fitter.n_i:].reshape(-1, 6)
    return np.concatenate([poses[old[k]] for k in prob.det_index])
