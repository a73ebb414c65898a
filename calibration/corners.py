"""Corners on one image (``panocal.calibration.corners``), for board detection
(:mod:`panocal.calibration.detect`): the checkerboard's corner order (a proper symmetry of the grid,
see the corner order in :mod:`panocal.calibration.detect`), sub-pixel refinement (the saddle point of
the image smoothed at about 1 px, or ``cv2.cornerSubPix``), the grid-regularity test, and OpenCV's
checkerboard and ChArUco detectors run on one raw or perspective image (the ChArUco board's
chessboard found whole and oriented by its markers when the markers alone give too few corners).

Pixels are ``(x, y)`` with (0, 0) at the centre of the top-left pixel (docs/conventions.md).
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np
from numpy.typing import NDArray

from panocal.calibration.boards import Board, CharucoBoard, Checkerboard
from panocal.calibration.detect_base import _OTHER_DICTIONARIES
from panocal.calibration.neighbours import nearest
from panocal.calibration.result import Detection
from panocal.calibration.views import _view_frame
from panocal.panorama import pixel_from_direction


# ---------------------------------------------------------------------------------------------
# corner order
# ---------------------------------------------------------------------------------------------
def _handedness(grid: NDArray) -> float:
    """Median sign of x-step cross y-step over the cells of a (rows, cols, 2) corner grid."""
    dx = grid[:-1, 1:] - grid[:-1, :-1]
    dy = grid[1:, :-1] - grid[:-1, :-1]
    cross = dx[..., 0] * dy[..., 1] - dx[..., 1] * dy[..., 0]
    return float(np.sign(np.median(cross)))


def _orient_checkerboard(corners: NDArray, board: Checkerboard, parity: int) -> tuple[NDArray, NDArray]:
    """Corners (cols rows, 2) in OpenCV's order -> (corners, ids) with the handedness ``parity``
    (+1: a normal-parity view, x cross y into the image; -1: the mirror image)."""
    cols, rows = board.cols, board.rows
    grid = corners.reshape(rows, cols, 2)
    if _handedness(grid) != parity:
        grid = grid[:, ::-1]
    return grid.reshape(-1, 2).copy(), np.arange(rows * cols)


# ---------------------------------------------------------------------------------------------
# sub-pixel refinement
# ---------------------------------------------------------------------------------------------
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 0.001)


def _neighbour_spacing(q: NDArray, ids: NDArray, board: Board) -> NDArray:
    """(N,) distance (px) from each corner to its nearest grid neighbour on the board."""
    if len(ids) < 2:
        return np.full(len(ids), 10.0)
    obj = board.object_points()[ids, :2]
    dd, jj = nearest(obj, min(5, len(obj)))
    near = np.abs(dd[:, 1:] - board.square) < 0.25 * board.square
    dist = np.linalg.norm(q[jj[:, 1:]] - q[:, None], axis=-1)
    dist = np.where(near, dist, np.inf)
    out = dist.min(axis=1)
    return np.where(np.isfinite(out), out, np.nanmedian(np.where(np.isfinite(out), out, np.nan)) if
                    np.isfinite(out).any() else 10.0)


def _subpix(img: NDArray, q: NDArray, half: NDArray | int) -> NDArray:
    """cornerSubPix with a per-corner half window (grouped by size). img: uint8 or float32 grey."""
    q = np.asarray(q, np.float32).reshape(-1, 1, 2)
    halves = np.broadcast_to(np.asarray(half, int), (len(q),))
    out = q.copy()
    for hw in np.unique(halves):
        sel = np.flatnonzero(halves == hw)
        pts = q[sel].copy()
        cv2.cornerSubPix(img, pts, (int(hw), int(hw)), (-1, -1), _SUBPIX_CRITERIA)
        out[sel] = pts
    return out.reshape(-1, 2).astype(np.float64)


def _bilinear(a: NDArray, q: NDArray) -> NDArray:
    """Bilinear samples of the (H, W) array ``a`` at points ``q`` (N, 2) (float, unquantised)."""
    x, y = q[:, 0], q[:, 1]
    x0 = np.clip(np.floor(x).astype(np.intp), 0, a.shape[1] - 2)
    y0 = np.clip(np.floor(y).astype(np.intp), 0, a.shape[0] - 2)
    fx, fy = x - x0, y - y0
    return ((a[y0, x0] * (1 - fx) + a[y0, x0 + 1] * fx) * (1 - fy)
            + (a[y0 + 1, x0] * (1 - fx) + a[y0 + 1, x0 + 1] * fx) * fy)


#: Weakest saddle (``Ixy² - Ixx Iyy`` of the smoothed image) that counts as a board's corner, as a
#: fraction of the median of the corners refined together (or of ``min_strength``'s reference): the
#: true corners of the synthetic sets of ``bench/calibrate_e2e.py`` reach 0.12 (4 px squares, JPEG),
#: the faint saddles of the image's noise that a point half a square off a corner converges to
#: (a quarter of them) 0.016 at the 95th percentile.
MIN_SADDLE_STRENGTH = 0.05


def _saddle_refine(img: NDArray, q: NDArray, sigma: float, max_move: float = 1.5, iters: int = 8,
                   return_ok: bool = False, min_strength: float | None = None, return_strength: bool = False):
    """Move each corner (N, 2) to the saddle point of the image smoothed at ``sigma`` px (Newton's
    method on the gradient). An X-junction with straight edges has its saddle exactly at the corner
    for any sigma, and a small sigma keeps a ChArUco corner clear of its markers, where
    ``cornerSubPix``'s window is not. Corners that end up farther than ``max_move`` px from where
    they started, or not on a saddle, keep their position (``return_ok``: also return which moved,
    (N,) bool). A saddle weaker than :data:`MIN_SADDLE_STRENGTH` times the median of the corners'
    (of three or more), or than ``min_strength``, is not one (the image's noise has faint saddles
    everywhere). ``return_strength``: also return each saddle's strength (N,), ``Ixy² - Ixx Iyy``.
    The derivatives are computed only in the corners' bounding box.
    """
    q = np.asarray(q, np.float64)
    out = q.copy()
    h, w = img.shape
    pad = int(math.ceil(4 * sigma + max_move + 4))
    x0, y0 = (max(0, int(np.floor(q[:, k].min())) - pad) for k in (0, 1))
    x1, y1 = min(w, int(np.ceil(q[:, 0].max())) + pad + 1), min(h, int(np.ceil(q[:, 1].max())) + pad + 1)
    if x1 - x0 < 8 or y1 - y0 < 8:
        none = np.zeros(len(q), bool)
        return (out, none, np.zeros(len(q))) if return_strength else (out, none) if return_ok else out
    g = cv2.GaussianBlur(np.asarray(img[y0:y1, x0:x1], np.float32), (0, 0), float(sigma))
    der = [cv2.Sobel(g, cv2.CV_32F, dx, dy, ksize=3) * k
           for dx, dy, k in ((1, 0, 0.125), (0, 1, 0.125), (2, 0, 0.25), (0, 2, 0.25), (1, 1, 0.25))]
    start = q - [x0, y0]
    p = start.copy()
    for _ in range(iters):
        gx, gy, gxx, gyy, gxy = (_bilinear(dd, p) for dd in der)
        det = gxx * gyy - gxy * gxy
        with np.errstate(divide="ignore", invalid="ignore"):
            st = np.stack([(gyy * gx - gxy * gy) / det, (gxx * gy - gxy * gx) / det], axis=-1)
        st = np.where(np.isfinite(st), st, 0.0)
        n = np.linalg.norm(st, axis=1, keepdims=True)
        p = p - np.where(n > 0.5, st * (0.5 / np.maximum(n, 1e-12)), st)
    gx, gy, gxx, gyy, gxy = (_bilinear(dd, p) for dd in der)
    strength = gxy * gxy - gxx * gyy
    ok = (strength > 0) & (np.linalg.norm(p - start, axis=1) <= max_move)
    ok &= (p[:, 0] >= 1) & (p[:, 0] <= g.shape[1] - 2) & (p[:, 1] >= 1) & (p[:, 1] <= g.shape[0] - 2)
    if ok.sum() >= 3:
        ok &= strength >= MIN_SADDLE_STRENGTH * float(np.median(strength[ok]))
    if min_strength is not None:
        ok &= strength >= min_strength
    out[ok] = p[ok] + [x0, y0]
    if return_strength:
        return out, ok, strength
    return (out, ok) if return_ok else out


#: Corners confirmed as saddle points more than a board square beyond the model's rim that show
#: the rim is wrong (:func:`_clear_of_rim`): at least this many, and this fraction of the confirmed.
RIM_WRONG_MIN = 3
RIM_WRONG_FRACTION = 0.1


def _clear_of_rim(model, q: NDArray, ids: NDArray, board: Board, confirmed: NDArray | None = None) -> NDArray:
    """(N,) bool: the corners ``q`` (N, 2, px) are farther inside the model's rim circle (the mirror's
    edge, a fisheye's image circle) than twice the refinement's smoothing and a pixel: nearer, the
    dark beyond the rim pulls the saddle point (0.9 and 5.9 px off, 2 px and 1 px from a fisheye's
    circle on the curved sets of ``bench/detect.py``). All True without a model or a rim, and where
    corners confirmed as saddle points (``confirmed``, (N,) bool; None: all) lie more than a board
    square beyond the rim (:data:`RIM_WRONG_MIN`, :data:`RIM_WRONG_FRACTION`): nothing is imaged
    beyond the mirror's rim, and a board's grid does not go on across it, so it is the model's rim
    that is wrong there (a rough model's, from a rim circle estimated wrong: a rim cut by
    the frame on every side, sweep camera 7020, whose 80 corners were all confirmed and all dropped)."""
    r_rim = getattr(model, "rim_image_radius", None) if model is not None else None
    if r_rim is None or not np.isfinite(r_rim) or not len(q):
        return np.ones(len(q), bool)
    spacing = float(np.median(_neighbour_spacing(q, ids, board)))
    sigma = float(np.clip(0.06 * spacing, 0.9, 2.5))
    r = np.hypot(q[:, 0] - model.cx, q[:, 1] - model.cy)
    sure = np.ones(len(q), bool) if confirmed is None else np.asarray(confirmed, bool)
    beyond = np.count_nonzero(r[sure] > r_rim + spacing)
    if beyond >= max(RIM_WRONG_MIN, RIM_WRONG_FRACTION * np.count_nonzero(sure)):
        return np.ones(len(q), bool)
    return r < r_rim - (2.0 * sigma + 1.0)


#: How :func:`detect_board` refines corners in the mirror image (``corner_refine``).
CORNER_REFINE = ("saddle", "subpix", "none")


def _saddle_refine_corners(grey8: NDArray, q: NDArray, ids: NDArray, board: Board) -> tuple[NDArray, NDArray]:
    """The ``"saddle"`` refinement of :func:`_refine_corners`: (refined corners (N, 2), (N,) bool
    whether each was confirmed as a saddle point, at once or coarse to fine)."""
    sp = _neighbour_spacing(q, ids, board)
    sigma = float(np.clip(0.06 * np.median(sp), 0.9, 2.5))
    out, ok, strength = _saddle_refine(grey8, q, sigma, return_strength=True)
    if not ok.all():  # started outside the small sigma's basin: coarse to fine
        # as strong as the board's other corners: a few corners refined alone have no median
        floor = MIN_SADDLE_STRENGTH * float(np.median(strength[ok])) if ok.sum() >= 3 else None
        bad = np.flatnonzero(~ok)
        coarse, ok_c = _saddle_refine(grey8, q[bad], 2.5 * sigma, max_move=0.25 * float(np.median(sp)),
                                      return_ok=True)
        fine, ok_f = _saddle_refine(grey8, coarse, sigma, return_ok=True, min_strength=floor)
        good = ok_c & ok_f & (np.linalg.norm(fine - q[bad], axis=1) <= 0.25 * float(np.median(sp)))
        out[bad[good]] = fine[good]
        ok[bad[good]] = True
    return out, ok


def _refine_corners(grey8: NDArray, q: NDArray, ids: NDArray, board: Board, method: str = "saddle") -> NDArray:
    """Refine corners (N, 2) in the mirror image itself.

    ``"saddle"``: :func:`_saddle_refine` with sigma = 6 % of the median square (0.9..2.5 px);
    ``"subpix"``: ``cv2.cornerSubPix`` with a half window of a third of the local square (2..5 px);
    corners moving more than 1 px keep their position; ``"none"``: unchanged.
    """
    if method == "none" or len(q) < 2:
        return q
    if method == "saddle":
        return _saddle_refine_corners(grey8, q, ids, board)[0]
    sp = _neighbour_spacing(q, ids, board)
    half = np.clip(np.floor(sp / 3.0), 2, 5).astype(int)
    h, w = grey8.shape
    inside = (q[:, 0] > half + 1) & (q[:, 0] < w - half - 2) & (q[:, 1] > half + 1) & (q[:, 1] < h - half - 2)
    out = q.copy()
    if inside.any():
        r = _subpix(grey8, q[inside], half[inside])
        moved = np.linalg.norm(r - q[inside], axis=1)
        out[inside] = np.where((moved <= 1.0)[:, None], r, q[inside])
    return out


#: Farthest a ChArUco corner may move to its saddle point (:func:`_charuco_saddles`), in grid steps:
#: the X-junctions of the markers' bits are 0.13 of a square or more from the chessboard's corners.
CHARUCO_REACH = 0.1


def _charuco_saddles(grey8: NDArray, q: NDArray, ids: NDArray, board: Board) -> tuple[NDArray, NDArray]:
    """ChArUco corners (N, 2, mirror-image px) refined to their saddle points, moving at most
    :data:`CHARUCO_REACH` grid steps (and 1.5 px): (corners, (N,) bool confirmed). No coarse-to-fine
    search as for a plain checkerboard's corners (:func:`_saddle_refine_corners`): from 1.5 px or more
    off (the chessboard fallback's corners next to markers, 2 to 7 px off on the 640 px set) it
    reaches a marker bit's junction as readily as the corner; such corners are left to
    :func:`_complete_grid`, which predicts them from their neighbours."""
    sp = float(np.median(_neighbour_spacing(q, ids, board)))
    sigma = float(np.clip(0.06 * sp, 0.9, 2.5))
    return _saddle_refine(grey8, q, sigma, max_move=min(1.5, CHARUCO_REACH * sp), return_ok=True)


#: Largest :func:`_grid_irregularity` of a ChArUco chessboard-fallback detection: on the synthetic
#: 640 and 960 px sets true boards reach 0.14 through the rough model, a grid of marker corners 0.63.
MAX_IRREGULARITY = 0.3


def _tangent_plane(model, q: NDArray) -> tuple[NDArray, NDArray, NDArray] | None:
    """Corners ``q`` (N, 2, mirror-image px) as points of a pinhole view looking at the mean of their
    rays through ``model``: (t (M, 2) on the view's plane z = 1, R (3, 3) its axes as columns in the
    mirror frame, ok (N,) which corners have a ray); None when fewer than 6 have one or a ray is
    more than 87 degrees off the view's axis."""
    d = model.unproject(q)
    ok = np.isfinite(d).all(axis=1)
    if ok.sum() < 6:
        return None
    axis = d[ok].sum(axis=0)
    axis /= np.linalg.norm(axis)
    R = _view_frame(math.atan2(axis[1], axis[0]), math.asin(float(np.clip(axis[2], -1, 1))))
    v = d[ok] @ R
    if np.any(v[:, 2] <= 0.05):
        return None
    return v[:, :2] / v[:, 2:3], R, ok


def _grid_irregularity(model, q: NDArray, ids: NDArray, board: Board) -> float:
    """How far corners ``q`` (N, 2, mirror-image px) with ``ids`` are from a plane's perspective
    image: they are turned into rays by ``model``, projected into a pinhole view looking at their
    mean, and fitted by a homography from the board; returns the RMS residual over the median grid
    step (a few hundredths for a true board seen through a rough model, tenths for a grid of
    marker corners mistaken for the board). NaN when it cannot be told."""
    if model is None or len(ids) < 6:
        return float("nan")
    plane = _tangent_plane(model, q)
    if plane is None:
        return float("nan")
    t, _, ok = plane
    ids = ids[ok]
    G = board.object_points()[ids, :2]
    H, _ = cv2.findHomography(G, t, 0)
    if H is None:
        return float("nan")
    r = cv2.perspectiveTransform(G[None].astype(np.float64), H)[0] - t
    step = float(np.median(_neighbour_spacing(t, ids, board)))
    return float(np.sqrt(np.mean(np.sum(r**2, axis=1))) / max(step, 1e-12))


def _drop_unconfirmed(grey8: NDArray, det: Detection, board: CharucoBoard, min_corners: int) -> Detection:
    """Drop the corners of a refined ChArUco chessboard-fallback detection that a second saddle
    refinement (0.3 px at most) does not confirm. Without the markers' homography to seed them,
    the chessboard detector's corners next to marker bits can be 1 px off, and there the saddle
    test fails: on the synthetic 640 and 960 px sets this drops 46 of 56 corners that are more than
    0.5 px off, and 29 of 944 that are not. Kept whole when too few would remain."""
    sp = _neighbour_spacing(det.corners_px, det.ids, board)
    _, ok = _saddle_refine(grey8, det.corners_px, float(np.clip(0.06 * np.median(sp), 0.9, 2.5)), max_move=0.3,
                           return_ok=True)
    if ok.all() or ok.sum() < min_corners:
        return det
    det.corners_px, det.ids = det.corners_px[ok], det.ids[ok]
    det.reason = f"{det.reason}; {int((~ok).sum())} corner(s) dropped: not confirmed as a saddle point"
    return det


#: Most a corner predicted by :func:`_complete_grid` may be from the saddle point it is refined to,
#: in grid steps: ChArUco marker bits and corners are at least 0.13 of a square farther away.
COMPLETE_MAX_MOVE = 0.2


#: Largest distance of a corner from where its neighbours put it (:func:`_grid_outliers`), in grid
#: steps on the tangent plane: the corners of the 640 px ChArUco set seen through the rough model
#: are within 0.09, the chessboard fallback's corners that sit on a marker's bit 0.37 and 0.62.
MAX_GRID_RESIDUAL = 0.15


def _grid_outliers(model, q: NDArray, ids: NDArray, board: Board) -> NDArray:
    """(N,) bool: the corners ``q`` (N, 2, mirror-image px) with ``ids`` that their neighbours on the
    board do not put where they are. Each is predicted from its (up to) 12 nearest other corners
    within 2.5 squares, by a homography from the board to the tangent plane of their rays through
    ``model`` (:func:`_tangent_plane`); the worst beyond :data:`MAX_GRID_RESIDUAL` grid steps is
    taken out, then the next, until none is (one bad corner bends its neighbours' predictions too).
    All False when it cannot be told (no model, fewer than 8 corners)."""
    out = np.zeros(len(ids), bool)
    if model is None or len(ids) < 8:
        return out
    plane = _tangent_plane(model, q)
    if plane is None:
        return out
    t, _, ok = plane
    idx = np.flatnonzero(ok)
    G = board.object_points()[ids[idx], :2] / board.square
    alive = np.ones(len(idx), bool)
    while alive.sum() >= 8:
        live = np.flatnonzero(alive)
        step = float(np.median(nearest(t[live], 2)[0][:, 1]))
        d2 = np.sum((G[live][:, None] - G[live][None]) ** 2, axis=-1)
        np.fill_diagonal(d2, np.inf)
        res = np.zeros(len(live))
        for j in range(len(live)):
            nb = np.argsort(d2[j], kind="stable")[:12]
            nb = nb[d2[j, nb] <= 6.25 + 1e-9]
            if len(nb) < 5 or np.ptp(G[live[nb], 0]) < 1 or np.ptp(G[live[nb], 1]) < 1:
                continue
            H, _ = cv2.findHomography(G[live[nb]], t[live[nb]], 0)
            if H is not None:
                res[j] = np.linalg.norm(cv2.perspectiveTransform(G[live[j]][None, None], H)[0, 0] - t[live[j]])
        worst = int(np.argmax(res))
        if res[worst] <= MAX_GRID_RESIDUAL * step:
            break
        alive[live[worst]] = False
    out[idx[~alive]] = True
    return out


def _complete_grid(grey8: NDArray, q: NDArray, ids: NDArray, board: Board, model, *,
                   rounds: int = 3) -> tuple[NDArray, NDArray, int]:
    """Add the corners of ``board`` that a partial detection (corners ``q`` (N, 2), mirror-image px,
    ``ids`` (N,), refined) misses: what a ChArUco board's undecoded markers leave out.

    Each missing corner within two squares of found ones (on the board) is predicted from its (up to)
    12 nearest found corners: their rays (``model``) on the tangent plane of the found corners' mean
    ray, a homography from the board fitted to them, and the predicted point back through the model.
    It is refined to the saddle point of the mirror image (coarse to fine, as the detectors' corners)
    and kept if it moved at most :data:`COMPLETE_MAX_MOVE` grid steps, is confirmed by a second
    refinement (0.3 px) and is not on a found corner. A rough model costs only the prediction's
    accuracy, which the local homography keeps within a few hundredths of a square. Up to ``rounds``
    rounds, each predicting from the corners the last one added.

    Returns
    -------
    (q (M, 2), ids (M,), added): the corners in ``board.object_points()`` order of ids, and how many
    were added.
    """
    obj = board.object_points()[:, :2] / board.square
    n_all = len(obj)
    q, ids = np.asarray(q, np.float64), np.asarray(ids, int)
    added = 0
    floor = None
    for _ in range(rounds):
        missing = np.setdiff1d(np.arange(n_all), ids)
        if model is None or not len(missing) or len(ids) < 6:
            break
        plane = _tangent_plane(model, q)
        if plane is None:
            break
        t, R, ok = plane
        G = obj[ids[ok]]
        d2 = np.sum((obj[missing][:, None] - G[None]) ** 2, axis=-1)
        near = np.argsort(d2, axis=1, kind="stable")[:, :min(12, len(G))]
        pred = np.full((len(missing), 2), np.nan)
        for j in np.flatnonzero(d2.min(axis=1) <= 4.0 + 1e-9):
            nb = near[j]
            if np.ptp(G[nb, 0]) < 1 or np.ptp(G[nb, 1]) < 1:
                continue  # collinear on the board: no homography
            H, _ = cv2.findHomography(G[nb], t[nb], 0)
            if H is not None:
                pred[j] = cv2.perspectiveTransform(obj[missing[j]][None, None], H)[0, 0]
        sel = np.isfinite(pred).all(axis=1)
        if not sel.any():
            break
        qp = pixel_from_direction(model, np.c_[pred[sel], np.ones(int(sel.sum()))] @ R.T)
        new_ids = missing[sel]
        inside = np.isfinite(qp).all(axis=1)
        qp, new_ids = qp[inside], new_ids[inside]
        if not len(new_ids):
            break
        # grid steps at the predicted corners, measured among all corners
        allq, allids = np.concatenate([q, qp]), np.concatenate([ids, new_ids])
        step = _neighbour_spacing(allq, allids, board)[len(ids):]
        sigma = float(np.clip(0.06 * np.median(step), 0.9, 2.5))
        reach = float(COMPLETE_MAX_MOVE * np.median(step))
        if floor is None:  # what a corner of this board is: a fraction of its found corners' saddles
            _, found_ok, found_s = _saddle_refine(grey8, q, sigma, max_move=0.3, return_strength=True)
            floor = MIN_SADDLE_STRENGTH * float(np.median(found_s[found_ok])) if found_ok.any() else 0.0
        fine, ok_f = _saddle_refine(grey8, qp, sigma, max_move=min(1.5, reach), return_ok=True, min_strength=floor)
        if not ok_f.all():  # started outside the small sigma's basin: coarse to fine
            bad = np.flatnonzero(~ok_f)
            coarse, ok_c = _saddle_refine(grey8, qp[bad], 2.5 * sigma, max_move=reach, return_ok=True)
            again, ok_a = _saddle_refine(grey8, coarse, sigma, return_ok=True, min_strength=floor)
            fine[bad], ok_f[bad] = again, ok_c & ok_a
        _, ok_2 = _saddle_refine(grey8, fine, sigma, max_move=0.3, return_ok=True, min_strength=floor)
        good = ok_f & ok_2 & (np.linalg.norm(fine - qp, axis=1) <= COMPLETE_MAX_MOVE * step)
        good &= _clear_of_rim(model, fine, new_ids, board, good)
        if good.any():  # not on a corner already found (two predictions can share none: one per id)
            dist = np.linalg.norm(fine[good][:, None] - q[None], axis=-1).min(axis=1)
            good[np.flatnonzero(good)[dist < 0.5 * step[good]]] = False
        if not good.any():
            break
        q, ids = np.concatenate([q, fine[good]]), np.concatenate([ids, new_ids[good]])
        added += int(good.sum())
    order = np.argsort(ids, kind="stable")
    return q[order], ids[order], added


# ---------------------------------------------------------------------------------------------
# detectors on one (raw or perspective) image
# ---------------------------------------------------------------------------------------------
#: ``findChessboardCornersSB`` flags: exhaustive, without ``CALIB_CB_ACCURACY``, whose upsampling
#: makes it 3 to 5 times slower (4.6 s instead of 1.2 s on the first views of 15 images at 1024x768)
#: and finds no more boards; the corners are refined in the mirror image anyway.
SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE


def _find_checkerboard(img8: NDArray, board: Checkerboard, *, sb: bool = True, classic: bool = True,
                       refine: bool = True, classic_first: bool = False):
    """(cols rows, 2) corners in OpenCV's order, or None. Tries the sector-based detector
    (:data:`SB_FLAGS`, robust to blur), then the classic one with an adaptive threshold and a fast pre-check
    (``classic_first``: the other way round; in a perspective view the classic detector is 5 to 15
    times faster and finds as many boards, and the corners are refined in the mirror image anyway)."""
    size = board.pattern_size
    for which in (("classic", "sb") if classic_first else ("sb", "classic")):
        if which == "sb" and sb:
            cv2.setRNGSeed(0)  # the SB detector samples with OpenCV's global RNG: same image, same result
            ok, c = cv2.findChessboardCornersSB(img8, size, SB_FLAGS)
            if ok and c is not None and len(c) == board.cols * board.rows:
                return c.reshape(-1, 2).astype(np.float64), "sb"
        if which == "classic" and classic:
            ok, c = cv2.findChessboardCorners(img8, size, cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
                                              | cv2.CALIB_CB_FAST_CHECK)
            if ok and c is not None and len(c) == board.cols * board.rows:
                c = c.reshape(-1, 2).astype(np.float64)
                if refine:
                    c = _subpix(img8, c, _classic_window(c, board))
                return c, "classic"
    return None, ""


def _find_checkerboard_sb(img8: NDArray, board: Checkerboard, *,
                          exhaustive: bool = True) -> tuple[NDArray | None, tuple[int, int] | None]:
    """The sector-based detector (:data:`SB_FLAGS`; without ``CALIB_CB_EXHAUSTIVE`` unless
    ``exhaustive``: a third of the cost where it fails), allowed to find a grid larger than the board:
    ((cols rows, 2) corners in OpenCV's order, None) when it finds the board, (None, (cols, rows) of
    the grid) when it finds a larger one -- another board than the one given, which no other search
    would find either -- and (None, None) when it finds nothing."""
    cv2.setRNGSeed(0)  # the SB detector samples with OpenCV's global RNG: same image, same result
    flags = (SB_FLAGS if exhaustive else SB_FLAGS & ~cv2.CALIB_CB_EXHAUSTIVE) | cv2.CALIB_CB_LARGER
    ok, c, meta = cv2.findChessboardCornersSBWithMeta(img8, board.pattern_size, flags)
    if not ok or c is None:
        return None, None
    n = board.cols * board.rows
    if meta is not None and meta.size > n:
        rows, cols = meta.shape[:2]
        return None, (int(cols), int(rows))
    if len(c) != n:
        return None, None
    return c.reshape(-1, 2).astype(np.float64), None


def _classic_window(c: NDArray, board: Checkerboard) -> int:
    """``cornerSubPix`` half window (px) for the classic detector's corners (N, 2): 40 % of the
    smallest grid step, 2..11 px."""
    grid = c.reshape(board.rows, board.cols, 2)
    sp = min(np.linalg.norm(np.diff(grid, axis=0), axis=-1).min(), np.linalg.norm(np.diff(grid, axis=1), axis=-1).min())
    return int(np.clip(sp * 0.4, 2, 11))


#: Shorter image side (px) from which :func:`detect_board` first looks for a checkerboard in the
#: raw image at half resolution (the classic detector, a few tens of ms on a megapixel image).
#: A board in a smaller image has squares too small at half size (on the 800 px synthetic set
#: half the boards are lost), and there the perspective views are cheap anyway.
RAW_HALF_MIN_SIDE = 900


def _find_checkerboard_scaled(img8: NDArray, board: Checkerboard, scale: int, refine: bool = True):
    """The classic detector on the image reduced ``scale`` times (area averaging): (cols rows, 2)
    corners in full-resolution pixels and OpenCV's order, or None. With ``refine``, refined with
    ``cornerSubPix`` at the reduced size, then at full resolution."""
    h, w = img8.shape
    small = cv2.resize(img8, (w // scale, h // scale), interpolation=cv2.INTER_AREA)
    c, _ = _find_checkerboard(small, board, sb=False, refine=refine)
    if c is None:
        return None
    # pixel centres: reduced pixel x averages full pixels scale x .. scale x + scale - 1
    c = c * scale + (scale - 1) / 2.0
    if refine:
        c = _subpix(img8, c, _classic_window(c, board))
    return c


def _charuco_detector(board: CharucoBoard, thorough: bool = True):
    """OpenCV's ChArUco detector with full error correction and the markers' refinement on the
    board (``tryRefineMarkers``). ``thorough``: tuned for views unwarped from a mirror image, with
    larger adaptive-threshold windows and smaller markers allowed (on the synthetic 640-px sets this
    finds about 15 % more boards than the defaults, at four times the cost: 0.28 s instead of 0.07 s
    on a 1280 px image); otherwise OpenCV's default thresholds (on the 1280 px ChArUco set of
    ``bench/calibrate_e2e.py`` it gives at least 6 corners in 17 of 20 images, the thorough one in 17)."""
    params = cv2.aruco.DetectorParameters()
    params.errorCorrectionRate = 1.0
    if thorough:
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.adaptiveThreshWinSizeMax = 53
        params.adaptiveThreshWinSizeStep = 6
        params.minMarkerPerimeterRate = 0.01
    cparams = cv2.aruco.CharucoParameters()
    cparams.tryRefineMarkers = True
    return cv2.aruco.CharucoDetector(board.cv_board(), cparams, params)


def _find_charuco(img8: NDArray, board: CharucoBoard, thorough: bool = True):
    """(corners (N, 2), ids (N,), markers) found by OpenCV's ChArUco detector (:func:`_charuco_detector`)
    on a normal-parity image; ``markers`` is (centres (M, 2), ids (M,)) of the ArUco markers it decoded."""
    cc, ci, mc, mi = _charuco_detector(board, thorough).detectBoard(img8)
    if mi is None or len(mi) == 0:
        markers = (np.zeros((0, 2)), np.zeros(0, int))
    else:
        markers = (np.array([np.asarray(m, np.float64).reshape(-1, 2).mean(axis=0) for m in mc]).reshape(-1, 2),
                   np.asarray(mi).reshape(-1).astype(int))
    if ci is None or len(ci) == 0:
        return np.zeros((0, 2)), np.zeros(0, int), markers
    return cc.reshape(-1, 2).astype(np.float64), ci.reshape(-1).astype(int), markers


#: ``findChessboardCornersSB`` flags tried, in order, for a ChArUco board's chessboard (fallback).
#: (``CALIB_CB_MARKER`` found none the two before had not, on 40 views of the sweep's ChArUco cameras.)
#: Without ``CALIB_CB_ACCURACY``, as :data:`SB_FLAGS`: on the 213 views of 10 sweep cameras the
#: fallback searched, its upsampling found the chessboard in 18 of them in 133 s, without it 24 in
#: 72 s; the corners are refined in the mirror image anyway.
_CHARUCO_SB_FLAGS = (cv2.CALIB_CB_EXHAUSTIVE, cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_NORMALIZE_IMAGE)


def _charuco_grid(board: CharucoBoard) -> Checkerboard:
    """The chessboard of a ChArUco board as a :class:`Checkerboard` of (squares_x-1) x (squares_y-1)
    inner corners: its object points (row by row, x fastest) are exactly ``board.object_points()``,
    whose ids are 0..N-1 in that order."""
    return Checkerboard(board.squares_x - 1, board.squares_y - 1, board.square)


def _find_charuco_chessboard(img8: NDArray, board: CharucoBoard, *, classic: bool = True, sb: int = 2,
                             refine: bool = True) -> NDArray | None:
    """All (squares_x-1)(squares_y-1) chessboard corners of a ChArUco board, in OpenCV's
    checkerboard order (rows of ``squares_x - 1``), found without its markers, or None: the
    sector-based detector with the first ``sb`` of :data:`_CHARUCO_SB_FLAGS`, then the classic one
    (``classic``)."""
    grid = _charuco_grid(board)
    n = grid.cols * grid.rows
    for flags in _CHARUCO_SB_FLAGS[:sb]:
        # CALIB_CB_LARGER: a grid larger than the board's (a phantom row of X-like junctions
        # between the edge markers and the margin) means the corners cannot be trusted
        cv2.setRNGSeed(0)  # the SB detector samples with OpenCV's global RNG: same image, same result
        ok, c, meta = cv2.findChessboardCornersSBWithMeta(img8, grid.pattern_size, flags | cv2.CALIB_CB_LARGER)
        if ok and c is not None and len(c) == n and (meta is None or meta.size == n):
            return c.reshape(-1, 2).astype(np.float64)
    if classic:
        c, _ = _find_checkerboard(img8, grid, sb=False, refine=refine)
        return c
    return None


@functools.lru_cache(maxsize=16)
def _marker_square_corners(board: CharucoBoard) -> dict[int, NDArray]:
    """Marker id -> ids of the chessboard corners of the square holding it (1, 2 or 4 of them)."""
    cb = board.cv_board()
    sx, sy = board.squares_x, board.squares_y
    out = {}
    for m, pts in zip(np.asarray(cb.getIds()).ravel(), cb.getObjPoints()):
        centre = np.asarray(pts, np.float64).reshape(-1, 3)[:, :2].mean(axis=0)
        i, j = (int(v) for v in np.floor(centre / board.square))  # square column, row
        ids = [(b - 1) * (sx - 1) + (a - 1) for a in (i, i + 1) for b in (j, j + 1)
               if 1 <= a <= sx - 1 and 1 <= b <= sy - 1]
        out[int(m)] = np.array(ids, int)
    return out


def _orient_charuco_chessboard(q: NDArray, board: CharucoBoard, markers: tuple[NDArray, NDArray]):
    """Ids for a ChArUco board's chessboard corners ``q`` (N, 2, mirror-image px) given in the
    checkerboard order of :func:`_orient_checkerboard` (proper handedness, true order up to a turn
    of the board by 180 degrees, or by 90 for a square grid).

    The turns are told apart by the decoded ArUco ``markers`` (centres (M, 2) in mirror-image px,
    ids (M,)): each votes for the turns that put the centre of its square (the mean of the square's
    chessboard corners) within 0.8 of a square of it. Returns (q, ids, fixed): ``fixed`` is whether
    markers decided the turn (a clear majority); otherwise ids are the checkerboard order as given.
    """
    grid = _charuco_grid(board)
    rows, cols = grid.rows, grid.cols
    base = np.arange(rows * cols).reshape(rows, cols)
    turns = [base, base[::-1, ::-1]]
    if rows == cols:
        turns += [np.rot90(base, 1), np.rot90(base, 3)]
    centres, mids = markers
    squares = _marker_square_corners(board)
    keep = np.array([int(m) in squares for m in mids], bool) if len(mids) else np.zeros(0, bool)
    centres, mids = centres[keep], mids[keep]
    if not len(mids):
        return q, base.ravel().copy(), False
    spacing = float(np.median(_neighbour_spacing(q, base.ravel(), grid)))
    votes = []
    for t in turns:
        pos = np.empty_like(q)
        pos[t.ravel()] = q  # the corner at grid place k gets id t[k]
        expected = np.array([pos[squares[int(m)]].mean(axis=0) for m in mids])
        votes.append(int(np.sum(np.linalg.norm(expected - centres, axis=1) < 0.8 * spacing)))
    k = int(np.argmax(votes))
    others = max(v for i, v in enumerate(votes) if i != k)
    if votes[k] == 0 or votes[k] <= others or 2 * votes[k] < len(mids):
        return q, base.ravel().copy(), False
    ids = turns[k].ravel().copy()
    order = np.argsort(ids)
    return q[order], ids[order], True


def _other_dictionary_markers(img8: NDArray, board: CharucoBoard) -> bool:
    """Whether at least two markers of another dictionary are decoded in ``img8`` (normal parity):
    then the chessboard seen is another ChArUco board, not ``board``."""
    for name in _OTHER_DICTIONARIES:
        if name == board.dictionary:
            continue
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)))
        _, mi, _ = det.detectMarkers(img8)
        if mi is not None and len(mi) >= 2:
            return True
    return False


def _charuco_fallback_detection(q: NDArray, board: CharucoBoard, markers, *, file: str, method: str,
                                image8: NDArray | None = None) -> Detection | None:
    """A :class:`Detection` of a ChArUco board from its chessboard corners alone (see
    :func:`detect_board`); None when no marker of the board decides the orientation and
    ``image8`` (normal parity) shows markers of another dictionary."""
    q, ids, fixed = _orient_charuco_chessboard(q, board, markers)
    if not fixed and image8 is not None and _other_dictionary_markers(image8, board):
        return None
    if fixed:
        reason = "ChArUco corners found as a chessboard; its orientation fixed by the decoded markers"
    else:
        turn = "90 or 180" if board.squares_x == board.squares_y else "180"
        reason = (f"ChArUco corners found as a chessboard without decodable markers: the ids may be those of "
                  f"the board turned by {turn} degrees (harmless for a single camera)")
    return Detection(file=file, found=True, corners_px=q, ids=ids, method=method, reason=reason)
