"""Rig feasibility: how far from a rig can it measure to a given accuracy? (the paper's "feasible region")

Two maps on slices through the rig (docs/maths.md §6-§7):

* **conditioning** sigma_3 / sigma_1 of the epipolar-plane system (unit-normal rows, docs/maths.md §6): 0 on
  the critical plane (every centre and the point coplanar), small far away;
* **expected 3-D error** (m) of ray triangulation for panorama-pixel noise ``sigma_px``
  (:func:`panocal.geometry.uncertainty.triangulation_covariance`): ray triangulation has no
  critical plane, and its error grows about as distance^2 far from the rig.

Slices are horizontal (z = const, rig frame, m: by default z = 0 and every camera height) and
vertical (planes holding the vertical line through the rig's centroid, at azimuths in degrees
from +x: by default 0 (x-z), 90 (y-z) and, if the centres are coplanar in a vertical plane, that
plane). On each horizontal slice the **range** answers "how far can I measure to ``target_m``?":
per azimuth, the distance from the centroid out to which the expected error stays <= target; the
minimum over azimuths is the slice's guaranteed range.

:func:`feasibility_maps` computes; :func:`write_feasibility` writes PNGs, an ``.npz``, a
``summary.json`` and an ``index.html``.

Examples
--------
>>> r = feasibility_maps("box", extent_m=4.0, step_m=0.2, n_azimuths=36)
>>> [s.label for s in r.slices]
['z=-0.300 m', 'z=+0.000 m', 'z=+0.300 m', 'azimuth 0.0 deg', 'azimuth 90.0 deg']
>>> round(r.guaranteed_range_m, 2), r.critical is None, len(r.circles)
(3.88, True, 48)
"""

from __future__ import annotations

import io
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal import __version__
from panocal.errors import ParameterError
from panocal.geometry.epipolar import (OrthogonalityCircle, all_pairs, critical_plane, exact_plane_conditioning,
                                       orthogonality_circles)
from panocal.geometry.uncertainty import AXIS_EPS_M, expected_error, pano_scale_from_width, triangulation_covariance
from panocal.io.atomic import atomic_write_bytes, atomic_write_text
from panocal.report import agg_figure, render
from panocal.rigs.layout import RigLayout, load_layout

__all__ = ["SliceMap", "RangeProfile", "FeasibilityResult", "feasibility_maps", "write_feasibility",
           "evaluate_points", "range_profile", "plane_trace", "circle_trace", "SUMMARY_FORMAT"]

SUMMARY_FORMAT = "panocal.rig-feasibility"
SUMMARY_VERSION = 1
#: Points evaluated per vectorised block (bounds the memory: ~ CHUNK * pairs * 3 doubles).
CHUNK = 2048
#: Largest number of grid samples along one side of a slice.
MAX_SAMPLES = 4001
#: A slice and a plane or circle closer than this (relative to the rig size) are "the same".
_COINCIDE = 1e-9


# ---------------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SliceMap:
    """One slice's maps.

    A grid point is ``origin + u[m] * axis_u + v[k] * axis_v`` (rig frame, m). Plot coordinates are
    ``X . axis_u`` and ``X . axis_v`` (for a horizontal slice: the rig's x and y; for a vertical one:
    the horizontal distance along the azimuth, ``x cos(az) + y sin(az)``, and z).

    Attributes
    ----------
    kind : ``"horizontal"`` or ``"vertical"``.
    label : e.g. ``"z=+0.300 m"`` or ``"azimuth 45.0 deg"``.
    origin : (3,) rig frame, m: the rig's centroid (horizontal slices: at the slice's height).
    axis_u, axis_v : (3,) orthonormal in-slice directions, rig frame.
    u : (M,) grid offsets along ``axis_u``, m.
    v : (K,) grid offsets along ``axis_v``, m.
    conditioning : (K, M) sigma_3 / sigma_1 of the unit-normal epipolar-plane system, in [0, 1].
    error_m : (K, M) expected RMS 3-D error of ray triangulation, m (inf: seen by < 2 cameras).
    n_visible : (K, M) how many cameras see each point.
    height_m : z of a horizontal slice (rig frame, m), else None.
    azimuth_deg : azimuth of a vertical slice (degrees from +x toward +y), else None.
    """

    kind: str
    label: str
    origin: NDArray
    axis_u: NDArray
    axis_v: NDArray
    u: NDArray
    v: NDArray
    conditioning: NDArray
    error_m: NDArray
    n_visible: NDArray
    height_m: float | None = None
    azimuth_deg: float | None = None

    @property
    def normal(self) -> NDArray:
        """(3,) unit normal of the slice plane, rig frame."""
        return np.cross(self.axis_u, self.axis_v)

    @property
    def plot_u(self) -> NDArray:
        """(M,) plot coordinate of the grid columns, m."""
        return self.u + self.origin @ self.axis_u

    @property
    def plot_v(self) -> NDArray:
        """(K,) plot coordinate of the grid rows, m."""
        return self.v + self.origin @ self.axis_v

    def points(self) -> NDArray:
        """(K, M, 3) the grid points, rig frame, m."""
        return (self.origin + self.u[None, :, None] * self.axis_u + self.v[:, None, None] * self.axis_v)

    def to_plot(self, X: ArrayLike) -> NDArray:
        """(..., 2) plot coordinates of points X (..., 3) (rig frame, m), projected onto the slice."""
        X = np.asarray(X, dtype=np.float64)
        return np.stack([X @ self.axis_u, X @ self.axis_v], axis=-1)


