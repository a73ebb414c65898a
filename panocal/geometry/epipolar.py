"""Epipolar planes of a rotation-free rig, their conditioning, and the rig's special sets (docs/maths.md §4-§6).

For cameras i, j with centres ``C_i``, ``C_j`` (rig frame, m) and unit rays ``d_i``, ``d_j`` toward a
point X (rig frame, unitless), the epipolar plane (docs/maths.md §6) is::

    b = C_j - C_i,   n_ij = unit( unit(b x d_i) + unit(b x d_j) ),   row = [n_ij, -n_ij . C_i]

It holds both centres exactly, even for noisy rays; for exact rays it holds X too. The planes of
all pairs determine X (rank 3) unless X and *all* centres are coplanar (the critical-set theorem,
docs/maths.md §6): :func:`critical_plane`. :func:`plane_conditioning` measures how far from that the
system is (sigma_3 / sigma_1 of the unit normals). :func:`orthogonality_circles` lists the curves
on which three of the planes are mutually orthogonal (docs/maths.md §5's general rule).

Everything is in the rig frame (m). The per-point functions broadcast over leading batch axes
(``...``); :func:`critical_plane` and :func:`orthogonality_circles` describe the rig (N, 3) itself.
:func:`exact_epipolar_normals` and :func:`exact_plane_conditioning` are the fast forms, for maps
over many points, of the same planes for noise-free rays.

Examples
--------
>>> import numpy as np
>>> C = np.array([[0.3, 0.3, 0.3], [0.3, 0.3, -0.3], [-0.3, -0.3, 0.3], [-0.3, -0.3, -0.3]])
>>> X = np.array([2.0, -1.0, 0.5])
>>> d = (X - C) / np.linalg.norm(X - C, axis=-1, keepdims=True)
>>> planes = epipolar_planes(C, d)
>>> planes.pairs
[(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
>>> bool(np.abs(planes.rows @ np.append(X, 1.0)).max() < 1e-12)
True
>>> round(float(plane_conditioning(planes.normals)), 3)
0.167
>>> critical_plane(C).round(4).tolist()       # the plane t_y X = t_x Y of docs/maths.md §4
[0.7071, -0.7071, 0.0, 0.0]
"""

from __future__ import annotations

import itertools
from typing import NamedTuple, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ShapeError, check_shape

__all__ = ["EpipolarPlanes", "OrthogonalityCircle", "epipolar_planes", "exact_epipolar_normals",
           "exact_plane_conditioning", "plane_conditioning", "critical_plane", "orthogonality_circles", "all_pairs",
           "unit"]

#: A ray within this angle (rad, as a sine) of the baseline gives no plane: the row is NaN.
DEGENERATE_SIN = 1e-9


def unit(v: ArrayLike, tiny: float = 0.0) -> NDArray:
    """``v / |v|`` along the last axis; NaN where ``|v| <= tiny`` (or is not finite).

    ``v`` is (..., k); so is the result.
    """
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    ok = np.isfinite(n) & (n > tiny)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok, v / np.where(ok, n, 1.0), np.nan)


def all_pairs(n: int) -> list[tuple[int, int]]:
    """Every pair (i, j), i < j, of ``n`` camera indices (the order :meth:`RigLayout.pairs` uses)."""
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def _check_pairs(pairs, n: int) -> list[tuple[int, int]]:
    if pairs is None:
        return all_pairs(n)
    out = []
    for p in pairs:
        i, j = (int(p[0]), int(p[1]))
        if not (0 <= i < n and 0 <= j < n) or i == j:
            raise ShapeError(f"pairs: ({i}, {j}) is not a pair of two different camera indices in 0..{n - 1}")
        out.append((i, j))
    return out


class EpipolarPlanes(NamedTuple):
    """The epipolar planes of a batch of points (unpacks as ``rows, pairs``).

    Attributes
    ----------
    rows : (..., P, 4) planes ``[n, -n . C_i]`` in the rig frame: n a unit normal (unitless), the
        fourth entry in m, so ``rows @ [X, 1]`` is a signed point-plane distance in m. A pair whose
        plane is undefined (a ray along the baseline, a missing ray) has a row of NaN.
    pairs : the P camera index pairs (i, j), in row order.
    """

    rows: NDArray
    pairs: list[tuple[int, int]]

    @property
    def normals(self) -> NDArray:
        """(..., P, 3) the unit normals (NaN rows where undefined)."""
        return self.rows[..., :3]

    @property
    def valid(self) -> NDArray:
        """(..., P) bool: True where the pair's plane is defined."""
        return np.isfinite(self.rows).all(axis=-1)


