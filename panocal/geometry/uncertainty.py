"""How well a rig of panorama cameras fixes a point: the covariance of ray triangulation.

Each camera i (centre ``C_i``, rotation-free, docs/maths.md §0) measures the point X in its equirectangular
panorama (docs/maths.md §3) as ``u = s * azimuth``, ``v = s * elevation`` of ``X - C_i``, with
``s = pano_scale = width / (2 pi)`` px/rad and independent isotropic noise ``sigma_px`` on both
coordinates. The maximum-likelihood (Gauss-Newton on panorama pixels) triangulation then has,
to first order, the covariance::

    Sigma(X) = ( sum_i  J_i^T J_i  s^2 / sigma^2 )^-1

where ``J_i`` is the 2 x 3 Jacobian of (azimuth, elevation) of ``X - C_i`` with respect to X::

    d azimuth / dX   = (-y, x, 0) / rho^2
    d elevation / dX = (-z x / rho, -z y / rho, rho) / r^2      ((x, y, z) = X - C_i, rho^2 = x^2 + y^2,
                                                                 r^2 = rho^2 + z^2)

Ray triangulation has no critical plane (docs/maths.md §6): Sigma is finite wherever two cameras see X from
different places, and only X on the line of those two cameras leaves depth unobservable.

Examples
--------
>>> import numpy as np
>>> C = np.array([[0.3, 0.3, 0.3], [0.3, 0.3, -0.3], [-0.3, -0.3, 0.3], [-0.3, -0.3, -0.3]])
>>> cov = triangulation_covariance([[3.0, 0.0, 0.0], [6.0, 0.0, 0.0]], C, 4000 / (2 * np.pi), 0.5)
>>> (1e3 * expected_error(cov)).round(1).tolist()      # mm; about 4x at twice the distance
[8.4, 33.4]
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ParameterError, ShapeError, check_shape

__all__ = ["pano_scale_from_width", "angle_jacobian", "triangulation_information", "triangulation_covariance",
           "expected_error"]

#: A point closer than this (m) to a camera's axis has no defined azimuth in that camera (the zenith
#: and nadir are never imaged, docs/maths.md §6): the camera does not count.
AXIS_EPS_M = 1e-9


def pano_scale_from_width(width_px: float) -> float:
    """The equirectangular scale ``f_s = W / (2 pi)`` (px/rad) of a full-turn panorama ``width_px`` wide."""
    if not width_px > 0:
        raise ParameterError(f"panorama width must be > 0 px, got {width_px!r}")
    return float(width_px) / (2 * math.pi)


def angle_jacobian(v: ArrayLike) -> NDArray:
    """(..., 2, 3) the Jacobian of (azimuth, elevation) (rad) of ``v`` (..., 3) (m) with respect to v (rad/m).

    Rows are NaN where ``v`` is within :data:`AXIS_EPS_M` of the z axis (no azimuth).

    >>> angle_jacobian([1.0, 0.0, 0.0]).tolist()
    [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    v = check_shape(v, "...,3", "v")
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    rho2 = x * x + y * y
    rho = np.sqrt(rho2)
    r2 = rho2 + z * z
    ok = rho > AXIS_EPS_M
    with np.errstate(invalid="ignore", divide="ignore"):
        ia = np.where(ok, 1.0 / rho2, np.nan)
        ie = np.where(ok, 1.0 / r2, np.nan)
        zr = np.where(ok, z / rho, np.nan)
    J = np.empty(v.shape[:-1] + (2, 3))
    J[..., 0, 0] = -y * ia
    J[..., 0, 1] = x * ia
    J[..., 0, 2] = 0.0 * ia
    J[..., 1, 0] = -zr * x * ie
    J[..., 1, 1] = -zr * y * ie
    J[..., 1, 2] = rho * ie
    return J + 0.0


def _prepare(X, C, visible):
    X = check_shape(X, "...,3", "X")
    C = check_shape(C, "N,3", "C")
    v = X[..., None, :] - C                                          # (..., N, 3)
    seen = v[..., 0] ** 2 + v[..., 1] ** 2 > AXIS_EPS_M ** 2
    if visible is not None:
        vis = np.asarray(visible, dtype=bool)
        try:
            seen = seen & np.broadcast_to(vis, seen.shape)
        except ValueError:
            raise ShapeError(f"visible must broadcast to {seen.shape} (points x cameras), got {vis.shape}") from None
    return v, seen


def triangulation_information(X: ArrayLike, C: ArrayLike, pano_scale: float, sigma_px: float,
                              visible: ArrayLike | None = None) -> tuple[NDArray, NDArray]:
    """The Fisher information of X from every camera's panorama observation.

    Parameters are as in :func:`triangulation_covariance`.

    Returns
    -------
    info : (..., 3, 3) ``sum_i J_i^T J_i s^2 / sigma^2`` over the cameras that see X, 1/m^2.
    n_seen : (...,) int, how many cameras see X.
    """
    if not pano_scale > 0 or not sigma_px > 0:
        raise ParameterError(f"pano_scale and sigma_px must be > 0, got {pano_scale!r} and {sigma_px!r}")
    v, seen = _prepare(X, C, visible)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]                                   # (..., N) m
    rho2 = x * x + y * y
    r2 = rho2 + z * z
    with np.errstate(invalid="ignore", divide="ignore"):
        wa = np.where(seen, 1.0 / np.where(seen, rho2 * rho2, 1.0), 0.0)
        we = np.where(seen, 1.0 / np.where(seen, r2 * r2 * rho2, 1.0), 0.0)
    # J^T J = a a^T + e e^T per camera: a = (-y, x, 0) / rho^2 = d azimuth / dX, and
    # e = (-z x, -z y, rho^2) / (r^2 rho) = d elevation / dX; wa = 1 / rho^4, we = 1 / (r^4 rho^2)
    zx, zy = z * x, z * y
    w = (pano_scale / sigma_px) ** 2
    info = np.empty(x.shape[:-1] + (3, 3))
    info[..., 0, 0] = (wa * y * y + we * zx * zx).sum(axis=-1)
    info[..., 1, 1] = (wa * x * x + we * zy * zy).sum(axis=-1)
    info[..., 2, 2] = (we * rho2 * rho2).sum(axis=-1)
    info[..., 0, 1] = info[..., 1, 0] = (-wa * x * y + we * zx * zy).sum(axis=-1)
    info[..., 0, 2] = info[..., 2, 0] = (-we * zx * rho2).sum(axis=-1)
    info[..., 1, 2] = info[..., 2, 1] = (-we * zy * rho2).sum(axis=-1)
    info *= w
    return info, seen.sum(axis=-1)


