"""The central models' projection with its gradients, in one place (docs/maths.md §11).

Every central model of the registry projects through the same chain, in the unified
parameters the calibration fits (docs/maths.md §9):

    p (mirror frame) -> m = p_xy / (xi |p| - p_z)                    (the unified plane)
      -> x0 = s m       (s = sqrt(1 - xi²) on a hyperbolic mirror's pinhole plane, else 1)
      -> x1 = proj(R_xy(tilt)ᵀ (x0, 1))                              (a tilted lens; hyperbolic only)
      -> xd = distort(x1; k1, k2, p1, p2)                            (radial and tangential)
      -> q = c + (gamma / s) xd

:func:`chain_project` evaluates it with the analytic derivatives with respect to the point and to
the flat parameter vector :data:`THETA` = (xi, gamma, cx, cy, k1, k2, p1, p2, tilt_x, tilt_y);
:func:`chain_parameters` gives a model's vector. Every central catadioptric model
(:class:`~panocal.models.HyperbolicCamera`, :class:`~panocal.models.ParaboloidCamera`,
:class:`~panocal.models.UnifiedCamera`) has it through :class:`ChainProjection`: ``model.theta``, its
inverse ``model.with_theta(theta)``, and ``model.project_with_gradients(p)`` (pixels, d q / d p and
d q / d theta, as mrcal's ``project(..., get_gradients=True)``), which the calibration's solver calls
(:meth:`panocal.calibration.fit._Fitter.jacobian`). The tests check the chain against each model's
own ``project`` and against finite differences (``tests/models/test_chain.py``).

>>> from panocal.models import HyperbolicCamera
>>> cam = HyperbolicCamera(a=0.015, b=0.0125, f=900.0, cx=639.5, cy=639.5)
>>> p = np.array([[0.3, -0.2, -0.1]])
>>> theta, pinhole = chain_parameters(cam)
>>> q, dq_dp, dq_dtheta = chain_project(p, theta, pinhole=pinhole)
>>> bool(np.allclose(q, cam.project(p)))
True
>>> q2, _, J = cam.project_with_gradients(p)
>>> bool(np.allclose(q2, q)), J.shape
(True, (1, 2, 10))
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ParameterError, check_shape

__all__ = ["THETA", "ChainProjection", "chain_parameters", "chain_project"]

#: the chain's flat parameter vector
THETA = ("xi", "gamma", "cx", "cy", "k1", "k2", "p1", "p2", "tilt_x", "tilt_y")


def _rot_xy(rx: float, ry: float) -> NDArray:
    """R_x(rx) R_y(ry): the lens tilt (rad), as :class:`~panocal.models.HyperbolicCamera`'s."""
    cx_, sx_, cy_, sy_ = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cx_, -sx_], [0.0, sx_, cx_]])
    Ry = np.array([[cy_, 0.0, sy_], [0.0, 1.0, 0.0], [-sy_, 0.0, cy_]])
    return Rx @ Ry


def chain_parameters(model) -> tuple[NDArray, bool]:
    """``(theta, pinhole)`` of a central registered model: its :data:`THETA` vector (10,) and
    whether its distortion lives on the pinhole plane (a hyperbolic mirror's) rather than on the
    unified plane (the paraboloid's and the unified model's). A model with a lens offset is not
    central and has no chain (ParameterError)."""
    if not getattr(model, "central", True):
        raise ParameterError(f"{getattr(model, 'name', type(model).__name__)}: a non-central model (lens offset) "
                             "has no unified projection chain")
    xi, gamma = model.to_unified()
    k = tuple(float(v) for v in getattr(model, "distortion", (0.0, 0.0, 0.0, 0.0)))
    tilt = tuple(float(v) for v in getattr(model, "misalignment", (0.0, 0.0))[:2])
    pinhole = bool(getattr(type(model), "chain_pinhole", False))
    return np.array([xi, gamma, model.cx, model.cy, *k, *tilt], dtype=float), pinhole


