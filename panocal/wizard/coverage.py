"""What the calibration wizard knows about the views kept so far, and the rules of auto-capture.

Coverage of the mirror image
    The usable annulus between the hole and the rim circle is cut into ``n_radius`` rings and
    ``n_azimuth`` sectors around the principal point, the grid
    :func:`panocal.calibration.report.coverage` uses (so the wizard's "enough" agrees with the
    coverage check of :func:`~panocal.calibration.calibrate.calibrate_images`). A view *covers* the
    cells that hold at least ``min_corners_per_cell`` of its corners; :class:`CaptureCoverage`
    counts, per cell, the views covering it.

Coverage of board tilt
    Each view's board pose is solved from its corners through the current model
    (:func:`~panocal.calibration.start.pose_from_rays`); its *tilt* is the angle between the board's
    normal and the ray to its centre, and the tilt's *direction* says which edge of the board is
    farther from the camera (top, right, bottom, left, as seen from the camera with the mirror's
    +z up). Tilt bins: facing (< ``tilt_edges_deg[0]``), then one bin per direction for each band
    of :data:`TILT_EDGES_DEG`.

Auto-capture (:class:`AutoCaptureRules`)
    A detection is *steady* when the board was found in ``steady_frames`` consecutive processed
    frames and its corners moved less than ``steady_px`` between each of them
    (:class:`SteadyTracker`). A steady view is kept when it adds coverage (it covers a cell that
    fewer than ``cell_target`` views cover, or a tilt bin no view has) and is not a near duplicate:
    its mean corner distance to every kept view is above ``duplicate_px``
    (:func:`corner_distance`, from :mod:`panocal.calibration.duplicates`: ``panocal calibrate``
    drops duplicates by the same rule).

Enough to calibrate (:class:`Criteria`)
    At least ``min_views`` views, corners in at least ``min_sectors`` of the sectors (any ring),
    in at least ``min_ring_sectors`` sectors of the inner ring and of the outer ring each, at least
    ``min_fraction`` of the reachable cells covered, and tilted views (>= the first tilt edge) in at
    least ``min_tilt_directions`` directions. :meth:`CaptureCoverage.missing` says, one line each,
    what is not there yet, and :meth:`CaptureCoverage.hint` where to put the board next.

Pixels are (x, y) with (0, 0) at the centre of the top-left pixel; azimuth is
``atan2(y - cy, x - cx)`` in degrees in [0, 360), so 90 degrees is straight below the centre in
the image (as in :mod:`panocal.calibration.report`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.calibration.duplicates import corner_distance, duplicate_threshold_px
from panocal.calibration.coverage import coverage_from_points, image_direction
from panocal.calibration.start import pose_from_rays
from panocal.errors import ParameterError, check_shape
from panocal.geometry.poses import T_from_rt

__all__ = [
    "TILT_EDGES_DEG", "TILT_DIRECTIONS", "AutoCaptureRules", "Criteria", "PolarGrid", "ViewCoverage",
    "CaptureCoverage", "SteadyTracker", "board_tilt", "tilt_bin", "corner_distance", "image_direction",
]

#: Tilt band edges, degrees: facing below the first, then "tilted", then "strongly tilted".
TILT_EDGES_DEG = (15.0, 30.0)
#: The edge of the board that is farther from the camera, per direction bin (seen from the camera).
TILT_DIRECTIONS = ("top", "right", "bottom", "left")

@dataclass(frozen=True)
class AutoCaptureRules:
    """When a view is kept without a click.

    Attributes
    ----------
    steady_frames : consecutive processed frames the board must be found in.
    steady_px : largest mean corner motion between those frames, px.
    duplicate_px : a view whose mean corner distance to a kept view is at most this is a near
        duplicate, px; None: 2 % of the image's shorter side.
    cell_target : a view adds coverage when it covers a cell fewer views than this cover.
    """

    steady_frames: int = 3
    steady_px: float = 1.5
    duplicate_px: float | None = None
    cell_target: int = 2

    def __post_init__(self):
        if self.steady_frames < 1 or self.cell_target < 1:
            raise ParameterError(f"auto-capture: steady_frames and cell_target must be >= 1, got "
                                 f"{self.steady_frames}, {self.cell_target}")
        if not self.steady_px > 0 or (self.duplicate_px is not None and not self.duplicate_px > 0):
            raise ParameterError(f"auto-capture: steady_px and duplicate_px must be > 0 px, got "
                                 f"{self.steady_px}, {self.duplicate_px}")

    def duplicate_threshold_px(self, image_size: tuple[int, int]) -> float:
        """The near-duplicate threshold, px: the rule ``panocal calibrate`` drops duplicates by
        (:func:`panocal.calibration.duplicates.duplicate_threshold_px`)."""
        return duplicate_threshold_px(image_size, self.duplicate_px)


@dataclass(frozen=True)
class Criteria:
    """What coverage is enough to calibrate (see the module docstring)."""

    min_views: int = 12
    min_sectors: int = 6
    min_ring_sectors: int = 3
    min_fraction: float = 0.6
    min_tilt_directions: int = 2

    def __post_init__(self):
        if self.min_views < 3:
            raise ParameterError(f"criteria: min_views must be >= 3 (a fit needs views all around), got "
                                 f"{self.min_views}")
        if not 0.0 <= self.min_fraction <= 1.0:
            raise ParameterError(f"criteria: min_fraction must be in [0, 1], got {self.min_fraction}")


@dataclass(frozen=True)
class PolarGrid:
    """Rings x sectors of the usable annulus of a mirror image.

    Attributes
    ----------
    centre_px : (2,) principal point, px.
    r_inner, r_outer : hole and rim radius, px.
    image_size : (width, height), px.
    n_azimuth, n_radius : sectors and rings.
    min_corners_per_cell : corners of one view a cell needs to count as covered by it.
    """

    centre_px: tuple[float, float]
    r_inner: float
    r_outer: float
    image_size: tuple[int, int]
    n_azimuth: int = 8
    n_radius: int = 3
    min_corners_per_cell: int = 2

    @classmethod
    def from_circle(cls, circle, image_size, **kw) -> "PolarGrid":
        """The grid of a :class:`~panocal.calibration.detect.MirrorCircle` (its rim and hole)."""
        hole = circle.hole_radius_px if circle.hole_radius_px is not None else 0.0
        return cls((float(circle.cx), float(circle.cy)), float(hole), float(circle.rim_radius_px),
                   (int(image_size[0]), int(image_size[1])), **kw)

    @classmethod
    def from_model(cls, model, image_size, **kw) -> "PolarGrid":
        """The grid of a calibrated model (principal point, hole radius, rim image radius)."""
        try:
            r_out = float(model.rim_image_radius)
        except Exception:
            r_out = float("nan")
        w, h = image_size
        if not (math.isfinite(r_out) and r_out > 0):
            r_out = float(min(model.cx + 0.5, w - 0.5 - model.cx, model.cy + 0.5, h - 0.5 - model.cy))
        return cls((float(model.cx), float(model.cy)), float(model.hole_radius or 0.0), r_out, (int(w), int(h)), **kw)

    def counts(self, q: ArrayLike):
        """:class:`panocal.calibration.report.Coverage` of the pixels ``q`` (N, 2) on this grid."""
        return coverage_from_points(check_shape(q, "N,2", "q").reshape(-1, 2), self.centre_px, self.r_inner,
                                    self.r_outer, n_azimuth=self.n_azimuth, n_radius=self.n_radius,
                                    image_size=self.image_size)

    def cells(self, q: ArrayLike) -> NDArray:
        """(n_radius, n_azimuth) bool: the cells holding at least ``min_corners_per_cell`` of ``q``."""
        return self.counts(q).counts >= self.min_corners_per_cell

    @property
    def reachable(self) -> NDArray:
        """(n_radius, n_azimuth) bool: cells mostly inside the image."""
        return self.counts(np.zeros((0, 2))).reachable

    def ring_name(self, i: int) -> str:
        names = {1: ["annulus"], 2: ["inner ring", "outer ring"], 3: ["inner ring", "middle ring", "outer ring"]}
        return names.get(self.n_radius, [f"ring {k + 1}" for k in range(self.n_radius)])[i]

    def describe_cell(self, ring: int, sector: int) -> str:
        """"the outer ring at the lower left of the image (azimuth 135-180 deg, radius 160-230 px)"."""
        a0 = 360.0 * sector / self.n_azimuth
        a1 = a0 + 360.0 / self.n_azimuth
        r_edges = np.linspace(self.r_inner, self.r_outer, self.n_radius + 1)
        return (f"the {self.ring_name(ring)} at the {image_direction(0.5 * (a0 + a1))} of the image "
                f"(azimuth {a0:.0f}-{a1:.0f} deg, radius {r_edges[ring]:.0f}-{r_edges[ring + 1]:.0f} px)")

    def to_json(self) -> dict:
        return {"centre_px": [float(v) for v in self.centre_px], "r_inner": float(self.r_inner),
                "r_outer": float(self.r_outer), "n_azimuth": self.n_azimuth, "n_radius": self.n_radius,
                "image_size": list(self.image_size)}


# ---------------------------------------------------------------------------------------------
# board tilt
# ---------------------------------------------------------------------------------------------
def board_tilt(model, board, corners_px: ArrayLike, ids: ArrayLike) -> tuple[float, float] | None:
    """The board's tilt away from facing the camera, and its direction, from its detected corners.

    Parameters
    ----------
    model : camera model (mirror frame) with ``unproject``; a rough one will do.
    board : the board.
    corners_px : (N, 2) detected corners, px. ids : (N,) their indices into ``board.object_points()``.

    Returns
    -------
    (tilt_deg, direction_deg), or None when no pose could be solved. ``tilt_deg`` is the angle
    between the board's normal and the ray from the mirror's focus to the board's centre;
    ``direction_deg`` is the direction of the edge that is farther away, seen from the camera:
    0 top (the mirror's +z side), 90 right, 180 bottom, 270 left.

    Examples
    --------
    >>> from panocal.calibration.boards import Checkerboard
    >>> from panocal.synth.boards import board_points_px
    >>> from panocal.synth.camera import default_camera
    >>> from panocal.geometry.poses import T_from_R_t, rot_x
    >>> cam, board = default_camera(480, 480), Checkerboard(7, 5, 0.05)
    >>> R0 = np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])  # board +z along +x, its y along +z
    >>> T = T_from_R_t(R0 @ rot_x(np.radians(20)), [0.5, 0, 0]) @ T_from_R_t(np.eye(3), -board.centre())
    >>> q = board_points_px(cam, board.object_points(), T, 480, 480)
    >>> tilt, direction = board_tilt(cam, board, q, np.arange(len(q)))
    >>> round(tilt), round(direction) % 360 in (0, 180)
    (20, True)
    """

    q = check_shape(corners_px, "N,2", "corners_px")
    ids = np.asarray(ids, dtype=int).reshape(-1)
    if len(q) < 4 or len(ids) != len(q):
        return None
    d = model.unproject(q)
    P = board.object_points()[ids]
    rt = pose_from_rays(P, d)
    if rt is None:
        return None
    T = T_from_rt(rt)
    R, t = T[:3, :3], T[:3, 3]
    c = R @ board.centre() + t
    v = c / np.linalg.norm(c)
    n = R[:, 2] if np.dot(R[:, 2], v) >= 0 else -R[:, 2]  # the normal pointing away from the camera
    tilt = math.degrees(math.acos(float(np.clip(np.dot(n, v), -1.0, 1.0))))
    up = np.array([0.0, 0.0, 1.0]) - v[2] * v
    if np.linalg.norm(up) < 1e-9:  # looking straight up or down: any axis will do
        up = np.array([1.0, 0.0, 0.0]) - v[0] * v
    up /= np.linalg.norm(up)
    right = np.cross(v, up)
    n_perp = n - np.dot(n, v) * v
    # the farther edge lies opposite the normal's sideways part
    far = -n_perp
    direction = math.degrees(math.atan2(float(np.dot(far, right)), float(np.dot(far, up)))) % 360.0
    return tilt, direction


def tilt_bin(tilt_deg: float, direction_deg: float, edges_deg=TILT_EDGES_DEG) -> int:
    """Bin of a tilt: 0 facing, then 1 + 4 k + d for band k (0, 1, ...) and direction d (top,
    right, bottom, left).

    >>> tilt_bin(5.0, 200.0), tilt_bin(20.0, 0.0), tilt_bin(40.0, 100.0)
    (0, 1, 6)
    """
    if not tilt_deg >= edges_deg[0]:
        return 0
    band = int(np.searchsorted(np.asarray(edges_deg), tilt_deg, side="right")) - 1
    d = int(math.floor(((direction_deg % 360.0) + 45.0) / 90.0)) % 4
    return 1 + 4 * band + d


def _tilt_bin_name(b: int) -> str:
    if b == 0:
        return "facing the camera"
    band, d = divmod(b - 1, 4)
    lo = TILT_EDGES_DEG[band]
    hi = TILT_EDGES_DEG[band + 1] if band + 1 < len(TILT_EDGES_DEG) else None
    span = f"{lo:.0f}-{hi:.0f}" if hi is not None else f"over {lo:.0f}"
    return f"tilted {span} deg, {TILT_DIRECTIONS[d]} edge away"


# ---------------------------------------------------------------------------------------------
# steadiness (corner_distance lives in panocal.calibration.duplicates)
# ---------------------------------------------------------------------------------------------
class SteadyTracker:
    """Whether the board has held still: found in ``n_frames`` consecutive frames, moving less than
    ``max_motion_px`` between each of them.

    >>> t = SteadyTracker(3, 1.0)
    >>> q, ids = np.array([[0.0, 0], [1, 0], [2, 0], [3, 0]]), np.arange(4)
    >>> [t.update(q + 0.1 * k, ids) for k in range(3)]
    [False, False, True]
    >>> t.update(q + 5.0, ids), t.update(None, None)
    (False, False)
    """

    def __init__(self, n_frames: int = 3, max_motion_px: float = 1.5, n_corners: int | None = None):
        self.n_frames = int(n_frames)
        self.max_motion_px = float(max_motion_px)
        self.n_corners = n_corners
        self.count = 0
        self.motion_px: float | None = None
        self._last: tuple[NDArray, NDArray] | None = None

    def reset(self) -> None:
        self.count = 0
        self.motion_px = None
        self._last = None

    @property
    def steady(self) -> bool:
        return self.count >= self.n_frames

    def update(self, q: ArrayLike | None, ids: ArrayLike | None) -> bool:
        """Add a frame's detection (None: not found); returns whether the board is steady now."""
        if q is None or ids is None or len(ids) == 0:
            self.reset()
            return False
        q = np.asarray(q, dtype=float).reshape(-1, 2)
        ids = np.asarray(ids, dtype=int).reshape(-1)
        if self._last is None:
            self.count = 1
            self.motion_px = None
        else:
            self.motion_px = corner_distance(q, ids, *self._last, n_corners=self.n_corners)
            self.count = self.count + 1 if self.motion_px <= self.max_motion_px else 1
        self._last = (q, ids)
        return self.steady


