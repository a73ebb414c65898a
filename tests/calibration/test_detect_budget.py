"""What board detection spends where it cannot succeed, and the corners it adds instead of searching.

A wrong board is given up on after a bounded number of detector calls per image, with the per-view
reason saying what was seen; a ChArUco board whose markers give enough corners gets the rest from
their neighbours (predicted through the model and confirmed as saddle points of the image) instead of
the seconds-long search for its whole chessboard; a checkerboard detector's corners that are a
pixel or two off are put back on their saddle points the same way.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from panocal.calibration import corners as C
from panocal.calibration import detect as D
from panocal.calibration.boards import CharucoBoard, Checkerboard
from panocal.calibration.detect import detect_board, estimate_mirror_circle, rough_model
from panocal.calibration.detect_base import _grey8
from panocal.synth.boards import render_board_set
from panocal.synth.camera import default_camera

#: OpenCV's checkerboard detectors, counted per call
DETECTORS = ("findChessboardCorners", "findChessboardCornersSB", "findChessboardCornersSBWithMeta")


@pytest.fixture
def detector_calls(monkeypatch):
    """name -> number of calls of each of OpenCV's checkerboard detectors during the test."""
    calls = dict.fromkeys(DETECTORS, 0)
    for name in DETECTORS:
        real = getattr(cv2, name)

        def counted(*a, _real=real, _name=name, **k):
            calls[_name] += 1
            return _real(*a, **k)

        monkeypatch.setattr(cv2, name, counted)
    return calls


@pytest.fixture(scope="module")
def nine_by_six():
    """Three 640 px views of the demo's 9x6 board (panocal demo's camera and board)."""
    cam = default_camera(640, 640)
    views = render_board_set(cam, Checkerboard(9, 6, 0.05), 3, rng=np.random.default_rng(3), width=640, height=640,
                             supersample=2)
    return cam, views


def test_a_larger_board_than_the_one_given_is_given_up_on_after_three_detector_calls(nine_by_six, detector_calls):
    """A 9x6 board given as 7x5 (``panocal calibrate --board checkerboard:7x5:... D/boards/a/*.png`` on
    the demo's images): the classic detector fails in the best view (at half and at 3/4 resolution),
    the sector-based one finds a grid larger than the board there, and the image is given up on at
    once -- not after every view, the raw image at full resolution and the diagnostics (15 detector
    calls and 2.4 s per image before), still saying what is visible."""
    _, views = nine_by_six
    images = [v.image for v in views]
    circle = estimate_mirror_circle(images)
    for img in images:
        before = sum(detector_calls.values())
        d = detect_board(img, Checkerboard(7, 5, 0.05), circle=circle)
        assert not d.found
        assert "a 9x6 checkerboard is visible, but the board given is 7x5 (inner corners)" in d.reason, d.reason
        assert sum(detector_calls.values()) - before <= 3, detector_calls


def test_the_right_board_is_still_found_in_the_same_images(nine_by_six):
    cam, views = nine_by_six
    for v in views:
        d = detect_board(v.image, Checkerboard(9, 6, 0.05))
        assert d.found, d.reason
        e = np.linalg.norm(d.corners_px - v.corners_px[d.ids], axis=1)
        e = np.minimum(e, np.linalg.norm(d.corners_px - v.corners_px[len(e) - 1 - d.ids], axis=1))
        assert np.median(e) < 0.1 and e.max() < 0.4


def test_sb_views_bounds_the_sector_based_detector(detector_calls):
    """A board smaller than the one given (7x5 seen, 9x6 given): nothing finds it, and the sector-based
    detector, 0.1-0.4 s a view where it fails, looks at ``sb_views`` views at most (what the
    re-detection with a fitted model uses: 1)."""
    cam = default_camera(640, 640)
    v = render_board_set(cam, Checkerboard(7, 5, 0.05), 1, rng=np.random.default_rng(5), width=640, height=640)[0]
    cache = D.DetectionCache()
    d = detect_board(v.image, Checkerboard(9, 6, 0.05), model=cam, cache=cache)
    assert not d.found and "7x5 checkerboard is visible" in d.reason, d.reason
    # what a smaller grid may also be: the right board, only partly in view (sweep views of an 11x4
    # board whose best view showed 9x4, said to be "a 9x4 checkerboard" as if the board were wrong)
    assert "a board cut by the image's edge or the mirror's rim, or seen too obliquely, shows fewer corners" \
        in d.reason, d.reason
    every = detector_calls["findChessboardCornersSBWithMeta"]
    for k in detector_calls:
        detector_calls[k] = 0
    d = detect_board(v.image, Checkerboard(9, 6, 0.05), model=cam, cache=cache, sb_views=1)
    assert not d.found
    sb_on_views = detector_calls["findChessboardCornersSBWithMeta"]
    # one view's sector-based search with the board's size, and the diagnostics' (3x3) searches of the
    # views shown; the first call looked at every view the classic detector failed in
    assert sb_on_views < every, (sb_on_views, every)