@dataclass(frozen=True, eq=False)
class RangeProfile:
    """How far the rig measures to the target on one horizontal slice.

    Attributes
    ----------
    label : the slice's label.
    height_m : the slice's z, rig frame, m.
    centre : (3,) where the distances are measured from (the centroid, at the slice's height), m.
    azimuth_rad : (A,) the azimuths (bin centres, from +x toward +y), rad.
    range_m : (A,) per azimuth, the distance out to which the expected error stays <= target all
        the way from the centre (0 if the centre itself misses it), m.
    outer_range_m : (A,) the largest distance with error <= target (ignores nearer gaps), m.
    capped : (A,) True where the error never exceeds the target out to ``max_radius_m`` (the range
        is then at least that).
    max_radius_m : how far out the profile looked, m.
    """

    label: str
    height_m: float
    centre: NDArray
    azimuth_rad: NDArray
    range_m: NDArray
    outer_range_m: NDArray
    capped: NDArray
    max_radius_m: float

    @property
    def guaranteed_m(self) -> float:
        """The minimum over azimuths of ``range_m``: the target holds everywhere within it, m."""
        return float(self.range_m.min())

    @property
    def median_m(self) -> float:
        """The median over azimuths of ``range_m``, m."""
        return float(np.median(self.range_m))


@dataclass(frozen=True, eq=False)
class FeasibilityResult:
    """Everything :func:`feasibility_maps` computed (see the module docstring).

    Attributes
    ----------
    layout_name, layout_source : the rig.
    names : the cameras' names; ``centres`` (N, 3) their centres, rig frame, m.
    target_m : the target RMS 3-D error, m.
    sigma_px : noise on each panorama coordinate, px; ``pano_width_px`` the panorama width and
        ``pano_scale`` = width / 2 pi, px/rad.
    elevation_range_deg : (lo, hi) of what a camera sees, degrees, or None (everything).
    extent_m, step_m : each slice covers +-extent_m around the centroid, sampled every step_m.
    slices : the :class:`SliceMap` s; ``ranges`` one :class:`RangeProfile` per horizontal slice.
    critical : the critical plane (4,), the pencil (2, 4) of a collinear rig, or None
        (:func:`panocal.geometry.epipolar.critical_plane`).
    circles : the orthogonality circles (:func:`panocal.geometry.epipolar.orthogonality_circles`).
    elapsed_s : computation time, s.
    """

    layout_name: str
    layout_source: str
    names: tuple[str, ...]
    centres: NDArray
    target_m: float
    sigma_px: float
    pano_width_px: float
    pano_scale: float
    elevation_range_deg: tuple[float, float] | None
    extent_m: float
    step_m: float
    slices: tuple[SliceMap, ...]
    ranges: tuple[RangeProfile, ...]
    critical: NDArray | None
    circles: tuple[OrthogonalityCircle, ...]
    elapsed_s: float = 0.0

    @property
    def guaranteed_range_m(self) -> float:
        """Minimum over all horizontal slices and azimuths of the range, m (NaN without horizontal slices)."""
        return min(r.guaranteed_m for r in self.ranges) if self.ranges else math.nan

    @property
    def median_range_m(self) -> float:
        """Median of the range over every horizontal slice's azimuths, m (NaN without horizontal slices)."""
        return float(np.median(np.concatenate([r.range_m for r in self.ranges]))) if self.ranges else math.nan

    @property
    def min_conditioning(self) -> float:
        """Smallest sigma_3 / sigma_1 over all slices' grids."""
        return min(float(s.conditioning.min()) for s in self.slices)

    @property
    def min_conditioning_at(self) -> NDArray:
        """(3,) where :attr:`min_conditioning` is reached (rig frame, m)."""
        s = min(self.slices, key=lambda s: float(s.conditioning.min()))
        k, m = np.unravel_index(np.argmin(s.conditioning), s.conditioning.shape)
        return s.origin + s.u[m] * s.axis_u + s.v[k] * s.axis_v

    def range_for(self, height_m: float) -> RangeProfile:
        """The range profile of the horizontal slice at ``height_m`` (m)."""
        best = min(self.ranges, key=lambda r: abs(r.height_m - height_m))
        if abs(best.height_m - height_m) > 1e-9:
            raise ParameterError(f"no horizontal slice at z={height_m:g} m (slices: "
                                 f"{', '.join(f'{r.height_m:g}' for r in self.ranges)})")
        return best

    def summary(self) -> dict:
        """The numbers of ``summary.json`` (JSON-ready: no NaN or inf, lists not arrays)."""
        crit = None if self.critical is None else np.atleast_2d(self.critical).tolist()
        slices = []
        rng = {r.label: r for r in self.ranges}
        for s in self.slices:
            err = s.error_m[np.isfinite(s.error_m)]
            d = {"label": s.label, "kind": s.kind, "height_m": s.height_m, "azimuth_deg": s.azimuth_deg,
                 "min_conditioning": float(s.conditioning.min()),
                 "median_conditioning": float(np.median(s.conditioning)),
                 "min_error_m": _num(err.min()) if err.size else None,
                 "fraction_within_target": float(np.mean(s.error_m <= self.target_m))}
            if s.label in rng:
                r = rng[s.label]
                d |= {"guaranteed_range_m": r.guaranteed_m, "median_range_m": r.median_m,
                      "min_outer_range_m": float(r.outer_range_m.min()),
                      "max_outer_range_m": float(r.outer_range_m.max()),
                      "range_capped": bool(r.capped.any()), "max_radius_m": r.max_radius_m}
            slices.append(d)
        return {
            "format": SUMMARY_FORMAT, "version": SUMMARY_VERSION,
            "layout": self.layout_name, "source": self.layout_source,
            "cameras": list(self.names), "centres_m": self.centres.tolist(),
            "target_m": self.target_m, "sigma_px": self.sigma_px, "pano_width_px": self.pano_width_px,
            "pano_scale_px_per_rad": self.pano_scale,
            "elevation_range_deg": None if self.elevation_range_deg is None else list(self.elevation_range_deg),
            "extent_m": self.extent_m, "step_m": self.step_m,
            "guaranteed_range_m": self.guaranteed_range_m if self.ranges else None,
            "median_range_m": self.median_range_m if self.ranges else None,
            "range_capped": any(bool(r.capped.any()) for r in self.ranges),
            "min_conditioning": self.min_conditioning,
            "min_conditioning_at_m": self.min_conditioning_at.tolist(),
            "critical_plane": crit,
            "n_orthogonality_circles": len(self.circles),
            "slices": slices,
            "elapsed_s": self.elapsed_s,
        }


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


