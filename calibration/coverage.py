"""Where a calibration's board corners lie in the mirror's usable annulus, and what to capture next.

A polar grid around the principal point (:class:`Coverage`), used by the calibration report, the
projection-uncertainty map (:mod:`panocal.calibration.uncertainty`) and the wizard's coverage.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.calibration.result import CalibResult, ViewResult
from panocal.errors import ParameterError, check_shape

__all__ = ["Coverage", "coverage", "coverage_from_points", "image_direction", "used_corners", "view_arrays"]


# =============================================================================================
# coverage
# =============================================================================================
@dataclass(frozen=True)
class Coverage:
    """How the corners of a calibration fill the usable annulus of the mirror image.

    The annulus between ``radius_edges_px[0]`` (the hole) and ``radius_edges_px[-1]`` (the rim) is
    cut into ``n_radius`` rings of equal width and ``n_azimuth`` equal sectors.

    Attributes
    ----------
    counts : (n_radius, n_azimuth) int, corners in each cell; row 0 is the innermost ring, column j
        the azimuths ``azimuth_edges_deg[j]`` to ``azimuth_edges_deg[j + 1]``.
    azimuth_edges_deg : (n_azimuth + 1,) sector edges, deg, from 0 to 360 (azimuth
        ``atan2(y - cy, x - cx)``: 0 is +x in the image, 90 is +y, i.e. down).
    radius_edges_px : (n_radius + 1,) ring edges, px from the centre.
    centre_px : (2,) the centre (the principal point), px.
    reachable : (n_radius, n_azimuth) bool, the cell lies mostly inside the image (cells that do
        not are neither counted in :attr:`fraction` nor hinted at).
    elevation_edges_deg : (n_radius + 1,) elevation seen at each ring edge, deg, or None without a model.
    hints : what to capture next, emptiest first; empty when every reachable cell has corners.
    min_corners : a cell with fewer corners than this counts as empty.
    n_points : corners counted.
    """

    counts: NDArray
    azimuth_edges_deg: NDArray
    radius_edges_px: NDArray
    centre_px: NDArray
    reachable: NDArray
    elevation_edges_deg: NDArray | None
    hints: tuple[str, ...]
    min_corners: int = 1
    n_points: int = 0

    @property
    def covered(self) -> NDArray:
        """(n_radius, n_azimuth) bool: the cell holds at least ``min_corners`` corners."""
        return self.counts >= self.min_corners

    @property
    def fraction(self) -> float:
        """Fraction of the reachable cells that are covered, in [0, 1]."""
        n = int(self.reachable.sum())
        return float((self.covered & self.reachable).sum()) / n if n else 0.0

    @property
    def empty_cells(self) -> list[tuple[int, int]]:
        """(ring, sector) indices of the reachable cells without enough corners."""
        return [(int(i), int(j)) for i, j in zip(*np.nonzero(self.reachable & ~self.covered))]


def _ring_name(i: int, n: int) -> str:
    names = {1: ["whole annulus"], 2: ["inner ring", "outer ring"], 3: ["inner ring", "middle ring", "outer ring"]}
    return names[n][i] if n in names else f"ring {i + 1} of {n}, 1 = innermost"


_DIRECTIONS = ["right", "lower right", "bottom", "lower left", "left", "upper left", "top", "upper right"]


def image_direction(az_deg: float) -> str:
    """Where azimuth ``az_deg`` points in the image (y down): "right", "lower right", ..."""
    return _DIRECTIONS[int(math.floor(((az_deg % 360.0) + 22.5) / 45.0)) % 8]


def _image_span(a0: float, a1: float) -> str:
    """Where the azimuths a0..a1 (deg, a1 > a0) lie in the image: "bottom to lower left"."""
    names: list[str] = []
    probes = (a0 + 1.0, 0.5 * (a0 + a1), a1 - 1.0) if a1 - a0 > 135.0 else (a0 + 1.0, a1 - 1.0)
    for a in probes:
        n = image_direction(a)
        if not names or names[-1] != n:
            names.append(n)
    if len(names) == 3 and names[0] == names[2]:
        names = names[:2]
    if len(names) == 1:
        return names[0]
    if len(names) == 2:
        return f"{names[0]} to {names[1]}"
    return f"{names[0]} via {names[1]} to {names[2]}"


def _fmt_deg(v: float) -> str:
    return f"{v:+.0f}" if round(v) != 0 else "0"


def _empty_runs(empty: NDArray) -> list[tuple[int, int]]:
    """Circular runs of True in a 1-D bool array: (start, length), start in [0, n)."""
    n = len(empty)
    if empty.all():
        return [(0, n)]
    runs = []
    start = int(np.argmin(empty))  # a covered cell: runs cannot wrap past it
    j = 0
    while j < n:
        k = (start + j) % n
        if empty[k]:
            length = 0
            while j < n and empty[(start + j) % n]:
                length += 1
                j += 1
            runs.append((k, length))
        else:
            j += 1
    return runs


def _ring_span_name(i0: int, i1: int, n: int) -> str:
    """Name of rings i0..i1 (i0 <= i1, 0 = innermost)."""
    if i0 == i1:
        return _ring_name(i0, n)
    if i0 == 0 and i1 == n - 1:
        return "all rings"
    return f"{_ring_name(i0, n).replace(' ring', '')} to {_ring_name(i1, n)}" if n <= 3 else \
        f"rings {i0 + 1}-{i1 + 1} of {n}, 1 = innermost"


def _hints(counts, reachable, az_edges, r_edges, el_edges, min_corners) -> tuple[str, ...]:
    n_r, n_a = counts.shape
    empty = reachable & (counts < min_corners)
    if not reachable.any():
        return ()
    if empty[reachable].all():
        return ("no corners anywhere in the mirror image: capture the board all around the camera",)
    runs = [set(_empty_runs(empty[i])) if empty[i].any() else set() for i in range(n_r)]
    found = []
    for i in range(n_r - 1, -1, -1):  # outer rings first: they constrain xi and f the most
        for start, length in sorted(runs[i]):
            lo_ring = i  # merge the same azimuth run in the rings further in
            while lo_ring > 0 and (start, length) in runs[lo_ring - 1]:
                lo_ring -= 1
                runs[lo_ring].discard((start, length))
            r0, r1 = r_edges[lo_ring], r_edges[i + 1]
            where = f"radius {r0:.0f}-{r1:.0f} px ({_ring_span_name(lo_ring, i, n_r)}"
            if el_edges is not None:
                lo, hi = sorted((el_edges[lo_ring], el_edges[i + 1]))
                where += f", elevation {_fmt_deg(lo)} to {_fmt_deg(hi)} deg"
            if length == n_a:
                text = (f"no corners at any azimuth at {where}): "
                        "place the board all around the camera at that height")
            else:
                a0 = float(az_edges[start])
                a1 = a0 + length * 360.0 / n_a
                if a1 > 360.0 + 1e-9:
                    az_txt = f"{a0:.0f}-360 and 0-{a1 - 360.0:.0f} deg"
                else:
                    az_txt = f"{a0:.0f}-{a1:.0f} deg"
                if a1 - a0 <= 180.0 + 1e-9:
                    img_txt = f"{_image_span(a0, a1)} of the image"
                else:
                    img_txt = f"everywhere except {_image_span(a1, a0 + 360.0)} of the image"
                text = f"no corners between azimuth {az_txt} at {where}, {img_txt}): place the board there"
            found.append((-length * (i - lo_ring + 1), n_r - 1 - i, start, text))
    found.sort()
    return tuple(t for *_, t in found)


def coverage_from_points(q: ArrayLike, centre_px: ArrayLike, r_inner: float, r_outer: float, *,
                         n_azimuth: int = 8, n_radius: int = 3, min_corners: int = 1,
                         image_size: tuple[int, int] | None = None, model=None) -> Coverage:
    """Grid the pixels ``q`` in polar coordinates around ``centre_px`` (see :class:`Coverage`).

    Parameters
    ----------
    q : (N, 2) pixels (corners), px. Non-finite rows are ignored; radii outside
        [r_inner, r_outer] are counted in the first / last ring.
    centre_px : (2,) the principal point, px.
    r_inner, r_outer : the usable annulus (hole radius and rim image radius), px.
    n_azimuth, n_radius : number of sectors and rings.
    min_corners : fewer corners than this make a cell empty.
    image_size : (width, height) px; cells mostly outside the image are marked unreachable.
    model : optional camera model, used to state each ring's elevation in the hints.

    Examples
    --------
    >>> ang = np.radians(np.arange(0, 360, 5))
    >>> q = np.concatenate([100 + r * np.stack([np.cos(ang), np.sin(ang)], -1) for r in (20, 50, 80)])
    >>> cov = coverage_from_points(q, (100, 100), 10, 90, n_azimuth=4, n_radius=2)
    >>> cov.fraction, cov.hints
    (1.0, ())
    >>> cov = coverage_from_points(q[q[:, 0] > 100], (100, 100), 10, 90, n_azimuth=4, n_radius=2)
    >>> cov.fraction, cov.hints[0][:40]
    (0.5, 'no corners between azimuth 90-270 deg at')
    """
    for name, v in (("n_azimuth", n_azimuth), ("n_radius", n_radius), ("min_corners", min_corners)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ParameterError(f"coverage: {name} must be an integer >= 1, got {v!r}")
    q = check_shape(q, "N,2", "q")
    c = check_shape(centre_px, "2", "centre_px")
    r_inner, r_outer = float(r_inner), float(r_outer)
    if not (math.isfinite(r_inner) and math.isfinite(r_outer) and 0 <= r_inner < r_outer):
        raise ParameterError(f"coverage: need 0 <= r_inner < r_outer (px), got {r_inner}, {r_outer}")
    q = q[np.all(np.isfinite(q), axis=1)]
    d = q - c
    rad = np.hypot(d[:, 0], d[:, 1])
    az = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360.0
    az_edges = np.linspace(0.0, 360.0, n_azimuth + 1)
    r_edges = np.linspace(r_inner, r_outer, n_radius + 1)
    ia = np.clip((az / 360.0 * n_azimuth).astype(int), 0, n_azimuth - 1)
    ir = np.clip(((rad - r_inner) / (r_outer - r_inner) * n_radius).astype(int), 0, n_radius - 1)
    counts = np.zeros((n_radius, n_azimuth), dtype=int)
    np.add.at(counts, (ir, ia), 1)

    reachable = np.ones_like(counts, dtype=bool)
    if image_size is not None:
        w, h = image_size
        s = (np.arange(9) + 0.5) / 9
        for i in range(n_radius):
            rr = r_edges[i] + s * (r_edges[i + 1] - r_edges[i])
            for j in range(n_azimuth):
                aa = np.radians(az_edges[j] + s * (az_edges[j + 1] - az_edges[j]))
                x = c[0] + rr[:, None] * np.cos(aa)[None, :]
                y = c[1] + rr[:, None] * np.sin(aa)[None, :]
                inside = (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)
                reachable[i, j] = inside.mean() >= 0.5

    el_edges = None
    if model is not None:
        el_edges = _ring_elevations(model, c, r_edges)
    hints = _hints(counts, reachable, az_edges, r_edges, el_edges, int(min_corners))
    return Coverage(counts=counts, azimuth_edges_deg=az_edges, radius_edges_px=r_edges, centre_px=c,
                    reachable=reachable, elevation_edges_deg=el_edges, hints=hints,
                    min_corners=int(min_corners), n_points=int(len(q)))


def _ring_elevations(model, centre: NDArray, r_edges: NDArray) -> NDArray | None:
    """Elevation (deg) seen at radius r along +x from the centre, without the rim / hole limits."""
    try:
        free = dataclasses.replace(model, rim_radius=None, hole_radius=None)
        q = np.stack([centre[0] + r_edges, np.full_like(r_edges, centre[1])], axis=-1)
        d = free.unproject(q)
        el = np.degrees(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])))
    except Exception:  # a model without these fields or rays: the hints simply omit elevations
        return None
    return el if np.all(np.isfinite(el)) else None


def view_arrays(v: ViewResult) -> tuple[NDArray, NDArray, NDArray]:
    """corners (N, 2), residuals (N, 2) (NaN where absent), inliers (N,) of a view."""
    q = np.asarray(v.corners_px, dtype=float).reshape(-1, 2)
    r = np.asarray(v.residuals_px, dtype=float).reshape(-1, 2)
    if len(r) != len(q):
        r = np.full_like(q, np.nan)
    inl = np.asarray(v.inliers, dtype=bool).reshape(-1)
    if len(inl) != len(q):
        inl = np.ones(len(q), dtype=bool)
    return q, r, inl


def _annulus(result: CalibResult) -> tuple[NDArray, float, float]:
    m = result.model
    if m is not None:
        r_in = float(m.hole_radius or 0.0)
        try:
            r_out = float(m.rim_image_radius)
        except Exception:
            r_out = float("nan")
        if result.image_size is not None and not (math.isfinite(r_out) and r_out > r_in):
            r_out = _inscribed(result.image_size, (m.cx, m.cy))
        return np.array([m.cx, m.cy], dtype=float), r_in, r_out
    if result.image_size is None:
        raise ParameterError("coverage: the result has neither a model nor an image size to centre the grid on")
    w, h = result.image_size
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    return c, 0.0, _inscribed(result.image_size, c)


def _inscribed(image_size, c) -> float:
    w, h = image_size
    return float(min(c[0] + 0.5, w - 0.5 - c[0], c[1] + 0.5, h - 0.5 - c[1]))


def used_corners(result: CalibResult, used_only: bool) -> NDArray:
    pts = []
    for v in result.views:
        if used_only and not v.used:
            continue
        q, _, inl = view_arrays(v)
        pts.append(q[inl] if v.used else q)
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def coverage(result: CalibResult, n_azimuth: int = 8, n_radius: int = 3, *, min_corners: int = 1,
             used_only: bool = True) -> Coverage:
    """Where the corners of ``result`` lie in the usable annulus, and what to capture next.

    Parameters
    ----------
    result : a calibration result. The grid is centred on the model's principal point and spans
        its hole radius to its rim image radius; without a model, the image centre and the circle
        inscribed in the image.
    n_azimuth, n_radius : number of sectors and rings.
    min_corners : fewer corners than this make a cell empty.
    used_only : count only the inlier corners of the used views (default); False also counts
        every corner of the views that were not used (e.g. for a result that failed before fitting).

    Returns
    -------
    :class:`Coverage`: ``counts``, ``fraction`` covered and ``hints`` such as
    ``"no corners between azimuth 90-135 deg at radius 440-615 px (outer ring, elevation +3 to +19 deg,
    bottom to lower left of the image): place the board there"``. Runs of empty sectors are merged,
    and so are rings empty over the same azimuths.

    Raises
    ------
    ParameterError
        When the result has neither a model nor an image size, or for bad grid sizes.
    """
    centre, r_in, r_out = _annulus(result)
    return coverage_from_points(used_corners(result, used_only), centre, r_in, r_out, n_azimuth=n_azimuth,
                                n_radius=n_radius, min_corners=min_corners, image_size=result.image_size,
                                model=result.model)