# ---------------------------------------------------------------------------------------------
# the corners added instead of searching: _complete_grid and _confirmed_grid
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def charuco_views():
    """Four 1024 px views of an 8x6 ChArUco board (DICT_4X4_50) through the default camera."""
    cam = default_camera(1024, 1024)
    board = CharucoBoard(8, 6, 0.05, 0.037)
    views = render_board_set(cam, board, 4, rng=np.random.default_rng(21), width=1024, height=1024,
                             distance=(0.35, 0.9), supersample=2)
    return cam, board, views


@pytest.mark.parametrize("which", ["true", "rough"])
def test_missing_charuco_corners_are_predicted_and_confirmed(charuco_views, which):
    """A third of each board's corners taken away (every third id) come back within 0.2 px of the truth,
    with the true model and with the rough model of the mirror circle (the prediction is local, so
    the rough model's error does not reach the corners)."""
    cam, board, views = charuco_views
    model = cam if which == "true" else rough_model(estimate_mirror_circle([v.image for v in views]), (1024, 1024))
    for v in views:
        _, g8 = _grey8(v.image)
        keep = np.arange(len(v.corners_px)) % 3 != 0
        ids = np.flatnonzero(keep)
        q, ids2, added = C._complete_grid(g8, v.corners_px[ids], ids, board, model)
        assert added == (~keep).sum() and np.array_equal(ids2, np.arange(len(v.corners_px)))
        e = np.linalg.norm(q - v.corners_px, axis=1)
        assert e[~keep].max() < 0.2, np.round(e[~keep], 2)


def test_completion_invents_no_corner_beyond_the_rim():
    """Corners of a board that runs beyond the mirror's rim are not added there: only the visible
    ones come back."""
    from panocal.synth.failure_sets import make_set

    s = make_set("rim-cut", seed=1, n_views=6, width=640, height=640, render=True)
    img = list(s.images.values())[0]
    model = rough_model(estimate_mirror_circle(list(s.images.values())), s.image_size)
    truth = s.views[0].corners_px
    visible = np.flatnonzero(np.isfinite(truth).all(axis=1))
    assert len(visible) < len(truth)  # the board is cut by the rim
    _, g8 = _grey8(img)
    ids = visible[::2]
    q, ids2, _ = C._complete_grid(g8, truth[ids], ids, s.board, model)
    assert set(ids2) <= set(visible)
    assert np.linalg.norm(q - truth[ids2], axis=1).max() < 0.3


def test_charuco_corners_are_completed_without_the_whole_chessboard_search(charuco_views, monkeypatch):
    """Where the markers give enough corners, the board's other corners come from their neighbours:
    the whole-chessboard search (findChessboardCornersSB, about 1.5 s a view at this size) does not
    run, and every corner is within 0.3 px of the truth."""
    cam, board, views = charuco_views
    rough = rough_model(estimate_mirror_circle([v.image for v in views]), (1024, 1024))
    searched = []
    real = D._find_charuco_chessboard
    monkeypatch.setattr(D, "_find_charuco_chessboard", lambda *a, **k: searched.append(1) or real(*a, **k))
    n_all = len(board.object_points())
    dets = [detect_board(v.image, board, model=rough) for v in views]
    assert searched == []
    assert all(d.found for d in dets), [d.reason for d in dets]
    assert sum(d.n_corners for d in dets) >= 0.95 * n_all * len(dets)
    assert any("added" in (d.reason or "") for d in dets)  # the markers alone missed some
    for d, v in zip(dets, views):
        e = np.linalg.norm(d.corners_px - v.corners_px[d.ids], axis=1)
        assert e.max() < 0.3 and np.median(e) < 0.1, (d.reason, np.round(np.sort(e)[-3:], 2))


def test_a_checkerboard_detectors_corners_off_by_two_px_are_put_back(nine_by_six):
    """Two of a detection's corners 2 px off (where the classic detector puts some corners of a board
    with 4-6 px squares): the saddle refinement cannot reach them, their neighbours predict them, and
    all 54 end within 0.2 px of the truth instead of the detection being dropped."""
    cam, views = nine_by_six
    board = Checkerboard(9, 6, 0.05)
    v = views[0]
    _, g8 = _grey8(v.image)
    ids = np.arange(54)
    q = v.corners_px.copy()
    q[[10, 31]] += [[2.0, 0.5], [-1.2, 1.8]]
    out = D._confirmed_grid(g8, q, ids, board, cam, "saddle")
    assert out is not None
    assert np.linalg.norm(out - v.corners_px, axis=1).max() < 0.2


