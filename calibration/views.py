"""Candidate regions and perspective views (``panocal.calibration.views``), for board detection
(:mod:`panocal.calibration.detect`): clusters of saddle points inside the mirror (the X-junctions of a
chessboard pattern), the most grid-like first, each given a perspective view centred on it at a scale
that makes its squares about 28 px; a fixed tiling of views when there is no candidate; and the
diagnostics that name, in a failed detection's reason, the checkerboard size or markers seen.

Pixels are ``(x, y)`` with (0, 0) at the centre of the top-left pixel (docs/conventions.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from panocal.calibration.boards import Board, CharucoBoard, Checkerboard
from panocal.calibration.detect_base import _OTHER_DICTIONARIES, _grey
from panocal.calibration.neighbours import components, kmeans, nearest, pairs_within
from panocal.panorama import PanoramaSpec, PerspectiveView, Unwarper, pixel_from_direction


# ---------------------------------------------------------------------------------------------
# candidate regions and perspective views
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ViewCandidate:
    """A perspective view to look for the board in.

    Attributes
    ----------
    azimuth, elevation : viewing direction in the mirror frame, rad.
    fov : horizontal (= vertical) field of view, rad.
    width : view size, px (square).
    n_points : number of saddle points behind the candidate (0 for a fixed tile).
    dirs : (n_points, 3) their directions (mirror frame), or None.
    """

    azimuth: float
    elevation: float
    fov: float
    width: int
    n_points: int = 0
    dirs: NDArray | None = field(default=None, compare=False, repr=False)

    def spec(self) -> PanoramaSpec:
        return PanoramaSpec(projection="perspective", azimuth=self.azimuth, elevation=self.elevation, fov=self.fov,
                            width=int(self.width), height=int(self.width))

    def widened(self, factor: float, max_width: int) -> "ViewCandidate":
        t = math.tan(self.fov / 2)
        fov = min(2 * math.atan(t * factor), math.radians(150))
        f = self.width / (2 * t)
        width = int(min(max_width, 2 * f * math.tan(fov / 2)))
        return ViewCandidate(self.azimuth, self.elevation, fov, max(width, 64), self.n_points)

    def scaled(self, factor: float) -> "ViewCandidate":
        """The same view at ``factor`` times the resolution (the same field of view)."""
        return ViewCandidate(self.azimuth, self.elevation, self.fov, max(64, int(round(self.width * factor))),
                             self.n_points, self.dirs)

    def split(self, model, k: int = 2) -> list["ViewCandidate"]:
        """Views of ``k`` sub-clusters (k-means on the directions) of this candidate's points: a board
        whose saddle points chain into the clutter next to it gets a view of its own."""
        if self.dirs is None or len(self.dirs) < 4 * k:
            return []
        _, lab = kmeans(self.dirs, k, seed=0)
        out = []
        for j in range(k):
            sub = self.dirs[lab == j]
            if len(sub) >= 4:
                v = _view_for_directions(model, sub, len(sub))
                if v is not None:
                    out.append(ViewCandidate(v.azimuth, v.elevation, v.fov, v.width, v.n_points))
        return out


def _saddle_points(grey: NDArray, sigma: float = 1.5, min_contrast: float = 0.08) -> tuple[NDArray, NDArray]:
    """Saddle points (X-junctions) of the image: (M, 2) px and their strength (M,).

    The response is minus the determinant of the Hessian of the smoothed image; for an ideal
    X-junction of contrast C it peaks at (C / (pi sigma²))². Points count if they beat a
    junction of contrast ``min_contrast`` at a third of its peak and the square of 25 times the
    noise of the mixed derivative.
    """
    g = cv2.GaussianBlur(grey, (0, 0), sigma)
    ixx = cv2.Sobel(g, cv2.CV_32F, 2, 0, ksize=3) * 0.25
    iyy = cv2.Sobel(g, cv2.CV_32F, 0, 2, ksize=3) * 0.25
    ixy = cv2.Sobel(g, cv2.CV_32F, 1, 1, ksize=3) * 0.25
    s = ixy * ixy - ixx * iyy
    # above both the response of a faint X-junction and the image's noise floor
    noise = 1.4826 * float(np.median(np.abs(ixy[::2, ::2])))  # robust sd of the mixed derivative
    thr = max(0.3 * (min_contrast / (math.pi * sigma * sigma)) ** 2, (25.0 * noise) ** 2)
    peak = (s >= cv2.dilate(s, np.ones((5, 5), np.uint8))) & (s > thr)
    ys, xs = np.nonzero(peak)
    return np.stack([xs, ys], axis=-1).astype(np.float64), s[ys, xs].astype(np.float64)


def _clusters(p: NDArray, min_points: int, same_scale: bool = False) -> list[NDArray]:
    """Groups (index arrays) of points that chain together at about their own grid spacing,
    largest first. With ``same_scale``, two points link only if their spacings agree within a
    factor of two, so that a board's grid does not merge with the dense clutter next to it."""
    if len(p) < max(min_points, 4):
        return []
    dd, _ = nearest(p, min(4, len(p)))
    nn = dd[:, -1]  # distance to the 3rd neighbour: one grid step inside a grid
    pairs = pairs_within(p, float(np.percentile(nn, 90)) * 1.6 + 1e-9)
    if len(pairs) == 0:
        return []
    dist = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=1)
    lo, hi = np.minimum(nn[pairs[:, 0]], nn[pairs[:, 1]]), np.maximum(nn[pairs[:, 0]], nn[pairs[:, 1]])
    keep = dist <= 1.6 * lo
    if same_scale:
        keep &= hi <= 2.0 * lo
    pairs = pairs[keep]
    labels = components(len(p), pairs)
    counts = np.bincount(labels)
    order = np.argsort(-counts)
    return [np.flatnonzero(labels == lab) for lab in order if counts[lab] >= min_points]