def chain_project(p: ArrayLike, theta: ArrayLike, *, pinhole: bool) -> tuple[NDArray, NDArray, NDArray]:
    """The chain's pixels and gradients.

    Parameters
    ----------
    p : (N, 3) points in the mirror frame (any length unit).
    theta : (10,) :data:`THETA` (xi; gamma, cx, cy in px; the distortion coefficients of the plane
        the model distorts; the tilt in rad).
    pinhole : distortion and tilt on the pinhole plane (s = sqrt(1 - xi²)); else s = 1 and no tilt.

    Returns
    -------
    q : (N, 2) px; dq_dp : (N, 2, 3) px per unit length; dq_dtheta : (N, 2, 10) in THETA's order.
    """
    p = np.asarray(p, dtype=float)
    xi, gamma, cx, cy, k1, k2, p1, p2, rx, ry = (float(v) for v in theta)
    s = math.sqrt(1.0 - xi * xi) if pinhole else 1.0
    f = gamma / s
    N = len(p)
    Rn = np.linalg.norm(p, axis=1)
    D = xi * Rn - p[:, 2]
    m = p[:, :2] / D[:, None]
    dD_dp = xi * p / Rn[:, None]
    dD_dp[:, 2] -= 1.0
    dm_dp = np.zeros((N, 2, 3))
    dm_dp[:, 0, 0] = dm_dp[:, 1, 1] = 1.0 / D
    dm_dp -= (m / D[:, None])[:, :, None] * dD_dp[:, None, :]
    dm_dxi = -m * (Rn / D)[:, None]
    x0 = s * m
    dx0_dxi = s * dm_dxi - (xi / s) * m if pinhole else dm_dxi
    dx1_drx = dx1_dry = np.zeros((N, 2))
    if pinhole:  # the tilt's homography (the identity at tilt 0, with its derivatives there)
        Rt = _rot_xy(rx, ry).T
        vv = np.column_stack([x0, np.ones(N)]) @ Rt.T
        x1 = vv[:, :2] / vv[:, 2:]
        # d x1 / d vv = [I, -x1] / vz ; d vv / d x0 = Rt[:, :2]
        Jv = np.zeros((N, 2, 3))
        Jv[:, 0, 0] = Jv[:, 1, 1] = 1.0 / vv[:, 2]
        Jv[:, :, 2] = -x1 / vv[:, 2:]
        J1 = Jv @ Rt[:, :2]
        cx_, sx_ = math.cos(rx), math.sin(rx)
        cy_, sy_ = math.cos(ry), math.sin(ry)
        Rx = np.array([[1, 0, 0], [0, cx_, -sx_], [0, sx_, cx_]])
        Ry = np.array([[cy_, 0, sy_], [0, 1, 0], [-sy_, 0, cy_]])
        dRx = np.array([[0, 0, 0], [0, -sx_, -cx_], [0, cx_, -sx_]])
        dRy = np.array([[-sy_, 0, cy_], [0, 0, 0], [-cy_, 0, -sy_]])
        v0 = np.column_stack([x0, np.ones(N)])
        dx1_drx = np.einsum("nij,nj->ni", Jv, v0 @ (Ry.T @ dRx.T).T)
        dx1_dry = np.einsum("nij,nj->ni", Jv, v0 @ (dRy.T @ Rx.T).T)
    else:
        x1 = x0
        J1 = np.broadcast_to(np.eye(2), (N, 2, 2))
    X, Y = x1[:, 0], x1[:, 1]
    r2 = X * X + Y * Y
    rad = 1 + k1 * r2 + k2 * r2 * r2
    xd = np.column_stack([X * rad + 2 * p1 * X * Y + p2 * (r2 + 2 * X * X),
                          Y * rad + p1 * (r2 + 2 * Y * Y) + 2 * p2 * X * Y])
    drad = k1 + 2 * k2 * r2  # d rad / d r2
    Jd = np.empty((N, 2, 2))
    Jd[:, 0, 0] = rad + 2 * X * X * drad + 2 * p1 * Y + 6 * p2 * X
    Jd[:, 0, 1] = 2 * X * Y * drad + 2 * p1 * X + 2 * p2 * Y
    Jd[:, 1, 0] = 2 * X * Y * drad + 2 * p1 * X + 2 * p2 * Y
    Jd[:, 1, 1] = rad + 2 * Y * Y * drad + 6 * p1 * Y + 2 * p2 * X
    dxd_dk = np.stack([np.column_stack([X * r2, Y * r2]), np.column_stack([X * r2 * r2, Y * r2 * r2]),
                       np.column_stack([2 * X * Y, r2 + 2 * Y * Y]), np.column_stack([r2 + 2 * X * X, 2 * X * Y])],
                      axis=2)  # (N, 2, 4)
    JdJ1 = Jd @ J1  # (N, 2, 2): d xd / d x0
    q = np.column_stack([cx + f * xd[:, 0], cy + f * xd[:, 1]])
    dq_dtheta = np.zeros((N, 2, len(THETA)))
    df_dxi = gamma * xi / s**3 if pinhole else 0.0
    dq_dtheta[:, :, 0] = xd * df_dxi + f * np.einsum("nij,nj->ni", JdJ1, dx0_dxi)
    dq_dtheta[:, :, 1] = xd / s
    dq_dtheta[:, 0, 2] = 1.0
    dq_dtheta[:, 1, 3] = 1.0
    dq_dtheta[:, :, 4:8] = f * dxd_dk
    if pinhole:
        dq_dtheta[:, :, 8] = f * np.einsum("nij,nj->ni", Jd, dx1_drx)
        dq_dtheta[:, :, 9] = f * np.einsum("nij,nj->ni", Jd, dx1_dry)
    dq_dp = f * s * np.einsum("nij,njk->nik", JdJ1, dm_dp)
    return q, dq_dp, dq_dtheta


