"""Ray triangulation for rotation-free rigs, vectorised over points (docs/maths.md §7's default).

Every camera i of the rig has its centre ``C_i`` (rig frame, m) and observes a unit ray ``d_i``
toward the point, or nothing (a visibility mask). Three estimators:

* :func:`triangulate_midpoint`: the point nearest to all rays in the least-squares sense,
  ``sum_i |(I - d_i d_iᵀ)(X - C_i)|² -> min`` (a 3x3 solve per point);
* :func:`triangulate_dlt`: the homogeneous DLT on ``d_i × (X - C_i) = 0`` (an SVD per point);
* :func:`refine_gauss_newton`: maximum likelihood for equirectangular panorama pixels
  (u = s·azimuth, v = s·elevation, s px/rad, isotropic noise), Gauss-Newton from either.

Ray triangulation needs two or more cameras, has no critical plane (docs/maths.md §6), and matches the ML
estimate (docs/maths.md §7). Batch axes come first: ``d`` is (..., N, 3) for N cameras.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ParameterError, check_shape
from panocal.geometry.epipolar import exact_plane_conditioning

__all__ = ["TriangulationResult", "triangulate_midpoint", "triangulate_dlt", "refine_gauss_newton", "triangulate",
           "pano_residuals", "azimuth_elevation"]


def _inputs(C, d, visible):
    C = check_shape(C, "N,3", "C")
    d = check_shape(d, "...,3", "d")
    if d.ndim < 2 or d.shape[-2] != C.shape[0]:
        raise ParameterError(f"triangulate: d must be (..., {C.shape[0]}, 3) for {C.shape[0]} cameras, got {d.shape}")
    if visible is None:
        visible = np.all(np.isfinite(d), axis=-1)
    else:
        visible = np.asarray(visible, bool) & np.all(np.isfinite(d), axis=-1)
        if visible.shape != d.shape[:-1]:
            raise ParameterError(f"triangulate: visible must be {d.shape[:-1]}, got {visible.shape}")
    d = np.where(visible[..., None], d, 0.0)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    d = np.divide(d, n, out=np.zeros_like(d), where=n > 0)
    return C, d, visible


def triangulate_midpoint(C: ArrayLike, d: ArrayLike, visible: ArrayLike | None = None) -> NDArray:
    """Linear least-squares (midpoint) triangulation.

    Parameters
    ----------
    C : (N, 3) camera centres, rig frame, m.
    d : (..., N, 3) rays from each centre toward the point (normalised here), rig frame.
    visible : (..., N) which cameras see the point (default: the finite rays).

    Returns
    -------
    (..., 3) points, rig frame, m; NaN where fewer than two cameras see a point or the rays are parallel.

    Examples
    --------
    >>> C = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    >>> X = np.array([0.3, 2.0, 0.5])
    >>> triangulate_midpoint(C, X - C).round(12).tolist()
    [0.3, 2.0, 0.5]
    """
    C = check_shape(C, "N,3", "C")
    d = check_shape(d, "...,3", "d")
    if d.ndim < 2 or d.shape[-2] != C.shape[0]:
        raise ParameterError(f"triangulate: d must be (..., {C.shape[0]}, 3) for {C.shape[0]} cameras, got {d.shape}")
    d2 = np.ascontiguousarray(d.reshape(-1, d.shape[-2], 3))
    vis = _visible(visible, d2.shape[:2])
    out = np.empty((d2.shape[0], 3))
    _midpoint_kernel(np.ascontiguousarray(C), d2, vis, out)
    return out.reshape(*d.shape[:-2], 3)


#: A point whose epipolar planes' conditioning (σ3/σ1) is below this is flagged near-critical.
NEAR_CRITICAL = 0.02


def _visible(visible, shape) -> NDArray:
    """(M, N) uint8 visibility for the kernels (1 everywhere when None)."""
    if visible is None:
        return np.ones(shape, np.uint8)
    return np.ascontiguousarray(np.asarray(visible, bool).reshape(shape), dtype=np.uint8)


# The per-point solves are compiled (numba): a loop over points, each a sum over its cameras and a
# 3x3 solve in registers. numpy's array-at-a-time form of the same arithmetic makes one pass over
# memory per operation, 2-3 times slower. The kernels release the GIL.
@numba.njit(cache=True, nogil=True)
def _midpoint_kernel(C, d, vis, out):  # pragma: no cover - compiled
    """out[m] = the midpoint of rays d[m] (N, 3) (any length; unseen: vis 0, zero or non-finite)
    from centres C (N, 3): A X = b with A = sum_i (I - d_i d_iᵀ / |d_i|²), b = sum_i (...) C_i,
    solved by the symmetric adjugate; NaN where A is singular (fewer than two rays, or parallel)."""
    M, N = d.shape[0], d.shape[1]
    for m in range(M):
        a00 = a11 = a22 = a01 = a02 = a12 = 0.0
        b0 = b1 = b2 = 0.0
        for i in range(N):
            x, y, z = d[m, i, 0], d[m, i, 1], d[m, i, 2]
            n2 = x * x + y * y + z * z
            if vis[m, i] == 0 or not (0.0 < n2 < np.inf):
                continue
            r = 1.0 / n2
            p00, p11, p22 = 1.0 - x * x * r, 1.0 - y * y * r, 1.0 - z * z * r
            p01, p02, p12 = -x * y * r, -x * z * r, -y * z * r
            a00 += p00
            a11 += p11
            a22 += p22
            a01 += p01
            a02 += p02
            a12 += p12
            cx, cy, cz = C[i, 0], C[i, 1], C[i, 2]
            b0 += p00 * cx + p01 * cy + p02 * cz
            b1 += p01 * cx + p11 * cy + p12 * cz
            b2 += p02 * cx + p12 * cy + p22 * cz
        # A is dimensionless (sums of projectors): singular below an absolute determinant
        x0, x1, x2, ok = _solve3(a00, a11, a22, a01, a02, a12, b0, b1, b2, 1e-12)
        if ok:
            out[m, 0], out[m, 1], out[m, 2] = x0, x1, x2
        else:
            out[m, 0] = out[m, 1] = out[m, 2] = np.nan


@numba.njit(cache=True, nogil=True, inline="always")
def _solve3(a00, a11, a22, a01, a02, a12, b0, b1, b2, det_min):  # pragma: no cover - compiled
    """The solution of the symmetric system [[a00 a01 a02] [a01 a11 a12] [a02 a12 a22]] x = b by
    the adjugate, and whether det > ``det_min`` (if not, x is 0)."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    if not det > det_min:
        return 0.0, 0.0, 0.0, False
    r = 1.0 / det
    return ((c00 * b0 + c01 * b1 + c02 * b2) * r, (c01 * b0 + c11 * b1 + c12 * b2) * r,
            (c02 * b0 + c12 * b1 + c22 * b2) * r, True)