def _inverse_3x3(A: NDArray, rcond: float = 1e-13) -> NDArray:
    """(..., 3, 3) inverse by the adjugate; ``inf`` where A is singular to ``rcond``."""
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 0], A[..., 1, 1], A[..., 1, 2]
    g, h, k = A[..., 2, 0], A[..., 2, 1], A[..., 2, 2]
    adj = np.stack([
        np.stack([e * k - f * h, c * h - b * k, b * f - c * e], axis=-1),
        np.stack([f * g - d * k, a * k - c * g, c * d - a * f], axis=-1),
        np.stack([d * h - e * g, b * g - a * h, a * e - b * d], axis=-1)], axis=-2)
    det = a * adj[..., 0, 0] + b * adj[..., 1, 0] + c * adj[..., 2, 0]
    scale = (np.abs(A).sum(axis=(-1, -2)) / 3.0) ** 3
    ok = np.isfinite(det) & (det > rcond * scale)
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = adj / np.where(ok, det, 1.0)[..., None, None]
    return np.where(ok[..., None, None], inv, np.inf)


def triangulation_covariance(X: ArrayLike, C: ArrayLike, pano_scale: float, sigma_px: float,
                             visible: ArrayLike | None = None) -> NDArray:
    """First-order covariance of the ML triangulation of X from every camera's panorama.

    Parameters
    ----------
    X : (..., 3) points, rig frame, m.
    C : (N, 3) camera centres (mirror foci), rig frame, m; the cameras are rotation-free.
    pano_scale : equirectangular scale s, px/rad (:func:`pano_scale_from_width`: 636.6 for 4000 px).
    sigma_px : standard deviation of the noise on each panorama coordinate (u and v), px.
    visible : optional (..., N) bool (broadcast against X's batch): which cameras see each point.
        A camera never sees a point within :data:`AXIS_EPS_M` of its axis (or at its centre).

    Returns
    -------
    (..., 3, 3) covariance of X, m^2, rig frame. Every entry is ``inf`` where fewer than two
    cameras see X, or where the rays that see it leave X undetermined (X on the line of the only
    two cameras that see it).

    Examples
    --------
    >>> import numpy as np
    >>> C = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    >>> cov = triangulation_covariance([[0.5, 2.0, 0.0]], C, 1.0, 1e-3, visible=[[True, False]])
    >>> bool(np.isinf(cov).all())
    True
    """
    info, n_seen = triangulation_information(X, C, pano_scale, sigma_px, visible)
    cov = _inverse_3x3(info)
    return np.where((n_seen >= 2)[..., None, None], cov, np.inf)


def expected_error(cov: ArrayLike) -> NDArray:
    """(...,) RMS 3-D error ``sqrt(trace(cov))`` (m) of (..., 3, 3) covariances (m^2); inf stays inf."""
    cov = check_shape(cov, "...,3,3", "cov")
    with np.errstate(invalid="ignore"):
        return np.sqrt(np.trace(cov, axis1=-2, axis2=-1))