def _pixel_from_view(U: Unwarper, q_view: NDArray) -> NDArray:
    """(N, 2) view pixels of the perspective :class:`Unwarper` ``U`` -> (N, 2) mirror-image pixels."""
    return U.pixel_from_pano(q_view)


def _view_frame(azimuth: float, elevation: float) -> NDArray:
    return PerspectiveView.looking(azimuth, elevation, 1.0, 2, 2).R_rig_view


def _local_resolution(model, axis: NDArray) -> float:
    """Largest stretch (mirror-image px per radian) of the mirror image around direction ``axis``."""
    az, el = math.atan2(axis[1], axis[0]), math.asin(float(np.clip(axis[2], -1, 1)))
    R = _view_frame(az, el)
    dlt = 1e-3
    d = np.stack([R[:, 2], R[:, 2] + dlt * R[:, 0], R[:, 2] + dlt * R[:, 1]])
    q = pixel_from_direction(model, d)
    if not np.isfinite(q).all():
        return float("nan")
    J = np.stack([(q[1] - q[0]) / dlt, (q[2] - q[0]) / dlt], axis=1)
    return float(np.linalg.svd(J, compute_uv=False)[0])


def _view_for_directions(model, d: NDArray, n_points: int, *, square_px: float = 28.0, upsample: tuple = (1.0, 4.0),
                         min_width: int = 160, max_width: int = 1400, margin: float = 1.35,
                         pad_steps: float = 2.5) -> ViewCandidate | None:
    """The view centred on unit directions ``d`` (M, 3) (a cluster of saddle points) that covers
    them with a margin. Its scale puts the cluster's grid step at ``square_px`` view pixels (the
    sector-based detector localises corners best at 25-30 px squares), within ``upsample`` times the
    mirror image's own resolution there."""
    axis = d.sum(axis=0)
    axis /= np.linalg.norm(axis)
    az, el = math.atan2(axis[1], axis[0]), math.asin(float(np.clip(axis[2], -1, 1)))
    R = _view_frame(az, el)
    v = d @ R
    if np.any(v[:, 2] <= 0.05):
        return None
    t = v[:, :2] / v[:, 2:3]
    t_max = float(np.abs(t).max())
    step = float(np.median(nearest(t, 2)[0][:, 1])) if len(t) >= 2 else 0.02
    t_half = margin * t_max + pad_steps * step
    t_half = float(np.clip(t_half, math.tan(math.radians(6)), math.tan(math.radians(70))))
    res = _local_resolution(model, axis)
    if not math.isfinite(res):
        return None
    f = float(np.clip(square_px / max(step, 1e-6), upsample[0] * res, upsample[1] * res))
    width = int(np.clip(round(2 * f * t_half), min_width, max_width))
    return ViewCandidate(az, el, 2 * math.atan(t_half), width, n_points, d)