def triangulate_dlt(C: ArrayLike, d: ArrayLike, visible: ArrayLike | None = None) -> NDArray:
    """Homogeneous DLT triangulation: the null vector of the stacked ``[d]× [I | -C]`` rows.

    Shapes as for :func:`triangulate_midpoint`. Rows of invisible cameras are zero.
    """
    C, d, vis = _inputs(C, d, visible)
    z = np.zeros(d.shape[:-1])
    # [d]_x (X - C) = 0  ->  [d]_x X - [d]_x C = 0, three rows per camera (rank 2)
    K = np.stack([np.stack([z, -d[..., 2], d[..., 1]], -1),
                  np.stack([d[..., 2], z, -d[..., 0]], -1),
                  np.stack([-d[..., 1], d[..., 0], z], -1)], axis=-2)    # (..., N, 3, 3)
    KC = np.einsum("...nij,nj->...ni", K, C)
    rows = np.concatenate([K, -KC[..., None]], axis=-1) * vis[..., None, None]   # (..., N, 3, 4)
    A = rows.reshape(*rows.shape[:-3], -1, 4)
    # normalise the scale (the centres are metres) for a well-conditioned SVD
    _, _, vt = np.linalg.svd(A)
    h = vt[..., -1, :]
    ok = (vis.sum(axis=-1) >= 2) & (np.abs(h[..., 3]) > 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        X = h[..., :3] / h[..., 3:4]
    return np.where(ok[..., None], X, np.nan)


def azimuth_elevation(v: ArrayLike) -> NDArray:
    """(..., 2) azimuth atan2(y, x) and elevation atan2(z, hypot(x, y)) of vectors (..., 3), rad."""
    v = np.asarray(v, float)
    return np.stack([np.arctan2(v[..., 1], v[..., 0]), np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1]))], -1)


def pano_residuals(X: ArrayLike, C: ArrayLike, ae_obs: ArrayLike, pano_scale: float) -> NDArray:
    """(..., N, 2) panorama-pixel residuals (predicted - observed) of points X (..., 3) seen from
    centres C (N, 3) as (azimuth, elevation) ``ae_obs`` (..., N, 2) rad; azimuth wrapped to (-pi, pi]."""
    ae = azimuth_elevation(np.asarray(X, float)[..., None, :] - np.asarray(C, float))
    r = ae - np.asarray(ae_obs, float)
    r[..., 0] = (r[..., 0] + np.pi) % (2 * np.pi) - np.pi
    return pano_scale * r