# ---------------------------------------------------------------------------------------------
# evaluation
# ---------------------------------------------------------------------------------------------
def _visibility(v: NDArray, elevation_range_deg) -> NDArray:
    """(..., N) bool from (..., N, 3) vectors camera -> point: off the camera's axis and in its elevation range."""
    rho = np.hypot(v[..., 0], v[..., 1])
    vis = rho > AXIS_EPS_M
    if elevation_range_deg is not None:
        lo, hi = np.radians(elevation_range_deg)
        eta = np.arctan2(v[..., 2], rho)
        vis &= (eta >= lo) & (eta <= hi)
    return vis


def evaluate_points(X: ArrayLike, C: ArrayLike, *, pano_scale: float, sigma_px: float,
                    elevation_range_deg: tuple[float, float] | None = None, conditioning: bool = True,
                    pairs: Sequence[tuple[int, int]] | None = None) -> tuple[NDArray, NDArray, NDArray]:
    """Conditioning, expected error and visibility count at many points, in blocks of :data:`CHUNK`.

    Parameters
    ----------
    X : (..., 3) points, rig frame, m.
    C : (N, 3) camera centres, rig frame, m.
    pano_scale : px/rad; sigma_px : px (see :func:`triangulation_covariance`).
    elevation_range_deg : (lo, hi) degrees: a camera sees X only if X's elevation from it is in
        [lo, hi]; None: every camera sees every point (docs/maths.md §7). Points on a camera's axis are never
        seen by it.
    conditioning : False skips the epipolar planes (the conditioning is then NaN).
    pairs : the camera pairs of the plane system (default all).

    Returns
    -------
    conditioning : (...,) sigma_3 / sigma_1 of the unit normals of the planes of the pairs whose
        both cameras see X.
    error_m : (...,) expected RMS 3-D error, m.
    n_visible : (...,) int.
    """
    X = np.asarray(X, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64)
    shape = X.shape[:-1]
    P = X.reshape(-1, 3)
    cond = np.full(P.shape[0], np.nan)
    err = np.empty(P.shape[0])
    nvis = np.empty(P.shape[0], dtype=np.int64)
    pairs = all_pairs(len(C)) if pairs is None else list(pairs)
    for a in range(0, P.shape[0], CHUNK):
        Xc = P[a:a + CHUNK]
        v = Xc[:, None, :] - C                                          # (m, N, 3)
        vis = _visibility(v, elevation_range_deg)
        nvis[a:a + CHUNK] = vis.sum(axis=-1)
        err[a:a + CHUNK] = expected_error(triangulation_covariance(Xc, C, pano_scale, sigma_px, vis))
        if conditioning:       # exact rays: the planes of epipolar_planes, computed in one product
            cond[a:a + CHUNK] = exact_plane_conditioning(Xc, C, pairs, visible=vis)
    return cond.reshape(shape), err.reshape(shape), nvis.reshape(shape)


def range_profile(C: ArrayLike, centre: ArrayLike, *, target_m: float, pano_scale: float, sigma_px: float,
                  elevation_range_deg: tuple[float, float] | None = None, max_radius_m: float = 10.0,
                  dr_m: float = 0.025, n_azimuths: int = 360, label: str = "") -> RangeProfile:
    """Per azimuth, how far from ``centre`` on the horizontal plane through it the error stays <= target.

    Samples the expected error along ``n_azimuths`` horizontal rays (azimuths at bin centres,
    ``2 pi (k + 1/2) / n``) every ``dr_m`` out to ``max_radius_m`` and interpolates the crossing
    (log error, linear in distance; where the next sample is not seen at all, the last good sample).

    Parameters
    ----------
    C : (N, 3) camera centres, rig frame, m.
    centre : (3,) where the distances start, rig frame, m (the rays stay at its z).
    target_m : target RMS 3-D error, m.
    pano_scale, sigma_px, elevation_range_deg : as in :func:`evaluate_points`.
    max_radius_m, dr_m : m.

    Returns
    -------
    RangeProfile
    """
    centre = np.asarray(centre, dtype=np.float64)
    az = 2 * np.pi * (np.arange(n_azimuths) + 0.5) / n_azimuths
    k = int(math.ceil(max_radius_m / dr_m))
    r = np.linspace(0.0, max_radius_m, k + 1)
    dirs = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], axis=-1)
    X = centre + r[None, :, None] * dirs[:, None, :]                     # (A, K, 3)
    _, err, _ = evaluate_points(X, C, pano_scale=pano_scale, sigma_px=sigma_px,
                                elevation_range_deg=elevation_range_deg, conditioning=False)
    good = err <= target_m                                               # inf/NaN are bad
    rows = np.arange(n_azimuths)

    def crossing(i_good: NDArray) -> NDArray:
        """Interpolated distance between sample i_good (good) and i_good + 1 (bad)."""
        i1 = np.minimum(i_good + 1, r.size - 1)
        e0, e1 = err[rows, i_good], err[rows, i1]
        with np.errstate(invalid="ignore", divide="ignore"):
            f = (np.log(target_m) - np.log(e0)) / (np.log(e1) - np.log(e0))
        f = np.where(np.isfinite(f) & (e0 > 0), np.clip(f, 0.0, 1.0), 0.0)
        return r[i_good] + f * (r[i1] - r[i_good])

    any_bad = ~good.all(axis=1)
    first_bad = np.where(any_bad, np.argmax(~good, axis=1), r.size)
    inner = np.where(first_bad == 0, 0.0, crossing(np.maximum(first_bad - 1, 0)))
    inner = np.where(any_bad, inner, max_radius_m)
    any_good = good.any(axis=1)
    last_good = r.size - 1 - np.argmax(good[:, ::-1], axis=1)
    outer = np.where(last_good == r.size - 1, max_radius_m, crossing(last_good))
    outer = np.where(any_good, outer, 0.0)
    return RangeProfile(label=label, height_m=float(centre[2]), centre=centre, azimuth_rad=az, range_m=inner,
                        outer_range_m=outer, capped=~any_bad, max_radius_m=float(max_radius_m))


