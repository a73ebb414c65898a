"""Ground truth for reconstructions of synthetic scenes (:mod:`panocal.synth.scene`).

A correspondence is right when every camera's keypoint ray hits the scene where the point was
triangulated: :func:`track_hits` traces the rays, :func:`correct_tracks` applies the tolerance and
:func:`surface_error` gives each point's distance to the true surface along its first ray
(with ``T_world_rig``: a set of a moving rig, measured at its true pose in the world).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from panocal.errors import ParameterError

__all__ = ["track_hits", "correct_tracks", "surface_error", "ray_surface_error"]


def track_hits(scene, cloud, T_world_rig: NDArray | None = None) -> NDArray:
    """(P, N, 3) where each camera's keypoint ray of each point hits the scene (rig frame, m);
    NaN where the camera is not in the track.

    ``T_world_rig`` (4, 4) is the pose of the cloud's rig in the scene's world frame (a moving rig,
    :mod:`panocal.synth.motion`); None for a rig at the world's origin (rig frame = world frame).
    The rays are traced in the world and the hits brought back to the rig frame."""
    P, N = cloud.tracks.kp.shape
    hits = np.full((P, N, 3), np.nan)
    R, t0 = (None, None) if T_world_rig is None else _pose(T_world_rig)
    for c in range(N):
        sel = np.flatnonzero(cloud.tracks.kp[:, c] >= 0)
        if not len(sel):
            continue
        d = cloud.features[c].rays[cloud.tracks.kp[sel, c]]
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(cloud.centres[c], d.shape)
        if R is None:
            t, _, _ = scene.intersect(o, d)
        else:
            t, _, _ = scene.intersect(o @ R.T + t0, d @ R.T)  # |R d| = |d|: the same t in both frames
        hits[sel, c] = o + t[:, None] * d
    return hits


def _pose(T_world_rig) -> tuple[NDArray, NDArray]:
    """(R (3, 3), t (3,)) of a (4, 4) pose, checked: finite, a proper rotation."""
    T = np.asarray(T_world_rig, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ParameterError(f"T_world_rig must be a finite (4, 4) pose, got shape {T.shape}")
    R = T[:3, :3]
    if not (np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
        raise ParameterError("T_world_rig: the rotation is not a proper rotation")
    return R, T[:3, 3]


def correct_tracks(scene, cloud, *, abs_m: float = 0.03, rel: float = 0.02,
                   T_world_rig: NDArray | None = None) -> NDArray:
    """(P,) bool: every observation's hit is within max(``abs_m``, ``rel`` x range) of the point
    (the rig at ``T_world_rig`` in the scene, as in :func:`track_hits`)."""
    hits = track_hits(scene, cloud, T_world_rig)
    dist = np.linalg.norm(hits - cloud.X[:, None], axis=-1)
    tol = np.maximum(abs_m, rel * np.linalg.norm(cloud.X - cloud.centres.mean(axis=0), axis=1))
    return np.all(np.isnan(dist) | (dist < tol[:, None]), axis=1) & (cloud.tracks.kp >= 0).any(axis=1)


def surface_error(scene, cloud, T_world_rig: NDArray | None = None) -> NDArray:
    """(P,) distance of each point to the scene along its first camera's ray, m; the cloud's rig at
    ``T_world_rig`` (4, 4) in the scene (None: at the origin, see :func:`track_hits`)."""
    hits = track_hits(scene, cloud, T_world_rig)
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
