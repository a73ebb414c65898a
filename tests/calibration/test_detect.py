"""Board detection in mirror images: the mirror circle, the rough model, detection rate and accuracy
against ground truth (synthetic) and against OpenCV (the shared real images), and the reasons given
when nothing is found."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from panocal.testing import SHARED
from panocal.calibration.boards import CharucoBoard, Checkerboard
from panocal.calibration.detect import (
    MirrorCircle,
    detect_all,
    detect_board,
    estimate_mirror_circle,
    find_candidate_views,
    rough_model,
)
from panocal.errors import ParameterError
from panocal.synth.boards import environment, render_board_set
from panocal.synth.camera import default_camera
from panocal.synth.render import render_mirror_image

REAL = SHARED / "data" / "opencv_omnidir_catadioptric"
#: Principal point cv2.omnidir.calibrate found on the real images (shared data README).
OMNIDIR_CENTRE = (629.8, 432.2)

CHECKER = Checkerboard(9, 6, 0.04)  # 40 x 28 cm of squares: 9-30 px squares at 640 px
CHARUCO = CharucoBoard(6, 5, 0.08, 0.06)  # 48 x 40 cm, DICT_4X4_50; its markers need ~960 px
N_VIEWS = 20


def _render(width, board, seed):
    cam = default_camera(width, width)
    views = render_board_set(cam, board, N_VIEWS, rng=np.random.default_rng(seed), width=width, height=width)
    return cam, [v for v in views if v.wholly_visible]


@pytest.fixture(scope="module")
def checker_set():
    return _render(640, CHECKER, 10)


@pytest.fixture(scope="module")
def charuco_set():
    return _render(960, CHARUCO, 11)


def _opencv_raw(view, board):
    """Did OpenCV find the board in the raw mirror image (checkerboard: the sector-based detector,
    whose run time is bounded; ChArUco: the raw or the flipped image, at least 6 corners)?"""
    if isinstance(board, Checkerboard):
        return bool(cv2.findChessboardCornersSB(view.image, board.pattern_size, cv2.CALIB_CB_EXHAUSTIVE)[0])
    det = cv2.aruco.CharucoDetector(board.cv_board())
    for img in (view.image, np.ascontiguousarray(view.image[:, ::-1])):
        ids = det.detectBoard(img)[1]
        if ids is not None and len(ids) >= 6:
            return True
    return False


def _errors(det, view, board):
    """Distances (px) from ground truth; checkerboards up to the 180-degree turn (a proper symmetry)."""
    gt = view.corners_px
    e = np.linalg.norm(det.corners_px - gt[det.ids], axis=1)
    if isinstance(board, Checkerboard):
        turned = len(gt) - 1 - det.ids
        e2 = np.linalg.norm(det.corners_px - gt[turned], axis=1)
        if np.median(e2) < np.median(e):
            e = e2
    return e


@pytest.fixture(scope="module")
def results(checker_set, charuco_set):
    """Detections of both sets with a rough model (from the mirror circle) and the true model."""
    out = {}
    for name, (cam, views), board in (("checker", checker_set, CHECKER), ("charuco", charuco_set, CHARUCO)):
        circle = estimate_mirror_circle([v.image for v in views])
        rough = rough_model(circle, views[0].image.shape[1::-1])
        out[name] = {
            "board": board, "views": views,
            "rough": [detect_board(v.image, board, model=rough) for v in views],
            "true": [detect_board(v.image, board, model=cam) for v in views],
            "opencv": [_opencv_raw(v, board) for v in views],
        }
    return out


# ---------------------------------------------------------------------------------------------
# the mirror circle and the rough model
# ---------------------------------------------------------------------------------------------
def test_mirror_circle_matches_the_true_model(checker_set, charuco_set):
    for cam, views in (checker_set, charuco_set):
        for imgs in (views[0].image, [v.image for v in views]):  # one image, and the median of several
            c = estimate_mirror_circle(imgs)
            assert c.ok, c.reason
            assert abs(c.cx - cam.cx) < 1.0 and abs(c.cy - cam.cy) < 1.0, (c, cam)
            assert abs(c.rim_radius_px - cam.rim_image_radius) < 1.0, (c, cam.rim_image_radius)
            assert abs(c.hole_radius_px - cam.hole_radius) < 3.0, (c, cam.hole_radius)


def test_mirror_circle_cut_by_the_image_border():
    """A 800 x 600 image whose rim circle leaves the image at the top and bottom, off-centre."""
    cam = default_camera(800, 600, f=540.0, cx=415.3, cy=290.8, hole_radius=60.0)
    r = cam.rim_image_radius
    assert cam.cy - r < 0 and cam.cy + r > 599 and cam.cx - r > 0 and cam.cx + r < 799  # cut top and bottom
    env = environment(np.random.default_rng(3))
    img = render_mirror_image(cam, 800, 600, lambda o, d: env(d), rng=np.random.default_rng(4), supersample=2)
    c = estimate_mirror_circle(img)
    assert c.ok, c.reason
    assert "inside the image" in c.reason
    assert abs(c.cx - cam.cx) < 1.0 and abs(c.cy - cam.cy) < 1.0, c
    assert abs(c.rim_radius_px - cam.rim_image_radius) < 1.0, (c, cam.rim_image_radius)
    assert abs(c.hole_radius_px - cam.hole_radius) < 3.0, c


def test_mirror_circle_on_a_blank_image_says_so():
    c = estimate_mirror_circle(np.full((480, 640), 90, np.uint8))
    assert not c.ok and not c
    assert "blank" in c.reason
    with pytest.raises(ParameterError, match="rough_model"):
        rough_model(c, (640, 480))


def test_rough_model_reproduces_the_circle():
    c = MirrorCircle(639.5, 479.5, 520.0, 60.0, True)
    m = rough_model(c, (1280, 960), xi=0.9, rim_elevation=math.radians(20))
    assert (m.cx, m.cy) == (639.5, 479.5)
    assert m.to_unified()[0] == pytest.approx(0.9)
    assert m.rim_image_radius == pytest.approx(520.0)
    assert m.rim_elevation == pytest.approx(math.radians(20))
    assert m.hole_radius == 60.0
    with pytest.raises(ParameterError, match="xi"):
        rough_model(c, (1280, 960), xi=1.2)
    with pytest.raises(ParameterError, match="inside"):
        rough_model(MirrorCircle(2000.0, 479.5, 520.0, None, True), (1280, 960))


@pytest.mark.skipif(not REAL.is_dir(), reason=f"shared real images not found at {REAL}")
def test_mirror_circle_on_the_real_images():
    files = sorted(REAL.glob("*.jpg"))
    assert len(files) == 18
    for imgs in ([str(f) for f in files], str(files[8]), str(files[0])):  # all (median), and single images
        c = estimate_mirror_circle(imgs)
        assert c.ok, c.reason
        assert math.hypot(c.cx - OMNIDIR_CENTRE[0], c.cy - OMNIDIR_CENTRE[1]) < 15.0, c
        assert 400 < c.rim_radius_px < 700 and 30 < c.hole_radius_px < 120, c
        assert "inside the image" in c.reason  # the disc is cut by the top and bottom borders


# ---------------------------------------------------------------------------------------------
# detection rate and accuracy on synthetic sets
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["checker", "charuco"])
def test_detection_rate_beats_opencv_raw(results, name):
    r = results[name]
    n = len(r["views"])
    assert n >= 15  # wholly visible views of 20
    rate_rough = np.mean([d.found for d in r["rough"]])
    rate_true = np.mean([d.found for d in r["true"]])
    rate_cv = np.mean(r["opencv"])
    print(f"{name}: {n} views, OpenCV raw {rate_cv:.2f}, panocal rough model {rate_rough:.2f}, "
          f"true model {rate_true:.2f}")
    assert rate_rough >= 0.95, [d.reason for d in r["rough"] if not d.found]
    assert rate_true >= 0.95, [d.reason for d in r["true"] if not d.found]
    assert rate_rough > rate_cv  # OpenCV alone misses a good share of these views
    # every view OpenCV finds, panocal finds too
    assert all(d.found for d, cv in zip(r["rough"], r["opencv"]) if cv)


@pytest.mark.parametrize("name", ["checker", "charuco"])
@pytest.mark.parametrize("which", ["rough", "true"])
def test_corners_agree_with_ground_truth(results, name, which):
    r = results[name]
    errs = [_errors(d, v, r["board"]) for d, v in zip(r[which], r["views"]) if d.found]
    e = np.concatenate(errs)
    print(f"{name}/{which}: {len(e)} corners, median {np.median(e):.3f} px, p95 {np.percentile(e, 95):.3f} px")
    assert np.median(e) < 0.1
    assert np.percentile(e, 95) < 0.3
    for d in r[which]:
        if d.found:
            assert d.corners_px.shape == (d.n_corners, 2) and d.method
            assert len(np.unique(d.ids)) == d.n_corners
            assert d.n_corners == len(r["board"].object_points()) or name == "charuco"


def test_checkerboard_order_has_the_mirror_images_handedness(results):
    """The ids are the true ones or turned by 180 degrees, never mirrored: mirroring the order (a
    reflection of the grid) would put the corners far from the truth."""
    board, views = CHECKER, results["checker"]["views"]
    for d, v in zip(results["checker"]["rough"], views):
        if not d.found:
            continue
        grid = np.arange(board.rows * board.cols).reshape(board.rows, board.cols)
        proper = [grid, grid[::-1, ::-1]]
        mirrored = [grid[:, ::-1], grid[::-1, :]]
        q = d.corners_px[np.argsort(d.ids)]
        err = [np.median(np.linalg.norm(q - v.corners_px[g.ravel()], axis=1)) for g in proper + mirrored]
        assert min(err[:2]) < 0.2 and min(err[2:]) > 1.0, err


def test_charuco_ids_are_the_boards(results):
    for d, v in zip(results["charuco"]["rough"], results["charuco"]["views"]):
        if d.found:
            assert d.n_corners >= 6
            assert np.all(np.isin(d.ids, CHARUCO.corner_ids))
            assert np.median(np.linalg.norm(d.corners_px - v.corners_px[d.ids], axis=1)) < 0.2


def test_refinement_options(checker_set):
    cam, views = checker_set
    v = views[0]
    base = detect_board(v.image, CHECKER, model=cam)
    none = detect_board(v.image, CHECKER, model=cam, refine=False)
    sub = detect_board(v.image, CHECKER, model=cam, corner_refine="subpix")
    assert base.found and none.found and sub.found
    assert np.array_equal(base.ids, none.ids)
    e_base, e_none = _errors(base, v, CHECKER), _errors(none, v, CHECKER)
    assert np.median(e_base) <= np.median(e_none) + 0.02
    assert np.abs(base.corners_px - none.corners_px).max() < 1.5  # refinement moves corners a little
    with pytest.raises(ParameterError, match="corner_refine"):
        detect_board(v.image, CHECKER, model=cam, corner_refine="magic")


def test_raw_image_detection_has_the_same_order_and_accuracy(results):
    """Without candidate views the raw image is searched; its corners come out in the same
    (proper) order as the views' and as accurate, after the refinement in the mirror image."""
    r = results["checker"]
    k = next(i for i, cv in enumerate(r["opencv"]) if cv)
    v = r["views"][k]
    d = detect_board(v.image, CHECKER, model=default_camera(640, 640), max_views=0, tiling=False)
    assert d.found and d.method == "raw", d.reason
    e = _errors(d, v, CHECKER)
    assert np.median(e) < 0.1 and e.max() < 0.5
    persp = r["true"][k]
    same = np.array_equal(d.ids, persp.ids) and np.abs(d.corners_px - persp.corners_px).max() < 0.5
    turned = np.abs(d.corners_px[::-1] - persp.corners_px).max() < 0.5
    assert same or turned