def refine_gauss_newton(X0: ArrayLike, C: ArrayLike, d: ArrayLike, pano_scale: float,
                        visible: ArrayLike | None = None, iters: int = 1) -> NDArray:
    """Gauss-Newton on equirectangular panorama pixels, all points at once.

    The residuals of camera i are ``s sin(az_pred - az_obs)`` and ``s sin(el_pred - el_obs)``
    (s = ``pano_scale``): the panorama-pixel residuals to third order (at 1 px on a 4000 px
    panorama the two differ by 1e-7 px), and free of atan2 and of the azimuth's wrap-around.
    Each point is refined on its own (a compiled loop): the 3x3 normal equations are accumulated
    camera by camera and solved by the adjugate; cameras whose ray is unseen are left out.

    Parameters
    ----------
    X0 : (..., 3) starting points, rig frame, m.
    C : (N, 3) camera centres, rig frame, m.
    d : (..., N, 3) observed rays, rig frame (unit or not; NaN where unseen).
    pano_scale : px per rad (panorama width / 2 pi).
    visible : (..., N) which observations exist (default: the finite ones).
    iters : Gauss-Newton steps. From the midpoint one reaches the optimum to well below the noise:
        on docs/maths.md §7's setup (0.5 px, 1.5-10 m) the point is then a median 0.4 µm (max 43 µm) from
        the converged optimum, against a median error of 12 mm; each further step divides that
        distance by about 10^4.

    Returns
    -------
    (..., 3) refined points; a point whose cost does not go down keeps ``X0``.
    """
    C = check_shape(C, "N,3", "C")
    X0 = np.asarray(X0, float)
    d = np.asarray(d, float)
    if d.ndim < 2 or d.shape[-2] != C.shape[0]:
        raise ParameterError(f"triangulate: d must be (..., {C.shape[0]}, 3) for {C.shape[0]} cameras, got {d.shape}")
    flat = np.ascontiguousarray(X0.reshape(-1, 3))
    dd = np.ascontiguousarray(d.reshape(flat.shape[0], -1, 3))
    out = np.empty_like(flat)
    _gauss_newton_kernel(flat, np.ascontiguousarray(C), dd, _visible(visible, dd.shape[:2]), float(pano_scale),
                         int(iters), out)
    return out.reshape(X0.shape)


@numba.njit(cache=True, nogil=True, inline="always")
def _observed(d, m, i):  # pragma: no cover - compiled
    """Camera i's observation of point m as (cos el, sin el, unit horizontal x, y), or h < 0 when unseen."""
    x, y, z = d[m, i, 0], d[m, i, 1], d[m, i, 2]
    n = np.sqrt(x * x + y * y + z * z)
    if not (0.0 < n < np.inf):
        return -1.0, 0.0, 0.0, 0.0
    hn = np.sqrt(x * x + y * y)
    if hn > 0.0:
        return hn / n, z / n, x / hn, y / hn
    return 0.0, z / n, 0.0, 0.0


@numba.njit(cache=True, nogil=True)
def _gn_pass(x, y, z, C, d, vis, m, s, want_normal):  # pragma: no cover - compiled
    """The cost at (x, y, z) and, when ``want_normal``, the normal equations JᵀJ, Jᵀr (px)."""
    cost = 0.0
    H0 = H1 = H2 = H3 = H4 = H5 = g0 = g1 = g2 = 0.0
    for i in range(C.shape[0]):
        if vis[m, i] == 0:
            continue
        h, sz, hx, hy = _observed(d, m, i)
        if h < 0.0:
            continue
        vx, vy, vz = x - C[i, 0], y - C[i, 1], z - C[i, 2]
        rho = np.sqrt(vx * vx + vy * vy)
        nn = np.sqrt(rho * rho + vz * vz)
        if not (rho > 0.0):
            continue
        inr, inn = 1.0 / rho, 1.0 / nn
        ra = s * (hx * vy - hy * vx) * inr                 # s sin(az_pred - az_obs)
        re = s * (vz * h - rho * sz) * inn                 # s sin(el_pred - el_obs)
        cost += ra * ra + re * re
        if want_normal:
            # d ra / dX = s (-hy, hx, 0) / rho - ra (vx, vy, 0) / rho^2
            q = ra * inr * inr
            ax = -s * hy * inr - q * vx
            ay = s * hx * inr - q * vy
            # d re / dX = s (-sz vx / rho, -sz vy / rho, h) / n - re v / n^2
            m3 = re * inn * inn
            f = s * sz * inr * inn + m3
            ex, ey, ez = -vx * f, -vy * f, s * h * inn - m3 * vz
            H0 += ax * ax + ex * ex
            H1 += ay * ay + ey * ey
            H2 += ez * ez
            H3 += ax * ay + ex * ey
            H4 += ex * ez
            H5 += ey * ez
            g0 += ax * ra + ex * re
            g1 += ay * ra + ey * re
            g2 += ez * re
    return cost, H0, H1, H2, H3, H4, H5, g0, g1, g2


