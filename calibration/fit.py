"""Fit a hyperbolic catadioptric camera to board corners (docs/maths.md §2).

Images determine the mirror only through Mei's unified parameters: xi (equivalently the ratio
b/a) and gamma = f sqrt(1 - xi²), plus the principal point. The optimiser therefore works in
``(xi, gamma, cx, cy)`` and converts to the mirror (a, b, e) and focal length f at the end, with
one datasheet value fixing the absolute size (:class:`MirrorPrior`), or none, in which case the
mirror is reported relative to b = 1.

Optional terms (:class:`FitOptions`): radial-tangential lens distortion (k1, k2, p1, p2), a lens
tilt about its own centre (the camera stays central), and an offset of the lens from the second
focus (non-central; projection then solves for the reflection point, and the offset needs the
metric scale). Lens distortion and xi are degenerate together (docs/maths.md §2): a fit with both free is
refused; :func:`fit_calibration` holds xi at the datasheet's b/a when given, else at the value of
the distortion-free fit, and says so.

The procedure:

1. initialisation without a user guess: the principal point from the mirror's rim circle (or the
   image centre); gamma from the board's lines with Mei's line-image method at xi = 1; each board's
   pose from a homography between the board plane and the lifted rays;
2. Levenberg-Marquardt (:mod:`panocal.calibration.lm`) on the reprojection error with the analytic
   Jacobian (the intrinsics touch every residual, a pose only its own view's: each step goes
   through the Schur complement on the intrinsics) and a robust loss; a multi-start over xi when
   the first start fails;
3. rejection of outlier corners and of views whose error is far above the others, each with a
   reason, then a final fit without the robust loss on what remains;
4. 1-sigma uncertainties from the covariance ``s² (JᵀJ)⁻¹`` at the solution, propagated to the
   derived values (f, b/a, a, b, e).

A fit that does not converge comes back as ``CalibResult(ok=False, message)``; it never fails
silently.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from panocal.calibration import families, lm
from panocal.calibration.boards import Board
from panocal.calibration.lm import BlockJacobian
from panocal.calibration.result import CalibResult, Detection, ViewResult
from panocal.calibration.start import init_gamma_from_lines, pose_from_rays
from panocal.errors import ParameterError
from panocal.geometry import R_from_rotvec, T_from_rt
from panocal.geometry.poses import skew
from panocal.models import (
    CameraModel, HyperbolicCamera, ParaboloidCamera, UnifiedCamera, unified_from_hyperbolic,
)
from panocal.models.chain import THETA, chain_project

__all__ = ["FitOptions", "MirrorPrior", "fit_calibration"]

#: The model families the fitter knows, most physical first: a hyperbolic mirror seen by a pinhole,
#: a paraboloid seen by a telecentric lens, and the generic central (unified) model.
FAMILIES = ("hyperbolic", "paraboloid", "unified")
DIST_NAMES = ("k1", "k2", "p1", "p2")
MAX_TILT = math.radians(3.0)  # rad: the largest lens tilt the fit will consider
TILT_NAMES = ("tilt_x", "tilt_y")
#: xi's range in the optimiser: a hyperbola's xi is below 1; the unified model's may pass it
XI_BOUNDS = {"hyperbolic": (1e-3, 1.0 - 1e-6), "unified": (1e-3, 5.0)}
OFFSET_NAMES = ("offset_x", "offset_y", "offset_z")


@dataclass(frozen=True)
class MirrorPrior:
    """Datasheet values of the mirror, metres (all optional).

    One of ``a``, ``b``, ``e`` or ``rim_radius`` fixes the absolute size. ``b_over_a`` (or two of a,
    b, e) fixes the shape, i.e. xi, which is what lets lens distortion be fitted (docs/maths.md §2).
    """

    a: float | None = None
    b: float | None = None
    e: float | None = None
    rim_radius: float | None = None
    b_over_a: float | None = None

    def __post_init__(self):
        for name in ("a", "b", "e", "rim_radius", "b_over_a"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ParameterError(f"mirror prior: {name} must be a positive number, got {v!r}")
        lengths = [n for n in ("a", "b", "e") if getattr(self, n) is not None]
        if self.rim_radius is not None and lengths:
            raise ParameterError("mirror prior: give the rim radius or one of a, b, e, not both "
                                 "(either fixes the size on its own)")
        if len(lengths) == 3:
            raise ParameterError("mirror prior: give at most two of a, b, e (e = sqrt(a² + b²))")
        if len(lengths) == 2:
            if "e" in lengths:
                other = self.a if self.a is not None else self.b
                if not self.e > other:
                    raise ParameterError(f"mirror prior: e ({self.e}) must exceed a and b (e² = a² + b²)")
            implied = self._ratio_from_lengths()
            if self.b_over_a is not None and not math.isclose(implied, self.b_over_a, rel_tol=1e-6):
                raise ParameterError(f"mirror prior: b/a = {self.b_over_a} contradicts a, b, e (which give {implied:.6g})")

    def implied_ratio(self) -> float | None:
        """b/a from the prior, if it fixes the shape."""
        if self.b_over_a is not None:
            return self.b_over_a
        return self._ratio_from_lengths()

    def _ratio_from_lengths(self) -> float | None:
        a, b, e = self.a, self.b, self.e
        if a is not None and b is not None:
            return b / a
        if a is not None and e is not None:
            return math.sqrt(e * e - a * a) / a
        if b is not None and e is not None:
            return b / math.sqrt(e * e - b * b)
        return None

    @property
    def has_scale(self) -> bool:
        return any(getattr(self, n) is not None for n in ("a", "b", "e", "rim_radius"))

    def describe(self) -> str:
        given = [f"{n} = {getattr(self, n):g} m" for n in ("a", "b", "e", "rim_radius") if getattr(self, n) is not None]
        if self.b_over_a is not None:
            given.append(f"b/a = {self.b_over_a:g}")
        return ", ".join(given)


@dataclass(frozen=True)
class FitOptions:
    """What to fit beyond the always-fitted xi (or b/a), f, cx, cy and board poses.

    Attributes
    ----------
    distortion : fit radial lens distortion k1, k2 (holds xi fixed, see the module docstring).
    tangential : fit tangential distortion p1, p2 as well. It is nearly degenerate with the lens
        tilt and the principal point (a decentred lens *is* a small tilt), so it cannot be combined
        with ``tilt``.
    tilt : fit the lens tilt about its centre (rad; the camera stays central).
    offset : fit the lens offset from the second focus (m; non-central; needs the mirror's size).
    loss, f_scale_px : robust loss of the first rounds (scipy names) and its scale, px.
    outlier_px : corners with a residual above this are outliers; None chooses 5 robust sigmas
        (at least 1 px).
    view_rms_factor : views whose RMS is this many times the median (and above 1 px) are dropped.
    max_rms_px : a fit whose RMS stays above this has not converged.
    jacobian : ``"analytic"`` (the default, see ``_Fitter.jacobian``) or ``"finite-differences"``
        (scipy's, grouped by ``jac_sparsity``; slower, for cross-checking).
    min_views : fewer usable views is an error.
    """

    model: str = "hyperbolic"
    distortion: bool = False
    tangential: bool = False
    tilt: bool = False
    offset: bool = False
    loss: str = "soft_l1"
    f_scale_px: float = 1.0
    outlier_px: float | None = None
    view_rms_factor: float = 3.0
    max_rms_px: float = 3.0
    min_views: int = 3
    xi_starts: tuple[float, ...] = (0.98, 0.9, 0.75, 0.5)
    jacobian: str = "analytic"

    def __post_init__(self):
        if self.model not in FAMILIES:
            raise ParameterError(f"unknown model family {self.model!r}; known: {', '.join(FAMILIES)}")
        if self.model != "hyperbolic" and (self.tilt or self.offset):
            raise ParameterError(f"the lens tilt and offset are terms of the hyperbolic model; the {self.model} "
                                 "model has neither (its distortion terms absorb a small decentring)")

    @property
    def terms(self) -> tuple[str, ...]:
        """The optional terms, by name: a subset of ``("tilt", "radial", "tangential", "offset")``."""
        return tuple(t for t, on in (("tilt", self.tilt), ("radial", self.distortion),
                                     ("tangential", self.tangential), ("offset", self.offset)) if on)

    @property
    def label(self) -> str:
        """``"hyperbolic"``, ``"paraboloid + radial + tangential"``, ..."""
        return " + ".join((self.model,) + self.terms)

    def with_terms(self, model: str, terms) -> "FitOptions":
        """A copy fitting the family ``model`` with exactly the optional ``terms``."""
        terms = set(terms)
        return replace(self, model=model, tilt="tilt" in terms, distortion="radial" in terms,
                       tangential="tangential" in terms, offset="offset" in terms)

    @classmethod
    def for_model(cls, model, **settings) -> "FitOptions":
        """The options that refit exactly the family and the terms a fitted ``model`` has."""
        k = tuple(getattr(model, "distortion", (0.0, 0.0, 0.0, 0.0)))
        mis = tuple(getattr(model, "misalignment", (0.0,) * 5))
        return cls(model=model.name, distortion=any(k), tangential=any(k[2:]), tilt=any(mis[:2]),
                   offset=any(mis[2:]), **settings)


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
    """The layout of the optimiser's intrinsic vector."""

    names: list[str]
    fixed: dict[str, float] = field(default_factory=dict)

    def index(self, name: str) -> int:
        return self.names.index(name)


class _Fitter:
    """Residuals, Jacobian sparsity and model building for one problem and one layout."""

    def __init__(self, prob: _Problem, layout: _Layout, b_scale: float, jac_mode: str = "analytic",
                 family: str = "hyperbolic"):
        self.jac_mode = jac_mode
        self.family = family
        # the hyperbolic model keeps its distortion on the pinhole's normalised plane; the paraboloid
        # and the unified model on the unified plane, where the optimiser works (see dist_scale)
        self.pinhole = family == "hyperbolic"
        self.prob = prob
        self.layout = layout
        self.b = b_scale
        self.n_i = len(layout.names)
        self.n_v = len(prob.files)
        # with the tilt free, the optimiser moves the image of the mirror axis (axis_x, axis_y)
        # instead of the principal point: a tilt shifts the whole image by about f * tilt, so c and
        # the tilt are nearly collinear, while the axis point and the tilt are not
        self.canonical_names = [{"axis_x": "cx", "axis_y": "cy"}.get(n, n) for n in layout.names]
        self._cache: tuple[bytes, dict] | None = None
        self._projected: tuple[bytes, NDArray] | None = None

    def params(self, x_i: NDArray) -> dict[str, float]:
        """The model's parameters (optimiser's distortion convention) from the optimiser's vector."""
        key = np.asarray(x_i, dtype=float).tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        v = dict(self.layout.fixed)
        v.update({n: float(x) for n, x in zip(self.layout.names, x_i)})
        if "axis_x" in v:
            # the image of the mirror axis (a point on it, through the model's chain with c = 0)
            k = np.array([v.get(n, 0.0) for n in DIST_NAMES]) * self.dist_scale_of(v["xi"])
            shift = chain_project(np.array([[0.0, 0.0, -1.0]]), [v["xi"], v["gamma"], 0.0, 0.0, *k,
                                  v.get("tilt_x", 0.0), v.get("tilt_y", 0.0)], pinhole=True)[0][0]
            v["cx"], v["cy"] = v.pop("axis_x") - shift[0], v.pop("axis_y") - shift[1]
        self._cache = (key, v)
        return v

    def value(self, x_i: NDArray, name: str, default: float = 0.0) -> float:
        return float(self.params(x_i).get(name, default))

    def to_canonical_jacobian(self, x_i: NDArray) -> NDArray:
        """(n_canonical, n_i) d(model parameters)/d(optimiser's), identity without the axis point."""
        if "axis_x" not in self.layout.names:
            return np.eye(self.n_i)
        M = np.zeros((self.n_i, self.n_i))
        for j in range(self.n_i):
            h = 1e-6 * max(abs(x_i[j]), 1e-3)
            xp, xm = x_i.copy(), x_i.copy()
            xp[j] += h
            xm[j] -= h
            vp, vm = self.params(xp), self.params(xm)
            M[:, j] = [(vp[n] - vm[n]) / (2 * h) for n in self.canonical_names]
        self.params(x_i)
        return M

    def dist_scale(self, x_i: NDArray) -> NDArray:
        """(4,) factors from the optimiser's distortion terms to the model's.

        The optimiser sees distortion on the unified model's normalised plane (omnidir's
        convention, well conditioned for any xi); the model keeps it on the pinhole's normalised
        plane, which is s = sqrt(1 - xi²) times smaller: k1 = k1'/s², k2 = k2'/s⁴, p = p'/s.
        """
        return self.dist_scale_of(self.value(x_i, "xi"))

    def dist_scale_of(self, xi: float) -> NDArray:
        if not self.pinhole:
            return np.ones(4)
        s = math.sqrt(1.0 - xi**2)
        return np.array([s**-2, s**-4, 1.0 / s, 1.0 / s])

    def model(self, x_i: NDArray, **limits) -> CameraModel:
        """The family's model at the optimiser's vector, at the fit's scale (b, or h, = ``self.b``)."""
        v = lambda n, d=0.0: self.value(x_i, n, d)  # noqa: E731
        dist = tuple(np.array([v(n) for n in DIST_NAMES]) * self.dist_scale(x_i))
        if self.family == "paraboloid":
            return ParaboloidCamera.from_unified(v("gamma"), v("cx"), v("cy"), h=self.b, distortion=dist, **limits)
        if self.family == "unified":
            return UnifiedCamera(xi=v("xi"), gamma=v("gamma"), cx=v("cx"), cy=v("cy"), distortion=dist, **limits)
        return HyperbolicCamera.from_unified(
            v("xi"), v("gamma"), v("cx"), v("cy"), b=self.b, distortion=dist,
            misalignment=tuple(v(n) for n in TILT_NAMES + OFFSET_NAMES), **limits)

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
        """Whether the model is central (no lens offset), so :meth:`jacobian` applies."""
        return not any(n in self.layout.names or self.layout.fixed.get(n) for n in OFFSET_NAMES)

    def jacobian(self, x: NDArray):
        """The (2N, n) Jacobian of :meth:`residuals` (a :class:`BlockJacobian`), analytic, for a
        central model.

        The projection and its derivatives are the model's own
        (:meth:`~panocal.models.chain.ChainProjection.project_with_gradients`, on its flat vector
        THETA: board point -> ``p = R(w) P + t`` -> unified plane -> pinhole plane -> lens tilt ->
        distortion -> pixel); here they are mapped to the optimiser's parameters: its distortion
        terms are scaled (see :meth:`dist_scale`), and with the tilt free it moves the axis point
        instead of c (:meth:`to_canonical_jacobian`). xi and distortion are never free together in
        the hyperbolic model (docs/maths.md §2).
        """
        n_i = self.n_i
        x_i, poses = x[:n_i], x[n_i:].reshape(self.n_v, 6)
        view = self.prob.view
        R = R_from_rotvec(poses[:, :3])
        RP = np.einsum("nij,nj->ni", R[view], self.prob.P)
        kscale = self.dist_scale(x_i)
        _, dq_dp, dq_dtheta = self.model(x_i).project_with_gradients(RP + poses[view, 3:], check=False)
        # the intrinsic columns for the model's parameters, then mapped to the optimiser's: its
        # distortion terms are scaled (dist_scale), and the tilt moves the axis point (canonical)
        scale = dict(zip(DIST_NAMES, kscale))
        Ji = np.zeros(dq_dp.shape[:2] + (len(self.canonical_names),))  # none: the intrinsics held
        for j, n in enumerate(self.canonical_names):
            Ji[:, :, j] = dq_dtheta[:, :, THETA.index(n)] * scale.get(n, 1.0)
        Ji = Ji @ self.to_canonical_jacobian(x_i)
        return self._assemble(x, Ji, dq_dp, RP)

    def jacobian_noncentral(self, x: NDArray):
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

    def _assemble(self, x: NDArray, Ji: NDArray, dq_dp: NDArray, RP: NDArray):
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

    def bounds(self):
        lo = np.full(self.n_i + 6 * self.n_v, -np.inf)
        hi = np.full(self.n_i + 6 * self.n_v, np.inf)
        if "xi" in self.layout.names:
            lo[self.layout.index("xi")], hi[self.layout.index("xi")] = XI_BOUNDS[self.family]
        if "gamma" in self.layout.names:
            lo[self.layout.index("gamma")] = 1e-3
        # a misalignment is small: a tilt of a few degrees at most (beyond, the tilt would be
        # imitating some other defect of the model, as on a mirror that is not hyperbolic)
        for n in TILT_NAMES:
            if n in self.layout.names:
                lo[self.layout.index(n)], hi[self.layout.index(n)] = -MAX_TILT, MAX_TILT
        return lo, hi

    def solve(self, x0: NDArray, loss: str, f_scale: float, max_nfev: int | None = None):
        """Minimise the reprojection error (robust ``loss`` of scale ``f_scale`` px) from ``x0``
        within :meth:`bounds`: :func:`panocal.calibration.lm.solve` on the analytic Jacobian (a
        step through the Schur complement on the intrinsics), or, for the finite-difference mode
        (``FitOptions(jacobian="numeric")``, for cross-checking), scipy's ``least_squares`` with the
        Jacobian's sparsity pattern."""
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
    model = fitter.model(x_i)
    P_all = board.object_points()
    poses = []
    for k in keep:
        det = detections[k]
        d = model.unproject(det.corners_px)
        rt = pose_from_rays(P_all[det.ids], d)
        if rt is None:
            return None
        poses.append(rt)
    return np.concatenate(poses)


def _rms(r: NDArray) -> float:
    return float(np.sqrt(np.mean(np.sum(r.reshape(-1, 2) ** 2, axis=1)))) if r.size else float("nan")


@dataclass
class FitState:
    """Where a fit ended, for refits of parts of its views (the model selection's held-out folds).

    ``fitter`` and ``x`` (its full vector: intrinsics, then one pose per view of ``fitter.prob``),
    ``inliers`` (detection index -> (n_corners,) bool) and ``detections``, ``board``, ``options``."""

    fitter: _Fitter
    x: NDArray
    inliers: dict[int, NDArray]
    detections: list[Detection]
    board: Board
    options: FitOptions


def fit_calibration(detections: list[Detection], board: Board, image_size: tuple[int, int], *,
                    prior: MirrorPrior = MirrorPrior(), options: FitOptions = FitOptions(),
                    circle=None, init_model: CameraModel | None = None) -> CalibResult:
    """Calibrate one camera from board detections, with the model family and terms of ``options``.

    :func:`panocal.calibration.select.select_model` chooses those from the data instead.

    Parameters
    ----------
    detections : one per image, from :func:`panocal.calibration.detect.detect_all` (or made by hand).
    board : the board.
    image_size : (width, height) of the images, px.
    prior : datasheet values of the mirror, if any.
    options : optional terms and robustness settings.
    circle : the mirror's rim/hole circle in the image (attributes cx, cy, rim_radius_px,
        hole_radius_px), used for the initial principal point and the model's image limits.
    init_model : a previous estimate to start from (skips the line initialisation and multi-start).

    Returns
    -------
    CalibResult (falsy with a message when the fit fails).
    """
    return fit_with_state(detections, board, image_size, prior=prior, options=options, circle=circle,
                          init_model=init_model)[0]


def fit_with_state(detections: list[Detection], board: Board, image_size: tuple[int, int], *,
                   prior: MirrorPrior = MirrorPrior(), options: FitOptions = FitOptions(), circle=None,
                   init_model: CameraModel | None = None) -> tuple[CalibResult, FitState | None]:
    """:func:`fit_calibration`, and the :class:`FitState` it ended in (None when it failed early).

    The steps of docs/maths.md §11: the usable views; the stages' layouts and the starts; the robust
    stages (multi-start); :func:`lm.fit_rounds` (outliers out, plain least squares, covariance);
    the result with its checks.
    """
    t_start = time.perf_counter()
    _check_options(options, prior)
    views, keep = _usable_views(detections)
    failed = lambda message: (CalibResult(ok=False, message=message, views=views, board=board,  # noqa: E731
                                          image_size=image_size), None)
    if len(keep) < options.min_views:
        return failed(f"only {len(keep)} view(s) with a detected board; at least {options.min_views} are needed")
    plan = _plan(options, prior, init_model)
    starts = _starts(detections, board, image_size, keep, options, plan, circle, init_model)
    staged = _robust_stages(detections, board, keep, options, prior, circle, plan, starts)
    if isinstance(staged, str):
        return failed(staged)
    fitter, x, attempts = staged
    inliers: dict[int, NDArray] = {}
    rounds = _ViewRounds(fitter, detections, board, keep, inliers, options)
    try:
        out = lm.fit_rounds(rounds, x, outlier_px=options.outlier_px, robust=False)
    except _TooFewViews as e:
        for k, why in rounds.rejected.items():
            views[k] = ViewResult(file=detections[k].file, used=False, reason=why, method=detections[k].method)
        return failed(f"only {e.n_views} view(s) left after rejecting outliers; at least {options.min_views} are "
                      "needed")
    fitter, x = out.problem.fitter, out.x
    result = _result(detections, board, image_size, prior, options, circle, views, plan.fixed, attempts, rounds, out,
                     time.perf_counter() - t_start)
    return result, FitState(fitter, x, dict(inliers), detections, board, options)


def _usable_views(detections: list[Detection]) -> tuple[list[ViewResult], list[int]]:
    """Every image's :class:`ViewResult` so far (why a board was not used) and the indices of the
    detections with a board of at least 6 corners."""
    views = [ViewResult(file=d.file, used=False, reason=d.reason or "board not found", method=d.method)
             if not d.found else ViewResult(file=d.file, used=True, method=d.method) for d in detections]
    keep = [k for k, d in enumerate(detections) if d.found and d.n_corners >= 6]
    for k, d in enumerate(detections):
        if d.found and d.n_corners < 6:
            views[k] = ViewResult(file=d.file, used=False, reason=f"only {d.n_corners} corners", method=d.method)
    return views, keep


@dataclass
class _Plan:
    """What the stages free: ``base`` (stage 1's layout), ``later`` (the distortion terms of stage
    2), ``xi_prior`` (xi fixed by the datasheet or the family), ``fixed`` (name -> why it was held,
    for the message), ``warm`` (a previous model's distortion, on the unified plane)."""

    base: _Layout
    later: list[str]
    xi_prior: float | None
    fixed: dict[str, str]
    warm: dict[str, float]


def _plan(options: FitOptions, prior: MirrorPrior, init_model: CameraModel | None) -> _Plan:
    """Stage 1 fits xi (unless the datasheet fixes it), gamma, c and the tilt; distortion joins it
    when xi is fixed by the datasheet, else comes in a second stage with xi held (docs/maths.md §2)."""
    family = options.model
    ratio = prior.implied_ratio() if family == "hyperbolic" else None
    xi_prior = None
    if ratio is not None:
        xi_prior, _ = unified_from_hyperbolic(1.0, ratio, 1.0)
    elif family == "paraboloid":
        xi_prior = 1.0  # a paraboloid seen by a telecentric lens is the unified model at xi = 1
    fixed: dict[str, str] = {}
    dist_names = list(DIST_NAMES if options.tangential else DIST_NAMES[:2]) if options.distortion else []
    tilt_names = list(TILT_NAMES) if options.tilt else []
    centre_names = ["axis_x", "axis_y"] if options.tilt else ["cx", "cy"]
    if xi_prior is not None:
        base = _Layout(names=["gamma"] + centre_names + tilt_names + dist_names, fixed={"xi": xi_prior})
        if family == "hyperbolic":
            fixed["xi"] = f"from the datasheet b/a = {ratio:.6g} (xi = {xi_prior:.6g})"
        later = []
    else:
        base = _Layout(names=["xi", "gamma"] + centre_names + tilt_names)
        later = dist_names
    # a previous model's distortion starts the distortion terms (on the unified plane, as the optimiser
    # sees them); a fit that starts near its answer takes a few steps instead of dozens
    warm = dict(zip(DIST_NAMES, _unified_distortion(init_model))) if init_model is not None else {}
    if family == "unified" and later and any(warm.values()):
        base, later = _Layout(names=base.names + later), []  # xi and distortion together from the start
    return _Plan(base, later, xi_prior, fixed, warm)


def _starts(detections, board: Board, image_size, keep: list[int], options: FitOptions, plan: _Plan, circle,
            init_model: CameraModel | None) -> list[tuple[float, float, float, float]]:
    """The starts ``(xi, gamma, cx, cy)`` of stage 1: the previous model, else c from the rim circle
    (or the image centre), gamma from the board's lines (or the rim), and each of the options' xi."""
    if init_model is not None:
        xi0, g0 = init_model.to_unified()
        lo, hi = XI_BOUNDS.get(options.model, (-math.inf, math.inf))
        if plan.xi_prior is not None or lo <= xi0 <= hi:
            return [(plan.xi_prior if plan.xi_prior is not None else xi0, g0, init_model.cx, init_model.cy)]
        # a previous model outside this family's domain (a unified xi above a hyperbola's 1): the usual starts
    w, h = image_size
    c0 = np.array([circle.cx, circle.cy]) if circle is not None and getattr(circle, "ok", True) else \
        np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    gamma0 = init_gamma_from_lines([detections[k].corners_px for k in keep], [detections[k].ids for k in keep],
                                   board, c0)
    if gamma0 is None:  # fall back on the rim: the rim circle near the horizon
        r = getattr(circle, "rim_radius_px", None) or 0.45 * min(w, h)
        gamma0 = float(r)
    xis = (plan.xi_prior,) if plan.xi_prior is not None else options.xi_starts
    return [(xi, gamma0, c0[0], c0[1]) for xi in xis]


def _robust_stages(detections, board: Board, keep: list[int], options: FitOptions, prior: MirrorPrior, circle,
                   plan: _Plan, starts) -> tuple[_Fitter, NDArray, list[str]] | str:
    """The robust rounds: stage 1 from each start until one converges (the lowest cost wins), then
    stage 2 (distortion; xi held for a hyperbola, free with it for the unified model) and stage 3
    (the lens offset, at the metric scale). Returns ``(fitter, x, attempts)``, or why it failed."""
    family = options.model
    best = None
    attempts = []
    prob = _problem(detections, board, keep, {})
    base = plan.base
    for xi0, g0, cx0, cy0 in starts:
        fitter = _Fitter(prob, base, 1.0, options.jacobian, family)
        start = {**plan.warm, "xi": xi0, "gamma": g0, "cx": cx0, "cy": cy0, "axis_x": cx0, "axis_y": cy0}
        x_i0 = np.array([start.get(n, 0.0) for n in base.names])
        poses0 = _initial_poses(fitter, x_i0, detections, board, keep)
        if poses0 is None:
            attempts.append(f"xi0 = {xi0:.2f}: no initial pose")
            continue
        res = fitter.solve(np.concatenate([x_i0, poses0]), options.loss, options.f_scale_px)
        rms = _rms(fitter.residuals(res.x))
        attempts.append(f"xi0 = {xi0:.2f}: rms {rms:.3g} px")
        if best is None or res.cost < best[1].cost:
            best = (fitter, res)
        if res.success and rms <= options.max_rms_px:
            break
    if best is None:
        return "could not initialise any board pose; " + "; ".join(attempts)
    fitter, res = best
    x = res.x

    def extend(x_prev: NDArray, old: _Layout, new: _Layout) -> NDArray:
        vals = {**plan.warm, **{n: x_prev[old.index(n)] for n in old.names}}
        vals.update(old.fixed)
        return np.concatenate([[vals.get(n, 0.0) for n in new.names], x_prev[len(old.names):]])

    later = plan.later
    if later and family == "unified":  # the generic model: xi and distortion free together, as omnidir's
        new = _Layout(names=base.names + later)
        x = extend(x, fitter.layout, new)
        fitter = _Fitter(prob, new, 1.0, options.jacobian, family)
        x = fitter.solve(x, options.loss, options.f_scale_px).x
    elif later:
        xi_held = float(x[base.index("xi")])
        new = _Layout(names=[n for n in base.names if n != "xi"] + later, fixed={"xi": xi_held})
        plan.fixed["xi"] = (f"held at {xi_held:.6g}, the value of the distortion-free fit: lens distortion and xi are "
                            "degenerate together (docs/maths.md §2); give the datasheet's b/a (--mirror-ratio, or two "
                            "of --mirror-a/-b/-e) to fix xi from the mirror instead")
        x = extend(x, fitter.layout, new)
        fitter = _Fitter(prob, new, 1.0, options.jacobian, family)
        x = fitter.solve(x, options.loss, options.f_scale_px).x
    if options.offset:
        b_scale = families.scale_of(fitter.model(x[:fitter.n_i]), prior, circle)
        if b_scale is None:
            return "the rim radius prior needs the mirror's rim circle in the images, which was not found"
        new = _Layout(names=fitter.layout.names + list(OFFSET_NAMES), fixed=fitter.layout.fixed)
        x = extend(x, fitter.layout, new)
        fitter = _Fitter(prob, new, b_scale, options.jacobian, family)
        x = fitter.solve(x, options.loss, options.f_scale_px).x
    return fitter, x, attempts


class _TooFewViews(Exception):
    def __init__(self, n_views: int):
        super().__init__(n_views)
        self.n_views = n_views


class _ViewRounds:
    """The single-camera fit as :func:`lm.fit_rounds` drives it: the fitter of the views in use; at
    each round every detected corner of every kept view is judged again, and a view is dropped when
    under 60 % of its corners are inliers or its rms is far above the median's.

    ``inliers`` (detection index -> (n_corners,) bool) is updated in place; ``rejected`` (detection
    index -> why the view was dropped) and ``notes`` (-> the corners rejected) collect the reasons.
    Raises :class:`_TooFewViews` when fewer than ``options.min_views`` views are left.
    """

    def __init__(self, fitter: _Fitter, detections, board: Board, keep: list[int], inliers: dict[int, NDArray],
                 options: FitOptions):
        self.fitter, self.detections, self.board, self.keep = fitter, detections, board, keep
        self.inliers, self.options = inliers, options
        self.rejected: dict[int, str] = {}
        self.notes: dict[int, str] = {}
        self._all: tuple[_Problem, NDArray] | None = None

    def solve(self, x0: NDArray, loss: str) -> lm.Solution:
        return self.fitter.solve(x0, loss, self.options.f_scale_px)

    def residuals(self, x: NDArray) -> NDArray:
        return self.fitter.residuals(x)

    def all_residuals(self, x: NDArray) -> NDArray:
        """(N, 2) px: every detected corner of every view not rejected, at the estimate ``x``."""
        fitter = self.fitter
        full = _problem(self.detections, self.board, [k for k in self.keep if k not in self.rejected], {})
        ffit = _Fitter(full, fitter.layout, fitter.b, self.options.jacobian, fitter.family)
        r = ffit.project(np.concatenate([x[:fitter.n_i], _poses_for(fitter, x, full)])) - full.q
        self._all = (full, r)
        return r

    def restricted(self, x: NDArray, inlier: NDArray, threshold: float):
        full, r_all = self._all
        changed = False
        for v, k in enumerate(full.det_index):
            ok_k = inlier[full.view == v]
            if not np.array_equal(ok_k, self.inliers.get(k, np.ones(len(ok_k), bool))):
                changed = True
            self.inliers[k] = ok_k
            n_bad = int((~ok_k).sum())
            if n_bad:
                self.notes[k] = f"{n_bad} corner(s) rejected (residual > {threshold:.2f} px)"
            else:
                self.notes.pop(k, None)
        view_r = {k: r_all[full.view == v] for v, k in enumerate(full.det_index)}
        view_rms = {k: _rms(view_r[k][self.inliers[k]]) for k in view_r if self.inliers[k].any()}
        med = float(np.median(list(view_rms.values()))) if view_rms else 0.0
        for k in view_r:
            frac = self.inliers[k].mean()
            if frac < 0.6:
                self.rejected[k] = f"{int((~self.inliers[k]).sum())} of {len(self.inliers[k])} corners are outliers"
                changed = True
            elif view_rms.get(k, 0.0) > max(1.0, self.options.view_rms_factor * med):
                self.rejected[k] = (f"view rms {view_rms[k]:.2f} px is {view_rms[k] / med:.1f} times the "
                                    f"median ({med:.2f} px)")
                changed = True
        active = [k for k in self.keep if k not in self.rejected]
        if len(active) < self.options.min_views:
            raise _TooFewViews(len(active))
        prob = _problem(self.detections, self.board, active, self.inliers)
        fitter = _Fitter(prob, self.fitter.layout, self.fitter.b, self.options.jacobian, self.fitter.family)
        x = np.concatenate([x[: fitter.n_i], _poses_for(self.fitter, x, prob)])
        self.fitter = fitter
        return self, x, changed


def _result(detections, board: Board, image_size, prior: MirrorPrior, options: FitOptions, circle, views: list,
            fixed: dict[str, str], attempts: list[str], rounds: _ViewRounds, out: lm.Rounds,
            seconds: float) -> CalibResult:
    """The finished fit as a :class:`CalibResult`: the model at its scale, the covariance of the
    model's parameters, every view's residuals or why it was dropped, the checks and the message."""
    fitter, x = rounds.fitter, out.x
    prob = fitter.prob
    r = out.residuals.reshape(-1, 2)
    rms = _rms(r)
    n_i = fitter.n_i
    x_i = x[:n_i]
    M = fitter.to_canonical_jacobian(x_i)  # covariance of the model's parameters, not the optimiser's
    cov = M @ out.covariance[:n_i, :n_i] @ M.T
    model, scale_note, scale = families.final_model(fitter.model(x_i), prior, circle, fitter.b, options.offset)
    sigma = families.sigmas(fitter, x_i, cov, scale, absolute=scale_note.startswith("absolute") or options.offset)
    inliers = rounds.inliers
    poses = x[n_i:].reshape(-1, 6)
    for v, k in enumerate(prob.det_index):
        det = detections[k]
        sel = prob.view == v
        resid = np.full((det.n_corners, 2), np.nan)
        resid[inliers.get(k, np.ones(det.n_corners, bool))] = -r[sel]
        views[k] = ViewResult(file=det.file, used=True, rms_px=_rms(r[sel]), reason=rounds.notes.get(k),
                              T_mirror_board=T_from_rt(poses[v]), corners_px=det.corners_px, ids=det.ids,
                              residuals_px=resid, inliers=inliers.get(k, np.ones(det.n_corners, bool)),
                              method=det.method)
    for k, why in rounds.rejected.items():
        det = detections[k]
        views[k] = ViewResult(file=det.file, used=False, reason=why, corners_px=det.corners_px, ids=det.ids,
                              method=det.method)
    ok, problems, unphysical = _problems(fitter, x_i, model, cov, rms, options, options.model, attempts)
    if not _centre_in_image(model, image_size):
        ok = False
        problems.append(f"the principal point ({model.cx:.0f}, {model.cy:.0f}) px lies far outside the "
                        f"{image_size[0]}x{image_size[1]} image: the fit found no camera (a wrong --board, or "
                        "views of another camera?)")
    held = "; ".join(f"{k} {v}" for k, v in fixed.items())
    numbers = "the fitted numbers are not shown: they describe no mirror" if unphysical else \
        families.summary(model, sigma)
    message = (f"{'calibrated' if ok else 'FAILED'}: {options.label}, {len(prob.det_index)} of {len(detections)} "
               f"views used, rms {rms:.3f} px; {numbers}; scale: {scale_note}"
               + (f"; held fixed: {held}" if held else "") + (f"; {'; '.join(problems)}" if problems else "")
               + f"; {seconds:.2f} s")
    return CalibResult(ok=ok, message=message, model=model, sigma=sigma, rms_px=rms, views=views, board=board,
                       image_size=image_size, fixed=fixed, scale=scale_note, param_names=tuple(fitter.canonical_names),
                       covariance=cov)


def _check_options(options: FitOptions, prior: MirrorPrior) -> None:
    """Refuse the combinations of terms and datasheet values no fit can use (ParameterError)."""
    family = options.model
    if options.tangential and options.tilt:
        raise ParameterError("tangential distortion and the lens tilt cannot both be free: they are nearly "
                             "degenerate together (and with the principal point); fit the tilt, or tangential "
                             "distortion, not both")
    if options.tangential and not options.distortion:
        raise ParameterError("tangential distortion is fitted with the radial terms: set distortion as well")
    if options.offset and not prior.has_scale:
        raise ParameterError("fitting the lens offset needs the mirror's size: give one of --mirror-a, "
                             "--mirror-b, --mirror-e or --rim-radius (metres)")
    if family == "paraboloid" and (prior.implied_ratio() is not None or any(
            getattr(prior, n) is not None for n in ("a", "b", "e"))):
        raise ParameterError("a paraboloidal mirror has no a, b, e or b/a (those describe a hyperbola); give its "
                             "size with --rim-radius")


def _centre_in_image(model, image_size) -> bool:
    """Whether the principal point lies within the image, or within a quarter of its size of it: a
    lens's axis meets its own sensor (a fit that puts it elsewhere found no camera)."""
    w, h = image_size
    return bool(-0.25 * w <= model.cx <= 1.25 * w and -0.25 * h <= model.cy <= 1.25 * h)


def _problems(fitter: _Fitter, x_i: NDArray, model, cov: NDArray, rms: float, options: FitOptions, family: str,
              attempts: list[str]) -> tuple[bool, list[str], list[str]]:
    """Whether a finished fit is a calibration, why not, and its family's physical problems: the rms
    above the limit, numbers that describe no mirror, xi at a bound, a singular covariance, the tilt
    at its bound."""
    ok = bool(rms <= options.max_rms_px and np.all(np.isfinite(x_i)))
    problems = []
    if rms > options.max_rms_px:
        problems.append(f"rms {rms:.2f} px is above {options.max_rms_px:g} px: the fit did not converge "
                        f"(starts: {'; '.join(attempts)})")
    unphysical = families.physical_problems(model)
    if unphysical:
        ok = False
        problems += unphysical
    elif "xi" in fitter.layout.names:
        xi = x_i[fitter.layout.index("xi")]
        lo, hi = XI_BOUNDS[family]
        if xi < 2 * lo or xi > hi - 1e-4:
            ok = False
            problems.append(f"xi = {xi:.6f} ran to its bound: the views do not constrain the model's shape")
    if not np.all(np.isfinite(np.diag(cov))):
        problems.append("the covariance is singular: some parameter is not determined by these views")
        ok = False
    for n in TILT_NAMES:
        if n in fitter.layout.names and abs(fitter.value(x_i, n)) > 0.999 * MAX_TILT:
            ok = False
            problems.append(f"the lens tilt reached its bound ({math.degrees(MAX_TILT):.0f} degrees): that is no "
                            "small misalignment, the model is missing something else (distortion, or the mirror "
                            "is not hyperbolic); drop --tilt or add --distortion")
    return ok, problems, unphysical


def _unified_distortion(model: CameraModel | None) -> tuple[float, float, float, float]:
    """(k1, k2, p1, p2) of ``model`` on the unified plane (cv2.omnidir's convention, the optimiser's)."""
    k = tuple(float(v) for v in getattr(model, "distortion", (0.0,) * 4))
    if isinstance(model, HyperbolicCamera) and any(k):
        s = math.sqrt(max(1.0 - model.to_unified()[0] ** 2, 0.0))  # pinhole plane -> unified plane
        k = (k[0] * s**2, k[1] * s**4, k[2] * s, k[3] * s)
    return k


def _poses_for(fitter: _Fitter, x: NDArray, prob: _Problem) -> NDArray:
    """The poses of ``prob``'s views taken from ``x`` (whose views are ``fitter.prob``'s)."""
    old = {k: v for v, k in enumerate(fitter.prob.det_index)}
    poses = x[fitter.n_i:].reshape(-1, 6)
    return np.concatenate([poses[old[k]] for k in prob.det_index])


def check_free_set(free: set[str], prior: MirrorPrior = MirrorPrior()) -> None:
    """Refuse a set of free parameters that images cannot determine (docs/maths.md §2).

    Raises
    ------
    ParameterError
        When xi (or b/a) and lens distortion are both free and no prior pins one of them.
    """
    if "xi" in free and (free & set(DIST_NAMES)) and prior.implied_ratio() is None:
        raise ParameterError("xi and lens distortion cannot both be free: they are degenerate together "
                             "(docs/maths.md §2: corr(xi, k1) = 1.000 for 20 boards). Fix xi from the datasheet's b/a, "
                             "or fix the distortion at zero")