def test_candidate_views_cover_the_board(checker_set):
    cam, views = checker_set
    v = views[1]
    cands = find_candidate_views(v.image, cam, CHECKER)
    assert cands
    c = cands[0]
    from panocal.panorama import PerspectiveView

    view = PerspectiveView.looking(c.azimuth, c.elevation, c.fov, c.width, c.width)
    q = view.project(cam.unproject(v.corners_px))
    assert np.all((q >= 0) & (q <= c.width - 1))


def test_inputs_colour_and_uint16_give_the_same_corners(checker_set):
    cam, views = checker_set
    img = views[2].image
    ref = detect_board(img, CHECKER, model=cam)
    colour = detect_board(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), CHECKER, model=cam)
    deep = detect_board(img.astype(np.uint16) * 257, CHECKER, model=cam)
    assert ref.found and colour.found and deep.found
    np.testing.assert_allclose(colour.corners_px, ref.corners_px, atol=1e-6)
    np.testing.assert_allclose(deep.corners_px, ref.corners_px, atol=0.05)
    with pytest.raises(ParameterError, match="board"):
        detect_board(img, "checkerboard:9x6:0.04", model=cam)
    with pytest.raises(ParameterError, match="image"):
        detect_board(np.zeros((4, 4, 7)), CHECKER)


