"""Ray triangulation for rotation-free rigs, vectorised over points (SPEC §7's default).

Every camera i of the rig has its centre ``C_i`` (rig frame, m) and observes a unit ray ``d_i``
toward the point, or nothing (a visibility mask). Three estimators:

* :func:`triangulate_midpoint`: the point nearest to all rays in the least-squares sense,
  ``sum_i |(I - d_i d_iᵀ)(X - C_i)|² -> min`` (a 3x3 solve per point);
* :func:`triangulate_dlt`: the homogeneous DLT on ``d_i × (X - C_i) = 0`` (an SVD per point);
* :func:`refine_gauss_newton`: maximum likelihood for equirectangular panorama pixels
  (u = s·azimuth, v = s·elevation, s px/rad, isotropic noise), Gauss-Newton from either.

Ray triangulation needs two or more cameras, has no critical plane (SPEC §6), and matches the ML
estimate (SPEC §7). Batch axes come first: ``d`` is (..., N, 3) for N cameras.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ParameterError, check_shape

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
    d2 = d.reshape(-1, d.shape[-2], 3)
    vis = None if visible is None else np.asarray(visible, bool).reshape(-1, d.shape[-2])
    return _midpoint_blocks(C, d2, vis).reshape(*d.shape[:-2], 3)


#: A point whose epipolar planes' conditioning (σ3/σ1) is below this is flagged near-critical.
NEAR_CRITICAL = 0.02

#: Points per block in the component-wise solvers: their temporaries stay in the CPU's cache.
BLOCK = 8192


def _blocks(d: NDArray, visible):
    """(m0, m1, D) per block of points: D (3, N, m1 - m0) contiguous component arrays of the rays
    d (M, N, 3), zero where unseen (NaN, or ``visible`` (M, N) False). The transpose is made per
    block, in the CPU's cache."""
    M = d.shape[0]
    finite = bool(np.isfinite(d).all())  # one pass over all, rather than a clean-up per block
    for m0 in range(0, M, BLOCK):
        m1 = min(M, m0 + BLOCK)
        D = np.ascontiguousarray(d[m0:m1].transpose(2, 1, 0), dtype=np.float64)
        if not finite:
            np.nan_to_num(D, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
        if visible is not None:
            D *= visible[m0:m1].T[None]
        yield m0, m1, D


def _midpoint_blocks(C: NDArray, d: NDArray, visible) -> NDArray:
    """:func:`_midpoint_soa` block by block over rays d (M, N, 3); returns (M, 3)."""
    out = np.empty((d.shape[0], 3))
    for m0, m1, D in _blocks(d, visible):
        out[m0:m1] = _midpoint_soa(C, D)
    return out


def _midpoint_soa(C: NDArray, D: NDArray) -> NDArray:
    """The midpoint solve on component arrays D (3, N, M) (rays of any length, zero where unseen):
    the rays are made unit, then the normal equations A X = b, A = sum_i w_i (I - d_i d_iᵀ),
    b = sum_i w_i (I - d_i d_iᵀ) C_i are accumulated camera by camera in place, and solved by the
    symmetric 3x3 adjugate. Returns (M, 3), NaN where fewer than two rays or parallel rays."""
    N, k = D.shape[1], D.shape[2]
    n2 = np.einsum("cnm,cnm->nm", D, D)
    w = n2 > 0
    if np.abs(n2[w] - 1.0).max(initial=0.0) > 1e-12:  # not unit already: normalise
        np.sqrt(n2, out=n2)
        n2[~w] = 1.0
        D /= n2[None]
    cnt = w.sum(axis=0).astype(np.float64)
    S = np.einsum("cnm,dnm->cdm", D, D)                              # sum_i d_i d_iᵀ
    a00, a11, a22 = cnt - S[0, 0], cnt - S[1, 1], cnt - S[2, 2]
    a01, a02, a12 = -S[0, 1], -S[0, 2], -S[1, 2]
    dc = np.einsum("cnm,nc->nm", D, C)                               # d_i . C_i
    b0, b1, b2 = C.T @ w - np.einsum("cnm,nm->cm", D, dc)            # sum_i w_i C_i - d_i (d_i . C_i)
    return _solve_sym3((a00, a11, a22, a01, a02, a12), (b0, b1, b2), (cnt >= 2), np.nan)


def _solve_sym3(A, b, ok, fill: float) -> NDArray:
    """(k, 3) solutions of k symmetric 3x3 systems given by components A = (a00, a11, a22, a01,
    a02, a12) and b = (b0, b1, b2), each (k,), by the adjugate; ``fill`` where not ``ok`` or singular."""
    a00, a11, a22, a01, a02, a12 = A
    b0, b1, b2 = b
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    ok = ok & (np.abs(det) > 1e-12 * np.abs(a00 * a11 * a22 + 1e-300))
    inv = np.divide(1.0, det, out=np.full(det.shape, np.nan), where=ok)
    out = np.empty(det.shape + (3,))
    out[..., 0] = (c00 * b0 + c01 * b1 + c02 * b2) * inv
    out[..., 1] = (c01 * b0 + c11 * b1 + c12 * b2) * inv
    out[..., 2] = (c02 * b0 + c12 * b1 + c22 * b2) * inv
    if not np.isnan(fill):
        out[~ok] = fill
    return out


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
                        visible: ArrayLike | None = None, iters: int = 2) -> NDArray:
    """Gauss-Newton on equirectangular panorama pixels, all points at once.

    The residuals of camera i are ``s sin(az_pred - az_obs)`` and ``s sin(el_pred - el_obs)``
    (s = ``pano_scale``): the panorama-pixel residuals to third order (at 1 px on a 4000 px
    panorama the two differ by 1e-7 px), and free of atan2 and of the azimuth's wrap-around.
    Everything is component arrays (structure of arrays), block by block in the CPU's cache: the
    3x3 normal equations are accumulated camera by camera and solved by the adjugate.

    Parameters
    ----------
    X0 : (..., 3) starting points, rig frame, m.
    C : (N, 3) camera centres, rig frame, m.
    d : (..., N, 3) observed rays, rig frame (unit or not; NaN where unseen).
    pano_scale : px per rad (panorama width / 2 pi).
    visible : (..., N) which observations exist (default: the finite ones).
    iters : Gauss-Newton steps (from the midpoint, two reach the optimum to 1e-6 of the error).

    Returns
    -------
    (..., 3) refined points; a point whose cost does not go down keeps ``X0``.
    """
    C = check_shape(C, "N,3", "C")
    X0 = np.asarray(X0, float)
    d = np.asarray(d, float)
    if d.ndim < 2 or d.shape[-2] != C.shape[0]:
        raise ParameterError(f"triangulate: d must be (..., {C.shape[0]}, 3) for {C.shape[0]} cameras, got {d.shape}")
    flat = X0.reshape(-1, 3)
    dd = d.reshape(flat.shape[0], -1, 3)
    vv = None if visible is None else np.asarray(visible, bool).reshape(flat.shape[0], -1)
    out = np.empty_like(flat)
    for m0, m1, D in _blocks(dd, vv):
        out[m0:m1] = _gauss_newton_soa(flat[m0:m1], C, D, float(pano_scale), iters)
    return out.reshape(X0.shape)


