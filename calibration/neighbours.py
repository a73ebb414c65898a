"""Nearest neighbours, graph components and k-means of point sets, in numpy (the detector's).

The detector asks, on the saddle points of one image (tens to a few thousand), for each point's k
nearest points and for the pairs closer than a distance. A hash grid of square cells answers both
exactly: a point's candidates are the points of the 3 x 3 cells around its own, which hold every
point nearer than one cell side; a point whose k-th candidate is farther than that is answered by
brute force. With :func:`components` and :func:`kmeans`, this keeps scipy (0.3 to 0.9 s to import:
``scipy.spatial``, ``scipy.sparse.csgraph``, ``scipy.cluster``) off the path from the images to the
corners.

>>> import numpy as np
>>> p = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
>>> d, i = nearest(p, 2)
>>> i[:, 1].tolist(), d[:, 1].tolist()
([1, 0, 1], [1.0, 1.0, 2.0])
>>> pairs_within(p, 2.5).tolist()
[[0, 1], [1, 2]]
>>> components(4, [[0, 2]]).tolist()
[0, 1, 0, 2]
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["components", "kmeans", "nearest", "pairs_within"]

#: candidate distances computed at once (queries x candidates): 2 M, 16 MB of float64
_BLOCK = 2_000_000
_OFFSETS = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)])


class _Grid:
    """The points ``p`` (N, 2) hashed into square cells of side ``h``."""

    def __init__(self, p: NDArray, h: float):
        self.p, self.h = p, h
        g = np.floor((p - p.min(axis=0)) / h).astype(np.int64)
        self.width = int(g[:, 1].max()) + 3
        self.key = (g[:, 0] + 1) * self.width + (g[:, 1] + 1)
        order = np.argsort(self.key, kind="stable")
        self.cells, start, count = np.unique(self.key[order], return_index=True, return_counts=True)
        self.table = np.full((len(self.cells) + 1, int(count.max())), -1, dtype=np.intp)  # last row: empty
        self.table[np.repeat(np.arange(len(self.cells)), count), np.arange(len(p)) - np.repeat(start, count)] = order

    def candidates(self, rows: NDArray) -> NDArray:
        """(len(rows), 9 cmax) the points (indices, -1: none) in the 3 x 3 cells around ``rows``'s."""
        near = self.key[rows, None] + (_OFFSETS[:, 0] * self.width + _OFFSETS[:, 1])[None, :]
        pos = np.minimum(np.searchsorted(self.cells, near), len(self.cells) - 1)
        cell = np.where(self.cells[pos] == near, pos, len(self.cells))
        return self.table[cell].reshape(len(rows), -1)

    def chunks(self):
        step = max(1, _BLOCK // (9 * self.table.shape[1]))
        for i0 in range(0, len(self.p), step):
            rows = np.arange(i0, min(len(self.p), i0 + step))
            cand = self.candidates(rows)
            safe = np.maximum(cand, 0)
            d2 = np.sum((self.p[safe] - self.p[rows, None, :]) ** 2, axis=-1)
            d2[cand < 0] = np.inf
            yield rows, cand, d2


def _area_per_point(p: NDArray) -> float:
    """The area (unit²) per point where most points are: the box of the middle 80 % of them in
    each axis over 64 % of the points (a far outlier does not inflate the cells)."""
    lo, hi = np.percentile(p, [10.0, 90.0], axis=0)
    span = np.maximum(hi - lo, 1e-9 * (np.abs(hi) + np.abs(lo) + 1.0))
    return float(span[0] * span[1] / max(0.64 * len(p), 1.0))


def nearest(p: ArrayLike, k: int) -> tuple[NDArray, NDArray]:
    """Each point's ``k`` nearest points of ``p`` (N, 2), itself first (at distance 0), as scipy's
    ``cKDTree(p).query(p, k)``: (N, k) distances (p's unit) and (N, k) indices, nearest first."""
    p = np.asarray(p, dtype=float)
    n = len(p)
    if not 1 <= k <= n:
        raise ValueError(f"k = {k} neighbours of {n} points")
    dist, idx = np.empty((n, k)), np.empty((n, k), dtype=np.intp)
    # cells holding about k points each where the points are spread evenly
    grid = _Grid(p, np.sqrt(_area_per_point(p) * k))
    todo = []
    for rows, cand, d2 in grid.chunks():
        d2[np.arange(len(rows)), np.argmax(cand == rows[:, None], axis=1)] = 0.0  # itself, exactly 0
        m = min(k, d2.shape[1])
        dk, part = _smallest(d2, m)
        # exact where the k-th candidate is nearer than the cell side (every nearer point is a candidate)
        ok = (m == k) & (dk[:, -1] < grid.h * grid.h) if m == k else np.zeros(len(rows), bool)
        if m == k:
            dist[rows[ok]] = np.sqrt(dk[ok])
            idx[rows[ok]] = np.take_along_axis(cand, part, axis=1)[ok]
        todo.append(rows[~ok])
    rest = np.concatenate(todo)
    step = max(1, _BLOCK // n)
    for i0 in range(0, len(rest), step):  # the points far from the others: brute force
        rows = rest[i0:i0 + step]
        d2 = np.sum((p[None, :, :] - p[rows, None, :]) ** 2, axis=-1)
        d2[np.arange(len(rows)), rows] = 0.0
        dk, idx[rows] = _smallest(d2, k)
        dist[rows] = np.sqrt(dk)
    return dist, idx


def _smallest(d2: NDArray, m: int) -> tuple[NDArray, NDArray]:
    """The ``m`` smallest values of each row of ``d2`` (R, C), ascending,
    and their columns: ((R, m), (R, m) int)."""
    part = np.argpartition(d2, m - 1, axis=1)[:, :m] if m < d2.shape[1] else \
        np.broadcast_to(np.arange(d2.shape[1]), d2.shape)
    dk = np.take_along_axis(d2, part, axis=1)
    order = np.argsort(dk, axis=1, kind="stable")
    return np.take_along_axis(dk, order, axis=1), np.take_along_axis(part, order, axis=1)


def pairs_within(p: ArrayLike, r: float) -> NDArray:
    """(P, 2) index pairs ``i < j`` of the points ``p`` (N, 2) at most ``r`` apart, sorted (the
    pairs of scipy's ``cKDTree(p).query_pairs(r)``)."""
    p = np.asarray(p, dtype=float)
    out = [np.zeros((0, 2), dtype=np.intp)]
    if len(p) < 2:
        return out[0]
    grid = _Grid(p, max(float(r), 1e-12))
    for rows, cand, d2 in grid.chunks():
        keep = (d2 <= r * r) & (cand > rows[:, None])
        qi, ci = np.nonzero(keep)
        out.append(np.stack([rows[qi], cand[qi, ci]], axis=1))
    pairs = np.concatenate(out, axis=0)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def components(n: int, pairs: ArrayLike) -> NDArray:
    """(n,) the connected component of each of ``n`` nodes in the undirected graph of the edges
    ``pairs`` (P, 2), numbered 0, 1, ... in the order of their smallest node."""
    pairs = np.asarray(pairs, dtype=np.intp).reshape(-1, 2)
    label = np.arange(n)
    while True:  # the smallest label spreads along the edges; pointer jumping shortens the chains
        low = np.minimum(label[pairs[:, 0]], label[pairs[:, 1]])
        new = label.copy()
        for end in (label[pairs[:, 0]], label[pairs[:, 1]], pairs[:, 0], pairs[:, 1]):
            np.minimum.at(new, end, low)
        while True:
            jumped = new[new]
            if np.array_equal(jumped, new):
                break
            new = jumped
        if np.array_equal(new, label):
            break
        label = new
    return np.unique(label, return_inverse=True)[1].reshape(-1)


def kmeans(p: ArrayLike, k: int, seed: int = 0, max_iter: int = 100) -> tuple[NDArray, NDArray]:
    """Lloyd's k-means of the points ``p`` (N, D) from a k-means++ start (random generator
    ``seed``: the same clusters on every call): the (k, D) centres and the (N,) label of each
    point. A centre that loses all its points keeps its place."""
    p = np.asarray(p, dtype=float)
    if not 1 <= k <= len(p):
        raise ValueError(f"k = {k} clusters of {len(p)} points")
    rng = np.random.default_rng(seed)
    centres = [p[rng.integers(len(p))]]
    d2 = np.sum((p - centres[0]) ** 2, axis=1)
    for _ in range(1, k):
        total = d2.sum()
        pick = rng.choice(len(p), p=d2 / total) if total > 0 else rng.integers(len(p))
        centres.append(p[pick])
        d2 = np.minimum(d2, np.sum((p - p[pick]) ** 2, axis=1))
    C = np.array(centres)
    label = np.full(len(p), -1)
    for _ in range(max_iter):
        new = np.argmin(np.sum((p[:, None, :] - C[None, :, :]) ** 2, axis=-1), axis=1)
        if np.array_equal(new, label):
            break
        label = new
        for j in range(k):
            if np.any(label == j):
                C[j] = p[label == j].mean(axis=0)
    return C, label