def test_detect_all_builds_its_own_model_and_reports_progress(checker_set):
    cam, views = checker_set
    calls = []
    dets = detect_all([v.image for v in views[:4]], CHECKER, files=["a", "b", "c", "d"],
                      progress=lambda i, n: calls.append((i, n)))
    assert [d.file for d in dets] == ["a", "b", "c", "d"]
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert all(d.found for d in dets), [d.reason for d in dets]
    with pytest.raises(ParameterError, match="files"):
        detect_all([v.image for v in views[:2]], CHECKER, files=["a"])


# ---------------------------------------------------------------------------------------------
# reasons when nothing is found
# ---------------------------------------------------------------------------------------------
def test_a_board_of_another_size_is_named():
    cam = default_camera(640, 640)
    v = render_board_set(cam, Checkerboard(7, 5, 0.05), 1, rng=np.random.default_rng(5), width=640, height=640)[0]
    d = detect_board(v.image, CHECKER, model=cam)
    assert not d.found
    assert "7x5 checkerboard is visible" in d.reason and "9x6" in d.reason, d.reason
    # the same image, given a ChArUco board: no markers, but a checkerboard
    d = detect_board(v.image, CHARUCO)
    assert not d.found and "7x5" in d.reason and "DICT_4X4_50" in d.reason, d.reason


