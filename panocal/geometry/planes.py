"""Reconstruction from epipolar planes: the paper's method (with the corrections of docs/maths.md §8) and all planes.

Each pair of cameras that sees a point gives one plane through both centres and the point
(:func:`panocal.geometry.epipolar.epipolar_planes`, docs/maths.md §6). The point is where they meet:

* :func:`planes_best_triple`: the paper's reconstruction (eqs 24-33): of all triples of planes,
  the one whose unit normals are closest to mutually orthogonal (largest smallest-over-largest
  eigenvalue of Ḡ = M̄M̄ᵀ, unit-normal rows: docs/maths.md §4), solved exactly as X = -M̄⁻¹ m̄₄
  (erratum 8); the four always-singular triples of a vertical square fall out by their ratio 0;
* :func:`planes_least_squares`: every plane, point-plane least squares (docs/maths.md §7's better variant).

Both fail near the critical set (X coplanar with all centres, docs/maths.md §6); :func:`plane_rank_ratio`
reports the conditioning so that points there can be flagged. Ray triangulation
(:mod:`panocal.geometry.triangulate`) is the recommended default; these are for users who want the
paper's method and for consistency checks.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.geometry.epipolar import epipolar_planes

__all__ = ["planes_best_triple", "planes_least_squares", "plane_rank_ratio"]


def _rows(C, d, visible):
    d = np.asarray(d, float)
    if visible is not None:
        d = np.where(np.asarray(visible, bool)[..., None], d, np.nan)
    return epipolar_planes(C, d)


def plane_rank_ratio(rows: NDArray) -> NDArray:
    """(...,) σ3/σ1 of the stacked unit normals of the valid rows (..., P, 4); 0 with < 3 rows."""
    N = np.where(np.isfinite(rows[..., :3]), rows[..., :3], 0.0)
    G = np.einsum("...pi,...pj->...ij", N, N)
    ev = np.linalg.eigvalsh(G)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.sqrt(np.clip(ev[..., 0], 0, None) / ev[..., 2])
    n_valid = np.isfinite(rows).all(axis=-1).sum(axis=-1)
    return np.where((n_valid >= 3) & np.isfinite(ratio), ratio, 0.0)


def planes_least_squares(C: ArrayLike, d: ArrayLike, visible: ArrayLike | None = None) -> tuple[NDArray, NDArray]:
    """All planes, point-plane least squares: X = argmin Σ (n·X + c)².

    Parameters
    ----------
    C : (N, 3) camera centres, rig frame, m.
    d : (..., N, 3) rays toward the point, rig frame (NaN where unseen).
    visible : (..., N) optional mask.

    Returns
    -------
    X : (..., 3) points, m (NaN with fewer than three valid planes or a singular system).
    ratio : (...,) σ3/σ1 of the unit normals (0 on the critical set).
    """
    rows = _rows(C, d, visible).rows
    ok_r = np.isfinite(rows).all(axis=-1)
    R = np.where(ok_r[..., None], rows, 0.0)
    N, c = R[..., :3], R[..., 3]
    A = np.einsum("...pi,...pj->...ij", N, N)
    b = -np.einsum("...pi,...p->...i", N, c)
    ratio = plane_rank_ratio(rows)
    ok = (ok_r.sum(axis=-1) >= 3) & (ratio > 1e-9)
    X = np.linalg.solve(np.where(ok[..., None, None], A, np.eye(3)), b[..., None])[..., 0]
    return np.where(ok[..., None], X, np.nan), ratio


def planes_best_triple(C: ArrayLike, d: ArrayLike, visible: ArrayLike | None = None
                       ) -> tuple[NDArray, NDArray, NDArray]:
    """The paper's reconstruction: the best-conditioned triple of epipolar planes, solved exactly.

    Shapes as for :func:`planes_least_squares`.

    Returns
    -------
    X : (..., 3) points, m.
    triple : (..., 3) indices of the chosen planes (into the pairs i < j), -1 where none.
    ratio : (...,) the chosen triple's smallest over largest eigenvalue of Ḡ (1: orthogonal planes).
    """
    rows = _rows(C, d, visible).rows
    P = rows.shape[-2]
    trip = np.array(list(combinations(range(P), 3)), int)          # (T, 3)
    if not len(trip):
        shape = rows.shape[:-2]
        return np.full(shape + (3,), np.nan), np.full(shape + (3,), -1), np.zeros(shape)
    R = rows[..., trip, :]                                           # (..., T, 3, 4)
    M = R[..., :3]
    G = np.einsum("...ik,...jk->...ij", np.nan_to_num(M), np.nan_to_num(M))
    ev = np.linalg.eigvalsh(G)
    with np.errstate(invalid="ignore", divide="ignore"):
        score = ev[..., 0] / ev[..., 2]
    score = np.where(np.isfinite(R).all(axis=(-1, -2)) & np.isfinite(score), score, -1.0)
    best = np.argmax(score, axis=-1)                                 # (...,)
    Mb = np.take_along_axis(M, best[..., None, None, None], axis=-3)[..., 0, :, :]
    cb = np.take_along_axis(R[..., 3], best[..., None, None], axis=-2)[..., 0, :]
    sb = np.take_along_axis(score, best[..., None], axis=-1)[..., 0]
    ok = sb > 1e-12
    X = np.linalg.solve(np.where(ok[..., None, None], Mb, np.eye(3)), -np.where(ok[..., None], cb, 0.0)[..., None])
    X = np.where(ok[..., None], X[..., 0], np.nan)
    return X, np.where(ok[..., None], trip[best], -1), np.where(ok, sb, 0.0)
