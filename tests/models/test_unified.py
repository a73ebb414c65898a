"""The unified camera is cv2.omnidir's model exactly (xi below, at and above 1, with distortion) and EUCM."""

import math

import cv2
import numpy as np
import pytest

from panocal.errors import ParameterError
from panocal.models import MODELS, HyperbolicCamera, S_cv_mirror, UnifiedCamera

XIS = [0.0, 0.6, 0.95, 1.0, 1.4, 2.5]
DIST = (0.05, -0.002, 0.0015, -0.001)  # radius stays monotonic over the image (no fold)


def cam_of(xi, distortion=(0.0, 0.0, 0.0, 0.0), **kw):
    return UnifiedCamera(xi=xi, gamma=420.0 * (1 + xi), cx=639.5, cy=481.25, distortion=distortion, **kw)


def visible_points(cam, rng, n=3000):
    p = rng.normal(size=(n, 3)) * [2.0, 2.0, 1.0] - [0.0, 0.0, 0.8]
    q = cam.project(p)
    # pixels of a 1280 x 960 image and a margin (near the edge of the view they run off to infinity)
    with np.errstate(invalid="ignore"):
        ok = np.all((q > -300) & (q < [1580, 1260]), axis=1)
    assert ok.sum() > n // 5
    return p[ok], q[ok]


@pytest.mark.parametrize("xi", XIS)
def test_agrees_with_opencv_omnidir(rng, xi):
    for dist in ((0.0, 0.0, 0.0, 0.0), DIST):
        cam = cam_of(xi, dist)
        p, q = visible_points(cam, rng, 1500)
        o = cam.opencv_params()
        assert float(o["xi"][0, 0]) == xi and np.array_equal(o["D"][0], dist)
        q_cv, _ = cv2.omnidir.projectPoints((p @ S_cv_mirror.T).reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                            o["K"], xi, o["D"])
        assert np.abs(q_cv.reshape(-1, 2) - q).max() < 1e-6
        d = cam.unproject(q)
        assert np.abs(d - p / np.linalg.norm(p, axis=1, keepdims=True)).max() < 1e-9
        assert np.abs(cam.project(d) - q).max() < 1e-9


def test_strong_distortion_stays_one_to_one(rng):
    """Beyond the radius where k1, k2 fold the image back, nothing is seen (two directions would share
    a pixel); within it, project and unproject invert each other."""
    cam = cam_of(0.0, (0.05, -0.012, 0.0, 0.0))
    r_fold = cam.fold_radius
    assert r_fold == pytest.approx(math.sqrt((0.15 + math.sqrt(0.15**2 + 4 * 0.06)) / 0.12))
    u = np.array([[0.999 * r_fold, 0.0], [1.001 * r_fold, 0.0], [2.0 * r_fold, 0.0]])
    p = np.column_stack([u, -np.ones(3)])  # xi = 0: u = p_xy / -p_z
    q = cam.project(p)
    assert np.isfinite(q[0]).all() and np.isnan(q[1:]).all()
    assert np.isnan(cam.project(p[1:], check=True)).all()
    p, q = visible_points(cam, rng, 3000)
    d = cam.unproject(q)
    assert np.abs(d - p / np.linalg.norm(p, axis=1, keepdims=True)).max() < 1e-9
    assert cam_of(0.5).fold_radius == math.inf and cam_of(0.5, (0.1, 0.01, 0, 0)).fold_radius == math.inf


@pytest.mark.parametrize("xi", [0.3, 1.0, 1.8])
def test_agrees_with_pycolmap_eucm(rng, xi):
    cam = cam_of(xi)
    p, q = visible_points(cam, rng, 1500)
    cc = cam.to_pycolmap(1280, 960)
    assert cc.model_name == "EUCM"
    q_colmap = cc.img_from_cam(p @ S_cv_mirror.T, check_cheirality=False) - 0.5
    assert np.abs(q_colmap - q).max() < 1e-8
    back = UnifiedCamera.from_pycolmap(cc)
    assert np.allclose(back.params, cam.params, rtol=1e-12)
    with pytest.raises(ParameterError, match="distortion"):
        cam_of(xi, DIST).to_pycolmap(1280, 960)


def test_equals_the_hyperbolic_model_it_stands_for(rng):
    hyp = HyperbolicCamera(a=0.03, b=0.025, f=1500.0, cx=639.5, cy=641.25)
    xi, gamma = hyp.to_unified()
    uni = UnifiedCamera.from_unified(xi, gamma, hyp.cx, hyp.cy)
    p, q = visible_points(hyp, rng, 1500)
    assert np.abs(uni.project(p) - q).max() < 1e-9
    assert np.abs(uni.unproject(q) - hyp.unproject(q)).max() < 1e-12
    # it claims no mirror: no metric dimension anywhere
    for attr in ("a", "b", "e", "h"):
        assert not hasattr(uni, attr)
    assert "mirror" not in uni.to_dict()