def test_charuco_markers_of_another_dictionary_are_named():
    cam = default_camera(800, 800)
    board = CharucoBoard(6, 5, 0.08, 0.06, "DICT_5X5_100")
    v = render_board_set(cam, board, 1, rng=np.random.default_rng(6), width=800, height=800, distance=(0.4, 0.6))[0]
    assert detect_board(v.image, board, model=cam).found
    d = detect_board(v.image, CHARUCO, model=cam)
    assert not d.found and "DICT_5X5_100" in d.reason and "DICT_4X4_50" in d.reason, d.reason


def test_nothing_found_in_a_blank_image_or_an_empty_mirror(checker_set):
    d = detect_board(np.zeros((480, 640), np.uint8), CHECKER)
    assert not d.found and d.n_corners == 0
    assert "no checkerboard" in d.reason and "nothing board-like" in d.reason and "blank" in d.reason, d.reason
    cam = default_camera(640, 640)
    env = environment(np.random.default_rng(7))
    empty = render_mirror_image(cam, 640, 640, lambda o, d: env(d), rng=np.random.default_rng(8), supersample=2)
    d = detect_board(empty, CHECKER)
    assert not d.found and "no checkerboard" in d.reason and "nothing board-like" in d.reason, d.reason


# ---------------------------------------------------------------------------------------------
# the real images
# ---------------------------------------------------------------------------------------------
@pytest.mark.skipif(not REAL.is_dir(), reason=f"shared real images not found at {REAL}")
def test_real_images_as_many_as_opencv_and_the_same_corners():
    ref = np.load(REAL / "opencv_corners_ours.npz")
    cols, rows = (int(v) for v in ref["pattern"])
    board = Checkerboard(cols, rows, 0.02)
    files = sorted(REAL.glob("*.jpg"), key=lambda p: int(p.stem))
    dets = detect_all([str(f) for f in files], board, files=[f.name for f in files])
    found = {d.file for d in dets if d.found}
    print(f"real images: panocal {len(found)} of {len(files)}, OpenCV {len(ref['names'])}")
    assert len(found) >= len(ref["names"]), [(d.file, d.reason) for d in dets if not d.found]
    dist = []
    for name, pts in zip(ref["names"], ref["image_points"]):
        d = next(d for d in dets if d.file == name)
        if not d.found:
            continue
        dd, _ = cKDTree(pts.reshape(-1, 2)).query(d.corners_px)
        assert np.median(dd) < 0.5, (name, np.median(dd))
        dist.append(dd)
    dist = np.concatenate(dist)
    print(f"real images: distance to OpenCV's corners median {np.median(dist):.3f} px, "
          f"{np.mean(dist < 0.5):.1%} within 0.5 px")
    # OpenCV's own 5x5 cornerSubPix slides off a few strongly stretched corners by several px
    assert np.mean(dist < 0.5) > 0.9