def find_candidate_views(image, model, board: Board | None = None, *, max_views: int = 6) -> list[ViewCandidate]:
    """Perspective views worth searching for a board: one per cluster of saddle points.

    Saddle points (X-junctions) inside the mirror are chained into clusters at their own grid
    spacing; clusters are ranked by how many of their points sit on a grid (two opposite
    neighbours), and each gets a view centred on it that covers it with a margin of about two
    squares, scaled to make its squares ~28 px (1..4 times the mirror image's resolution there).

    Parameters
    ----------
    image : (H, W[, C]) mirror image.
    model : camera model of the image (mirror frame), e.g. from :func:`rough_model`.
    board : the board (sets the smallest cluster worth a view); None for any.
    max_views : most views returned, the most grid-like clusters first.

    Returns
    -------
    list of :class:`ViewCandidate`.
    """
    grey = _grey(image)
    return _candidates(grey, model, board, max_views)


def _candidates(grey: NDArray | None, model, board, max_views: int, saddles: NDArray | None = None
                ) -> list[ViewCandidate]:
    """:func:`find_candidate_views` of the grey image, or of its saddle points (M, 2) px when given."""
    pts = _saddle_points(grey)[0] if saddles is None else saddles
    if len(pts) == 0:
        return []
    d = model.unproject(pts)
    inside = np.isfinite(d).all(axis=1)
    pts, d = pts[inside], d[inside]
    if board is None:
        min_pts = 6
    elif isinstance(board, Checkerboard):
        min_pts = max(4, int(0.3 * board.cols * board.rows))
    else:
        min_pts = 4
    clusters = _clusters(pts, min_pts, same_scale=isinstance(board, Checkerboard))
    grid = _grid_points(pts)
    # the most grid-like clusters first: a board's saddle points sit on a grid, clutter's do not
    scored = sorted(((int(grid[idx].sum()), idx) for idx in clusters), key=lambda t: -t[0])
    out: list[ViewCandidate] = []
    for n_grid, idx in scored:
        if n_grid < min(min_pts, 4) or len(out) >= max_views:
            break
        v = _view_for_directions(model, d[idx], len(idx))
        if v is not None:
            out.append(v)
    return out


def _grid_step(pts: NDArray, board: Board) -> float:
    """Median distance (px) to the nearest point in the most grid-like cluster of saddle points
    ``pts`` (M, 2) -- the board's grid step -- or NaN when there is no such cluster."""
    min_pts = max(4, int(0.3 * board.cols * board.rows)) if isinstance(board, Checkerboard) else 4
    clusters = _clusters(pts, min_pts, same_scale=isinstance(board, Checkerboard))
    if not clusters:
        return float("nan")
    grid = _grid_points(pts)
    best = max(clusters, key=lambda idx: int(grid[idx].sum()))
    return float(np.median(nearest(pts[best], 2)[0][:, 1]))


def _grid_points(p: NDArray) -> NDArray:
    """(M,) bool: the point has two of its four nearest neighbours on opposite sides, at about the
    same distance -- as every corner of a grid has, except the grid's own four corners."""
    if len(p) < 5:
        return np.zeros(len(p), bool)
    _, nb = nearest(p, 5)
    v = p[nb[:, 1:]] - p[:, None]  # (M, 4, 2)
    ln = np.linalg.norm(v, axis=-1)
    s = v[:, :, None, :] + v[:, None, :, :]  # (M, 4, 4, 2): zero for an opposite pair
    mean_len = 0.5 * (ln[:, :, None] + ln[:, None, :])
    opposite = np.linalg.norm(s, axis=-1) < 0.25 * mean_len
    opposite &= ~np.eye(4, dtype=bool)[None]
    return opposite.any(axis=(1, 2))