def epipolar_planes(C: ArrayLike, d: ArrayLike, pairs: Sequence[tuple[int, int]] | None = None, *,
                    degenerate_sin: float = DEGENERATE_SIN) -> EpipolarPlanes:
    """The epipolar plane of every camera pair, built as in docs/maths.md §6.

    Parameters
    ----------
    C : (N, 3) camera centres (the mirror foci), rig frame, m.
    d : (..., N, 3) rays from each centre toward the point, rig frame, unitless (any length: only
        their directions are used; a zero or NaN ray means "camera i does not see the point").
    pairs : the pairs (i, j) to build, default every i < j (P = N(N-1)/2).
    degenerate_sin : a pair's row is NaN where the sine of the angle between a ray and the baseline
        is below this (the point is on the baseline line: the plane is undefined), or where the two
        half-normals unit(b x d_i), unit(b x d_j) cancel (inconsistent rays).

    Returns
    -------
    EpipolarPlanes
        ``rows`` (..., P, 4) ``[n_ij, -n_ij . C_i]`` (unit n, m) and ``pairs``; ``.valid`` (..., P)
        masks the undefined rows.

    Examples
    --------
    >>> import numpy as np
    >>> C = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]])
    >>> d = np.array([[1.0, 0, 0], [1.0, 0, 0], [2.0, -1, 0]])   # X = (2, 0, 0): on baseline 01
    >>> epipolar_planes(C, d).valid.tolist()
    [False, True, True]
    """
    C = check_shape(C, "N,3", "C")
    d = check_shape(d, "...,N,3", "d")
    if d.shape[-2] != C.shape[0]:
        raise ShapeError(f"d must be (..., {C.shape[0]}, 3) (one ray per centre), got {d.shape}")
    pairs = _check_pairs(pairs, C.shape[0])
    if not pairs:
        return EpipolarPlanes(np.zeros(d.shape[:-2] + (0, 4)), [])
    i = np.array([p[0] for p in pairs])
    j = np.array([p[1] for p in pairs])
    bx, by, bz = unit(C[j] - C[i]).T                                 # (P,) baseline directions
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]                      # (..., N)
    eps2 = degenerate_sin * degenerate_sin

    def half_normal(k):
        """b_hat x d_k, normalised, and where it is defined: component arrays (..., P)."""
        ux, uy, uz = dx[..., k], dy[..., k], dz[..., k]
        cx, cy, cz = by * uz - bz * uy, bz * ux - bx * uz, bx * uy - by * ux
        s2 = cx * cx + cy * cy + cz * cz                              # sin^2 |d|^2
        ok = s2 > eps2 * (ux * ux + uy * uy + uz * uz)                # False for NaN
        with np.errstate(invalid="ignore", divide="ignore"):
            inv = 1.0 / np.sqrt(s2)
            return cx * inv, cy * inv, cz * inv, ok

    ax, ay, az, ok_i = half_normal(i)
    cx, cy, cz, ok_j = half_normal(j)
    sx, sy, sz = ax + cx, ay + cy, az + cz
    s2 = sx * sx + sy * sy + sz * sz
    ok = ok_i & ok_j & (s2 > eps2)
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(ok, 1.0 / np.sqrt(np.where(ok, s2, 1.0)), np.nan)
    rows = np.empty(ok.shape + (4,))
    rows[..., 0] = sx * inv
    rows[..., 1] = sy * inv
    rows[..., 2] = sz * inv
    Ci = C[i]
    rows[..., 3] = -(rows[..., 0] * Ci[:, 0] + rows[..., 1] * Ci[:, 1] + rows[..., 2] * Ci[:, 2])
    return EpipolarPlanes(rows, pairs)


def exact_epipolar_normals(X: ArrayLike, C: ArrayLike, pairs: Sequence[tuple[int, int]] | None = None, *,
                           visible: ArrayLike | None = None,
                           degenerate_sin: float = DEGENERATE_SIN) -> NDArray:
    """The unit normals of the planes (X, C_i, C_j): what :func:`epipolar_planes` gives for exact rays.

    For exact rays ``d_k = unit(X - C_k)`` both half-normals of docs/maths.md §6 equal
    ``unit(b x (X - C_i))``, which is linear in X before the normalisation; this computes it with one
    matrix product for all pairs, for maps over many points.

    Parameters
    ----------
    X : (..., 3) points, rig frame, m.
    C : (N, 3) camera centres, rig frame, m.
    pairs : as in :func:`epipolar_planes`.
    visible : optional (..., N) bool: a pair's row is NaN unless both its cameras see X.
    degenerate_sin : as in :func:`epipolar_planes` (X on a baseline line gives a NaN row).

    Returns
    -------
    (..., P, 3) unit normals (unitless, rig frame), NaN rows where undefined, same signs as
    :func:`epipolar_planes`.
    """
    X = check_shape(X, "...,3", "X")
    N, s2, ok = _exact_raw(X, C, pairs, visible, degenerate_sin)
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(ok, 1.0 / np.sqrt(np.where(ok, s2, 1.0)), np.nan)
    return (N * inv[..., None]).reshape(X.shape[:-1] + (N.shape[1], 3))


