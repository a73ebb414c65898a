"""Strongly curved boards: fisheyes of 180 to 200 degrees and fisheye-like unified cameras (xi > 1).

Boards close to the camera and centred 60 to 100 degrees from its axis bend strongly in the image (a
row's sagitta reaches 12 to 15 % of its chord) and every view here has corners beyond 90 degrees
from the axis. The image circle of a fisheye has no hole, and gets a fisheye-like rough model
(:func:`~panocal.calibration.circle.fisheye_rough_model`); the perspective views made with it
straighten the boards enough for OpenCV's detectors, whose corners are then refined in the image.

Measured on these sets (640 px, 10 views each): panocal 10/10 (Kannala-Brandt 200 degrees) and 9/10
(unified xi = 2.0) boards with the rough model, OpenCV's findChessboardCorners + SB on the raw image
10/10 and 7/10; corner error median 0.065 px, max 0.3 px (OpenCV: median 0.18-0.21 px, max 8.6-10 px).
Before the fisheye rough model (a hyperbolic mirror's, with a 6 px "hole" found in the fisheye's
centre): 10/10 and 8/10, max 0.3 and 18 px.
"""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from panocal.calibration.boards import Checkerboard
from panocal.calibration.detect import detect_board, estimate_mirror_circle, rough_model
from panocal.models import UnifiedCamera
from panocal.synth.boards import board_points_px, environment, random_board_poses, render_board_view
from panocal.synth.render import ImageEffects

SIZE = 640
R_RIM = 0.96 * SIZE / 2
BOARD = Checkerboard(9, 6, 0.03)
N_VIEWS = 10


def _kannala_brandt_200():
    models = pytest.importorskip("panocal.models")
    if not hasattr(models, "KannalaBrandtCamera"):
        pytest.skip("no KannalaBrandtCamera in panocal.models")
    from panocal.models.kannala_brandt import kb_theta_d

    k = (-0.01, 0.002, 0.0, 0.0)
    th = math.radians(100.0)
    f = R_RIM / float(kb_theta_d(th, k))
    return models.KannalaBrandtCamera(fx=f, fy=f, cx=(SIZE - 1) / 2, cy=(SIZE - 1) / 2, k1=k[0], k2=k[1], k3=k[2],
                                      k4=k[3], rim_radius=R_RIM, max_theta=th)


def _unified(xi: float, rim_elevation_deg: float = 10.0) -> UnifiedCamera:
    """A fisheye-like unified camera: no hole, the image circle at ``rim_elevation_deg`` above the
    horizon (100 degrees from the axis), a little radial distortion."""
    eta = math.radians(rim_elevation_deg)
    gamma = R_RIM * (xi - math.sin(eta)) / math.cos(eta)
    return UnifiedCamera(xi=xi, gamma=gamma, cx=(SIZE - 1) / 2, cy=(SIZE - 1) / 2, rim_radius=R_RIM,
                         distortion=(0.02, -0.002, 0.0, 0.0))


def _near_rim_views(cam, seed: int):
    """N_VIEWS boards 0.15-0.35 m away whose centre is 60 to 100 degrees from the axis (the poses of
    random_board_poses for the camera with a hole out to 60 degrees), every corner in view and some
    beyond 90 degrees from the axis; rendered through ``cam`` itself (no hole)."""
    rng = np.random.default_rng(seed)
    th = math.radians(60.0)
    r60 = float(np.hypot(*(cam.project(np.array([math.sin(th), 0.0, -math.cos(th)])) - [cam.cx, cam.cy])))
    T = random_board_poses(replace(cam, hole_radius=r60), BOARD, 400 * N_VIEWS, rng=rng, distance=(0.15, 0.35),
                           tilt_deg=(0.0, 45.0), wholly_visible=False)
    q = board_points_px(cam, BOARD.object_points(), T, SIZE, SIZE)
    d = cam.unproject(np.where(np.isfinite(q), q, 0.0).reshape(-1, 2)).reshape(len(T), -1, 3)
    beyond = (np.arccos(np.clip(-d[..., 2], -1.0, 1.0)) > math.pi / 2).any(axis=-1)
    T = T[np.isfinite(q).all(axis=(-1, -2)) & beyond][:N_VIEWS]
    assert len(T) == N_VIEWS
    env = environment(rng)
    effects = ImageEffects(blur_sigma_px=0.8, read_noise=0.008)
    return [render_board_view(cam, BOARD, t, SIZE, SIZE, rng=rng, effects=effects, supersample=2, background=env)
            for t in T]