def _elevation_range(model) -> tuple[float, float]:
    """(top, bottom) elevation (rad) the mirror sees: the rim, and just outside the hole."""
    top = float(getattr(model, "rim_elevation", 0.3))
    hole = getattr(model, "hole_radius", None)
    if hole:
        # HyperbolicCamera.hole_elevation unprojects exactly at the hole radius, which rounding can
        # put inside the hole (NaN); step half a pixel outwards
        d = model.unproject(np.array([model.cx + hole + 0.5, model.cy]))
        bottom = math.atan2(d[2], math.hypot(d[0], d[1])) if np.isfinite(d).all() else -1.2
    else:
        bottom = float(getattr(model, "hole_elevation", -1.2))
    if not math.isfinite(top):
        top = 0.3
    return top, max(bottom, -1.4)


def _tiling(model, n_az: int = 8) -> list[ViewCandidate]:
    """A fixed tiling of views around the mirror, between the hole and the rim."""
    top, bottom = _elevation_range(model)
    span = top - bottom
    n_el = max(1, int(math.ceil(span / math.radians(45))))
    fov = min(math.radians(100), max(2 * math.pi / n_az, span / n_el) * 1.3)
    out = []
    for i in range(n_el):
        el = bottom + (i + 0.5) * span / n_el
        for k in range(n_az):
            az = -math.pi + (k + 0.5 * (i % 2)) * 2 * math.pi / n_az
            axis = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
            res = _local_resolution(model, axis)
            if not math.isfinite(res):
                continue
            width = int(np.clip(2 * 1.2 * res * math.tan(fov / 2), 320, 1000))
            out.append(ViewCandidate(az, el, fov, width, 0))
    return out


def _view_unwarper(model, cand: ViewCandidate, image_size, step: int = 6) -> Unwarper:
    """The :class:`Unwarper` of a view, its table evaluated every ``step`` px and interpolated
    (``grid_step``): within 0.003 px of the exact table, which costs about 0.35 s per megapixel."""
    return Unwarper(model, cand.spec(), image_size, grid_step=step)


# ---------------------------------------------------------------------------------------------
# diagnostics for the reason string
# ---------------------------------------------------------------------------------------------
def _seen_checkerboard_size(images: Sequence[NDArray]) -> tuple[int, int] | None:
    """(cols, rows) of the largest checkerboard visible in any of ``images`` (uint8), or None."""
    best = None
    for img in images:
        cv2.setRNGSeed(0)
        ok, corners, meta = cv2.findChessboardCornersSBWithMeta(img, (3, 3), cv2.CALIB_CB_LARGER
                                                                | cv2.CALIB_CB_EXHAUSTIVE)
        if ok and meta is not None:
            rows, cols = meta.shape[:2]
            if best is None or rows * cols > best[0] * best[1]:
                best = (cols, rows)
    return best


def _seen_markers(images: Sequence[NDArray], board: CharucoBoard) -> str | None:
    """A note on the ArUco markers visible in ``images`` (normal parity, uint8) when the board's were not."""
    board_ids = set(int(i) for i in np.asarray(board.cv_board().getIds()).ravel())
    own = {}
    for name in (board.dictionary,) + tuple(n for n in _OTHER_DICTIONARIES if n != board.dictionary):
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)))
        ids = set()
        for img in images:
            _, mi, _ = det.detectMarkers(img)
            if mi is not None:
                ids |= set(int(i) for i in mi.ravel())
        own[name] = ids
        if name == board.dictionary and ids:
            off = sorted(ids - board_ids)
            on = sorted(ids & board_ids)
            if off and len(off) >= len(on):
                return (f"{len(ids)} {name} markers are visible but their ids ({_ids_text(off)}) are not on the "
                        f"{board.squares_x}x{board.squares_y} board (ids {min(board_ids)}..{max(board_ids)})")
            if on:
                return f"{len(on)} of the board's markers are visible, too few to interpolate 6 corners"
        elif ids and len(ids) >= 2:
            return f"{len(ids)} markers of {name} are visible, but the board uses {board.dictionary}"
    return None


def _ids_text(ids: list[int], n: int = 6) -> str:
    return ", ".join(str(i) for i in ids[:n]) + (", ..." if len(ids) > n else "")