@numba.njit(cache=True, nogil=True)
def _gauss_newton_kernel(X0, C, d, vis, s, iters, out):  # pragma: no cover - compiled
    """out[m]: Gauss-Newton from X0[m]; X0[m] itself when the cost did not go down."""
    for m in range(X0.shape[0]):
        x, y, z = X0[m, 0], X0[m, 1], X0[m, 2]
        c0 = np.inf
        for it in range(iters):
            cost, H0, H1, H2, H3, H4, H5, g0, g1, g2 = _gn_pass(x, y, z, C, d, vis, m, s, True)
            if it == 0:
                c0 = cost
            det_min = 1e-12 * H0 * H1 * H2
            sx, sy, sz_, ok = _solve3(H0, H1, H2, H3, H4, H5, g0, g1, g2, det_min)
            if not ok:
                break
            x, y, z = x - sx, y - sy, z - sz_
        c1 = _gn_pass(x, y, z, C, d, vis, m, s, False)[0] if iters else c0
        if np.isfinite(c1) and c1 <= c0:
            out[m, 0], out[m, 1], out[m, 2] = x, y, z
        else:
            out[m, 0], out[m, 1], out[m, 2] = X0[m, 0], X0[m, 1], X0[m, 2]


class TriangulationResult(NamedTuple):
    """Points and what to trust them for.

    Attributes
    ----------
    X : (..., 3) points, rig frame, m (NaN where not triangulated).
    residuals_px : (..., N, 2) panorama-pixel residuals per camera (NaN where not seen).
    rms_px : (...,) RMS residual over the cameras that see the point, px.
    n_views : (...,) number of cameras that see the point.
    method : the method used.
    conditioning : (...,) σ3/σ1 of the unit normals of the point's epipolar planes (docs/maths.md §4, §6):
        what the epipolar-plane methods would have to work with (0 on the critical set).
    near_critical : (...,) bool, ``conditioning`` below :data:`NEAR_CRITICAL`: the point is on or
        near the plane of all the centres, where the plane methods fail (rays do not).
    """

    X: NDArray
    residuals_px: NDArray
    rms_px: NDArray
    n_views: NDArray
    method: str
    conditioning: NDArray | None = None
    near_critical: NDArray | None = None


def triangulate(C: ArrayLike, d: ArrayLike, *, pano_scale: float, visible: ArrayLike | None = None,
                method: str = "gauss-newton", iters: int = 1) -> TriangulationResult:
    """Triangulate points seen by a rotation-free rig.

    Parameters
    ----------
    C : (N, 3) camera centres, rig frame, m.
    d : (..., N, 3) rays toward the points, rig frame (NaN or ``visible`` False where unseen).
    pano_scale : panorama px per rad, for the residuals and the Gauss-Newton refinement.
    method : ``"midpoint"``, ``"dlt"`` or ``"gauss-newton"`` (midpoint, then refined; the default).
    """
    if method not in ("midpoint", "dlt", "gauss-newton"):
        raise ParameterError(f"triangulate: method must be midpoint, dlt or gauss-newton, got {method!r}")
    C, dd, vis = _inputs(C, d, visible)
    X = triangulate_dlt(C, dd, vis) if method == "dlt" else triangulate_midpoint(C, dd, vis)
    ae = np.where(vis[..., None], azimuth_elevation(dd), np.nan)
    if method == "gauss-newton":
        ok = np.isfinite(X).all(axis=-1)
        X = np.where(ok[..., None], refine_gauss_newton(np.where(ok[..., None], X, 0.0), C, dd, pano_scale, vis,
                                                        iters), np.nan)
    r = pano_residuals(X, C, np.where(vis[..., None], ae, 0.0), pano_scale)
    r = np.where(vis[..., None], r, np.nan)
    n = vis.sum(axis=-1)
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.nansum(np.sum(r**2, axis=-1), axis=-1) / np.where(n > 0, n, np.nan))

    cond = exact_plane_conditioning(np.where(np.isfinite(X), X, 0.0), C, visible=vis)
    cond = np.where(np.isfinite(X).all(axis=-1), cond, np.nan)
    return TriangulationResult(X, r, rms, n, method, cond, ~(cond >= NEAR_CRITICAL))
