"""Correspondences across a rotation-free rig: features on panoramas, matched under the
parallel-axis epipolar constraint, made consistent across all cameras, pruned by triangulation.

1. Every camera's image is unwarped to an equirectangular panorama in the rig frame (derotated
   by the rig check's ``R_rig_cam``), all with the same width, so that a vertical pair sees a
   point in the same column.
2. SIFT features (OpenCV) on each panorama, resized (area average) to ``detect_scale`` of its width
   first: OpenCV's SIFT doubles its input, so its first octave costs 3/4 of the pyramid. By default
   SIFT sees about 1,350 px of width (:func:`detect_scale_for`: 0.7 of a 1936 px panorama, 0.6 of a
   3864 px one, all of a smaller one), which on the synthetic rig scene keeps the fraction of correct
   points and their error (``bench/reconstruct.py``) for half the work or less. Keypoints are given
   back in full-panorama pixels; each becomes a ray in the rig frame.
3. For every camera pair, candidates must lie on each other's epipolar plane (the plane through
   both centres and the ray; for a vertical pair, the same azimuth) within ``epi_tol_px`` and
   their rays must meet in front of both cameras; among them, mutual nearest neighbours in
   descriptor space that pass Lowe's ratio test.
4. The pairwise matches form a graph over (camera, keypoint); its connected components are the
   tracks. A component that holds two keypoints of one camera is inconsistent and dropped.
5. Every track is triangulated (:func:`panocal.geometry.triangulate.triangulate`); observations
   with a panorama residual above ``max_residual_px`` are removed one by one (worst first) and
   tracks left with fewer than two cameras are dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from panocal.errors import ParameterError
from panocal.geometry.triangulate import triangulate

__all__ = ["Features", "Tracks", "MatchOptions", "panorama_features", "match_pair", "build_tracks",
           "point_descriptors"]


@dataclass(frozen=True)
class MatchOptions:
    """Matching settings.

    Attributes
    ----------
    n_features : SIFT features per panorama (0: all).
    detect_scale : SIFT runs on the panorama resized to this fraction of its width and height, in
        (0, 1]; 1 is the full panorama (the path before issue 17). None (the default):
        :func:`detect_scale_for` the panorama's width, so that SIFT sees about
        :data:`DETECT_WIDTH_PX`. The keypoints, rays and the tolerances below stay in full-panorama
        pixels.
    ratio : Lowe's ratio test threshold.
    epi_tol_px : largest distance of a match from its epipolar plane, panorama px.
    max_residual_px : largest triangulation residual of an observation, panorama px.
    min_depth_m : rays must meet at least this far in front of both cameras, m.
    min_views : cameras a track needs to be kept. Two views cannot check each other (any match on
        the epipolar plane passes): on the synthetic rig scene 74 % of two-view tracks are right,
        92 % of three-view and 95 % of four-view ones, hence 3 by default.
    """

    n_features: int = 4000
    ratio: float = 0.8
    epi_tol_px: float = 1.0
    max_residual_px: float = 1.0
    min_depth_m: float = 0.2
    min_views: int = 3
    detect_scale: float | None = None

    def __post_init__(self):
        v = self.detect_scale
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v <= 1)):
            raise ParameterError(f"match options: detect_scale must be a number in (0, 1], got {v!r}")


#: the panorama width (px) SIFT detects on by default. Measured by bench/reconstruct.py on the
#: synthetic room: detecting at about 1,350 px or more kept the full panorama's fraction of correct
#: points to within its scatter (1936 px panoramas at scales 0.66 to 0.8: 92.2 to 93.8 %, full size
#: 93.6 %; 3864 px at 0.6: 99.4 % vs 98.5 %), and well below it the fraction fell (776 px at 0.7:
#: 65.9 % vs 70.6 %).
DETECT_WIDTH_PX = 1350
#: the smallest default detection scale (at 0.5 the points fell by a fifth at 3864 px)
MIN_DETECT_SCALE = 0.6


def detect_scale_for(width: int, scale: float | None = None) -> float:
    """The detection scale for a panorama ``width`` px wide: ``scale`` when given, else
    :data:`DETECT_WIDTH_PX` / ``width`` within [:data:`MIN_DETECT_SCALE`, 1]."""
    if scale is not None:
        return float(scale)
    return float(min(1.0, max(MIN_DETECT_SCALE, DETECT_WIDTH_PX / max(int(width), 1))))


@dataclass(eq=False)
class Features:
    """One camera's panorama features.

    Attributes
    ----------
    xy : (K, 2) keypoint positions on the panorama, px.
    rays : (K, 3) unit rays in the rig frame.
    desc : (K, 128) float32 SIFT descriptors.
    colour : (K, 3) uint8 colour (RGB) sampled on the panorama.
    """

    xy: NDArray
    rays: NDArray
    desc: NDArray
    colour: NDArray


@dataclass(eq=False)
class Tracks:
    """Multi-camera correspondences.

    Attributes
    ----------
    kp : (T, N) keypoint index per camera, -1 where the camera has none.
    X : (T, 3) triangulated points, rig frame, m.
    rms_px : (T,) RMS panorama residual.
    n_views : (T,) cameras per track.
    residuals_px : (T, N, 2).
    colour : (T, 3) uint8 RGB (mean over the observations).
    stats : counts at each stage, for the report.
    conditioning : (T,) σ3/σ1 of each point's epipolar planes; near_critical : (T,) bool (see
        :class:`panocal.geometry.triangulate.TriangulationResult`).
    """

    kp: NDArray
    X: NDArray
    rms_px: NDArray
    n_views: NDArray
    residuals_px: NDArray
    colour: NDArray
    stats: dict = field(default_factory=dict)
    conditioning: NDArray | None = None
    near_critical: NDArray | None = None

    def __len__(self) -> int:
        return int(self.kp.shape[0])


def panorama_features(pano: NDArray, unwarper, n_features: int = 4000, valid: NDArray | None = None,
                      detect_scale: float = 1.0) -> Features:
    """SIFT keypoints of a panorama (H, W[, 3]) and their rig-frame rays (through ``unwarper.ray_from_pano``).

    ``detect_scale`` in (0, 1]: SIFT runs on the panorama resized to round(W s) x round(H s) px by
    area averaging (no aliasing), and the keypoints are mapped back to full-panorama pixels
    (x = (x_s + 0.5) W / W_s - 0.5, pixel centres at integers, as OpenCV's keypoints); the colours
    are sampled on the full panorama. 1 runs SIFT on the panorama itself, bit for bit the old path.
    Thread-safe: each call has its own detector (OpenCV releases the GIL while it runs).
    """
    grey = pano if pano.ndim == 2 else cv2.cvtColor(pano, cv2.COLOR_BGR2GRAY)
    if grey.dtype != np.uint8:
        grey = cv2.normalize(grey, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    mask = None if valid is None else (valid.astype(np.uint8) * 255)
    if mask is not None:
        mask = cv2.erode(mask, np.ones((9, 9), np.uint8))  # nothing on the rim, hole or housing edge
    h, w = grey.shape
    ws, hs = max(1, round(w * detect_scale)), max(1, round(h * detect_scale))
    small = (ws, hs) != (w, h)
    if small:
        grey = cv2.resize(grey, (ws, hs), interpolation=cv2.INTER_AREA)
        if mask is not None:
            mask = cv2.resize(mask, (ws, hs), interpolation=cv2.INTER_NEAREST)
    sift = cv2.SIFT_create(nfeatures=n_features)
    kps, desc = sift.detectAndCompute(grey, mask)
    if desc is None or not kps:
        return Features(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 128), np.float32), np.zeros((0, 3), np.uint8))
    xy = np.array([k.pt for k in kps], float)
    if small:
        xy = (xy + 0.5) * np.array([w / ws, h / hs]) - 0.5
    rays = unwarper.ray_from_pano(xy)
    ix = np.clip(np.round(xy[:, 0]).astype(int), 0, w - 1)
    iy = np.clip(np.round(xy[:, 1]).astype(int), 0, h - 1)
    col = pano[iy, ix] if pano.ndim == 3 else np.repeat(pano[iy, ix][:, None], 3, axis=1)
    col = np.asarray(col)[:, :3][:, ::-1] if pano.ndim == 3 else col  # BGR -> RGB
    if col.dtype != np.uint8:
        col = np.clip(col / max(float(np.max(col)), 1e-12) * 255, 0, 255).astype(np.uint8)
    return Features(xy, rays, desc.astype(np.float32), col.astype(np.uint8))


def _epipolar_pairs(Ci: NDArray, Cj: NDArray, ri: NDArray, rj: NDArray, tol_rad: float,
                    min_depth: float) -> tuple[NDArray, NDArray]:
    """(ii, jj) index pairs of rays ri (Ki, 3) and rj (Kj, 3) on a common epipolar plane (within
    ``tol_rad``), facing the same way and meeting at least ``min_depth`` in front of both centres.

    Every plane through the baseline b is an angle θ around it; a ray's plane is its θ, and ray j
    is within ``tol`` of ray i's plane when s_j |sin(θ_j - θ_i)| < sin(tol) (s_j: the sine of the
    ray's angle to b). So the candidates of ray j are the rays i whose θ lies within
    asin(sin(tol) / s_j) of θ_j: a window search in the θ-sorted rays of i, then the exact tests on
    the candidates only (not the Ki x Kj dense pairs)."""
    b = Cj - Ci
    L = float(np.linalg.norm(b))
    bu = b / L
    e1 = np.cross(bu, [1.0, 0.0, 0.0] if abs(bu[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(bu, e1)
    th_i, th_j = np.arctan2(ri @ e2, ri @ e1), np.arctan2(rj @ e2, rj @ e1)
    ni, nj = np.cross(bu, ri), np.cross(bu, rj)                        # epipolar-plane normals
    si, sj = np.linalg.norm(ni, axis=1), np.linalg.norm(nj, axis=1)
    s_tol = math.sin(tol_rad)
    with np.errstate(divide="ignore"):
        w = np.arcsin(np.minimum(1.0, s_tol / sj)) + 1e-9               # window half-width, <= pi/2
    order = np.argsort(th_i, kind="stable")
    T = th_i[order]
    T3 = np.concatenate([T - 2 * np.pi, T, T + 2 * np.pi])           # windows may wrap around
    idx3 = np.concatenate([order, order, order])
    lo, hi = np.searchsorted(T3, th_j - w, "left"), np.searchsorted(T3, th_j + w, "right")
    cnt = hi - lo
    jj = np.repeat(np.arange(len(rj)), cnt)
    ii = idx3[np.repeat(lo - np.r_[0, np.cumsum(cnt)[:-1]], cnt) + np.arange(cnt.sum())]
    # the exact tests on the candidates
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.abs(np.einsum("kc,kc->k", ni[ii] / si[ii, None], rj[jj]))  # sin of the angle out of i's plane
    same = np.einsum("kc,kc->k", ni[ii], nj[jj]) > 0                  # the same side of the baseline
    ai = np.arccos(np.clip(ri @ bu, -1, 1))                            # angle at C_i between b and r_i
    aj = np.arccos(np.clip(rj @ bu, -1, 1))
    gamma = aj[jj] - ai[ii]                                            # the angle at X: r_j ahead of r_i
    with np.errstate(invalid="ignore", divide="ignore"):
        depth_i = L * np.sin(np.pi - aj[jj]) / np.sin(gamma)          # law of sines: |X - C_i|
        depth_j = L * np.sin(ai[ii]) / np.sin(gamma)
    ok = (off < s_tol) & same & (gamma > 1e-6) & (depth_i > min_depth) & (depth_j > min_depth)
    ok &= (si[ii] > 1e-6) & (sj[jj] > 1e-6)
    return ii[ok], jj[ok]


def _best_two(key: NDArray, other: NDArray, d: NDArray, n: int) -> tuple[NDArray, NDArray, NDArray]:
    """For each key value 0..n-1 over pairs (key, other, d): the other index of its smallest d
    (-1 if none), that d and the second smallest (inf if none)."""
    o = np.lexsort((d, key))
    k, x, dd = key[o], other[o], d[o]
    first = np.flatnonzero(np.r_[True, k[1:] != k[:-1]]) if len(k) else np.zeros(0, int)
    best_o, best_d, second = np.full(n, -1), np.full(n, np.inf), np.full(n, np.inf)
    best_o[k[first]], best_d[k[first]] = x[first], dd[first]
    nxt = first + 1
    has2 = nxt < len(k)
    has2[has2] = k[nxt[has2]] == k[first[has2]]
    second[k[first[has2]]] = dd[nxt[has2]]
    return best_o, best_d, second


def match_pair(fi: Features, fj: Features, Ci: NDArray, Cj: NDArray, pano_scale: float,
               opt: MatchOptions = MatchOptions()) -> NDArray:
    """(M, 2) keypoint index pairs matched between two cameras: among the pairs the epipolar
    geometry allows, mutual nearest neighbours in descriptor space passing Lowe's ratio test both ways."""
    if not len(fi.xy) or not len(fj.xy):
        return np.zeros((0, 2), int)
    ii, jj = _epipolar_pairs(Ci, Cj, fi.rays, fj.rays, opt.epi_tol_px / pano_scale, opt.min_depth_m)
    if not len(ii):
        return np.zeros((0, 2), int)
    a, b = fi.desc, fj.desc
    d2 = (np.einsum("kc,kc->k", a, a).astype(np.float64)[ii] + np.einsum("kc,kc->k", b, b)[jj]
          - 2.0 * np.einsum("kc,kc->k", a[ii], b[jj]))                  # squared descriptor distances
    d2 = np.maximum(d2, 0.0)
    j_best, best, second_row = _best_two(ii, jj, d2, len(a))
    i_best, _, second_col = _best_two(jj, ii, d2, len(b))
    rows = np.flatnonzero(j_best >= 0)
    jb = j_best[rows]
    r2 = opt.ratio * opt.ratio
    keep = (i_best[jb] == rows) & (best[rows] < r2 * second_row[rows]) & (best[rows] < r2 * second_col[jb])
    return np.stack([rows[keep], jb[keep]], axis=1)


def build_tracks(features: list[Features], C: NDArray, pano_scale: float,
                 opt: MatchOptions = MatchOptions()) -> Tracks:
    """Match every camera pair and merge the matches into consistent multi-camera tracks."""
    n_cam = len(features)
    offs = np.concatenate([[0], np.cumsum([len(f.xy) for f in features])])
    edges = []
    n_pair = {}
    for i in range(n_cam):
        for j in range(i + 1, n_cam):
            m = match_pair(features[i], features[j], C[i], C[j], pano_scale, opt)
            n_pair[f"{i}-{j}"] = int(len(m))
            if len(m):
                edges.append(np.stack([m[:, 0] + offs[i], m[:, 1] + offs[j]], axis=1))
    stats = {"features": [int(len(f.xy)) for f in features], "pair_matches": n_pair,
             "detect_scale": None if opt.detect_scale is None else float(opt.detect_scale)}
    empty = Tracks(np.zeros((0, n_cam), int), np.zeros((0, 3)), np.zeros(0), np.zeros(0, int),
                   np.zeros((0, n_cam, 2)), np.zeros((0, 3), np.uint8), stats)
    if not edges:
        return empty
    E = np.concatenate(edges)
    n = int(offs[-1])
    G = coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n))
    n_comp, label = connected_components(G, directed=False)
    used = np.zeros(n, bool)
    used[E.ravel()] = True
    cam_of = np.searchsorted(offs, np.arange(n), side="right") - 1
    nodes = np.flatnonzero(used)
    lab = label[nodes]
    order = np.argsort(lab, kind="stable")
    nodes, lab = nodes[order], lab[order]
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    ends = np.r_[starts[1:], len(lab)]
    kp = []
    n_conflict = 0
    for s0, s1 in zip(starts, ends):
        members = nodes[s0:s1]
        cams = cam_of[members]
        if len(np.unique(cams)) != len(cams):  # two keypoints of one camera: inconsistent
            n_conflict += 1
            continue
        row = np.full(n_cam, -1)
        row[cams] = members - offs[cams]
        kp.append(row)
    stats["components"] = int(len(starts))
    stats["inconsistent"] = n_conflict
    if not kp:
        return empty
    kp = np.array(kp)
    # rays per track, then triangulate and prune the worst observation while it is above the bound
    rays = np.full(kp.shape + (3,), np.nan)
    for c in range(n_cam):
        sel = kp[:, c] >= 0
        rays[sel, c] = features[c].rays[kp[sel, c]]
    removed = 0
    for _ in range(n_cam):
        res = triangulate(C, rays, pano_scale=pano_scale)
        e = np.linalg.norm(res.residuals_px, axis=-1)
        e = np.where(np.isfinite(e), e, -1.0)
        worst = np.argmax(e, axis=1)
        bad = (e[np.arange(len(e)), worst] > opt.max_residual_px) & (res.n_views > 2)
        if not bad.any():
            break
        rays[np.flatnonzero(bad), worst[bad]] = np.nan
        kp[np.flatnonzero(bad), worst[bad]] = -1
        removed += int(bad.sum())
    res = triangulate(C, rays, pano_scale=pano_scale)
    ok = np.isfinite(res.X).all(axis=1) & (res.n_views >= max(2, opt.min_views)) & (res.rms_px <= opt.max_residual_px)
    stats["observations_pruned"] = removed
    stats["tracks_dropped"] = int((~ok).sum())
    kp = kp[ok]
    col = np.zeros((len(kp), 3))
    cnt = np.zeros(len(kp))
    for c in range(n_cam):
        sel = kp[:, c] >= 0
        col[sel] += features[c].colour[kp[sel, c]]
        cnt[sel] += 1
    colour = (col / np.maximum(cnt, 1)[:, None]).round().astype(np.uint8)
    stats["tracks"] = int(len(kp))
    stats["by_views"] = {int(k): int(v) for k, v in zip(*np.unique(res.n_views[ok], return_counts=True))}
    stats["near_critical"] = int(res.near_critical[ok].sum())
    return Tracks(kp, res.X[ok], res.rms_px[ok], res.n_views[ok], res.residuals_px[ok], colour, stats,
                  res.conditioning[ok], res.near_critical[ok])


def point_descriptors(tracks: Tracks, features: list[Features]) -> NDArray:
    """(T, 128) float32 unit descriptor of every track: the mean of its observations' descriptors,
    each L2-normalised first, normalised again.

    The mean of unit vectors is the direction closest (in summed squared distance) to all of them,
    so a new observation of the point (another set, another camera) is expected nearest to it; it
    averages the pixel noise of the observations, where the observation nearest the mean keeps it.
    Units: none (unit vectors, the same metric as SIFT's L2 distance up to a scale)."""
    T, N = tracks.kp.shape
    acc = np.zeros((T, 128), np.float64)
    for c in range(N):
        sel = np.flatnonzero(tracks.kp[:, c] >= 0)
        if len(sel):
            d = np.asarray(features[c].desc[tracks.kp[sel, c]], np.float64)
            acc[sel] += d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return (acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-12)).astype(np.float32)
