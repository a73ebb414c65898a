"""One synchronised set of rig images to a measured point cloud.

:func:`reconstruct_set` unwarps every camera's image to a panorama in the rig frame (derotated by
its rig pose), finds and matches features (:mod:`panocal.reconstruct.matching`), triangulates the
tracks by rays refined on panorama pixels, and gives every point its expected 3-D error from the
ray-triangulation covariance (:func:`panocal.geometry.uncertainty.triangulation_covariance`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from panocal.errors import PanocalError, ParameterError
from panocal.geometry.uncertainty import expected_error, triangulation_covariance
from panocal.panorama import PanoramaSpec, default_width, get_unwarper
from panocal.reconstruct.matching import MatchOptions, Tracks, build_tracks, panorama_features

__all__ = ["PointCloud", "reconstruct_set", "EmptyReconstructionError", "views_shortfall", "empty_reason",
           "require_points"]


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
    timings_s : seconds per stage.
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

    @property
    def pano_scale(self) -> float:
        return self.pano_width / (2 * math.pi)

    def __len__(self) -> int:
        return int(len(self.X))


def reconstruct_set(images: Mapping[str, NDArray], models: Mapping[str, object], T_rig_cam: Mapping[str, NDArray], *,
                    width: int | None = None, options: MatchOptions = MatchOptions(), sigma_px: float = 0.5,
                    progress: Callable[[str, int, int], None] | None = None, keep_panoramas: bool = False) -> PointCloud:
    """Reconstruct one synchronised set.

    Parameters
    ----------
    images : camera name -> mirror image (H, W[, C]).
    models : camera name -> model (mirror frame).
    T_rig_cam : camera name -> (4, 4) pose in the rig frame (from a checked rig calibration), m.
    width : panorama width, px (default: the largest camera's rim circumference).
    options : matching settings.
    sigma_px : panorama-pixel noise assumed for the per-point uncertainty.
    progress : ``progress(stage, done, total)``.
    """
    names = tuple(n for n in T_rig_cam if n in images)
    missing = [n for n in T_rig_cam if n not in images]
    if len(names) < 2:
        raise ParameterError(f"reconstruct: need images from two or more cameras of the rig, got {len(names)}"
                             + (f" (no image for {', '.join(missing)})" if missing else ""))
    t = {}
    t0 = time.perf_counter()
    W = int(width or max(default_width(models[n]) for n in names))
    panos, feats = {}, []
    C = np.array([np.asarray(T_rig_cam[n])[:3, 3] for n in names])
    for k, n in enumerate(names):
        img = images[n]
        R = np.asarray(T_rig_cam[n])[:3, :3]
        ts = time.perf_counter()
        U = get_unwarper(models[n], PanoramaSpec(width=W, R_rig_cam=R), (img.shape[1], img.shape[0]))
        pano = U(img)
        t["unwarp"] = t.get("unwarp", 0.0) + time.perf_counter() - ts
        ts = time.perf_counter()
        feats.append(panorama_features(pano, U, options.n_features, valid=U.mask))
        t["features"] = t.get("features", 0.0) + time.perf_counter() - ts
        if keep_panoramas:
            panos[n] = pano
        if progress:
            progress("features", k + 1, len(names))
    ts = time.perf_counter()
    s = W / (2 * math.pi)
    tracks = build_tracks(feats, C, s, options)
    t["match+triangulate"] = time.perf_counter() - ts
    ts = time.perf_counter()
    vis = tracks.kp >= 0
    cov = triangulation_covariance(tracks.X, C, s, sigma_px, visible=vis)
    sigma = expected_error(cov)
    t["uncertainty"] = time.perf_counter() - ts
    t["total"] = time.perf_counter() - t0
    return PointCloud(names, tracks.X, tracks.colour, sigma, tracks.rms_px, tracks.n_views, tracks, C, W, t,
                      panos, feats)