def _positive(name: str, v) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise ParameterError(f"feasibility: {name} must be a number, got {v!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ParameterError(f"feasibility: {name} must be > 0, got {v!r}")
    return v


def _default_azimuths(C: NDArray, critical: NDArray | None) -> list[float]:
    az = [0.0, 90.0]
    if critical is not None and critical.ndim == 1 and abs(critical[2]) < 1e-9:
        n = critical[:3]
        az.append(math.degrees(math.atan2(n[0], -n[1])) % 180.0)        # the plane's horizontal direction
    out: list[float] = []
    for a in az:
        if all(abs(((a - b) + 90.0) % 180.0 - 90.0) > 1e-6 for b in out):
            out.append(a)
    return out


def feasibility_maps(layout: RigLayout | str | os.PathLike, *, extent_m: float = 10.0, step_m: float = 0.05,
                     resolution: int | None = None, heights: Sequence[float] | None = None,
                     vertical_azimuths_deg: Sequence[float] | None = None, pano_width: float = 4000,
                     sigma_px: float = 0.5, elevation_range_deg: tuple[float, float] | None = None,
                     target_m: float = 0.01, n_azimuths: int = 360) -> FeasibilityResult:
    """Conditioning and expected-error maps of a rig on horizontal and vertical slices, and its range.

    Parameters
    ----------
    layout : a :class:`RigLayout`, or a layout name or file for :func:`load_layout`.
    extent_m : each slice covers +-extent_m (m) around the rig's centroid; the range is looked for
        out to extent_m too.
    step_m : grid spacing, m (rounded so that the grid ends on +-extent_m). The range profiles
        sample every step_m / 2.
    resolution : samples along each side of a slice instead of ``step_m``.
    heights : z of the horizontal slices, rig frame, m; default 0 and every distinct camera height.
    vertical_azimuths_deg : azimuths of the vertical slices (planes through the vertical line
        through the centroid), degrees from +x toward +y; default 0, 90 and the plane of the
        centres if they are coplanar in a vertical plane. ``[]`` for none.
    pano_width : equirectangular panorama width, px (scale = width / 2 pi px/rad).
    sigma_px : noise on each panorama coordinate of each camera, px.
    elevation_range_deg : (lo, hi): a camera sees a point only if its elevation from the camera is
        within [lo, hi] degrees; None (default, as docs/maths.md §7): every camera sees every point.
    target_m : target RMS 3-D error of the range answer, m (default 1 cm).
    n_azimuths : azimuth bins of the range profiles.

    Returns
    -------
    FeasibilityResult

    Raises
    ------
    ParameterError
        A non-positive size, noise, width or target, an empty or inverted elevation range, or a grid
        of more than :data:`MAX_SAMPLES` samples a side. RigLayoutError for an unreadable layout.
    """
    t0 = time.perf_counter()
    if not isinstance(layout, RigLayout):
        layout = load_layout(layout)
    extent_m = _positive("extent_m", extent_m)
    sigma_px = _positive("sigma_px", sigma_px)
    target_m = _positive("target_m", target_m)
    pano_scale = pano_scale_from_width(_positive("pano_width", pano_width))
    if resolution is not None:
        n = int(resolution)
        if n < 2:
            raise ParameterError(f"feasibility: resolution must be >= 2 samples, got {resolution!r}")
    else:
        n = int(round(2 * extent_m / _positive("step_m", step_m))) + 1
    if n > MAX_SAMPLES:
        raise ParameterError(f"feasibility: {n} samples a side is too many (at most {MAX_SAMPLES}); "
                             f"use a larger step_m or a smaller extent_m")
    grid = np.linspace(-extent_m, extent_m, n)
    step = round(float(grid[1] - grid[0]), 12)
    if elevation_range_deg is not None:
        lo, hi = (float(x) for x in elevation_range_deg)
        if not (-90.0 <= lo < hi <= 90.0):
            raise ParameterError(f"feasibility: elevation_range_deg must be (lo, hi) with -90 <= lo < hi <= 90, "
                                 f"got {tuple(elevation_range_deg)!r}")
        elevation_range_deg = (lo, hi)
    n_azimuths = int(n_azimuths)
    if n_azimuths < 1:
        raise ParameterError(f"feasibility: n_azimuths must be >= 1, got {n_azimuths}")

    C = layout.centres
    centroid = C.mean(axis=0)
    critical = critical_plane(C)
    circles = tuple(orthogonality_circles(C))
    if heights is None:
        hs: list[float] = []
        for z in [0.0, *C[:, 2]]:
            if all(abs(z - h) > 1e-9 for h in hs):
                hs.append(float(z))
        heights = sorted(hs)
    azimuths = _default_azimuths(C, critical) if vertical_azimuths_deg is None else [float(a) for a in
                                                                                     vertical_azimuths_deg]
    if not len(heights) and not len(azimuths):
        raise ParameterError("feasibility: no slices to evaluate (heights and vertical_azimuths_deg are both empty)")
    ev = dict(pano_scale=pano_scale, sigma_px=sigma_px, elevation_range_deg=elevation_range_deg)

    slices, ranges = [], []
    ex, ey, ez = np.eye(3)
    for h in heights:
        o = np.array([centroid[0], centroid[1], float(h)])
        label = f"z={float(h):+.3f} m"
        X = o + grid[None, :, None] * ex + grid[:, None, None] * ey
        cond, err, nv = evaluate_points(X, C, **ev)
        slices.append(SliceMap("horizontal", label, o, ex, ey, grid, grid, cond, err, nv.astype(np.uint8),
                               height_m=float(h)))
        ranges.append(range_profile(C, o, target_m=target_m, max_radius_m=extent_m, dr_m=step / 2,
                                    n_azimuths=n_azimuths, label=label, **ev))
    for a in azimuths:
        psi = math.radians(a)
        eu = np.array([math.cos(psi), math.sin(psi), 0.0])
        X = centroid + grid[None, :, None] * eu + grid[:, None, None] * ez
        cond, err, nv = evaluate_points(X, C, **ev)
        slices.append(SliceMap("vertical", f"azimuth {a:.1f} deg", centroid.copy(), eu, ez.copy(), grid, grid,
                               cond, err, nv.astype(np.uint8), azimuth_deg=a))
    return FeasibilityResult(
        layout_name=layout.name, layout_source=layout.source, names=layout.names, centres=C, target_m=target_m,
        sigma_px=sigma_px, pano_width_px=float(pano_width), pano_scale=pano_scale,
        elevation_range_deg=elevation_range_deg, extent_m=extent_m, step_m=step, slices=tuple(slices),
        ranges=tuple(ranges), critical=critical, circles=circles, elapsed_s=time.perf_counter() - t0)


# ---------------------------------------------------------------------------------------------
# traces of the critical plane and the circles on a slice
# ---------------------------------------------------------------------------------------------
def plane_trace(plane: ArrayLike, sl: SliceMap, *, scale: float = 1.0) -> tuple[str, NDArray | None]:
    """Where a plane ``[n, d]`` (n . X + d = 0, rig frame, m) meets a slice, in its plot coordinates.

    Returns ``("line", (3,) [a, b, c])`` for the line ``a p + b q + c = 0`` (p, q plot coordinates,
    m), ``("whole", None)`` if the slice lies in the plane, or ``("none", None)`` if they are
    parallel and apart. ``scale`` (m) sets the tolerance (:data:`_COINCIDE` times it).
    """
    plane = np.asarray(plane, dtype=np.float64)
    n, d = plane[:3], plane[3]
    m = sl.normal
    if np.linalg.norm(np.cross(n, m)) <= _COINCIDE:
        return ("whole", None) if abs(n @ sl.origin + d) <= _COINCIDE * scale else ("none", None)
    return "line", np.array([n @ sl.axis_u, n @ sl.axis_v, (n @ m) * (sl.origin @ m) + d])


def circle_trace(circle: OrthogonalityCircle, sl: SliceMap, *, n: int = 181,
                 scale: float = 1.0) -> tuple[str, NDArray]:
    """Where a circle meets a slice, in the slice's plot coordinates (m).

    Returns ``("whole", (n, 2))`` for a circle lying in the slice (a closed polyline),
    ``("points", (k, 2))`` with k = 0, 1 or 2 crossing points otherwise.
    """
    m = sl.normal
    off = (circle.centre - sl.origin) @ m
    if np.linalg.norm(np.cross(circle.normal, m)) <= _COINCIDE:
        if abs(off) <= _COINCIDE * scale:
            return "whole", sl.to_plot(circle.points(n - 1)[np.r_[0:n - 1, 0]])
        return "points", np.zeros((0, 2))
    a, b = circle.basis()
    A, B, D = circle.radius * (a @ m), circle.radius * (b @ m), -off   # A cos t + B sin t = D
    rho = math.hypot(A, B)
    if abs(D) > rho * (1 + 1e-12):
        return "points", np.zeros((0, 2))
    phi0 = math.atan2(B, A)
    dt = math.acos(max(-1.0, min(1.0, D / rho)))
    ts = [phi0] if dt < 1e-12 else [phi0 - dt, phi0 + dt]
    X = np.array([circle.centre + circle.radius * (math.cos(t) * a + math.sin(t) * b) for t in ts])
    return "points", sl.to_plot(X)


# ---------------------------------------------------------------------------------------------
# output
# ---------------------------------------------------------------------------------------------
def _slug(sl: SliceMap) -> str:
    """A file-name part for a slice: ``z+0.300m`` or ``az045.0deg``."""
    if sl.kind == "horizontal":
        return f"z{sl.height_m:+.3f}m"
    return f"az{sl.azimuth_deg % 360.0:05.1f}deg"


def _circle_traces(result: FeasibilityResult, sl: SliceMap, scale: float) -> tuple[NDArray, NDArray]:
    """Plot coordinates (m) of the circles lying in the slice (closed polylines, NaN-separated) and of
    the points where the others cross it."""
    whole, points = [], [np.zeros((0, 2))]
    for circ in result.circles:
        kind, pts = circle_trace(circ, sl, scale=scale)
        if kind == "whole":
            whole += [pts, np.full((1, 2), np.nan)]
        else:
            points.append(pts)
    return (np.concatenate(whole) if whole else np.zeros((0, 2))), np.concatenate(points)


def _overlay(ax, result: FeasibilityResult, sl: SliceMap, scale: float, rng: RangeProfile | None,
             lims: tuple[float, float, float, float], traces: tuple[NDArray, NDArray], *, notes: bool = True,
             labels: bool = True) -> None:
    """Draw the centres, the critical plane's trace, the circles' traces and the range circle."""
    big = 4 * result.extent_m + 10 * scale
    lab = (lambda text: text) if labels else (lambda text: None)
    crit = result.critical
    if crit is not None and crit.ndim == 2:
        if notes:
            ax.text(0.02, 0.97, "collinear centres: every point is critical", transform=ax.transAxes, color="m",
                    fontsize=8, va="top", bbox=dict(facecolor="white", alpha=0.7, lw=0))
    elif crit is not None:
        kind, abc = plane_trace(crit, sl, scale=scale)
        if kind == "whole" and notes:
            ax.text(0.02, 0.97, "slice lies in the critical plane", transform=ax.transAxes, color="m", fontsize=8,
                    va="top", bbox=dict(facecolor="white", alpha=0.7, lw=0))
        elif kind == "line":
            a, b, c = abc
            foot = -c * np.array([a, b]) / (a * a + b * b)
            dvec = np.array([-b, a]) / math.hypot(a, b)
            p = np.array([foot - big * dvec, foot + big * dvec])
            ax.plot(p[:, 0], p[:, 1], "m--", lw=1.2, label=lab("critical plane"))
    whole, crossings = traces
    if len(whole):
        ax.plot(whole[:, 0], whole[:, 1], "c-", lw=1.0, label=lab("orthogonality circle"))
    if len(crossings):
        ax.plot(crossings[:, 0], crossings[:, 1], "cx", ms=5, mew=1.2, label=lab("orthogonality circle crossing"))
    if rng is not None and rng.guaranteed_m > 0:
        t = np.linspace(0, 2 * np.pi, 181)
        c = sl.to_plot(rng.centre)
        ax.plot(c[0] + rng.guaranteed_m * np.cos(t), c[1] + rng.guaranteed_m * np.sin(t), ":", color="orange",
                lw=1.4, label=lab(f"guaranteed range {rng.guaranteed_m:.2f} m"))
    P = sl.to_plot(result.centres)
    on = np.abs((result.centres - sl.origin) @ sl.normal) <= 1e-6 * scale
    ax.scatter(P[on, 0], P[on, 1], marker="^", s=36, c="red", edgecolors="k", linewidths=0.6, zorder=5,
               label=lab("camera centre"))
    if (~on).any():
        ax.scatter(P[~on, 0], P[~on, 1], marker="^", s=36, facecolors="none", edgecolors="red", linewidths=1.0,
                   zorder=5, label=lab("camera centre (projected)"))
    if not labels:                      # name the centres: those on the slice first, projected ones in ()
        groups: dict[tuple, list[list[str]]] = {}
        for name, p, o in zip(result.names, P, on):
            key = tuple(np.round(p / (1e-6 * scale)).astype(int))
            groups.setdefault(key, [[], [], p])[0 if o else 1].append(name)
        for inside, outside, p in groups.values():
            text = ",".join(inside) + (f" ({','.join(outside)})" if outside else "")
            ax.annotate(text, p, xytext=(3, 3), textcoords="offset points", fontsize=7, color="w")
    ax.set_xlim(lims[0], lims[1])
    ax.set_ylim(lims[2], lims[3])
    ax.set_aspect("equal")


def _slice_figure(result: FeasibilityResult, sl: SliceMap, rng: RangeProfile | None, cond_max: float = 1.0):
    """The figure of one slice: the conditioning and the expected-error maps side by side; when the rig
    is small on them, a second row zooms on the rig (own axes, never an inset over the map). The
    legend and the notes sit below the maps, never on them. Returns the matplotlib Figure."""
    from matplotlib import colors  # heavy: matplotlib, only when a plot is drawn

    scale = float(np.ptp(result.centres, axis=0).max()) or 1.0
    h = result.step_m / 2
    pu, pv = sl.plot_u, sl.plot_v
    lims = (pu[0] - h, pu[-1] + h, pv[0] - h, pv[-1] + h)
    xl, yl = ("x (m)", "y (m)") if sl.kind == "horizontal" else (
        f"x cos({sl.azimuth_deg:g}\N{DEGREE SIGN}) + y sin({sl.azimuth_deg:g}\N{DEGREE SIGN}) (m)", "z (m)")
    err = np.where(np.isfinite(sl.error_m), sl.error_m, np.nan)
    fin = err[np.isfinite(err) & (err > 0)]
    lo = max(float(fin.min()) if fin.size else result.target_m / 10, 1e-6)
    hi = max(float(fin.max()) if fin.size else result.target_m * 10, lo * 10)
    cm1, cm2 = _cmap("viridis"), _cmap("inferno").with_extremes(bad="0.75")
    layers = [(sl.conditioning, dict(cmap=cm1, vmin=0.0, vmax=cond_max)),
              (err, dict(cmap=cm2, norm=colors.LogNorm(vmin=lo, vmax=hi)))]
    contour = fin.size and lo < result.target_m < hi
    errc = np.where(np.isfinite(sl.error_m), sl.error_m, 10 * hi)
    traces = _circle_traces(result, sl, scale)

    # a zoom on the rig, if it is small on the map
    P = sl.to_plot(result.centres)
    c0 = sl.to_plot(sl.origin)
    w = max(2.5 * float(np.abs(P - c0).max()), 0.5)
    zoom = w < 0.35 * result.extent_m
    if zoom:
        ku = np.flatnonzero(np.abs(pu - c0[0]) <= w)
        kv = np.flatnonzero(np.abs(pv - c0[1]) <= w)
        zl = (pu[ku[0]] - h, pu[ku[-1]] + h, pv[kv[0]] - h, pv[kv[-1]] + h)

    fig = agg_figure(13.0, 12.0 if zoom else 6.6)
    axs = fig.subplots(2 if zoom else 1, 2, squeeze=False)
    for k, (data, kw) in enumerate(layers):
        ax = axs[0, k]
        im = ax.imshow(data, origin="lower", extent=lims, interpolation="nearest", **kw)
        label = "\u03c3\u2083/\u03c3\u2081 of the epipolar planes" if k == 0 else "expected 3-D error (m)"
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, label=label)
        if k == 1 and contour:
            ax.contour(pu, pv, errc, levels=[result.target_m], colors="w", linewidths=1.2)
            from matplotlib import patheffects  # heavy: matplotlib, only when a plot is drawn

            ax.plot([], [], "w-", lw=1.5, label=f"error = {1e3 * result.target_m:g} mm",  # outlined: shows in the legend
                    path_effects=[patheffects.Stroke(linewidth=3.2, foreground="k"), patheffects.Normal()])
        _overlay(ax, result, sl, scale, rng, lims, traces, notes=False)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        if zoom:
            ins = axs[1, k]
            im = ins.imshow(data[np.ix_(kv, ku)], origin="lower", extent=zl, interpolation="nearest", **kw)
            fig.colorbar(im, ax=ins, fraction=0.046, pad=0.02, label=label)
            if k == 1 and contour:
                ins.contour(pu[ku], pv[kv], errc[np.ix_(kv, ku)], levels=[result.target_m], colors="w",
                            linewidths=1.0)
            _overlay(ins, result, sl, scale, rng, zl, traces, notes=False, labels=False)
            ins.set_xlabel(xl)
            ins.set_ylabel(yl)
            ins.set_title(f"zoom on the rig (\u00b1{w:.2g} m), cameras named", fontsize=10)
    axs[0, 0].set_title(f"{result.layout_name}, {sl.label}: plane conditioning (min {sl.conditioning.min():.3g})",
                        fontsize=10)
    axs[0, 1].set_title(f"ray triangulation, \u03c3 = {result.sigma_px:g} px, W = {result.pano_width_px:g} px "
                        f"(grey: seen by < 2)", fontsize=10)
    notes = []
    crit = result.critical
    if crit is not None and crit.ndim == 2:
        notes.append("collinear centres: every point is critical")
    elif crit is not None and plane_trace(crit, sl, scale=scale)[0] == "whole":
        notes.append("this slice lies in the critical plane")
    handles, labels = axs[0, 1].get_legend_handles_labels()
    if handles:   # below the maps, outside every axes
        leg = fig.legend(handles, labels, loc="outside lower center", ncols=min(len(handles), 4), fontsize=8,
                         title="; ".join(notes) or None, title_fontsize=9)
        leg.get_frame().set_facecolor("0.95")
    elif notes:
        fig.supxlabel("; ".join(notes), fontsize=9)
    return fig


