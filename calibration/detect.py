"""Board detection in catadioptric mirror images (``panocal.calibration.detect``).

A mirror image is mirror-reversed (odd parity, docs/maths.md §2) and strongly warped, so OpenCV's detectors
find a checkerboard in only part of the views and ChArUco markers only on the flipped image.
:func:`detect_board` therefore looks in

* the **raw image**: ChArUco with ``cv2.aruco.CharucoDetector`` on the horizontally flipped image,
  mapped back (``x -> width - 1 - x``); checkerboards with ``findChessboardCornersSB`` and
  ``findChessboardCorners`` (after the views, because the latter can take seconds to fail);
* **perspective views** unwarped with the current camera model (given, or :func:`rough_model` of
  the :func:`estimate_mirror_circle`): candidate regions are clusters of saddle points (the
  X-junctions of a chessboard pattern) inside the mirror, the most grid-like first, and each gets a
  view (:class:`~panocal.panorama.Unwarper`, ``PanoramaSpec(projection="perspective")``) centred
  on it, wide enough to cover it, at a scale that makes its squares about 28 px (within 1 to 4
  times the mirror image's own resolution there). A perspective view has the parity of a normal
  photo and near-straight lines, so OpenCV's detectors work well in it. A view that fails is
  retried wider and split into sub-clusters; with no candidate at all a fixed tiling of views
  around the mirror is tried.

Corners found in a view are mapped back to mirror-image pixels through the view's rays and the
model (what :meth:`~panocal.panorama.Unwarper.pixel_from_pano` does, with the directions pushed
far outside the mirror so that models in relative units work). The mapping is exact for the model
the view was made with, so a rough model costs no accuracy. Finally every corner is refined in the
mirror image itself, by default to the saddle point of the image smoothed at about 1 px
(``corner_refine="saddle"``), which on the synthetic sets halves the error of the detectors'
corners and of ``cv2.cornerSubPix`` (see :func:`detect_board`). A corner counts only where the
image has a saddle as strong as a corner's, clear of the rim; a detector's corner that is off (a
pixel or two on small squares, a ChArUco corner next to a marker not decoded) is predicted from its
confirmed neighbours and refined from there (:func:`_complete_grid`).

The searches that fail are bounded: the cheap detectors first, the sector-based one on few views,
and a board of another size than the one given ends the search at once, with a reason naming it.

Corner order (``Detection.ids``)
    ChArUco: OpenCV's ChArUco ids, which index :meth:`CharucoBoard.object_points`.
    Checkerboard: indices into :meth:`Checkerboard.object_points` (row by row, x fastest), in an
    order that is a *proper* symmetry of the grid: the board's x axis (along a row) and y axis
    (down a column) appear with the handedness the printed face has in the image. In pixel
    coordinates (x right, y down) the cross product of a step along a row and a step down a column
    is negative in the mirror image (positive in a perspective view), as for the true order; the
    order is never mirrored. What cannot be told apart on a plain checkerboard is the 180-degree
    turn of the board (and, for a square grid, the 90-degree turns), which the pose absorbs.

Where the stages live: this module has the entry points (:func:`detect_board`, :func:`detect_all`,
:class:`DetectionCache`) and re-exports the public names of the stages it runs, so that
``from panocal.calibration.detect import ...`` stays the one import: the mirror circle and the rough
model in :mod:`panocal.calibration.circle`, candidate regions and perspective views in
:mod:`panocal.calibration.views`, corner order, refinement and the detectors on one image (ChArUco
too) in :mod:`panocal.calibration.corners`, image helpers and threads in
:mod:`panocal.calibration.detect_base`.

Pixels are ``(x, y)`` with (0, 0) at the centre of the top-left pixel (docs/conventions.md).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from panocal.calibration.boards import Board, CharucoBoard, Checkerboard
from panocal.calibration.circle import MirrorCircle, estimate_mirror_circle, rough_model
from panocal.calibration.corners import (CORNER_REFINE, MAX_IRREGULARITY, RAW_HALF_MIN_SIDE,
                                         _charuco_fallback_detection, _charuco_grid, _charuco_saddles,
                                         _clear_of_rim, _complete_grid, _drop_unconfirmed, _find_charuco,
                                         _find_charuco_chessboard, _find_checkerboard, _find_checkerboard_sb,
                                         _find_checkerboard_scaled, _grid_irregularity, _grid_outliers,
                                         _neighbour_spacing, _orient_checkerboard, _refine_corners,
                                         _saddle_refine_corners)
from panocal.calibration.detect_base import _grey, _grey8, _in_order, _load, _single_or_many, detection_jobs
from panocal.calibration.result import Detection
from panocal.calibration.views import (ViewCandidate, _candidates, _grid_step, _pixel_from_view, _saddle_points,
                                       _seen_checkerboard_size, _seen_markers, _tiling, _view_unwarper,
                                       find_candidate_views)
from panocal.errors import ParameterError

__all__ = [
    "MirrorCircle",
    "estimate_mirror_circle",
    "rough_model",
    "detect_board",
    "detect_all",
    "DetectionCache",
    "detection_jobs",
    "find_candidate_views",
    "ViewCandidate",
]


# ---------------------------------------------------------------------------------------------
# what one detection pass learns for the next
# ---------------------------------------------------------------------------------------------
class DetectionCache:
    """What :func:`detect_board` learnt about one image that does not depend on the camera model.

    The first detection pass (with the rough model of the mirror circle) and the re-detection
    (with the fitted model) look at the same image; the uint8 grey image, its saddle points, what
    the raw-image detectors found -- or that they found nothing -- and the board sizes visible in
    it are the same both times, and are computed once. The perspective views depend on the model
    and are made again. A cache belongs to one image (and is used by one thread at a time): given
    another image it raises :class:`~panocal.errors.ParameterError`. Results are the same with and
    without a cache.

    Attributes
    ----------
    g8 : (H, W) uint8 grey image, or None before the first use.
    hits : how many results were taken from the cache instead of computed.
    """

    def __init__(self) -> None:
        self._key: tuple | None = None
        self.g8: NDArray | None = None
        self._memo: dict = {}
        self.hits = 0

    @staticmethod
    def _fingerprint(img: NDArray) -> tuple:
        """Shape, type and a hash of every 7th row (a fraction of a ms on a megapixel image)."""
        return img.shape, img.dtype.str, hashlib.blake2b(np.ascontiguousarray(img[::7]).data,
                                                         digest_size=16).digest()

    def prepare(self, img: NDArray, name: str = "image") -> tuple[NDArray, NDArray | None]:
        """(g8, grey) of the image: grey (float32) only when it was computed now and had to be (to
        make g8 of an image that is not uint8), else None."""
        key = self._fingerprint(img)
        if self._key is None:
            grey, self.g8 = _grey8(img, name, lazy=True)
            self._key = key
            return self.g8, grey
        if key != self._key:
            raise ParameterError(f"detect: this DetectionCache holds another image ({self._key[0]} px, "
                                 f"not the {img.shape} given); use one cache per image")
        self.hits += 1
        return self.g8, None

    def memo(self, key, compute: Callable[[], object]):
        """``compute()``, once per key; arrays come back as copies (callers change them in place)."""
        if key in self._memo:
            self.hits += 1
        else:
            self._memo[key] = compute()
        return _copied(self._memo[key])


def _copied(v):
    if isinstance(v, np.ndarray):
        return v.copy()
    if isinstance(v, tuple):
        return tuple(_copied(x) for x in v)
    return v



# ---------------------------------------------------------------------------------------------
# 3. detect_board
# ---------------------------------------------------------------------------------------------
def _charuco_min_corners(board: CharucoBoard) -> int:
    return min(6, (board.squares_x - 1) * (board.squares_y - 1))


#: Width (px) from which a perspective view is searched at half its resolution by the classic
#: checkerboard detector (:func:`_search_views`).
CLASSIC_HALF_MIN_WIDTH = 400


def _search_views(g8: NDArray, board: Board, model, cands: list[ViewCandidate], *, corner_refine: str,
                  widen: bool, best: Detection | None, file: str, shown: list[NDArray],
                  raw_markers: tuple[NDArray, NDArray] | None = None, whole_grid: bool = True,
                  sb_views: int | None = None):
    """Look for the board in the perspective views ``cands`` (:func:`_checkerboard_views`,
    :func:`_charuco_views`). Returns (best detection, views tried, the (cols, rows) of a larger
    checkerboard seen instead of the board, or None); the first views are appended to ``shown``
    (for the diagnostics)."""
    if isinstance(board, Checkerboard):
        return _checkerboard_views(g8, board, model, cands, corner_refine=corner_refine, widen=widen, file=file,
                                   shown=shown, sb_views=sb_views)
    most = WHOLE_GRID_VIEWS if sb_views is None else min(sb_views, WHOLE_GRID_VIEWS)
    best, tried = _charuco_views(g8, board, model, cands, corner_refine=corner_refine, widen=widen, best=best,
                                 file=file, shown=shown, raw_markers=raw_markers, whole_grid=whole_grid,
                                 whole_grid_views=most)
    return best, tried, None


def _checkerboard_views(g8: NDArray, board: Checkerboard, model, cands: list[ViewCandidate], *,
                        corner_refine: str, widen: bool, file: str, shown: list[NDArray],
                        sb_views: int | None = None):
    """The checkerboard in the perspective views ``cands``: (detection or None, views tried, the
    (cols, rows) of a larger checkerboard seen, or None).

    Every view with the classic detector first (:func:`_classic_in_view`: half resolution, fast),
    the best three retried wider and as views of sub-clusters when it fails. The best view gets the
    classic detector again at 3/4 resolution, then the sector-based detector (robust to blur, ten
    times slower), as soon as the classic one fails there; the other views it failed in get the
    sector-based detector once none gave the board. That may find a grid larger than the board:
    then the board in view is another one (a 9x6 board given as 7x5), no detector could find the
    board given, and the search stops. ``sb_views``: most views the
    sector-based detector looks at (None: all those the classic one failed in)."""
    h, w = g8.shape
    tried = 0
    failed: list[ViewCandidate] = []  # views the classic detector failed in, not yet seen by the SB one

    def sb(cand: ViewCandidate, exhaustive: bool = True):
        U = _view_unwarper(model, cand, (w, h))
        view = U(g8)
        if len(shown) < 3:
            shown.append(view)
        c, larger = _find_checkerboard_sb(view, board, exhaustive=exhaustive)
        if c is None:
            return None, larger
        c, ids = _orient_checkerboard(c, board, parity=+1)
        q = _pixel_from_view(U, c)
        if not np.isfinite(q).all():
            return None, None
        return _kept_corners(g8, q, ids, board, model, corner_refine, file=file, method="perspective"), None

    # the best (most grid-like) candidates get a retry with a wider view and with sub-clusters
    queue = [(c, widen and c.n_points > 0 and i < 3, i == 0) for i, c in enumerate(cands)]
    while queue:
        cand, can_widen, first = queue.pop(0)
        tried += 1
        det = _classic_in_view(g8, board, model, cand, corner_refine=corner_refine, file=file)
        if det is not None:
            return det, tried, None
        if first:
            # the classic detector at 3/4 of the view's resolution finds half the boards it missed
            # at half (in 20 to 140 ms), the sector-based one the rest (0.15 to 0.4 s)
            det = _classic_in_view(g8, board, model, cand, corner_refine=corner_refine, file=file, scale=0.75)
            if det is not None:
                return det, tried, None
            det, larger = sb(cand)
            if det is not None or larger is not None:
                return det, tried, larger
        else:
            failed.append(cand)
        if can_widen:  # the saddle cluster may have covered only part of the board, or chained
            # into the clutter next to it
            queue[0:0] = [(cand.widened(1.7, 1400), False, False)] + [(sc, False, False) for sc in cand.split(model)]
    n_sb = int(bool(cands))
    for cand in failed:
        if sb_views is not None and n_sb >= sb_views:
            break
        n_sb += 1
        # without the exhaustive search: as many boards in the other views of the synthetic sets
        # (26 of 30 views at 640x480, 28 of 28), a third of the cost where it fails (0.1 s, not 0.4)
        det, larger = sb(cand, exhaustive=False)
        if det is not None or larger is not None:
            return det, tried, larger
    return None, tried, None


def _classic_in_view(g8: NDArray, board: Checkerboard, model, cand: ViewCandidate, *, corner_refine: str,
                     file: str, scale: float = 0.5) -> Detection | None:
    """The classic checkerboard detector in the view ``cand``, at ``scale`` times its resolution
    (half by default: squares of ~14 px, which it finds as often as at 28 px, three times as fast,
    and the view costs a quarter; views narrower than :data:`CLASSIC_HALF_MIN_WIDTH` at full
    resolution); its corners checked in the mirror image (:func:`_confirmed_grid`)."""
    h, w = g8.shape
    U = _view_unwarper(model, cand.scaled(scale) if cand.width >= CLASSIC_HALF_MIN_WIDTH else cand, (w, h))
    c, _ = _find_checkerboard(U(g8), board, refine=corner_refine != "none", sb=False)
    if c is None:
        return None
    c, ids = _orient_checkerboard(c, board, parity=+1)
    q = _confirmed_grid(g8, _pixel_from_view(U, c), ids, board, model, corner_refine)
    return None if q is None else Detection(file=file, found=True, corners_px=q, ids=ids, method="perspective")


def _confirmed_grid(g8: NDArray, q: NDArray, ids: NDArray, board: Checkerboard, model,
                    corner_refine: str) -> NDArray | None:
    """A checkerboard detector's corners ``q`` (cols rows, 2, mirror-image px, ids ``ids`` =
    0..N-1) refined, each confirmed as a saddle point of the mirror image; None if they cannot be.

    The classic detector puts corners of a board with small squares 1.5 to 2.5 px off (1 to 6 of the
    77 corners of the 7x11 boards, 4-6 px squares, of the 640x480 JPEG set of
    ``bench/calibrate_e2e.py``), too far for the refinement to reach: those are predicted again from
    their confirmed neighbours and refined from there (:func:`_complete_grid`), and the detection is
    kept when every corner is confirmed."""
    if not np.isfinite(q).all():
        return None
    refined, ok = _saddle_refine_corners(g8, q, ids, board)
    ok &= _clear_of_rim(model, refined, ids, board, ok)
    if not ok.all():
        refined, got, _ = _complete_grid(g8, refined[ok], ids[ok], board, model)
        if len(got) != len(ids):
            return None
    return refined if corner_refine == "saddle" else _refine_corners(g8, q, ids, board, corner_refine)


#: Least fraction of a sector-based or full-resolution raw detection's corners that must be
#: confirmed (:func:`_kept_corners`) for the detection to be kept.
MIN_CONFIRMED = 0.9


def _kept_corners(g8: NDArray, q: NDArray, ids: NDArray, board: Checkerboard, model, corner_refine: str, *,
                  file: str, method: str) -> Detection | None:
    """The detection of a detector whose result has no other check (the sector-based one in a view,
    the detectors on the raw image at full resolution): its corners confirmed and completed as by
    :func:`_confirmed_grid`; a corner that is neither is dropped, said in the reason (one corner
    24 px off, on the rim side of a board bent by a 190-degree fisheye, from the raw image's SB
    detector), and the detection is None when more than a tenth would be (:data:`MIN_CONFIRMED`).
    With ``corner_refine`` other than ``"saddle"`` the corners are refined as they are."""
    if not np.isfinite(q).all():
        return None
    if corner_refine != "saddle":
        return Detection(file=file, found=True, corners_px=_refine_corners(g8, q, ids, board, corner_refine),
                         ids=ids, method=method)
    refined, ok = _saddle_refine_corners(g8, q, ids, board)
    ok &= _clear_of_rim(model, refined, ids, board, ok)
    if ok.all():
        return Detection(file=file, found=True, corners_px=refined, ids=ids, method=method)
    got_q, got_ids, _ = _complete_grid(g8, refined[ok], ids[ok], board, model)
    if len(got_ids) == len(ids):
        return Detection(file=file, found=True, corners_px=got_q, ids=got_ids, method=method)
    if len(got_ids) < MIN_CONFIRMED * len(ids):
        return None
    return Detection(file=file, found=True, corners_px=got_q, ids=got_ids, method=method,
                     reason=f"{len(ids) - len(got_ids)} corner(s) dropped: not confirmed as a saddle point")


#: ChArUco: most perspective views per image searched for the board's whole chessboard (where its
#: markers are too small to decode; 0.3 to 10 s a view where it fails). On the sweep's ChArUco
#: cameras the first view or its widened retry gave every chessboard found in a view.
WHOLE_GRID_VIEWS = 2
#: The largest width (px) of a cluster's view searched for the whole chessboard.
WHOLE_GRID_MAX_WIDTH = 1000
#: ChArUco: once a board is found, the views in a row that add no corner to it before the search
#: stops (None: every candidate view). A board cut by the frame or the rim never has every corner,
#: and its image searched every view for them: the first pass on sweep camera 12193 (a 184-degree
#: fisheye, four of eight views partial) unwarped 79 views in 1.95 s, now 13 in 1.02 s, with the same
#: corners. On the 30 ChArUco cameras of sweep 12000 that both tools calibrate, every camera keeps
#: its views and corners (with 1, camera 12192 loses a corner).
STALL_VIEWS: int | None = 2


def _charuco_views(g8: NDArray, board: CharucoBoard, model, cands: list[ViewCandidate], *, corner_refine: str,
                   widen: bool, best: Detection | None, file: str, shown: list[NDArray],
                   raw_markers: tuple[NDArray, NDArray] | None, whole_grid: bool,
                   whole_grid_views: int = WHOLE_GRID_VIEWS):
    """The ChArUco board in the perspective views ``cands``: (best detection, views tried).

    Each view's corners (cheap detector first, :func:`_charuco_cheap_first`) are joined to what the
    raw image and the views before gave (:func:`_union`), and the corners their undecoded markers
    leave out are predicted and confirmed in the mirror image (:func:`_completed`). Only when the
    markers give too few corners (too small to decode) is the view's chessboard looked for as a
    plain checkerboard (:func:`_find_charuco_chessboard`, seconds per view) and, found whole,
    oriented by the markers decoded in the view and ``raw_markers`` (mirror-image px, from the
    flipped raw image)."""
    n_all = board.object_points().shape[0]
    min_corners = _charuco_min_corners(board)
    h, w = g8.shape
    tried = 0
    n_whole = 0  # views searched for the whole chessboard
    queue = [(c, widen and c.n_points > 0 and i < 3) for i, c in enumerate(cands)]
    stalled = 0  # views since the board was found that added no corner
    while queue:
        if STALL_VIEWS is not None and stalled >= STALL_VIEWS:
            break
        cand, can_widen = queue.pop(0)
        tried += 1
        before = best.n_corners if best is not None and best.found else None
        U = _view_unwarper(model, cand, (w, h))
        view = U(g8)
        if len(shown) < 3:
            shown.append(view)
        c, ids, vmarks = _charuco_cheap_first(view, board)
        q = _pixel_from_view(U, c) if len(ids) else c
        ok = np.isfinite(q).all(axis=1)
        q, ids = q[ok], ids[ok]
        if len(ids):
            q, ids = _charuco_refined(g8, q, ids, board, model, corner_refine)
            best = _completed(g8, _union(best, Detection(file=file, found=False, corners_px=q, ids=ids,
                                                         method="perspective")), board, model, corner_refine,
                              min_corners)
            if best.n_corners == n_all:
                break
        if before is not None:
            stalled = stalled + 1 if best.n_corners <= before else 0
        # the markers decoded give too few corners (too small to read): the board's whole
        # chessboard, unless what the view shows of it already reaches the rim
        cut = len(ids) >= 3 and _reaches_rim(q, ids, board, model)
        if not (best is not None and best.found) and whole_grid and not cut and n_whole < whole_grid_views:
            n_whole += 1
            # a cluster's view at most WHOLE_GRID_MAX_WIDTH px wide (squares of 20 px and more, where
            # the sector-based detector is 2-4 times as fast as at 1400 px; at 2/3 of a 640 px view it
            # took a grid of marker corners for the board), a widened view (whose squares are
            # smaller) as it is
            scale = 1.0 if cand.dirs is None else min(1.0, WHOLE_GRID_MAX_WIDTH / cand.width)
            Uw = _view_unwarper(model, cand.scaled(scale), (w, h)) if scale < 1 else U
            # the second view (the first widened) with the first flags only: where the second
            # found the chessboard, the first flags did
            cc = _find_charuco_chessboard(Uw(g8) if Uw is not U else view, board, classic=False,
                                          sb=2 if n_whole == 1 else 1)
            if cc is None and n_whole == 1:  # the classic detector finds a few more, at full resolution
                Uw = U
                cc = _find_charuco_chessboard(view, board, sb=0, refine=corner_refine != "none")
            if cc is not None:
                cc, _ = _orient_checkerboard(cc, _charuco_grid(board), parity=+1)
                q = _pixel_from_view(Uw, cc)
                if np.isfinite(q).all():
                    marks = (_pixel_from_view(U, vmarks[0]) if len(vmarks[1]) else vmarks[0], vmarks[1])
                    if raw_markers is not None and len(raw_markers[1]):
                        marks = (np.concatenate([raw_markers[0], marks[0]]),
                                 np.concatenate([raw_markers[1], marks[1]]))
                    ok = np.isfinite(marks[0]).all(axis=1)
                    fb = _charuco_fallback_detection(q, board, (marks[0][ok], marks[1][ok]), file=file,
                                                     method="perspective-chessboard", image8=view)
                    if fb is not None and _grid_irregularity(model, fb.corners_px, fb.ids, board) > \
                            MAX_IRREGULARITY:
                        fb = None  # a grid of marker corners, not the board's chessboard
                    if fb is not None:
                        best = _refined_fallback(g8, fb, board, model, corner_refine, min_corners)
                        break
        if can_widen:
            queue[0:0] = [(cand.widened(1.7, 1400), False)] + ([] if len(ids) else
                                                               [(sc, False) for sc in cand.split(model)])
    return best, tried


def detect_board(image, board: Board, *, model=None, file: str = "", circle: MirrorCircle | None = None,
                 refine: bool = True, max_views: int = 6, tiling: bool = True,
                 corner_refine: str = "saddle", cache: DetectionCache | None = None,
                 sb_views: int | None = None, raw_scale: int = 2, diagnose: bool = True) -> Detection:
    """Find a calibration board in one mirror image.

    The order is chosen for speed and robustness, the cheap detectors first:

    1. ChArUco: the horizontally flipped raw image (OpenCV's default thresholds first, cheap); the
       corners next to markers it did not decode are predicted from their neighbours and kept where
       the image confirms them (:func:`_complete_grid`); if every corner is found, done.
       Checkerboard, in an image whose shorter side is at least :data:`RAW_HALF_MIN_SIDE` px: the
       raw image at half resolution, or at full resolution for a camera whose board squares are
       small (``raw_scale``; ``findChessboardCorners`` with adaptive threshold and fast check, a
       few ms to tens of ms); its corners are kept if, seen through the model, they lie on a
       plane's perspective image (:func:`_grid_irregularity`) and are confirmed as saddle points.
    2. Perspective views around candidate regions (clusters of saddle points), unwarped with
       ``model`` -- or with a :func:`rough_model` of ``circle``, or of the image's own
       :func:`estimate_mirror_circle` (a fisheye-like model for an image circle without a hole);
       in each, the classic detector first, the sector-based one where it fails (the best view at
       once). A view that fails is retried wider and as views of sub-clusters. A checkerboard
       larger than the board given, seen by the sector-based detector, ends the search: the board
       in view is another one. ChArUco: each view's corners joined to the ones before and
       completed; the board's whole chessboard is searched for only where the markers decoded give
       too few corners.
    3. The raw image at full resolution (checkerboard: ``findChessboardCornersSB``, then
       ``findChessboardCorners``, which can take seconds on a board it then fails to order, which
       is why it comes after the views; ChArUco: the whole chessboard, where the markers gave too
       few corners).
    4. A fixed tiling of views around the mirror (``tiling=True``), when no region looked like a
       board (no grid-like cluster of saddle points).

    With a ``cache`` (:class:`DetectionCache`, one per image) what does not depend on the model
    -- the grey image, its saddle points, the raw-image detectors' results and the board sizes
    seen -- is computed on the first call and reused by the next (the re-detection with a fitted
    model); the result is the same.

    Corners found in a view are mapped back to mirror-image pixels and refined there (see the
    module docstring).

    Parameters
    ----------
    image : (H, W[, C]) mirror image, uint8, uint16 or float (BGR if colour).
    board : :class:`~panocal.calibration.boards.Checkerboard` or
        :class:`~panocal.calibration.boards.CharucoBoard`.
    model : current camera model (mirror frame), or None.
    file : name of the image, copied to the result.
    circle : mirror circle to build a rough model from when ``model`` is None.
    refine : refine the corners to sub-pixel accuracy (False: the detectors' corners as they are).
    max_views : most candidate views tried (the best three get two retries each, a wider view and
        views of sub-clusters).
    tiling : try the fixed tiling of views when there is no candidate region.
    corner_refine : the final refinement in the mirror image: ``"saddle"`` (default; the saddle point
        of the image smoothed at about 1 px), ``"subpix"`` (``cv2.cornerSubPix``, small window) or
        ``"none"``. On the synthetic sets of ``bench/detect.py`` the detectors' corners mapped back
        have a median error of 0.05 px (checkerboard) and 0.13 px (ChArUco); ``"subpix"`` makes that
        0.10 and 0.17 px, ``"saddle"`` 0.045 and 0.05 px (p95 0.10 and 0.14 px).
    cache : what an earlier call on the same image learnt (see above), filled by this call.
    sb_views : checkerboard: most perspective views the sector-based detector looks at (about 0.1
        to 0.4 s each where it fails; None: every view the classic detector failed in); ChArUco:
        most views searched for the board's whole chessboard (at most :data:`WHOLE_GRID_VIEWS`). The
        re-detection with a fitted model, whose views the classic detector finds a board in when
        any does, uses 1 (on 5 ChArUco sweep cameras: 90 s of re-detection instead of 195 s).
    diagnose : when the board is not found, say in the reason what is visible instead (the board
        sizes and markers the detectors see in the raw image and the first views: up to 0.2 s).
        The re-detection, whose failures keep the first pass's reason, does without.
    raw_scale : checkerboard, in an image of at least :data:`RAW_HALF_MIN_SIDE` px: the first look
        at the raw image at half resolution (2) or at full resolution (1). :func:`detect_all`
        chooses it from the board's squares in the first image (:func:`raw_scale_for`).

    Returns
    -------
    Detection
        ``corners_px`` (N, 2) mirror-image px, ``ids`` (N,) indices into
        ``board.object_points()`` (order: see the module docstring), ``method`` ``"raw"``,
        ``"raw-flipped"`` or ``"perspective"``. A checkerboard is found only with all its corners
        (but those a detector misplaced and the image does not confirm, at most a tenth, which the
        reason counts), a ChArUco board with at least 6. When not found, ``reason`` says what was
        tried and what was seen instead (a board of another size, markers of another dictionary,
        nothing).

    Raises
    ------
    ParameterError
        For an image that is not an image, a board that is not a board, or an unknown
        ``corner_refine``.

    Examples
    --------
    >>> from panocal.synth.boards import render_board_set
    >>> from panocal.synth.camera import default_camera
    >>> cam, board = default_camera(480, 480), Checkerboard(7, 5, 0.05)
    >>> view = render_board_set(cam, board, 1, rng=np.random.default_rng(1), width=480, height=480)[0]
    >>> det = detect_board(view.image, board)  # no model: a rough one from the mirror circle
    >>> det.found, det.method, det.corners_px.shape
    (True, 'perspective', (35, 2))
    """
    if not isinstance(board, (Checkerboard, CharucoBoard)):
        raise ParameterError(f"detect: board must be a Checkerboard or CharucoBoard, got {type(board).__name__}")
    if corner_refine not in CORNER_REFINE:
        raise ParameterError(f"detect: corner_refine must be one of {', '.join(CORNER_REFINE)}, got {corner_refine!r}")
    img = _load(image)
    cache = DetectionCache() if cache is None else cache
    g8, grey = cache.prepare(img)
    h, w = g8.shape
    corner_refine = corner_refine if refine else "none"
    is_cb = isinstance(board, Checkerboard)
    n_all = board.object_points().shape[0]
    min_corners = n_all if is_cb else _charuco_min_corners(board)

    def grey_() -> NDArray:
        nonlocal grey
        if grey is None:
            grey = _grey(img)
        return grey

    note = None
    if model is None:
        if circle is None:
            circle = estimate_mirror_circle(grey_())
        if circle.ok:
            model = rough_model(circle, (w, h))
        else:
            note = f"no model given, and {circle.reason}"

    def finish(det: Detection) -> Detection:
        """Refine the corners of a raw detection."""
        det.corners_px = _refine_corners(g8, det.corners_px, det.ids, board, corner_refine)
        return det

    best: Detection | None = None
    shown: list[NDArray] = []
    n_views = 0
    # 1. ChArUco on the flipped raw image; a checkerboard in the raw image at half resolution
    raw_markers = None
    if not is_cb:
        c, ids, raw_markers = cache.memo(("charuco-flipped", board), lambda: _raw_charuco(g8, board))
        c, ids = _charuco_refined(g8, c, ids, board, model, corner_refine)
        if len(ids):
            best = _completed(g8, Detection(file=file, found=False, corners_px=c, ids=ids, method="raw-flipped"),
                              board, model, corner_refine, min_corners)
            if best.n_corners == n_all:
                return best
    elif min(h, w) >= RAW_HALF_MIN_SIDE:
        refined = corner_refine != "none"
        if raw_scale == 1:  # the same search as step 3's, done once
            c = cache.memo(("raw-classic", 1, board.pattern_size, refined),
                           lambda: _find_checkerboard(g8, board, sb=False, refine=refined)[0])
        else:
            c = cache.memo(("raw-classic", 2, board.pattern_size, refined),
                           lambda: _find_checkerboard_scaled(g8, board, 2, refine=refined))
        if c is not None:
            # the classic detector puts a corner or two of a strongly warped board several px off
            # (2 of 16 boards on the 1280 px synthetic set, 3 of 16 on the real images): kept only
            # if every corner is confirmed as a saddle point, else the views are tried
            c, ids = _orient_checkerboard(c, board, parity=-1)
            q, ok = _saddle_refine_corners(g8, c, ids, board)
            if ok.all() and not _grid_irregularity(model, c, ids, board) > MAX_IRREGULARITY:  # NaN: cannot be told
                q = q if corner_refine == "saddle" else _refine_corners(g8, c, ids, board, corner_refine)
                return Detection(file=file, found=True, corners_px=q, ids=ids, method="raw")
    # a ChArUco board whose corners reach the mirror's rim is cut by it: its whole chessboard is not in
    # the image, and the search for it (findChessboardCornersSB, seconds per view) cannot succeed
    rim_cut = not is_cb and best is not None and _reaches_rim(best.corners_px, best.ids, board, model)
    # 2. perspective views around candidate regions
    cands: list[ViewCandidate] = []
    larger = None  # (cols, rows) of a checkerboard larger than the board given, seen in a view
    if model is not None:
        saddles = cache.memo("saddles", lambda: _saddle_points(grey_())[0])
        cands = _candidates(None, model, board, max_views, saddles=saddles)
        best, n, larger = _search_views(g8, board, model, cands, corner_refine=corner_refine, widen=True,
                                        best=best, file=file, shown=shown, raw_markers=raw_markers,
                                        whole_grid=not rim_cut, sb_views=sb_views)
        n_views += n
        if best is not None and best.found and (is_cb or best.n_corners == n_all):
            return best
    # 3. checkerboard in the raw image, unless a larger board was seen instead of the one given
    raw_full = is_cb and larger is None
    if raw_full:
        refined = corner_refine != "none"
        c = cache.memo(("raw-sb", board.pattern_size), lambda: _find_checkerboard(g8, board, classic=False)[0])
        if c is None:
            c = cache.memo(("raw-classic", 1, board.pattern_size, refined),
                           lambda: _find_checkerboard(g8, board, sb=False, refine=refined)[0])
        if c is not None:
            c, ids = _orient_checkerboard(c, board, parity=-1)
            det = _kept_corners(g8, c, ids, board, model, corner_refine, file=file, method="raw")
            if det is not None:
                return det
    elif not is_cb and not (best is not None and best.found) and not rim_cut:
        # ChArUco: the raw image's chessboard, whole, when the markers decoded gave too few corners
        c = cache.memo(("charuco-raw-chessboard", board), lambda: _find_charuco_chessboard(g8, board, classic=False))
        if c is not None:
            c, _ = _orient_checkerboard(c, _charuco_grid(board), parity=-1)
            fb = _charuco_fallback_detection(c, board, raw_markers, file=file, method="raw-chessboard",
                                             image8=np.ascontiguousarray(g8[:, ::-1]))
            if fb is not None and _grid_irregularity(model, fb.corners_px, fb.ids, board) > MAX_IRREGULARITY:
                fb = None  # a grid of marker corners, not the board's chessboard
            if fb is not None:
                return _refined_fallback(g8, fb, board, model, corner_refine, min_corners)
    # 4. the fixed tiling, when no region looked like a board
    if model is not None and tiling and not cands and larger is None and not (best is not None and best.found):
        best, n, larger = _search_views(g8, board, model, _tiling(model), corner_refine=corner_refine,
                                        widen=False, best=best, file=file, shown=shown, raw_markers=raw_markers,
                                        sb_views=sb_views)
        n_views += n
    if best is not None and best.found:
        return best

    # not found: say what was tried and what was seen
    what = "checkerboard" if is_cb else "ChArUco board"
    raw = not is_cb or raw_full or min(h, w) >= RAW_HALF_MIN_SIDE  # the raw image was searched
    views = f"in {n_views} perspective view{'s' if n_views > 1 else ''}" if n_views else ""
    where = (("in the raw image" + (f" or {views}" if views else "")) if raw else views) or "anywhere"
    if best is not None:
        reason = (f"only {best.n_corners} ChArUco corners found ({best.method}), fewer than the "
                  f"{min_corners} needed")
    else:
        reason = f"no {what} {where}"
    seen = None
    if not diagnose:
        pass
    elif is_cb:
        # a larger board seen by the sector-based detector ended the search: no need to look again
        # (in the raw image and the best view: 40-90 ms each, and the other views rarely show more)
        size = larger if larger is not None else _larger_size(
            cache.memo("seen-size", lambda: _seen_checkerboard_size([g8])), _seen_checkerboard_size(shown[:1]))
        if size is not None and sorted(size) != sorted(board.pattern_size):
            # a turned board swaps its sides: name the sides in the order the given board has them
            size = tuple(sorted(size, reverse=board.cols >= board.rows))
            seen = (f"a {size[0]}x{size[1]} checkerboard is visible, but the board given is "
                    f"{board.cols}x{board.rows} (inner corners)")
            if size[0] * size[1] < board.cols * board.rows:  # also what part of the right board shows
                seen += ("; a board cut by the image's edge or the mirror's rim, or seen too obliquely, "
                         "shows fewer corners")
    else:
        seen = _seen_markers([np.ascontiguousarray(g8[:, ::-1])] + shown[:1], board)
        if seen is None:
            size = _seen_checkerboard_size(shown[:1]) if shown else cache.memo("seen-size",
                                                                                lambda: _seen_checkerboard_size([g8]))
            if size is not None:
                size = tuple(sorted(size, reverse=True))
                seen = (f"a {size[0]}x{size[1]} checkerboard (inner corners) without {board.dictionary} markers "
                        "is visible")
    if seen is None and best is None and diagnose:
        seen = "nothing board-like was seen"
    parts = [reason] + [x for x in (seen, note) if x]
    empty = best is None
    return Detection(file=file, found=False, corners_px=np.zeros((0, 2)) if empty else best.corners_px,
                     ids=np.zeros(0, int) if empty else best.ids, method="" if empty else best.method,
                     reason="; ".join(parts))


def _charuco_refined(g8: NDArray, q: NDArray, ids: NDArray, board: CharucoBoard, model,
                     corner_refine: str) -> tuple[NDArray, NDArray]:
    """The ChArUco detector's corners ``q`` (N, 2, mirror-image px) refined in the mirror image;
    with ``"saddle"``, those not confirmed as a saddle point are dropped (1.5 to 3 px off on the
    1280 px ChArUco set of ``bench/calibrate_e2e.py``, interpolated from markers that are seen
    obliquely), to be predicted again from their neighbours by :func:`_complete_grid`."""
    if not len(ids):
        return q, ids
    if corner_refine != "saddle":
        return _refine_corners(g8, q, ids, board, corner_refine), ids
    q, ok = _charuco_saddles(g8, q, ids, board)
    ok &= _clear_of_rim(model, q, ids, board, ok)
    return q[ok], ids[ok]


def _refined_fallback(g8: NDArray, fb: Detection, board: CharucoBoard, model, corner_refine: str,
                      min_corners: int) -> Detection:
    """A ChArUco chessboard-fallback detection (its corners found as a plain checkerboard's) refined:
    with ``"saddle"``, the corners that do not confirm within a tenth of a square
    (:func:`_charuco_saddles`) or that their neighbours do not put where they are
    (:func:`_grid_outliers`) are taken out, predicted again from their neighbours and kept where
    confirmed (:func:`_completed`), and a second refinement drops what it does not confirm
    (:func:`_drop_unconfirmed`). The chessboard detector puts the corners next to markers 2 to 7 px
    off on the 640 px synthetic set, where a wider search for their saddle point found a marker's bit
    instead (4 to 6 px off) in one view of 20."""
    if corner_refine != "saddle":
        fb.corners_px = _refine_corners(g8, fb.corners_px, fb.ids, board, corner_refine)
        return fb
    q, ok = _charuco_saddles(g8, fb.corners_px, fb.ids, board)
    ok &= ~_grid_outliers(model, q, fb.ids, board)  # on a marker's bit, where its neighbours do not put it
    ok &= _clear_of_rim(model, q, fb.ids, board, ok)
    if ok.sum() >= min_corners and model is not None:
        n = len(fb.ids)
        fb.corners_px, fb.ids, _ = _complete_grid(g8, q[ok], fb.ids[ok], board, model)
        if fb.n_corners < n:
            fb.reason = f"{fb.reason}; {n - fb.n_corners} corner(s) dropped: not confirmed as a saddle point"
        return fb
    fb.corners_px = _refine_corners(g8, fb.corners_px, fb.ids, board, corner_refine)
    return _drop_unconfirmed(g8, fb, board, min_corners)


def _union(a: Detection | None, b: Detection) -> Detection:
    """The corners of two detections of one ChArUco board in one image (the raw image's and a
    view's): ``a``'s, and ``b``'s of the ids ``a`` lacks; the one with more corners alone when the ids
    both have disagree (more than 1 px apart, a marker misread)."""
    if a is None or not len(a.ids):
        return b
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) and np.median(np.linalg.norm(a.corners_px[ia] - b.corners_px[ib], axis=1)) > 1.0:
        return a if a.n_corners >= b.n_corners else b
    extra = ~np.isin(b.ids, a.ids)
    if not extra.any():
        return a
    return Detection(file=a.file, found=a.found, corners_px=np.concatenate([a.corners_px, b.corners_px[extra]]),
                     ids=np.concatenate([a.ids, b.ids[extra]]), method=a.method if a.n_corners >= b.n_corners
                     else b.method, reason=a.reason)


def _completed(g8: NDArray, det: Detection, board: CharucoBoard, model, corner_refine: str,
               min_corners: int) -> Detection:
    """A ChArUco detection with the corners its undecoded markers left out added where the mirror
    image confirms them (:func:`_complete_grid`; not with ``corner_refine="none"``, which keeps the
    detectors' corners only), and ``found`` when it has at least ``min_corners``."""
    if corner_refine != "none" and model is not None and len(det.ids) < len(board.object_points()):
        q, ids, added = _complete_grid(g8, det.corners_px, det.ids, board, model)
        if added:
            note = (f"{added} corner(s) next to undecoded markers added where the image has the saddle point the "
                    "decoded ones predict")
            det = Detection(file=det.file, found=False, corners_px=q, ids=ids, method=det.method,
                            reason=f"{det.reason}; {note}" if det.reason else note)
    det.found = det.n_corners >= min_corners
    return det


def _reaches_rim(q: NDArray, ids: NDArray, board: Board, model) -> bool:
    """Whether corners ``q`` (N, 2, mirror-image px) of board ``ids`` come within 3 corner spacings of
    the model's rim circle: a ChArUco board there runs on beyond the rim (its corners next to the rim
    are not found, since their markers are cut, and the mirror squeezes the squares there)."""
    r_rim = getattr(model, "rim_image_radius", None)
    if r_rim is None or not np.isfinite(r_rim) or len(q) < 3:
        return False
    spacing = float(np.median(_neighbour_spacing(q, ids, board)))
    r = np.hypot(q[:, 0] - model.cx, q[:, 1] - model.cy)
    return bool(r.max() > r_rim - 3.0 * spacing)


def _charuco_cheap_first(img8: NDArray, board: CharucoBoard):
    """:func:`_find_charuco` with OpenCV's default thresholds, and with the thorough detector when
    that gives fewer corners than a detection needs (four times the cost, for small markers)."""
    found = _find_charuco(img8, board, thorough=False)
    if len(found[1]) >= _charuco_min_corners(board):
        return found
    return _find_charuco(img8, board, thorough=True)


def _raw_charuco(g8: NDArray, board: CharucoBoard):
    """ChArUco on the horizontally flipped raw image, mapped back: (corners (N, 2), ids (N,),
    markers (centres (M, 2), ids (M,))), mirror-image px."""
    w = g8.shape[1]
    c, ids, markers = _charuco_cheap_first(np.ascontiguousarray(g8[:, ::-1]), board)
    if len(markers[1]):
        markers[0][:, 0] = (w - 1) - markers[0][:, 0]
    if len(ids):
        c[:, 0] = (w - 1) - c[:, 0]
    return c, ids, markers


def _larger_size(a: tuple[int, int] | None, b: tuple[int, int] | None) -> tuple[int, int] | None:
    """The larger of two (cols, rows) board sizes (the first on a tie), as
    :func:`_seen_checkerboard_size` of both images' lists would give."""
    if a is None or (b is not None and b[0] * b[1] > a[0] * a[1]):
        return b
    return a


#: Grid step (px) of a checkerboard's corners from which the raw image is first searched at half
#: resolution (:func:`raw_scale_for`): below it the classic detector fails at half resolution on a
#: third of the boards (steps of 8 to 11 px on the 1024x768 and 1280x1024 sets of
#: ``bench/calibrate_e2e.py``; 0.1 to 0.3 s each), and finds them at full resolution in 2 to 15 ms.
RAW_HALF_MIN_STEP = 12.0


def raw_scale_for(image, board: Checkerboard, cache: DetectionCache | None = None) -> int:
    """The resolution :func:`detect_board` first searches a camera's raw images at (``raw_scale``):
    2 (half) when the grid step of the board's saddle points in ``image`` (one of the camera's
    images) is at least :data:`RAW_HALF_MIN_STEP` px, or cannot be told; 1 (full) below it. The
    image's saddle points are kept in ``cache`` for its detection. Images smaller than
    :data:`RAW_HALF_MIN_SIDE` are searched in the views first, and get 2."""
    img = _load(image)
    cache = DetectionCache() if cache is None else cache
    g8, grey = cache.prepare(img)
    if min(g8.shape) < RAW_HALF_MIN_SIDE:
        return 2
    saddles = cache.memo("saddles", lambda: _saddle_points(_grey(img) if grey is None else grey)[0])
    step = _grid_step(saddles, board)
    return 2 if not np.isfinite(step) or step >= RAW_HALF_MIN_STEP else 1


# ---------------------------------------------------------------------------------------------
# 4. detect_all
# ---------------------------------------------------------------------------------------------
def detect_all(images, board: Board, *, model=None, files: Sequence[str] | None = None,
               progress: Callable[[int, int], None] | None = None, circle: MirrorCircle | None = None,
               jobs: int | None = None, caches: Sequence[DetectionCache] | None = None,
               **kwargs) -> list[Detection]:
    """:func:`detect_board` on every image of one camera, several images at once.

    Without a model, the mirror circle (``circle``, or estimated once from all the images: their
    median) gives a :func:`rough_model` for the perspective views.

    The images are detected in ``jobs`` threads (OpenCV's detectors and most of numpy release the
    GIL); the detections are exactly those of one image after another, and come back in input
    order. ``progress`` is called from the calling thread only, in input order.

    Parameters
    ----------
    images : sequence of (H, W[, C]) images, or of file names (read with
        :func:`panocal.io.images.read_image`, within its default pixel limit).
    board : the board.
    model : current camera model, or None.
    files : names for the results (default: the file names, or ``"0"``, ``"1"``, ...).
    progress : called as ``progress(i, n)`` after each image (i = 1..n, in order).
    circle : the mirror circle, when ``model`` is None (default: estimated from the images).
    jobs : threads (default :func:`detection_jobs`: ``$PANOCAL_JOBS`` or every core); 1 detects
        one image after another in the calling thread.
    caches : one :class:`DetectionCache` per image, kept between passes over the same images
        (e.g. the first detection and the re-detection with a fitted model).
    **kwargs : passed to :func:`detect_board`.

    Returns
    -------
    list of :class:`~panocal.calibration.result.Detection`, in input order.

    Raises
    ------
    ParameterError
        For images of different sizes (from :func:`estimate_mirror_circle`), a ``files`` or
        ``caches`` list of the wrong length, or a bad ``jobs``.
    PanocalError
        For a file that cannot be read (the first such file in input order).
    """
    imgs = _single_or_many(images)
    n = len(imgs)
    if files is None:
        files = [str(im) if isinstance(im, (str, Path)) else str(i) for i, im in enumerate(imgs)]
    elif len(files) != n:
        raise ParameterError(f"detect_all: files must name the {n} images, got {len(files)} names")
    if caches is not None and len(caches) != n:
        raise ParameterError(f"detect_all: caches must hold one DetectionCache per image ({n}), got {len(caches)}")
    n_jobs = detection_jobs(jobs)
    if model is None and circle is None and n:
        circle = estimate_mirror_circle(imgs, jobs=n_jobs)

    caches = list(caches) if caches is not None else [None] * n
    if n and isinstance(board, Checkerboard) and "raw_scale" not in kwargs:
        if caches[0] is None:
            caches[0] = DetectionCache()
        kwargs["raw_scale"] = raw_scale_for(_load(imgs[0]), board, caches[0])

    def one(i: int) -> Detection:
        return detect_board(_load(imgs[i]), board, model=model, file=files[i], circle=circle, cache=caches[i],
                            **kwargs)

    return _in_order(one, range(n), n_jobs, progress)