# ---------------------------------------------------------------------------------------------
# the coverage of the kept views
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ViewCoverage:
    """What one view covers.

    Attributes
    ----------
    cells : (n_radius, n_azimuth) bool, the polar cells it covers.
    tilt_deg, direction_deg : its board tilt (see :func:`board_tilt`), NaN when unknown.
    tilt_bin : its tilt bin (:func:`tilt_bin`), -1 when unknown.
    """

    cells: NDArray
    tilt_deg: float = float("nan")
    direction_deg: float = float("nan")
    tilt_bin: int = -1


@dataclass
class CaptureCoverage:
    """The kept views' coverage on a :class:`PolarGrid`, and the wizard's verdicts on new views."""

    grid: PolarGrid
    criteria: Criteria = field(default_factory=Criteria)
    rules: AutoCaptureRules = field(default_factory=AutoCaptureRules)
    views: list[ViewCoverage] = field(default_factory=list)

    @property
    def n_tilt_bins(self) -> int:
        return 1 + 4 * len(TILT_EDGES_DEG)

    def measure(self, model, board, corners_px: ArrayLike, ids: ArrayLike) -> ViewCoverage:
        """The :class:`ViewCoverage` of a detection, with tilt through ``model`` (None: no tilt)."""
        cells = self.grid.cells(corners_px)
        tilt = board_tilt(model, board, corners_px, ids) if model is not None else None
        if tilt is None:
            return ViewCoverage(cells)
        return ViewCoverage(cells, tilt[0], tilt[1], tilt_bin(*tilt))

    # ---- counts -------------------------------------------------------------------------------
    @property
    def cell_views(self) -> NDArray:
        """(n_radius, n_azimuth) int: kept views covering each cell."""
        out = np.zeros((self.grid.n_radius, self.grid.n_azimuth), dtype=int)
        for v in self.views:
            out += v.cells
        return out

    @property
    def tilt_views(self) -> NDArray:
        """(n_tilt_bins,) int: kept views per tilt bin."""
        out = np.zeros(self.n_tilt_bins, dtype=int)
        for v in self.views:
            if v.tilt_bin >= 0:
                out[v.tilt_bin] += 1
        return out

    def adds(self, view: ViewCoverage) -> str | None:
        """What ``view`` adds ("2 new cells", "a new tilt bin: ..."), or None when nothing."""
        cv = self.cell_views
        reach = self.grid.reachable
        new = view.cells & reach & (cv < self.rules.cell_target)
        parts = []
        if new.any():
            empty = int((new & (cv == 0)).sum())
            parts.append(f"{int(new.sum())} cell(s) with fewer than {self.rules.cell_target} views"
                         + (f" ({empty} empty)" if empty else ""))
        if view.tilt_bin >= 0 and self.tilt_views[view.tilt_bin] == 0:
            parts.append(f"a new tilt ({_tilt_bin_name(view.tilt_bin)})")
        return "; ".join(parts) if parts else None

    # ---- enough? --------------------------------------------------------------------------------
    def summary(self) -> dict:
        cv = self.cell_views
        reach = self.grid.reachable
        covered = (cv > 0) & reach
        tv = self.tilt_views
        dirs = sorted({(b - 1) % 4 for b in range(1, self.n_tilt_bins) if tv[b] > 0})
        return {"views": len(self.views), "sectors": int(covered.any(axis=0).sum()),
                "inner_sectors": int(covered[0].sum()), "outer_sectors": int(covered[-1].sum()),
                "fraction": float(covered.sum()) / max(int(reach.sum()), 1), "tilt_directions": len(dirs),
                "tilt_direction_names": [TILT_DIRECTIONS[d] for d in dirs]}

    def missing(self) -> list[str]:
        """What is missing before calibrating, one line each (empty: coverage suffices)."""
        c, s, g = self.criteria, self.summary(), self.grid
        out = []
        if s["views"] < c.min_views:
            out.append(f"{c.min_views - s['views']} more view(s) (have {s['views']} of {c.min_views})")
        if s["sectors"] < c.min_sectors:
            out.append(f"corners in {c.min_sectors - s['sectors']} more azimuth sector(s) "
                       f"(have {s['sectors']} of the {c.min_sectors} of {g.n_azimuth} needed)")
        if g.n_radius > 1:
            for key, ring in (("inner_sectors", 0), ("outer_sectors", g.n_radius - 1)):
                if s[key] < c.min_ring_sectors:
                    out.append(f"corners in the {g.ring_name(ring)} in {c.min_ring_sectors - s[key]} more sector(s) "
                               f"(have {s[key]} of {c.min_ring_sectors})")
        if s["fraction"] < c.min_fraction:
            out.append(f"cover {100 * c.min_fraction:.0f} % of the cells (have {100 * s['fraction']:.0f} %)")
        if s["tilt_directions"] < c.min_tilt_directions:
            have = ", ".join(s["tilt_direction_names"]) or "none"
            out.append(f"boards tilted {TILT_EDGES_DEG[0]:.0f} deg or more in {c.min_tilt_directions} directions "
                       f"(have {s['tilt_directions']}: {have})")
        return out

    @property
    def sufficient(self) -> bool:
        return not self.missing()

    def target_cell(self, last_azimuth_deg: float | None = None) -> tuple[int, int] | None:
        """(ring, sector) where the board should go next: the reachable cell with the fewest views,
        outer rings first, then the nearest in azimuth to ``last_azimuth_deg``; None when every
        cell has ``cell_target`` views."""
        cv = self.cell_views
        reach = self.grid.reachable
        cand = [(int(cv[i, j]), self.grid.n_radius - 1 - i, 0.0, i, j)
                for i in range(self.grid.n_radius) for j in range(self.grid.n_azimuth)
                if reach[i, j] and cv[i, j] < self.rules.cell_target]
        if not cand:
            return None
        if last_azimuth_deg is not None:
            step = 360.0 / self.grid.n_azimuth
            cand = [(n, r, abs(((j + 0.5) * step - last_azimuth_deg + 180.0) % 360.0 - 180.0), i, j)
                    for n, r, _, i, j in cand]
        n, r, _, i, j = min(cand)
        return i, j

    def hint(self, last_azimuth_deg: float | None = None) -> str:
        """One line: where to put the board next (or how to tilt it), or that coverage suffices."""
        missing = self.missing()
        s = self.summary()
        if missing and s["tilt_directions"] < self.criteria.min_tilt_directions and len(self.views) >= 4:
            have = set(s["tilt_direction_names"])
            want = next(d for d in TILT_DIRECTIONS if d not in have)
            return (f"tilt the board about {TILT_EDGES_DEG[0] + 10:.0f} deg with its {want} edge away from the camera, "
                    "anywhere in the mirror")
        cell = self.target_cell(last_azimuth_deg)
        if cell is None:
            if missing:
                return "vary the board's distance and tilt"
            return "coverage suffices: calibrate (more views still help)"
        where = self.grid.describe_cell(*cell)
        if not missing:
            return f"coverage suffices: calibrate, or add a view at {where}"
        return f"move the board to {where}"