def test_field_of_view_rim_hole_and_lift_domain():
    # xi > 1: points are seen where d_z < 1/xi; the lift is defined within |u| <= 1/sqrt(xi² - 1)
    cam = cam_of(2.0)
    lim = math.asin(0.5)
    assert cam.rim_elevation == pytest.approx(lim)
    for de, seen in ((-1e-6, True), (1e-6, False)):
        assert np.isfinite(cam.project([math.cos(lim + de), 0.0, math.sin(lim + de)])).all() == seen
    r_edge = cam.rim_image_radius
    assert r_edge == pytest.approx(cam.gamma / math.sqrt(3.0))
    assert np.isfinite(cam.unproject([cam.cx + r_edge * (1 - 1e-9), cam.cy])).all()
    assert np.isnan(cam.unproject([cam.cx + r_edge * (1 + 1e-6), cam.cy])).all()
    # xi < 1: d_z < xi; the pinhole (xi = 0) sees only below the horizon
    assert cam_of(0.6).rim_elevation == pytest.approx(math.asin(0.6))
    assert np.isnan(cam_of(0.0).project([1.0, 0.0, 0.01])).all()
    assert np.isfinite(cam_of(0.0).project([1.0, 0.0, -0.01])).all()
    # rim and hole are image radii (px), tested on the real (distorted) pixels
    c = cam_of(0.9, DIST, rim_radius=500.0, hole_radius=80.0)
    for r, seen in ((79.0, False), (81.0, True), (499.0, True), (501.0, False)):
        assert np.isfinite(c.unproject([c.cx + r, c.cy])).all() == seen
        d = c.unproject([c.cx + r, c.cy + 0.0]) if seen else None
        if seen:
            assert np.abs(c.project(d) - [c.cx + r, c.cy]).max() < 1e-9
    eta_rim, eta_hole = c.rim_elevation, c.hole_elevation
    assert -math.pi / 2 < eta_hole < eta_rim < math.asin(0.9)
    ideal = cam_of(0.9, rim_radius=500.0, hole_radius=80.0)
    for eta, de_seen in ((ideal.rim_elevation, (-1e-4, 1e-4)), (ideal.hole_elevation, (1e-4, -1e-4))):
        assert np.isfinite(ideal.project([math.cos(eta + de_seen[0]), 0.0, math.sin(eta + de_seen[0])])).all()
        assert np.isnan(ideal.project([math.cos(eta + de_seen[1]), 0.0, math.sin(eta + de_seen[1])])).all()


def test_dicts_batches_and_bad_input(rng):
    cam = cam_of(1.3, DIST, rim_radius=600.0, hole_radius=40.0)
    d = cam.to_dict()
    assert d["units"]["rim_radius"] == "px" and d["camera"]["xi"] == 1.3
    assert MODELS["unified"].from_dict(d) == cam
    p, _ = visible_points(cam, rng, 400)
    pb = p[:24].reshape(2, 3, 4, 3)
    q = cam.project(pb)
    loop = np.array([cam.project(pi) for pi in pb.reshape(-1, 3)]).reshape(q.shape)
    assert np.array_equal(q, loop)
    with pytest.raises(ParameterError, match="xi must be >= 0"):
        UnifiedCamera(xi=-0.1, gamma=1.0, cx=0.0, cy=0.0)
    with pytest.raises(ParameterError, match="gamma must be > 0"):
        UnifiedCamera(xi=0.5, gamma=0.0, cx=0.0, cy=0.0)
    with pytest.raises(ParameterError, match="distortion must be"):
        UnifiedCamera(xi=0.5, gamma=1.0, cx=0.0, cy=0.0, distortion=(0.1, 0.0))


def test_pure_functions_are_the_model(rng):
    from panocal.models import unified_project, unified_unproject

    cam = cam_of(1.3, rim_radius=550.0, hole_radius=60.0)
    p, _ = visible_points(cam, rng, 500)
    assert np.array_equal(unified_project(p, cam.params), cam.project_ideal(p, check=False))
    grid = rng.uniform(0, 1280, (2000, 2))
    assert np.array_equal(unified_unproject(grid, cam.params, cam.rim_radius, cam.hole_radius),
                          cam.unproject(grid), equal_nan=True)
