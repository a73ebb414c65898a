"""Ground truth for reconstructions of synthetic scenes (:mod:`panocal.synth.scene`).

A correspondence is right when every camera's keypoint ray hits the scene where the point was
triangulated: :func:`track_hits` traces the rays, :func:`correct_tracks` applies the tolerance and
:func:`surface_error` gives each point's distance to the true surface along its first ray.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["track_hits", "correct_tracks", "surface_error"]


def track_hits(scene, cloud) -> NDArray:
    """(P, N, 3) where each camera's keypoint ray of each point hits the scene (rig frame, m);
    NaN where the camera is not in the track."""
    P, N = cloud.tracks.kp.shape
    hits = np.full((P, N, 3), np.nan)
    for c in range(N):
        sel = np.flatnonzero(cloud.tracks.kp[:, c] >= 0)
        if not len(sel):
            continue
        d = cloud.features[c].rays[cloud.tracks.kp[sel, c]]
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(cloud.centres[c], d.shape)
        t, _, _ = scene.intersect(o, d)
        hits[sel, c] = o + t[:, None] * d
    return hits


def correct_tracks(scene, cloud, *, abs_m: float = 0.03, rel: float = 0.02) -> NDArray:
    """(P,) bool: every observation's hit is within max(``abs_m``, ``rel`` x range) of the point."""
    hits = track_hits(scene, cloud)
    dist = np.linalg.norm(hits - cloud.X[:, None], axis=-1)
    tol = np.maximum(abs_m, rel * np.linalg.norm(cloud.X - cloud.centres.mean(axis=0), axis=1))
    return np.all(np.isnan(dist) | (dist < tol[:, None]), axis=1) & (cloud.tracks.kp >= 0).any(axis=1)


def surface_error(scene, cloud) -> NDArray:
    """(P,) distance of each point to the scene along its first camera's ray, m."""
    hits = track_hits(scene, cloud)
    first = np.argmax(cloud.tracks.kp >= 0, axis=1)
    h = hits[np.arange(len(first)), first]
    return np.linalg.norm(h - cloud.X, axis=1)


def ray_surface_error(scene, X: NDArray, centres: NDArray) -> NDArray:
    """(P,) distance of points X (P, 3) to the scene along the ray from the nearest of the
    ``centres`` (N, 3) through each point, m: :func:`surface_error` for points without tracks
    (e.g. read back from a PLY)."""
    X = np.asarray(X, float)
    C = np.asarray(centres, float)
    o = C[np.argmin(np.linalg.norm(X[:, None] - C[None], axis=-1), axis=1)]
    d = X - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, _, _ = scene.intersect(o, d)
    return np.linalg.norm(o + t[:, None] * d - X, axis=1)