def _exact_raw(X, C, pairs, visible, degenerate_sin):
    """(M, P, 3) b x (X - C_i) (m), (M, P) its squared norm and where it gives a plane; X (..., 3) -> M."""
    C = check_shape(C, "N,3", "C")
    pairs = _check_pairs(pairs, C.shape[0])
    i = np.array([p[0] for p in pairs], dtype=np.intp)
    j = np.array([p[1] for p in pairs], dtype=np.intp)
    Xf = X.reshape(-1, 3)
    b = unit(C[j] - C[i])                                             # (P, 3)
    zero = np.zeros(len(pairs))
    # b x X = X @ K_p with K_p the transposed cross-product matrix of b: stacked to (3, 3P)
    K = np.stack([np.stack([zero, b[:, 2], -b[:, 1]], axis=-1),
                  np.stack([-b[:, 2], zero, b[:, 0]], axis=-1),
                  np.stack([b[:, 1], -b[:, 0], zero], axis=-1)], axis=0).reshape(3, -1)
    N = (Xf @ K).reshape(-1, len(pairs), 3) - np.cross(b, C[i])       # b x (X - C_i), m
    s2 = np.einsum("mpk,mpk->mp", N, N)
    r2 = ((Xf[:, None, :] - C) ** 2).sum(axis=-1)                     # (M, N) squared distances, m^2
    ok = s2 > degenerate_sin ** 2 * np.maximum(r2[:, i], r2[:, j])
    if visible is not None:
        vis = np.broadcast_to(np.asarray(visible, dtype=bool), X.shape[:-1] + (C.shape[0],)).reshape(-1, C.shape[0])
        ok &= vis[:, i] & vis[:, j]
    return N, s2, ok


def exact_plane_conditioning(X: ArrayLike, C: ArrayLike, pairs: Sequence[tuple[int, int]] | None = None, *,
                             visible: ArrayLike | None = None, degenerate_sin: float = DEGENERATE_SIN,
                             min_rows: int = 3) -> NDArray:
    """(...,) ``plane_conditioning(exact_epipolar_normals(X, C, ...))`` without the (..., P, 3) normals.

    Parameters are as in :func:`exact_epipolar_normals` and :func:`plane_conditioning`; X (..., 3)
    rig frame, m; C (N, 3) rig frame, m. The result is unitless, in [0, 1].
    """
    X = check_shape(X, "...,3", "X")
    N, s2, ok = _exact_raw(X, C, pairs, visible, degenerate_sin)
    w = np.where(ok, 1.0 / np.where(ok, s2, 1.0), 0.0)                # 1 / |n_raw|^2: unit rows
    G = np.swapaxes(N * w[..., None], -1, -2) @ N                     # (M, 3, 3)
    return _gram_conditioning(G, ok.sum(axis=-1), min_rows).reshape(X.shape[:-1])


def _gram_conditioning(G: NDArray, count: NDArray, min_rows: int) -> NDArray:
    """sigma_3 / sigma_1 from the Gram matrices (..., 3, 3) of ``count`` (...,) unit rows."""
    lam = np.linalg.eigvalsh(G)                                         # ascending
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.sqrt(np.clip(lam[..., 0], 0.0, None) / lam[..., 2])
    enough = (count >= min_rows) & (lam[..., 2] > 0)
    return np.where(enough, np.minimum(np.nan_to_num(r, nan=0.0), 1.0), 0.0)