def _gauss_newton_soa(X0: NDArray, C: NDArray, D: NDArray, s: float, iters: int) -> NDArray:
    """Gauss-Newton for one block: X0 (k, 3), rays D (3, N, k), zero where unseen (which zeroes
    that camera's residuals and Jacobian rows: no masks needed)."""
    N, k = D.shape[1], D.shape[2]
    h = np.sqrt(D[0] * D[0] + D[1] * D[1])                          # (N, k): |horizontal part|
    n = np.sqrt(h * h + D[2] * D[2])
    n[n == 0] = 1.0
    h /= n                                                            # cos of the observed elevation
    sz = D[2] / n                                                     # sin of the observed elevation
    hh = np.where(h > 0, h * n, 1.0)
    hx, hy = D[0] / hh, D[1] / hh                                     # unit horizontal direction
    x, y, z = (np.array(X0[:, j]) for j in range(3))
    vx, vy, vz, rho, inr, inn, t1, t2 = np.empty((8, k))

    def residuals(i):
        """The camera's two residuals (px) at (x, y, z), leaving v, 1/rho, 1/n in the buffers."""
        np.subtract(x, C[i, 0], out=vx)
        np.subtract(y, C[i, 1], out=vy)
        np.subtract(z, C[i, 2], out=vz)
        np.multiply(vx, vx, out=rho)
        np.add(rho, np.multiply(vy, vy, out=t1), out=rho)
        np.add(rho, np.multiply(vz, vz, out=t1), out=inn)
        np.sqrt(rho, out=rho)
        np.sqrt(inn, out=inn)
        np.divide(1.0, rho, out=inr)
        np.divide(1.0, inn, out=inn)
        ra = (hx[i] * vy - hy[i] * vx) * inr
        ra *= s
        re = (vz * h[i] - rho * sz[i]) * inn
        re *= s
        return ra, re

    def cost():
        c = np.zeros(k)
        for i in range(N):
            ra, re = residuals(i)
            c += ra * ra
            c += re * re
        return c

    with np.errstate(divide="ignore", invalid="ignore"):
        c0 = np.zeros(k)
        for it in range(iters):
            H = np.zeros((6, k))
            g = np.zeros((3, k))
            for i in range(N):
                ra, re = residuals(i)
                if it == 0:  # the starting cost, from the first pass's residuals
                    c0 += ra * ra
                    c0 += re * re
                # d ra / dX = s (-hy, hx, 0) / rho - ra (vx, vy, 0) / rho^2
                kk = s * inr
                q = ra * inr * inr
                ax = -hy[i] * kk - q * vx
                ay = hx[i] * kk - q * vy
                # d re / dX = s (-sz vx / rho, -sz vy / rho, h) / n - re v / n^2
                m = s * inn
                m3 = re * inn * inn
                f = sz[i] * inr * m + m3
                ex = -vx * f
                ey = -vy * f
                ez = h[i] * m - m3 * vz
                H[0] += ax * ax + ex * ex
                H[1] += ay * ay + ey * ey
                H[2] += ez * ez
                H[3] += ax * ay + ex * ey
                H[4] += ex * ez
                H[5] += ey * ez
                g[0] += ax * ra + ex * re
                g[1] += ay * ra + ey * re
                g[2] += ez * re
            np.nan_to_num(H, copy=False)
            np.nan_to_num(g, copy=False)
            step = _solve_sym3(H, g, np.ones(k, bool), 0.0)
            x, y, z = x - step[:, 0], y - step[:, 1], z - step[:, 2]
        c1 = cost() if iters else c0
    keep = ~(np.isfinite(c1) & (c1 <= c0))
    out = np.stack([x, y, z], axis=-1)
    out[keep] = X0[keep]
    return out


class TriangulationResult(NamedTuple):
    """Points and what to trust them for.

    Attributes
    ----------
    X : (..., 3) points, rig frame, m (NaN where not triangulated).
    residuals_px : (..., N, 2) panorama-pixel residuals per camera (NaN where not seen).
    rms_px : (...,) RMS residual over the cameras that see the point, px.
    n_views : (...,) number of cameras that see the point.
    method : the method used.
    conditioning : (...,) σ3/σ1 of the unit normals of the point's epipolar planes (SPEC §4, §6):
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
                method: str = "gauss-newton", iters: int = 2) -> TriangulationResult:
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
    from panocal.geometry.epipolar import exact_plane_conditioning

    cond = exact_plane_conditioning(np.where(np.isfinite(X), X, 0.0), C, visible=vis)
    cond = np.where(np.isfinite(X).all(axis=-1), cond, np.nan)
    return TriangulationResult(X, r, rms, n, method, cond, ~(cond >= NEAR_CRITICAL))