# ---------------------------------------------------------------------------------------------
# ChArUco at 640 px: markers too small to decode, the chessboard found as a plain checkerboard
# ---------------------------------------------------------------------------------------------
def test_charuco_chessboard_corners_are_its_object_points():
    """The fallback relies on this: the ChArUco corners are the (sx-1) x (sy-1) chessboard's inner
    corners, row by row with x fastest, ids 0..N-1."""
    from panocal.calibration.detect import _charuco_grid

    grid = _charuco_grid(CHARUCO)
    assert np.allclose(CHARUCO.object_points(), grid.object_points(), atol=1e-7)
    assert np.array_equal(CHARUCO.corner_ids, np.arange(grid.cols * grid.rows))


@pytest.fixture(scope="module")
def charuco_640():
    out = []
    for seed in (0,):  # one set of views: the fallback's cases are in it, and each costs seconds
        cam, views = _render(640, CHARUCO, seed)
        rough = rough_model(estimate_mirror_circle([v.image for v in views]), (640, 640))
        out += [(v, detect_board(v.image, CHARUCO, model=rough)) for v in views]
    return out


def test_charuco_at_640_px_found_through_its_chessboard(charuco_640):
    n = len(charuco_640)
    found = [d for _, d in charuco_640 if d.found]
    methods = [d.method for d in found]
    print(f"charuco @ 640: {len(found)} of {n}; methods {sorted(set(methods))}, "
          f"{sum(m.endswith('chessboard') for m in methods)} by the chessboard fallback")
    assert len(found) >= 0.95 * n, [d.reason for _, d in charuco_640 if not d.found]
    assert any(m.endswith("chessboard") for m in methods)
    errs = []
    n_all = len(CHARUCO.object_points())
    for v, d in charuco_640:
        if not d.found:
            continue
        gt = v.corners_px
        e = np.linalg.norm(d.corners_px - gt[d.ids], axis=1)
        if d.method.endswith("chessboard"):
            # corners a second saddle refinement does not confirm are dropped, and said so
            assert d.reason and (d.n_corners == n_all or "dropped" in d.reason)
            e_turned = np.linalg.norm(d.corners_px - gt[n_all - 1 - d.ids], axis=1)
            if "markers" in d.reason and "without" not in d.reason:  # markers fixed the orientation
                assert np.median(e) < 0.3, d.reason
            elif np.median(e_turned) < np.median(e):
                e = e_turned  # the 180-degree turn, told in the reason
        errs.append(e)
        assert np.median(e) < 0.3, (d.method, d.reason, d.ids, np.round(e, 1))
    e = np.concatenate(errs)
    print(f"charuco @ 640: median {np.median(e):.3f} px, p95 {np.percentile(e, 95):.3f} px")
    assert np.median(e) < 0.1
    assert np.percentile(e, 95) < 0.35  # 0.23 px measured; unconfirmed corners dropped


def test_detection_is_the_same_on_every_call(charuco_640):
    """OpenCV's SB detector samples with OpenCV's global RNG; seeded per call, the same image gives
    the same detection whatever ran before (unseeded, one 640 px view alternated between the
    perspective and a wrong raw-image detection)."""
    v, d0 = next((v, d) for v, d in charuco_640 if d.method.endswith("chessboard"))
    rough = rough_model(estimate_mirror_circle([v.image]), (640, 640))
    runs = [detect_board(v.image, CHARUCO, model=rough) for _ in range(3)]
    for d in runs[1:]:
        assert d.method == runs[0].method and np.array_equal(d.ids, runs[0].ids)
        assert np.array_equal(d.corners_px, runs[0].corners_px)