def plane_conditioning(normals: ArrayLike, *, min_rows: int = 3) -> NDArray:
    """sigma_3 / sigma_1 of the stacked unit normals: 0 at a critical point, 1 for an isotropic set.

    Parameters
    ----------
    normals : (..., P, 3) unit plane normals (e.g. ``epipolar_planes(...).normals``), unitless.
        Rows with a NaN are ignored (an undefined plane), as if they were not there.
    min_rows : fewer valid rows than this give 0 (three planes are needed to fix a point).

    Returns
    -------
    (...,) the ratio of the smallest to the largest singular value of the (valid rows of the)
    P x 3 normal matrix, in [0, 1]. Its absolute accuracy near 0 is ~1e-8 (it is computed from the
    3 x 3 Gram matrix).

    Examples
    --------
    >>> import numpy as np
    >>> float(plane_conditioning(np.eye(3)))
    1.0
    >>> float(plane_conditioning([[1.0, 0, 0], [0, 1.0, 0], [np.nan, 0, 0]]))   # two valid rows
    0.0
    """
    N = check_shape(normals, "...,P,3", "normals")
    valid = np.isfinite(N).all(axis=-1)
    Z = np.where(valid[..., None], N, 0.0)
    return _gram_conditioning(np.swapaxes(Z, -1, -2) @ Z, valid.sum(axis=-1), min_rows)


def _canonical_sign(n: NDArray, tol: float = 1e-12) -> NDArray:
    """Flip ``n`` (3,) so that its first component with |.| > tol is positive (and clear -0.0)."""
    n = np.where(np.abs(n) <= 1e-15, 0.0, n)
    for k in range(n.shape[-1]):
        if abs(n[k]) > tol:
            return (n if n[k] > 0 else -n) + 0.0
    return n + 0.0


def critical_plane(C: ArrayLike, *, tol: float = 1e-9) -> NDArray | None:
    """The critical set of the epipolar-plane system of a rig (docs/maths.md §6's critical-set theorem).

    For non-collinear centres, the planes of all pairs lose rank exactly where the point X and
    *all* centres are coplanar. So:

    * centres spanning 3-D (e.g. the box): no critical point: returns ``None``;
    * coplanar centres (the vertical and horizontal squares): the critical set is their plane:
      returns (4,) ``[n, -n . c0]`` (unit n, m; c0 the first centre; n's first non-zero component
      positive);
    * collinear centres (e.g. any two cameras): every plane of the pencil through the line holds all
      centres, so *every* point of space is critical (rank <= 2 everywhere). Returns (2, 4): two
      planes with orthonormal normals whose intersection is that line; any combination
      ``a*row0 + b*row1`` is a critical plane. Test ``result.ndim == 2`` for this case.

    Parameters
    ----------
    C : (N, 3) camera centres, rig frame, m.
    tol : a singular value of the centred centres below ``tol`` times the largest counts as 0.

    Examples
    --------
    >>> critical_plane([[0.3, 0.3, 0.0], [-0.3, 0.3, 0.0], [-0.3, -0.3, 0.0]]).tolist()
    [0.0, 0.0, 1.0, 0.0]
    >>> critical_plane([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]) is None
    True
    >>> critical_plane([[0, 0, 0], [0, 0, 1.0]]).shape
    (2, 4)
    """
    C = check_shape(C, "N,3", "C")
    if C.shape[0] < 2:
        raise ShapeError(f"C must hold at least two centres, got {C.shape}")
    c0 = C.mean(axis=0)
    _, S, Vt = np.linalg.svd(C - c0, full_matrices=True)
    size = float(np.abs(C).max())

    def offset(n):                     # -n . C_0, with rounding noise below the rig's size cleared
        d = -float(n @ C[0])
        return 0.0 if abs(d) <= 1e-12 * size else d

    S = np.concatenate([S, np.zeros(3 - S.size)])
    if S[0] == 0:
        raise ShapeError("C: all centres coincide")
    if S[1] <= tol * S[0]:                                            # collinear
        out = np.empty((2, 4))
        for k, n in enumerate((Vt[1], Vt[2])):
            n = _canonical_sign(n)
            out[k] = [*n, offset(n)]
        return out
    if S[2] <= tol * S[0]:
        n = _canonical_sign(Vt[2])
        return np.array([*n, offset(n)])
    return None