# ---------------------------------------------------------------------------------------------
# a ChArUco board's whole chessboard, where its markers are too small to decode
# ---------------------------------------------------------------------------------------------
def test_a_charuco_chessboard_with_undecodable_markers_is_found_in_the_raw_image(tmp_path):
    """Sweep camera 8010 (a paraboloid, 480x300 JPEGs, an 8x6 ChArUco board of DICT_6X6_250 markers
    too small to decode): the chessboard's search kept ``CALIB_CB_ACCURACY``, whose upsampling found
    the whole chessboard of views 2 and 5 in neither the views nor the raw image (4 of 8 views
    found, 1.3 s each to fail). Without it, as the checkerboard's search, the raw image gives both."""
    from panocal.synth.random_cameras import draw_case, write_case

    case = draw_case(8010, "full")
    files = sorted(str(f) for f in write_case(case, tmp_path) if f.name.startswith("view_"))
    dets = D.detect_all(files, case.board)
    n = (case.board.squares_x - 1) * (case.board.squares_y - 1)
    for k in (2, 5):
        assert dets[k].found and dets[k].n_corners == n, (k, dets[k].method, dets[k].reason)
    assert sum(d.found for d in dets) >= 6, [d.method for d in dets]


def test_sb_views_bounds_the_charuco_chessboards_search(detector_calls, monkeypatch):
    """ChArUco: the views searched for the board's whole chessboard (where the markers give too few
    corners; 0.3 to 10 s a view where it fails) are bounded by ``sb_views`` too: the re-detection
    with a fitted model (``sb_views=1``) searches one, the first pass :data:`WHOLE_GRID_VIEWS`."""
    board = CharucoBoard(11, 8, 0.05, 0.037)  # a chessboard of 10x7 inner corners, where 7x5 are seen
    cam = default_camera(640, 640)
    v = render_board_set(cam, Checkerboard(7, 5, 0.05), 1, rng=np.random.default_rng(5), width=640, height=640)[0]
    searched = []
    real = D._find_charuco_chessboard

    def counted(img8, b, **kw):
        if img8.shape != v.image.shape[:2] and kw.get("sb", 2):  # a view's sector-based search
            searched.append(img8.shape)
        return real(img8, b, **kw)

    monkeypatch.setattr(D, "_find_charuco_chessboard", counted)
    cache = D.DetectionCache()
    counts = {}
    for sb_views in (None, 1):
        searched.clear()
        d = detect_board(v.image, board, model=cam, cache=cache, sb_views=sb_views, diagnose=False)
        assert not d.found
        counts[sb_views] = len(searched)
    assert counts[1] == 1 and counts[None] == D.WHOLE_GRID_VIEWS, counts


def test_a_cut_charuco_board_stops_the_view_search_once_views_add_nothing(tmp_path, monkeypatch):
    """Sweep camera 12193 (a 184-degree fisheye, 1264x948 JPEGs, four of its eight views cut by the
    frame): a ChArUco board that never shows every corner had every candidate view searched for the
    rest (79 views unwarped in the first pass). The search now stops after
    :data:`~panocal.calibration.detect.STALL_VIEWS` views in a row add no corner: the same corners
    from a sixth of the views."""
    from panocal.synth.random_cameras import draw_case, write_case

    case = draw_case(12193, "full")
    files = sorted(str(f) for f in write_case(case, tmp_path) if f.name.startswith("view_"))
    real = D._view_unwarper
    views = []

    def counted(*a, **k):
        views.append(1)
        return real(*a, **k)

    monkeypatch.setattr(D, "_view_unwarper", counted)
    got = {}
    for stall in (None, D.STALL_VIEWS):
        monkeypatch.setattr(D, "STALL_VIEWS", stall)
        views.clear()
        dets = D.detect_all(files, case.board, jobs=1)
        got[stall] = (len(views), [(d.file, sorted(d.ids.tolist()), d.corners_px.round(6).tolist()) for d in dets])
    (n_all, every), (n_stall, stalled) = got[None], got[D.STALL_VIEWS]
    assert stalled == every  # the same corners, where they are
    assert sum(len(ids) for _, ids, _ in every) > 300 and n_all > 60 and n_stall <= n_all // 4, (n_all, n_stall)
