"""One synchronised set of rig images to a measured point cloud.

:func:`reconstruct_set` unwarps every camera's image to a panorama in the rig frame (derotated by
its rig pose), finds and matches features (:mod:`panocal.reconstruct.matching`), triangulates the
tracks by rays refined on panorama pixels, and gives every point its expected 3-D error from the
ray-triangulation covariance (:func:`panocal.geometry.uncertainty.triangulation_covariance`).

The features are computed once per image, the cameras in parallel threads (OpenCV releases the GIL
in its remap and SIFT), and kept on the cloud: each point's descriptor
(:attr:`PointCloud.descriptors`) and observations (:meth:`PointCloud.observations`) are what the
session mapper matches across sets, without detecting again.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from panocal.errors import PanocalError, ParameterError
from panocal.geometry.uncertainty import expected_error, triangulation_covariance
from panocal.panorama import PanoramaSpec, default_width, get_unwarper
from panocal.reconstruct.matching import (MatchOptions, Tracks, build_tracks, detect_scale_for, panorama_features,
                                          point_descriptors)

__all__ = ["PointCloud", "Observations", "reconstruct_set", "EmptyReconstructionError", "views_shortfall",
           "empty_reason", "require_points"]

#: the most feature threads :func:`reconstruct_set` accepts (far above any rig's camera count)
MAX_THREADS = 256


class EmptyReconstructionError(PanocalError):
    """A reconstruction that would give no points; the message says why in one line."""


def views_shortfall(names, min_views: int) -> str | None:
    """Why ``names`` (the cameras with an image) cannot give a single track of ``min_views``
    cameras, or None when they can: checked before any work, so an empty result is never written."""
    names = list(names)
    if len(names) >= max(2, int(min_views)):
        return None
    given = f"{len(names)} camera{'s' if len(names) != 1 else ''} given ({', '.join(names) or 'none'})"
    if len(names) < 2:
        return f"{given}; a point needs two or more cameras"
    return (f"{given}; tracks need {int(min_views)} (--min-views {int(min_views)}): give images of "
            f"{int(min_views)} or more cameras, or pass --min-views {len(names)}")


def empty_reason(cloud: "PointCloud", min_views: int) -> str:
    """One line saying why ``cloud`` holds no points: the stage where the correspondences ran out."""
    st = cloud.tracks.stats
    feats = dict(zip(cloud.names, st.get("features", [])))
    short = views_shortfall(cloud.names, min_views)
    if short:
        return short
    bare = [n for n, k in feats.items() if k == 0]
    if len(cloud.names) - len(bare) < max(2, min_views):
        return (f"no points: no features on the panorama(s) of {', '.join(bare)} (blank, dark or out-of-focus "
                f"images?), {len(cloud.names) - len(bare)} camera(s) left; tracks need {min_views} (--min-views)")
    pairs = st.get("pair_matches", {})
    if not any(pairs.values()):
        return (f"no points: no camera pair has a match ({', '.join(f'{n} {k}' for n, k in feats.items())} "
                "features); are the images of one moment, and the calibrations of these cameras?")
    views = st.get("by_views") or {}
    return (f"no points: {st.get('components', 0)} candidate tracks from {sum(pairs.values())} pair matches, none "
            f"seen by {min_views} or more cameras within the residual bound (--min-views {min_views}{'; by views ' + str(views) if views else ''})")


def require_points(cloud: "PointCloud", min_views: int) -> "PointCloud":
    """``cloud``, or :class:`EmptyReconstructionError` with :func:`empty_reason` when it has no points."""
    if not len(cloud):
        raise EmptyReconstructionError(empty_reason(cloud, min_views))
    return cloud


class Observations(NamedTuple):
    """Every observation of every point of a :class:`PointCloud`, O of them, ordered by camera and
    then by point.

    Attributes
    ----------
    point : (O,) int index of the point (row of ``PointCloud.X``).
    camera : (O,) int index of the camera (in ``PointCloud.names`` order).
    keypoint : (O,) int index of the keypoint in ``PointCloud.features[camera]`` (its descriptor is
        ``features[camera].desc[keypoint]``, (128,) float32 SIFT).
    ray : (O, 3) float unit ray of the keypoint in the rig frame (from the camera's centre
        ``PointCloud.centres[camera]``).
    xy : (O, 2) float keypoint position on the camera's panorama, px (``pano_width`` wide).
    """

    point: NDArray
    camera: NDArray
    keypoint: NDArray
    ray: NDArray
    xy: NDArray


@dataclass(eq=False)
class PointCloud:
    """A reconstructed set.

    Attributes
    ----------
    names : camera names, in rig order.
    X : (P, 3) points, rig frame, m.
    colour : (P, 3) uint8 RGB.
    sigma_m : (P,) expected 3-D error (1-sigma, sqrt of the covariance's trace) for ``sigma_px``.
    rms_px : (P,) RMS panorama residual.
    n_views : (P,) cameras that see each point.
    tracks : the correspondences (keypoint indices per camera).
    centres : (N, 3) camera centres, rig frame, m.
    pano_width : panorama width, px; ``pano_scale`` = width / (2 pi).
    timings_s : seconds per stage (wall time; the cameras of a stage run in parallel threads).
    panoramas : camera name -> panorama (only with ``keep_panoramas``).
    features : per camera (rig order), its :class:`~panocal.reconstruct.matching.Features` (keypoints
        in panorama px, unit rays in the rig frame, (K, 128) float32 SIFT descriptors), computed once.
    descriptors : (P, 128) float32 unit descriptor of each point: the mean of its observations'
        L2-normalised descriptors, normalised (:func:`~panocal.reconstruct.matching.point_descriptors`:
        it averages the observations' noise, and a new view of the point is expected nearest to it).
    """

    names: tuple[str, ...]
    X: NDArray
    colour: NDArray
    sigma_m: NDArray
    rms_px: NDArray
    n_views: NDArray
    tracks: Tracks
    centres: NDArray
    pano_width: int
    timings_s: dict = field(default_factory=dict)
    panoramas: dict = field(default_factory=dict, repr=False)
    features: list = field(default_factory=list, repr=False)
    descriptors: NDArray | None = field(default=None, repr=False)

    def __post_init__(self):
        if self.descriptors is None and self.features:
            self.descriptors = point_descriptors(self.tracks, self.features)

    def observations(self) -> Observations:
        """All observations of the points (:class:`Observations`: point, camera, keypoint, ray, xy)."""
        kp = self.tracks.kp
        pt, cam, key, ray, xy = [], [], [], [], []
        for c in range(kp.shape[1]):
            sel = np.flatnonzero(kp[:, c] >= 0)
            pt.append(sel)
            cam.append(np.full(len(sel), c))
            key.append(kp[sel, c])
            ray.append(np.asarray(self.features[c].rays, float).reshape(-1, 3)[kp[sel, c]])
            xy.append(np.asarray(self.features[c].xy, float).reshape(-1, 2)[kp[sel, c]])
        if not pt:
            z = np.zeros(0, int)
            return Observations(z, z, z, np.zeros((0, 3)), np.zeros((0, 2)))
        return Observations(np.concatenate(pt), np.concatenate(cam), np.concatenate(key), np.concatenate(ray),
                            np.concatenate(xy))

    @property
    def pano_scale(self) -> float:
        return self.pano_width / (2 * math.pi)

    def __len__(self) -> int:
        return int(len(self.X))


def reconstruct_set(images: Mapping[str, NDArray], models: Mapping[str, object], T_rig_cam: Mapping[str, NDArray], *,
                    width: int | None = None, options: MatchOptions = MatchOptions(), sigma_px: float = 0.5,
                    progress: Callable[[str, int, int], None] | None = None, keep_panoramas: bool = False,
                    threads: int | None = None) -> PointCloud:
    """Reconstruct one synchronised set.

    Parameters
    ----------
    images : camera name -> mirror image (H, W[, C]).
    models : camera name -> model (mirror frame).
    T_rig_cam : camera name -> (4, 4) pose in the rig frame (from a checked rig calibration), m.
    width : panorama width, px (default: the largest camera's rim circumference).
    options : matching settings.
    sigma_px : panorama-pixel noise assumed for the per-point uncertainty.
    progress : ``progress(stage, done, total)``, called from the calling thread, cameras in order.
    keep_panoramas : keep every camera's panorama on the cloud (``PointCloud.panoramas``).
    threads : cameras unwarped and detected at once, 1 to 256 (None: one per camera, at most the
        CPUs this process may use). The result does not depend on it.
    """
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or not 1 <= threads <= MAX_THREADS:
            raise ParameterError(f"reconstruct: threads must be an integer from 1 to {MAX_THREADS}, got {threads!r}")
        threads = int(threads)
    names = tuple(n for n in T_rig_cam if n in images)
    missing = [n for n in T_rig_cam if n not in images]
    if len(names) < 2:
        raise ParameterError(f"reconstruct: need images from two or more cameras of the rig, got {len(names)}"
                             + (f" (no image for {', '.join(missing)})" if missing else ""))
    t = {}
    t0 = time.perf_counter()
    W = int(width or max(default_width(models[n]) for n in names))
    C = np.array([np.asarray(T_rig_cam[n])[:3, 3] for n in names])
    if threads is None:
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        threads = max(1, min(len(names), cpus))

    options = replace(options, detect_scale=detect_scale_for(W, options.detect_scale))

    def detect(k):
        return panorama_features(panos[k], U[k], options.n_features, valid=U[k].mask,
                                 detect_scale=options.detect_scale)

    ts = time.perf_counter()
    # the tables from the caches (or built) in this thread: the caches are not shared between threads
    U = [get_unwarper(models[n], PanoramaSpec(width=W, R_rig_cam=np.asarray(T_rig_cam[n])[:3, :3]),
                      (images[n].shape[1], images[n].shape[0])) for n in names]
    with ThreadPoolExecutor(max_workers=threads) as pool:  # map: results in camera order
        panos = list(pool.map(lambda k: U[k](images[names[k]]), range(len(names))))
        t["unwarp"] = time.perf_counter() - ts
        ts = time.perf_counter()
        feats = []
        for k, f in enumerate(pool.map(detect, range(len(names)))):
            feats.append(f)
            if progress:
                progress("features", k + 1, len(names))
        t["features"] = time.perf_counter() - ts
    panos = dict(zip(names, panos)) if keep_panoramas else {}
    ts = time.perf_counter()
    s = W / (2 * math.pi)
    tracks = build_tracks(feats, C, s, options)
    t["match+triangulate"] = time.perf_counter() - ts
    ts = time.perf_counter()
    vis = tracks.kp >= 0
    cov = triangulation_covariance(tracks.X, C, s, sigma_px, visible=vis)
    sigma = expected_error(cov)
    t["uncertainty"] = time.perf_counter() - ts
    ts = time.perf_counter()
    desc = point_descriptors(tracks, feats)
    t["descriptors"] = time.perf_counter() - ts
    t["total"] = time.perf_counter() - t0
    return PointCloud(names, tracks.X, tracks.colour, sigma, tracks.rms_px, tracks.n_views, tracks, C, W, t,
                      panos, feats, desc)
