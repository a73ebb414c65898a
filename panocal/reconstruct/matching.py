"""Correspondences across a rotation-free rig: features on panoramas, matched under the
parallel-axis epipolar constraint, made consistent across all cameras, pruned by triangulation.

1. Every camera's image is unwarped to an equirectangular panorama in the rig frame (derotated
   by the rig check's ``R_rig_cam``), all with the same width, so that a vertical pair sees a
   point in the same column.
2. SIFT features (OpenCV) on each panorama; each keypoint becomes a ray in the rig frame.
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

from panocal.geometry.triangulate import triangulate

__all__ = ["Features", "Tracks", "MatchOptions", "panorama_features", "match_pair", "build_tracks"]


@dataclass(frozen=True)
class MatchOptions:
    """Matching settings.

    Attributes
    ----------
    n_features : SIFT features per panorama (0: all).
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


def panorama_features(pano: NDArray, unwarper, n_features: int = 4000, valid: NDArray | None = None) -> Features:
    """SIFT keypoints of a panorama (H, W[, 3]) and their rig-frame rays (through ``unwarper.ray_from_pano``)."""
    grey = pano if pano.ndim == 2 else cv2.cvtColor(pano, cv2.COLOR_BGR2GRAY)
    if grey.dtype != np.uint8:
        grey = cv2.normalize(grey, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    mask = None if valid is None else (valid.astype(np.uint8) * 255)
    if mask is not None:
        mask = cv2.erode(mask, np.ones((9, 9), np.uint8))  # nothing on the rim, hole or housing edge
    sift = cv2.SIFT_create(nfeatures=n_features)
    kps, desc = sift.detectAndCompute(grey, mask)
    if desc is None or not kps:
        return Features(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 128), np.float32), np.zeros((0, 3), np.uint8))
    xy = np.array([k.pt for k in kps], float)
    rays = unwarper.ray_from_pano(xy)
    h, w = grey.shape
    ix = np.clip(np.round(xy[:, 0]).astype(int), 0, w - 1)
    iy = np.clip(np.round(xy[:, 1]).astype(int), 0, h - 1)
    col = pano[iy, ix] if pano.ndim == 3 else np.repeat(pano[iy, ix][:, None], 3, axis=1)
    col = np.asarray(col)[:, :3][:, ::-1] if pano.ndim == 3 else col  # BGR -> RGB
    if col.dtype != np.uint8:
        col = np.clip(col / max(float(np.max(col)), 1e-12) * 255, 0, 255).astype(np.uint8)
    return Features(xy, rays, desc.astype(np.float32), col.astype(np.uint8))


def _epipolar_mask(Ci, Cj, ri, rj, tol_rad: float, min_depth: float) -> NDArray:
    """(Ki, Kj) bool: ray pairs on a common epipolar plane (within ``tol_rad``), meeting in front."""
    b = Cj - Ci
    L = float(np.linalg.norm(b))
    bu = b / L
    ni = np.cross(bu, ri)                                            # normal of i's epipolar plane
    si = np.linalg.norm(ni, axis=1)
    nj = np.cross(bu, rj)
    sj = np.linalg.norm(nj, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ni_u = ni / si[:, None]
    # the angle of rj out of i's plane, and the planes must face the same way (same side of b)
    off = np.abs(ni_u @ rj.T)                                         # sin of the angle out of the plane
    same = (ni @ nj.T) > 0
    # where they meet: in the plane, the triangle C_i, C_j, X with angles from the baseline
    cos_i = ri @ bu
    cos_j = rj @ bu
    ai = np.arccos(np.clip(cos_i, -1, 1))[:, None]                    # angle at C_i between b and r_i
    aj = np.arccos(np.clip(cos_j, -1, 1))[None, :]                    # angle at C_j between b and r_j
    # r_j must be "ahead" of r_i along the baseline for the rays to meet: angle at X = aj - ai > 0
    gamma = aj - ai
    with np.errstate(invalid="ignore", divide="ignore"):
        depth_i = L * np.sin(np.pi - aj) / np.sin(gamma)              # law of sines: |X - C_i|
        depth_j = L * np.sin(ai) / np.sin(gamma)
    ok = (off < math.sin(tol_rad)) & same & (gamma > 1e-6) & (depth_i > min_depth) & (depth_j > min_depth)
    ok &= (si[:, None] > 1e-6) & (sj[None, :] > 1e-6)
    return ok


def match_pair(fi: Features, fj: Features, Ci: NDArray, Cj: NDArray, pano_scale: float,
               opt: MatchOptions = MatchOptions()) -> NDArray:
    """(M, 2) keypoint index pairs matched between two cameras (see the module docstring)."""
    if not len(fi.xy) or not len(fj.xy):
        return np.zeros((0, 2), int)
    ok = _epipolar_mask(Ci, Cj, fi.rays, fj.rays, opt.epi_tol_px / pano_scale, opt.min_depth_m)
    # descriptor distances (squared), only where the geometry allows
    a, b = fi.desc, fj.desc
    d2 = (np.sum(a * a, axis=1)[:, None] + np.sum(b * b, axis=1)[None, :] - 2.0 * (a @ b.T)).astype(np.float64)
    d2 = np.where(ok, np.maximum(d2, 0.0), np.inf)
    if not np.isfinite(d2).any():
        return np.zeros((0, 2), int)
    # mutual nearest neighbours with the ratio test in both directions
    j_best = np.argmin(d2, axis=1)
    i_best = np.argmin(d2, axis=0)
    rows = np.arange(len(a))
    mutual = i_best[j_best] == rows
    best = d2[rows, j_best]
    d2s = d2.copy()
    d2s[rows, j_best] = np.inf
    second_i = d2s.min(axis=1)
    d2t = d2.copy()
    d2t[i_best, np.arange(len(b))] = np.inf
    second_j = d2t.min(axis=0)[j_best]
    r2 = opt.ratio * opt.ratio
    keep = mutual & np.isfinite(best) & (best < r2 * second_i) & (best < r2 * second_j)
    return np.stack([rows[keep], j_best[keep]], axis=1)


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
    stats = {"features": [int(len(f.xy)) for f in features], "pair_matches": n_pair}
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