def _plot_slice(result: FeasibilityResult, sl: SliceMap, rng: RangeProfile | None, cond_max: float = 1.0) -> bytes:
    """The PNG of :func:`_slice_figure`."""
    fig = _slice_figure(result, sl, rng, cond_max)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, facecolor="white")
    return buf.getvalue()


def _cmap(name: str):
    from matplotlib import colormaps  # heavy: matplotlib, only when a plot is drawn

    return colormaps[name].copy()


def _npz_bytes(result: FeasibilityResult) -> bytes:
    d: dict[str, NDArray] = {
        "centres_m": result.centres, "camera_names": np.array(result.names, dtype=str),
        "target_m": np.float64(result.target_m), "sigma_px": np.float64(result.sigma_px),
        "pano_width_px": np.float64(result.pano_width_px), "pano_scale_px_per_rad": np.float64(result.pano_scale),
        "elevation_range_deg": np.array(result.elevation_range_deg if result.elevation_range_deg else [np.nan] * 2,
                                        dtype=np.float64),
        "extent_m": np.float64(result.extent_m), "step_m": np.float64(result.step_m),
        "slice_labels": np.array([s.label for s in result.slices], dtype=str),
        "slice_kinds": np.array([s.kind for s in result.slices], dtype=str),
        "slice_origins_m": np.array([s.origin for s in result.slices]).reshape(-1, 3),
        "slice_axes": np.array([[s.axis_u, s.axis_v] for s in result.slices]).reshape(-1, 2, 3),
        "critical_plane": (np.zeros((0, 4)) if result.critical is None else np.atleast_2d(result.critical)),
        "circle_centres_m": np.array([c.centre for c in result.circles]).reshape(-1, 3),
        "circle_normals": np.array([c.normal for c in result.circles]).reshape(-1, 3),
        "circle_radii_m": np.array([c.radius for c in result.circles], dtype=np.float64),
    }
    for k, s in enumerate(result.slices):
        d |= {f"slice{k}_u_m": s.u, f"slice{k}_v_m": s.v, f"slice{k}_conditioning": s.conditioning,
              f"slice{k}_error_m": s.error_m, f"slice{k}_n_visible": s.n_visible}
    labels = [s.label for s in result.slices]
    d["range_slice_index"] = np.array([labels.index(r.label) for r in result.ranges], dtype=np.int64)
    for k, r in enumerate(result.ranges):
        d |= {f"range{k}_azimuth_rad": r.azimuth_rad, f"range{k}_range_m": r.range_m,
              f"range{k}_outer_range_m": r.outer_range_m, f"range{k}_capped": r.capped,
              f"range{k}_centre_m": r.centre}
    buf = io.BytesIO()
    np.savez_compressed(buf, **d)
    return buf.getvalue()