class OrthogonalityCircle(NamedTuple):
    """A circle on which three epipolar planes are mutually orthogonal (docs/maths.md §5's general rule).

    Attributes
    ----------
    centre : (3,) rig frame, m.
    normal : (3,) unit normal of the circle's plane (= the direction u of the parallel baselines).
    radius : m.
    triples : every (l1, l2, l3) that makes it, each a camera index pair: l1 || l2 (direction u),
        l3 perpendicular to u and lying in the circle's plane.
    """

    centre: NDArray
    normal: NDArray
    radius: float
    triples: tuple

    def basis(self) -> tuple[NDArray, NDArray]:
        """Two orthonormal (3,) vectors spanning the circle's plane."""
        a = np.cross(self.normal, [1.0, 0, 0] if abs(self.normal[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        return a, np.cross(self.normal, a)

    def points(self, n: int = 64, phase: float = 0.0) -> NDArray:
        """(n, 3) points on the circle, rig frame, m, at angles ``phase + 2 pi k / n``."""
        a, b = self.basis()
        t = phase + 2 * np.pi * np.arange(n) / n
        return self.centre + self.radius * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)


def orthogonality_circles(C: ArrayLike, pairs: Sequence[tuple[int, int]] | None = None, *,
                          tol: float = 1e-9) -> list[OrthogonalityCircle]:
    """Every circle of docs/maths.md §5's general rule for a rig's baselines, deduplicated.

    For baselines l1 || l2 (direction u, distinct lines) and a baseline l3 perpendicular to u, the
    planes (X, l1), (X, l2), (X, l3) are mutually orthogonal exactly on the circle in the plane Pi3
    that holds l3 and is perpendicular to u, with diameter P1 P2 (P1 = l1 n Pi3, P2 = l2 n Pi3).
    (On Pi3 the plane (X, l3) is Pi3 itself, normal u; the normals of (X, l1) and (X, l2) lie in Pi3
    and are perpendicular to X - P1 and X - P2, so they are orthogonal iff X sees P1 P2 at a right
    angle: Thales.) The three planes are undefined only at P1, P2 and where l3 crosses the circle.

    Parameters
    ----------
    C : (N, 3) camera centres, rig frame, m.
    pairs : the baselines to use, default every camera pair.
    tol : relative tolerance (of the rig size) for "parallel", "perpendicular" and "the same circle".

    Returns
    -------
    list of :class:`OrthogonalityCircle`, sorted by normal, then centre, then radius.

    Examples
    --------
    >>> import numpy as np
    >>> C = np.array([[0.3, 0.3, 0.3], [0.3, 0.3, -0.3], [-0.3, -0.3, 0.3], [-0.3, -0.3, -0.3]])
    >>> for c in orthogonality_circles(C):
    ...     print(c.centre.round(3).tolist(), c.normal.round(3).tolist(), round(c.radius, 4), c.triples)
    [0.0, 0.0, -0.3] [0.0, 0.0, 1.0] 0.4243 (((0, 1), (2, 3), (1, 3)),)
    [0.0, 0.0, 0.3] [0.0, 0.0, 1.0] 0.4243 (((0, 1), (2, 3), (0, 2)),)
    [-0.3, -0.3, 0.0] [0.707, 0.707, 0.0] 0.3 (((0, 2), (1, 3), (2, 3)),)
    [0.3, 0.3, 0.0] [0.707, 0.707, 0.0] 0.3 (((0, 2), (1, 3), (0, 1)),)
    """
    C = check_shape(C, "N,3", "C")
    pairs = _check_pairs(pairs, C.shape[0])
    scale = float(np.ptp(C, axis=0).max()) or 1.0
    U = unit(np.array([C[j] - C[i] for i, j in pairs]).reshape(-1, 3))
    found: list[list] = []                 # [centre, normal, radius, triples]
    for p, q in itertools.combinations(range(len(pairs)), 2):
        u = U[p]
        if np.linalg.norm(np.cross(u, U[q])) > tol:
            continue                                                  # not parallel
        a1, a2 = C[pairs[p][0]], C[pairs[q][0]]
        off = a2 - a1
        if np.linalg.norm(off - (off @ u) * u) <= tol * scale:
            continue                                                  # the same line
        for r in range(len(pairs)):
            if abs(U[r] @ u) > tol:
                continue                                              # l3 not perpendicular to u
            h = u @ C[pairs[r][0]]                                    # Pi3: u . X = h
            P1 = a1 + (h - u @ a1) * u
            P2 = a2 + (h - u @ a2) * u
            centre = 0.5 * (P1 + P2)
            radius = 0.5 * float(np.linalg.norm(P2 - P1))
            normal = _canonical_sign(u.copy())
            triple = (pairs[p], pairs[q], pairs[r])
            for f in found:
                if (np.linalg.norm(f[0] - centre) <= tol * scale and abs(f[2] - radius) <= tol * scale
                        and np.linalg.norm(np.cross(f[1], normal)) <= tol):
                    if triple not in f[3]:
                        f[3].append(triple)
                    break
            else:
                found.append([centre, normal, radius, [triple]])
    found.sort(key=lambda f: (*np.round(f[1], 9), *np.round(f[0], 9), round(f[2], 9)))
    return [OrthogonalityCircle(f[0], f[1], f[2], tuple(f[3])) for f in found]