@pytest.fixture(scope="module", params=["kannala_brandt_200", "unified_xi2"])
def curved(request):
    cam = _kannala_brandt_200() if request.param == "kannala_brandt_200" else _unified(2.0)
    return request.param, cam, _near_rim_views(cam, seed=7)


def _opencv(img: np.ndarray) -> np.ndarray | None:
    """OpenCV as a user runs it on the raw image: the classic detector, the SB one where it fails."""
    ok, c = cv2.findChessboardCorners(img, BOARD.pattern_size, cv2.CALIB_CB_ADAPTIVE_THRESH
                                      | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        ok, c = cv2.findChessboardCornersSB(img, BOARD.pattern_size, cv2.CALIB_CB_EXHAUSTIVE)
    return c.reshape(-1, 2) if ok else None


def _errors(q, ids, truth):
    """Distances (px) from the truth, up to the checkerboard's half turn."""
    e = np.linalg.norm(q - truth[ids], axis=1)
    e2 = np.linalg.norm(q - truth[len(truth) - 1 - ids], axis=1)
    return e if np.median(e) <= np.median(e2) else e2


def test_the_boards_are_strongly_curved_and_reach_beyond_90_degrees(curved):
    _, cam, views = curved
    for v in views:
        d = cam.unproject(v.corners_px)
        assert np.degrees(np.arccos(-d[:, 2])).max() > 90.0
    g = np.stack([v.corners_px.reshape(BOARD.rows, BOARD.cols, 2) for v in views])
    chord = np.linalg.norm(g[:, :, -1] - g[:, :, 0], axis=-1)
    mid = 0.5 * (g[:, :, 0] + g[:, :, -1])
    sagitta = np.linalg.norm(g[:, :, BOARD.cols // 2] - mid, axis=-1)
    assert (sagitta / chord).max() > 0.08  # rows bent by 8 % of their length or more


def test_a_fisheye_circle_has_no_hole_and_gets_a_fisheye_rough_model(curved):
    _, _, views = curved
    circle = estimate_mirror_circle([v.image for v in views])
    assert circle.ok and circle.hole_radius_px is None, circle
    assert abs(circle.rim_radius_px - R_RIM) < 2.0
    model = rough_model(circle, (SIZE, SIZE))
    assert isinstance(model, UnifiedCamera) and model.xi > 1.0
    assert abs(math.degrees(model.rim_elevation) - 5.0) < 1e-6


def test_curved_boards_found_as_often_as_opencv_and_accurate(curved):
    """With the rough model of the image circle, at least as many boards as OpenCV's detectors on
    the raw image, and every corner within 1 px of the truth (median under 0.1 px, 95 % under
    0.25 px); OpenCV's corners on the same boards reach 8 to 20 px off."""
    name, _, views = curved
    images = [v.image for v in views]
    circle = estimate_mirror_circle(images)
    model = rough_model(circle, (SIZE, SIZE))
    dets = [detect_board(img, BOARD, model=model) for img in images]
    found = sum(d.found for d in dets)
    by_opencv = sum(_opencv(img) is not None for img in images)
    print(f"{name}: panocal {found}/{len(views)}, OpenCV {by_opencv}/{len(views)}")
    assert found >= by_opencv and found >= 0.9 * len(views), [d.reason for d in dets if not d.found]
    e = np.concatenate([_errors(d.corners_px, d.ids, v.corners_px) for d, v in zip(dets, views) if d.found])
    print(f"{name}: corner error median {np.median(e):.3f} px, p95 {np.percentile(e, 95):.3f}, max {e.max():.2f}")
    assert np.median(e) < 0.1 and np.percentile(e, 95) < 0.25 and e.max() < 1.0
    for d in dets:
        if d.found:
            assert d.n_corners >= 0.9 * len(BOARD.object_points())


def test_the_views_work_with_the_true_fisheye_model(curved):
    """The perspective views are made with any central model: with the true one (a Kannala-Brandt
    lens beyond 90 degrees, or the unified model with xi > 1) the boards are found as accurately."""
    _, cam, views = curved
    dets = [detect_board(v.image, BOARD, model=cam) for v in views]
    assert sum(d.found for d in dets) >= 0.9 * len(views)
    e = np.concatenate([_errors(d.corners_px, d.ids, v.corners_px) for d, v in zip(dets, views) if d.found])
    assert np.median(e) < 0.1 and e.max() < 1.0