def _fmt_m(x) -> str:
    return "\u2014" if x is None else f"{x:.3g}"


def _cell(x):
    """A table cell: a length rounded to mm, or a dash."""
    return "\u2014" if x is None else round(float(x), 3)


def _index_html(result: FeasibilityResult, pngs: list[tuple[str, SliceMap]], summary: dict) -> str:

    cap = " (capped: the error stays below the target out to the map's edge)" if summary["range_capped"] else ""
    vis = ("all cameras see every point" if result.elevation_range_deg is None
           else "a camera sees elevations %g..%g deg" % result.elevation_range_deg)
    rows = []
    for s in summary["slices"]:
        rows.append([s["label"], _cell(s.get("guaranteed_range_m")), _cell(s.get("median_range_m")),
                     _cell(s.get("min_outer_range_m")), s["min_conditioning"], s["median_conditioning"],
                     s["fraction_within_target"]])
    header = ["slice", "guaranteed range (m)", "median range (m)", "min outer range (m)",
              "min \u03c3\u2083/\u03c3\u2081", "median \u03c3\u2083/\u03c3\u2081",
              f"fraction of map \u2264 {1e3 * result.target_m:g} mm"]
    what = (": left, how well the epipolar planes through a point are conditioned (\u03c3\u2083/\u03c3\u2081, "
            "0 where the epipolar-plane method fails); right, the expected 3-D error of a point triangulated "
            "from its rays (log colours; the white line is the target error). Where the rig is small on the "
            "map, the row below zooms on it. The legend under the maps names every line and marker.")
    return render("feasibility.html.j2", title=f"Rig feasibility: {result.layout_name}",
                  target_mm=f"{1e3 * result.target_m:g}", width_px=f"{result.pano_width_px:g}",
                  scale=f"{result.pano_scale:.1f}", sigma_px=f"{result.sigma_px:g}", visibility=vis,
                  guaranteed=_fmt_m(summary["guaranteed_range_m"]), cap=cap, median=_fmt_m(summary["median_range_m"]),
                  conditioning=f"{summary['min_conditioning']:.3g}", critical=_critical_text(result.critical),
                  circles=len(result.circles), header=header, rows=rows, what=what,
                  maps=[(name, sl.label) for name, sl in pngs],
                  footer=f"panocal {__version__}; numbers in feasibility.npz and summary.json")


