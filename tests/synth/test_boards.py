"""Boards seen through the catadioptric camera: the ground truth must agree with the pixels."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from panocal.errors import ParameterError
from panocal.geometry.poses import T_from_R_t, rot_x, transform
from panocal.synth.boards import (
    INK_ALBEDO,
    PAPER_ALBEDO,
    CharucoBoard,
    Checkerboard,
    board_points_px,
    board_wholly_visible,
    environment,
    random_board_poses,
    render_board_set,
    render_board_view,
)
from panocal.synth.camera import default_camera
from panocal.synth.render import ImageEffects

W = 640  # most tests use a 640 x 640 mirror image
CHECKER = Checkerboard(7, 5, 0.06)
NEAR = (0.3, 0.55)  # distance range (m) that makes the 6 cm squares 8-20 px wide at 640 px


def facing_pose(board, eta, phi, dist, *, away=False, extra=np.eye(3)):
    """T_mirror_board with the sheet's centre at elevation eta, azimuth phi (rad), distance dist (m) from F.

    The printed face (-z) looks at F, or away from it when ``away``; ``extra`` rotates the board
    about its centre (board frame).
    """
    z = np.array([math.cos(eta) * math.cos(phi), math.cos(eta) * math.sin(phi), math.sin(eta)])
    x = np.array([-math.sin(phi), math.cos(phi), 0.0])
    R = np.column_stack([x, np.cross(z, x), z]) @ extra
    if away:
        R = R @ np.diag([1.0, -1.0, -1.0])
    return T_from_R_t(R, dist * z - R @ board.centre())


def grid_spacing_px(q, rows, cols):
    """Smallest distance (px) between neighbouring corners of a (rows*cols, 2) grid."""
    g = q.reshape(rows, cols, 2)
    return min(np.nanmin(np.linalg.norm(np.diff(g, axis=0), axis=-1)),
               np.nanmin(np.linalg.norm(np.diff(g, axis=1), axis=-1)))


def subpix_errors(view, rows, cols, offset=(1.0, 0.0)):
    """cornerSubPix started 1 px off every visible ground-truth corner -> distance (px) from ground truth."""
    gt = view.corners_px[view.visible]
    win = max(2, int(0.4 * grid_spacing_px(view.corners_px, rows, cols)))
    start = (gt + offset).astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    ref = cv2.cornerSubPix(view.image, start, (win, win), (-1, -1), crit).reshape(-1, 2)
    return np.linalg.norm(ref - gt, axis=1)


@pytest.fixture(scope="module")
def cam():
    return default_camera(W, W)


@pytest.fixture(scope="module")
def checker_views(cam):
    """Six checkerboard views at 640 px with the default effects (blur, vignetting, noise)."""
    return render_board_set(cam, CHECKER, 6, rng=np.random.default_rng(11), width=W, height=W, distance=NEAR)


# ---------------------------------------------------------------------------------------------
# board definitions
# ---------------------------------------------------------------------------------------------
def test_checkerboard_geometry_and_albedo():
    b = Checkerboard(4, 3, 0.1)
    p = b.object_points()
    assert p.shape == (12, 3) and np.all(p[:, 2] == 0)
    assert np.allclose(p[:4, 0], [0.0, 0.1, 0.2, 0.3]) and np.allclose(p[4], [0.0, 0.1, 0.0])  # x fastest
    assert np.allclose(b.extent(), [-0.2, 0.5, -0.2, 0.4])  # one square of pattern + one of margin
    a = b.albedo([[-0.05, -0.05], [0.05, -0.05], [0.05, 0.05], [0.35, 0.15], [-0.15, 0.0], [0.45, 0.35]])
    assert np.allclose(a, [INK_ALBEDO, PAPER_ALBEDO, INK_ALBEDO, INK_ALBEDO, PAPER_ALBEDO, PAPER_ALBEDO])


def _agreement_with_print(b: CharucoBoard, n: int = 40) -> float:
    """Fraction of the pixels of OpenCV's print of ``b`` (``generateImage``, ``n`` px a square) whose
    ink or paper the albedo, sampled at their centres, gives."""
    img = b.cv_board().generateImage((b.squares_x * n, b.squares_y * n), marginSize=0, borderBits=1)
    ys, xs = np.mgrid[0:b.squares_y * n, 0:b.squares_x * n]
    s = b.square
    xy = np.stack([(xs.ravel() + 0.5) * s / n - s, (ys.ravel() + 0.5) * s / n - s], -1)
    a = b.albedo(xy).reshape(img.shape)
    return float(np.mean((a > 0.5 * (INK_ALBEDO + PAPER_ALBEDO)) == (img > 127)))


def test_charuco_matches_opencv():
    b = CharucoBoard(5, 7, 0.04, 0.03)
    cvb = b.cv_board()
    assert np.allclose(b.object_points() + [0.04, 0.04, 0.0], cvb.getChessboardCorners())
    assert np.array_equal(b.corner_ids, np.arange(24))
    # the albedo is OpenCV's print
    assert _agreement_with_print(b) > 0.995
    # beyond the pattern is white margin, and a ray can land anywhere on the sheet
    x0, x1, y0, y1 = b.extent()
    assert np.allclose([x0, x1, y0, y1], [-0.08, 0.20, -0.08, 0.28])
    assert np.allclose(b.albedo([[x0 + 0.01, 0.0], [0.0, y1 - 0.01]]), PAPER_ALBEDO)


def test_a_charuco_board_opencv_cannot_draw_at_the_default_texels_is_drawn_at_a_neighbouring_count():
    """OpenCV 5.1's generateImage fails an assertion for an 11x5 board of 0.0369 m markers on 0.05 m
    squares at 120 texels a square (sweep camera 12103: the bench could not render it); the albedo
    comes from the nearest count it draws, and is still its print (sampled at 40 px a square)."""
    assert _agreement_with_print(CharucoBoard(11, 5, 0.05, 0.0369, "DICT_4X4_250")) > 0.99


@pytest.mark.parametrize("make, name", [
    (lambda: Checkerboard(1, 5, 0.04), "cols"),
    (lambda: Checkerboard(5, 1, 0.04), "rows"),
    (lambda: Checkerboard(5.5, 4, 0.04), "cols"),
    (lambda: Checkerboard(5, 4, 0.0), "square"),
    (lambda: Checkerboard(5, 4, -0.04), "square"),
    (lambda: Checkerboard(5, 4, 0.04, margin=-1.0), "margin"),
    (lambda: CharucoBoard(1, 5, 0.04, 0.03), "squares_x"),
    (lambda: CharucoBoard(5, 5, 0.0, 0.03), "square"),
    (lambda: CharucoBoard(5, 5, 0.04, 0.05), "marker"),
    (lambda: CharucoBoard(5, 5, 0.04, 0.03, dictionary="DICT_NOPE"), "dictionary"),
    (lambda: CharucoBoard(12, 12, 0.04, 0.03, dictionary="DICT_4X4_50"), "DICT_4X4_50"),
    (lambda: random_board_poses(default_camera(W, W), CHECKER, 1, rng=np.random.default_rng(0),
                                distance=(1.0, 0.5)), "distance"),
    (lambda: random_board_poses(default_camera(W, W), CHECKER, 1, rng=np.random.default_rng(0),
                                tilt_deg=(0, 120)), "tilt_deg"),
])
def test_bad_arguments_raise_parameter_error(make, name):
    with pytest.raises(ParameterError, match=name):
        make()


# ---------------------------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------------------------
def test_render_is_deterministic():
    cam = default_camera(320, 320)
    board = Checkerboard(4, 3, 0.06)
    T = random_board_poses(cam, board, 1, rng=np.random.default_rng(3))
    assert np.array_equal(T, random_board_poses(cam, board, 1, rng=np.random.default_rng(3)))
    v1 = render_board_view(cam, board, T[0], 320, 320, rng=np.random.default_rng(5))
    v2 = render_board_view(cam, board, T[0], 320, 320, rng=np.random.default_rng(5))
    v3 = render_board_view(cam, board, T[0], 320, 320, rng=np.random.default_rng(6))
    assert np.array_equal(v1.image, v2.image)
    assert not np.array_equal(v1.image, v3.image)
    assert np.array_equal(v1.corners_px, v3.corners_px, equal_nan=True)  # ground truth does not depend on rng


@pytest.mark.parametrize("dtype, npdtype", [("uint8", np.uint8), ("uint16", np.uint16), ("float32", np.float32)])
def test_image_dtype_follows_effects(dtype, npdtype):
    cam = default_camera(160, 160)
    T = facing_pose(CHECKER, -0.3, 0.5, 0.5)
    v = render_board_view(cam, CHECKER, T, 160, 160, rng=np.random.default_rng(0),
                          effects=ImageEffects(dtype=dtype), supersample=2)
    assert v.image.dtype == npdtype and v.image.shape == (160, 160)


def test_environment_is_smooth_low_contrast_and_brighter_above_horizon():
    env = environment(np.random.default_rng(4))
    rng = np.random.default_rng(0)
    d = rng.standard_normal((5000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = env(d)
    assert np.all((r >= 0) & (r <= 1))
    up, down = r[d[:, 2] > 0.3].mean(), r[d[:, 2] < -0.3].mean()
    assert up > down + 0.15
    # smooth: a 1 mrad step (about a pixel) changes the radiance by far less than a board edge
    d2 = d + 1e-3 * rng.standard_normal(d.shape)
    d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
    assert np.max(np.abs(env(d2) - r)) < 5e-3


def test_back_and_edge_on_boards_show_no_corners(cam):
    eff = ImageEffects.ideal()
    front = render_board_view(cam, CHECKER, facing_pose(CHECKER, -0.3, 1.0, 0.5), W, W,
                              rng=np.random.default_rng(0), effects=eff, supersample=1)
    assert front.visible.all() and front.wholly_visible
    back = render_board_view(cam, CHECKER, facing_pose(CHECKER, -0.3, 1.0, 0.5, away=True), W, W,
                             rng=np.random.default_rng(0), effects=eff, supersample=1, background=0.6)
    assert not back.visible.any() and not back.wholly_visible
    # where the corners would be, the image shows the board's uniform grey back
    q = cam.project(transform(back.T_mirror_board, CHECKER.object_points()))
    assert np.isfinite(q).all()
    i = np.rint(q).astype(int)
    assert np.allclose(back.image[i[:, 1], i[:, 0]], 0.3)
    # seen from behind at a grazing 1 degree: still invisible, though the points project to pixels
    graze = facing_pose(CHECKER, -0.3, 1.0, 0.5, extra=rot_x(math.radians(91.0)))
    assert np.isfinite(cam.project(transform(graze, CHECKER.object_points()))).any()
    assert np.isnan(board_points_px(cam, CHECKER.object_points(), graze, W, W)).all()


# ---------------------------------------------------------------------------------------------
# the ground truth agrees with the pixels
# ---------------------------------------------------------------------------------------------
def test_corner_subpix_matches_ground_truth_with_effects(checker_views):
    assert all(v.wholly_visible and v.visible.all() for v in checker_views)
    e = np.concatenate([subpix_errors(v, CHECKER.rows, CHECKER.cols) for v in checker_views])
    assert np.median(e) < 0.1 and np.percentile(e, 95) < 0.25, (np.median(e), np.percentile(e, 95))


def test_corner_subpix_matches_ground_truth_ideal(cam):
    views = render_board_set(cam, CHECKER, 4, rng=np.random.default_rng(12), width=W, height=W,
                             effects=ImageEffects.ideal(), distance=NEAR)
    assert views[0].image.dtype == np.float32
    e = np.concatenate([subpix_errors(v, CHECKER.rows, CHECKER.cols) for v in views])
    assert np.median(e) < 0.1 and np.percentile(e, 95) < 0.25, (np.median(e), np.percentile(e, 95))


def test_find_chessboard_corners_matches_ground_truth(checker_views):
    found = 0
    for v in checker_views:
        ok, c = cv2.findChessboardCorners(v.image, CHECKER.pattern_size,
                                          flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok:
            continue
        found += 1
        d = np.linalg.norm(c.reshape(-1, 2)[:, None] - v.corners_px[None], axis=-1)
        assert len(set(d.argmin(axis=1))) == len(v.corners_px)  # one detection per corner
        assert d.min(axis=1).max() < 0.5
    assert found >= 2, f"findChessboardCorners found the board in {found}/{len(checker_views)} views"


def test_charuco_detected_only_on_flipped_image():
    w = 960
    cam = default_camera(w, w)
    board = CharucoBoard(5, 7, 0.06, 0.036)
    views = render_board_set(cam, board, 3, rng=np.random.default_rng(3), width=w, height=w,
                             distance=(0.35, 0.55), tilt_deg=(0, 40))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX  # without it, 1 corner in ~500 is px off
    det = cv2.aruco.CharucoDetector(board.cv_board(), cv2.aruco.CharucoParameters(), params)
    n_flipped = n_plain = corners_checked = 0
    for v in views:
        gt = dict(zip(v.corner_ids.tolist(), v.corners_px))
        cc, ci, _, mi = det.detectBoard(np.ascontiguousarray(v.image[:, ::-1]))
        _, ci_plain, _, mi_plain = det.detectBoard(v.image)
        n_flipped += 0 if mi is None else len(mi)
        n_plain += 0 if mi_plain is None else len(mi_plain)
        assert ci_plain is None or len(ci_plain) == 0  # a mirrored print gives no ChArUco corners
        if ci is None:
            continue
        q = cc.reshape(-1, 2).astype(float)
        q[:, 0] = w - 1 - q[:, 0]
        for k, qk in zip(ci.ravel().tolist(), q):
            assert np.linalg.norm(qk - gt[k]) < 0.5, (k, qk, gt[k])
            corners_checked += 1
    assert n_flipped >= 10 and corners_checked >= 10
    # DICT_4X4_50 ids 8 and 9 are mirror-symmetric, so a few markers are found unflipped
    assert n_plain < n_flipped / 3


def test_distorted_misaligned_ground_truth():
    model = default_camera(W, W, distortion=(0.02, 0.0, 0.0, 0.0),
                           misalignment=(math.radians(0.3), 0.0, 0.0005, 0.0, 0.0))
    assert not model.central
    views = render_board_set(model, CHECKER, 2, rng=np.random.default_rng(21), width=W, height=W, distance=NEAR)
    e = np.concatenate([subpix_errors(v, CHECKER.rows, CHECKER.cols) for v in views])
    assert np.median(e) < 0.1 and np.percentile(e, 95) < 0.25, (np.median(e), np.percentile(e, 95))
    ideal = default_camera(W, W)
    for v in views:
        # the ideal model's ground truth would be several px off: the test sees the non-ideal effects
        q_ideal = ideal.project(transform(v.T_mirror_board, CHECKER.object_points()))
        assert np.nanmedian(np.linalg.norm(q_ideal - v.corners_px, axis=1)) > 1.0


# ---------------------------------------------------------------------------------------------
# visibility and poses
# ---------------------------------------------------------------------------------------------
def test_wholly_visible_false_beyond_rim(cam):
    pts = CHECKER.object_points()
    etas = np.linspace(cam.rim_elevation - 0.6, cam.rim_elevation + 0.5, 221)
    poses = np.stack([facing_pose(CHECKER, eta, -2.0, 0.6) for eta in etas])
    vis = np.isfinite(board_points_px(cam, pts, poses, W, W)).all(axis=-1)  # (221, N)
    wholly = board_wholly_visible(cam, CHECKER, poses, W, W)
    assert wholly[0] and not wholly[-1] and not vis[-1].any()
    assert not np.any(wholly & ~vis.all(axis=1))
    # poses whose corners are all seen but whose white margin crosses the rim are not wholly visible
    margin_cut = vis.all(axis=1) & ~wholly
    assert margin_cut.any()
    v = render_board_view(cam, CHECKER, poses[np.flatnonzero(margin_cut)[0]], W, W,
                          rng=np.random.default_rng(0), supersample=1)
    assert v.visible.all() and not v.wholly_visible
    # partly beyond the rim: some corners are seen, some not
    partly = vis.any(axis=1) & ~vis.all(axis=1)
    v = render_board_view(cam, CHECKER, poses[np.flatnonzero(partly)[0]], W, W,
                          rng=np.random.default_rng(0), supersample=1)
    assert v.visible.any() and not v.visible.all() and not v.wholly_visible
    assert np.isnan(v.corners_px[~v.visible]).all() and np.isfinite(v.corners_px[v.visible]).all()


def test_random_board_poses(cam):
    n = 8
    T = random_board_poses(cam, CHECKER, n, rng=np.random.default_rng(2), distance=NEAR, tilt_deg=(10, 40))
    assert T.shape == (n, 4, 4)
    R = T[:, :3, :3]
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12) and np.allclose(np.linalg.det(R), 1.0)
    assert board_wholly_visible(cam, CHECKER, T, W, W).all()
    c = transform(T, CHECKER.centre())
    dist = np.linalg.norm(c, axis=1)
    assert np.all((dist >= NEAR[0] - 1e-9) & (dist <= NEAR[1] + 1e-9))
    eta = np.arcsin(c[:, 2] / dist)
    assert np.all((eta >= cam.hole_elevation) & (eta <= cam.rim_elevation))
    # the printed face (-z) is tilted by 10..40 degrees away from looking straight at F
    tilt = np.degrees(np.arccos(np.einsum("bi,bi->b", -R[:, :, 2], -c / dist[:, None])))
    assert np.all((tilt > 10 - 1e-6) & (tilt < 40 + 1e-6))
    # without the filter, some draws are not wholly visible, so the filter does something
    T_any = random_board_poses(cam, CHECKER, 40, rng=np.random.default_rng(2), distance=NEAR, wholly_visible=False)
    assert not board_wholly_visible(cam, CHECKER, T_any, W, W).all()
    with pytest.raises(ParameterError, match="wholly visible"):
        random_board_poses(cam, Checkerboard(20, 20, 0.1), 1, rng=np.random.default_rng(0),
                           distance=(0.4, 0.5), max_tries=50)