def test_grid_irregularity_tells_a_board_from_a_scrambled_grid(charuco_set):
    from panocal.calibration.detect import MAX_IRREGULARITY, _grid_irregularity

    cam, views = charuco_set
    ids = CHARUCO.corner_ids
    for v in views[:4]:
        q = v.corners_px[ids]
        assert _grid_irregularity(cam, q, ids, CHARUCO) < 0.05 * MAX_IRREGULARITY  # a plane: a homography
        swapped = ids.copy()
        swapped[[0, 7]] = swapped[[7, 0]]  # two corners exchanged
        assert _grid_irregularity(cam, q, swapped, CHARUCO) > MAX_IRREGULARITY
    assert np.isnan(_grid_irregularity(None, q, ids, CHARUCO))


def test_a_charuco_board_cut_by_the_rim_is_not_searched_for_whole(monkeypatch):
    """Its whole chessboard is not in the image: the search for it (seconds of findChessboardCornersSB
    per view) cannot succeed, so it is skipped, and the corners that are there are kept."""
    from panocal.calibration import detect
    from panocal.synth.failure_sets import make_set

    s = make_set("rim-cut", seed=1, n_views=6, width=640, height=640, render=True)
    images = list(s.images.values())
    circle = detect.estimate_mirror_circle(images)
    model = detect.rough_model(circle, s.image_size)
    calls = []
    real = detect._find_charuco_chessboard
    monkeypatch.setattr(detect, "_find_charuco_chessboard", lambda *a, **k: calls.append(1) or real(*a, **k))
    det = detect.detect_board(images[0], s.board, model=model, circle=circle)  # a board half beyond the rim
    assert det.found and det.n_corners >= 12
    assert detect._reaches_rim(det.corners_px, det.ids, s.board, model)
    assert calls == []
    whole = detect.detect_board(images[3], s.board, model=model, circle=circle)  # a whole board
    assert whole.found and whole.n_corners == len(s.board.object_points())
    assert not detect._reaches_rim(whole.corners_px, whole.ids, s.board, model)


def test_corners_far_beyond_a_wrong_rim_prove_the_rim_wrong():
    """Nothing is imaged beyond the mirror's rim: corners confirmed as saddle points more than a
    board square beyond the model's rim show that the rim (a rough model's, from a circle estimated
    wrong) is wrong, and none is dropped for it (sweep camera 7020: a rim cut by the frame on every
    side, estimated at 155 px for 502; all 80 corners of every view were confirmed and dropped). Near
    a right rim, the corners the dark beyond it pulls are still dropped."""
    from panocal.calibration.corners import _clear_of_rim
    from panocal.models import UnifiedCamera

    board = Checkerboard(10, 8, 0.06)
    ids = np.arange(80)
    gx, gy = np.meshgrid(np.arange(10), np.arange(8))
    q = np.c_[gx.ravel(), gy.ravel()] * 20.0 + [420.0, 300.0]          # 20 px squares, 420..600 px right
    wrong = UnifiedCamera(xi=0.96, gamma=369.0, cx=332.0, cy=282.0, rim_radius=155.0)
    assert wrong.rim_image_radius < 300
    assert _clear_of_rim(wrong, q, ids, board, np.ones(80, bool)).all()
    right = UnifiedCamera(xi=0.96, gamma=369.0, cx=332.0, cy=282.0, rim_radius=502.0)
    r = np.hypot(*(q - [332.0, 282.0]).T)
    near = r > right.rim_image_radius - 4.0
    q_near = q.copy()
    q_near[:3] = [332.0 + right.rim_image_radius - 1.0, 282.0]               # three corners at the rim
    kept = _clear_of_rim(right, q_near, ids, board, np.ones(80, bool))
    assert not kept[:3].any() and kept[3:][~near[3:]].all()