def _critical_text(crit: NDArray | None) -> str:
    if crit is None:
        return "none (the centres span 3-D)"
    if crit.ndim == 2:
        return "the centres are collinear: every point is critical"
    n, d = crit[:3], crit[3]
    return f"{n[0]:+.3f} x {n[1]:+.3f} y {n[2]:+.3f} z {d:+.3f} = 0"


def write_feasibility(result: FeasibilityResult, out_dir: str | os.PathLike) -> list[Path]:
    """Write the maps and numbers of a :class:`FeasibilityResult` into ``out_dir`` (created if needed).

    Files (all written atomically):

    * ``sliceNN_<label>.png``: per slice, the conditioning and expected-error maps (log colours,
      white contour at the target), with the centres (filled: on the slice; hollow: projected), the
      critical plane's trace (dashed), the orthogonality circles (whole if in the slice, crosses
      where they cross it) and, on horizontal slices, the guaranteed-range circle (dotted);
    * ``feasibility.npz``: every grid and profile (plain arrays: ``np.load(..., allow_pickle=False)``);
    * ``summary.json``: :meth:`FeasibilityResult.summary`;
    * ``index.html``: the PNGs and the summary table.

    Returns
    -------
    list of Path: every file written (PNGs, then the npz, summary.json and index.html).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    pngs: list[tuple[str, SliceMap]] = []
    rng = {r.label: r for r in result.ranges}
    cond_max = max(max(float(s.conditioning.max()) for s in result.slices), 1e-3)
    for k, sl in enumerate(result.slices):
        name = f"slice{k:02d}_{_slug(sl)}.png"
        written.append(atomic_write_bytes(out / name, _plot_slice(result, sl, rng.get(sl.label), cond_max),
                                          fsync=False))
        pngs.append((name, sl))
    written.append(atomic_write_bytes(out / "feasibility.npz", _npz_bytes(result), fsync=False))
    summary = result.summary()
    written.append(atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n",
                                     fsync=False))
    written.append(atomic_write_text(out / "index.html", _index_html(result, pngs, summary), fsync=False))
    return written