def distortion_clause(k) -> str:
    """``", k = (k1, k2, p1, p2)"`` for a summary, or nothing when there is no distortion."""
    return f", k = ({', '.join(f'{v:.4g}' for v in k)})" if any(k) else ""


class ChainProjection:
    """Mixin of the central catadioptric models: the chain on the model's flat vector :data:`THETA`.

    A family sets :attr:`chain_pinhole` (its distortion and tilt on the pinhole plane, as a
    hyperbolic mirror's) and implements ``_with_theta(xi, gamma, cx, cy, k, tilt)``. What the
    calibration asks of a chain family and is alike for all of them is here too
    (:class:`~panocal.models.family.CalibrationFamily`): θ is :data:`THETA`, the starts are a
    multi-start over ξ from the line-image γ, and the unified parameters other families start from
    are θ itself with the distortion on the unified plane (:meth:`unified_theta`).
    """

    #: whether the family distorts (and tilts) on the pinhole plane rather than the unified plane
    chain_pinhole: ClassVar[bool] = False
    #: the solver's vector (docs/maths.md §11)
    theta_names: ClassVar[tuple[str, ...]] = THETA

    def kalibr_intrinsics(self) -> dict:
        """Kalibr's camchain entry: ``camera_model: omni`` with ``distortion_model: radtan``,
        ``intrinsics [xi, fu, fv, pu, pv]`` and omnidir's distortion (the unified plane's)."""
        ocv = self.opencv_params()
        gamma = float(ocv["K"][0, 0])
        return {"camera_model": "omni", "distortion_model": "radtan",
                "intrinsics": [float(ocv["xi"][0, 0]), gamma, gamma, float(self.cx), float(self.cy)],
                "distortion_coeffs": [float(v) for v in np.ravel(ocv["D"])]}

    @classmethod
    def start_thetas(cls, c0, gamma0, rim_px, xi_starts) -> list[dict[str, float]]:
        """One start per ξ of ``xi_starts`` (one start when the family fixes ξ), each from the line-image
        γ and the image centre ``c0``."""
        xis = (cls.fixed_theta["xi"],) if "xi" in cls.fixed_theta else tuple(xi_starts)
        return [{"xi": float(xi), "gamma": float(gamma0), "cx": float(c0[0]), "cy": float(c0[1])} for xi in xis]

    def _unified_scale(self, xi: float) -> NDArray:
        """(4,) factors from this family's distortion (k1, k2, p1, p2) to the unified plane's: 1, or
        for a family distorting on the pinhole plane (s², s⁴, s, s), s = sqrt(1 - xi²) (docs/maths.md §9)."""
        if not self.chain_pinhole:
            return np.ones(4)
        s = math.sqrt(max(1.0 - xi * xi, 0.0))
        return np.array([s * s, s**4, s, s])

    def unified_theta(self) -> dict[str, float]:
        """θ with the distortion on the unified plane (cv2.omnidir's convention): the parameters any
        chain family starts from."""
        values = self.fitted_values()  # also for a non-central model, which has no chain of its own
        t = {n: float(values.get(n, 0.0)) for n in THETA}
        k = np.array([t[n] for n in THETA[4:8]]) * self._unified_scale(t["xi"])
        t.update({n: float(v) for n, v in zip(THETA[4:8], k)})
        return t

    @classmethod
    def theta_from_unified(cls, u: dict[str, float]) -> dict[str, float] | None:
        """This family's θ from unified parameters (None where their ξ is outside the family's
        bounds or differs from the ξ it fixes)."""
        xi = float(u.get("xi", 1.0))
        lo, hi = cls.theta_bounds.get("xi", (-math.inf, math.inf))
        if "xi" in cls.fixed_theta:
            xi = cls.fixed_theta["xi"]
        elif not lo <= xi <= hi:
            return None
        t = {n: float(u.get(n, 0.0)) for n in THETA}
        t["xi"] = xi
        if cls.chain_pinhole:
            s = math.sqrt(max(1.0 - xi * xi, 1e-300))
            t.update({n: t[n] / f for n, f in zip(THETA[4:8], (s * s, s**4, s, s))})
        else:
            t["tilt_x"] = t["tilt_y"] = 0.0
        return t

    @property
    def theta(self) -> NDArray:
        """(10,) the model's :data:`THETA` vector (ParameterError for a non-central model)."""
        return chain_parameters(self)[0]

    def with_theta(self, theta: ArrayLike):
        """The model with its :data:`THETA` vector replaced by ``theta`` (10,), its size (b, h) and
        image limits kept."""
        t = np.asarray(theta, dtype=float)
        if t.shape != (len(THETA),) or not np.all(np.isfinite(t)):
            raise ParameterError(f"{self.name}: theta must be ({len(THETA)},) finite [{', '.join(THETA)}], got "
                                 f"{t.shape if t.shape != (len(THETA),) else t.tolist()}")
        if not self.chain_pinhole and np.any(t[8:] != 0.0):
            raise ParameterError(f"{self.name}: the model has no lens tilt, got tilt_x, tilt_y = {t[8:].tolist()}")
        return self._with_theta(float(t[0]), float(t[1]), float(t[2]), float(t[3]), tuple(float(v) for v in t[4:8]),
                                (float(t[8]), float(t[9])))

    def _with_theta(self, xi: float, gamma: float, cx: float, cy: float, k: tuple, tilt: tuple):
        raise NotImplementedError

    def project_with_gradients(self, p_mirror: ArrayLike, check: bool = True) -> tuple[NDArray, NDArray, NDArray]:
        """The model's pixels with their gradients (distortion and tilt included).

        Parameters
        ----------
        p_mirror : (..., 3) points in the mirror frame (the model's length unit).
        check : NaN pixels where the model sees nothing (as :meth:`project`); else the chain's
            values everywhere (the solver's choice, as ``project(..., check=False)``).

        Returns
        -------
        q : (..., 2) px; dq_dp : (..., 2, 3) px per unit length; dq_dtheta : (..., 2, 10) d q / d
        :attr:`theta`, in :data:`THETA`'s order.
        """
        p = check_shape(p_mirror, "...,3", "p_mirror")
        theta, pinhole = chain_parameters(self)
        flat = p.reshape(-1, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            q, dq_dp, dq_dtheta = chain_project(flat, theta, pinhole=pinhole)
        if check:
            ok = np.isfinite(self.project(flat)[:, 0])
            q = np.where(ok[:, None], q, np.nan)
        lead = p.shape[:-1]
        return q.reshape(lead + (2,)), dq_dp.reshape(lead + (2, 3)), dq_dtheta.reshape(lead + (2, len(THETA)))
