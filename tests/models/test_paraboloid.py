"""The paraboloid camera is physics: a telecentric lens, the reflection law, OpenCV (xi = 1) and COLMAP."""

import math

import cv2
import numpy as np
import pytest

from panocal.errors import ParameterError, ShapeError
from panocal.models import MODELS, ParaboloidCamera, S_cv_mirror

CAM = ParaboloidCamera(h=0.02, magnification=25000.0, cx=639.5, cy=641.25, rim_radius=0.03, hole_radius=60.0)
DIST = ParaboloidCamera(h=0.02, magnification=25000.0, cx=639.5, cy=641.25, rim_radius=0.03, hole_radius=60.0,
                        distortion=(0.04, -0.01, 0.0015, -0.001))


def visible_points(cam, rng, n=3000):
    p = rng.normal(size=(n, 3)) * [2.0, 2.0, 1.0] - [0.0, 0.0, 0.3]
    q = cam.project(p)
    ok = np.isfinite(q[:, 0])
    assert ok.sum() > n // 4
    return p[ok], q[ok]


def test_reflection_law_with_a_telecentric_lens(rng):
    """A ray from the lens, parallel to the axis through the mirror point imaged at q, meets the mirror
    z = r²/(2h) - h/2, reflects about the normal and leaves along unproject(q) on a line through F."""
    p, q = visible_points(CAM, rng, 800)
    h = CAM.h
    xy = (q - [CAM.cx, CAM.cy]) / CAM.magnification  # orthographic: the mirror point's x, y
    x = np.column_stack([xy, np.sum(xy * xy, axis=1) / (2 * h) - h / 2])
    up = np.array([0.0, 0.0, 1.0])  # the lens looks along +z
    n = np.column_stack([x[:, :2] / h, -np.ones(len(x))])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    r = up - 2 * (n @ up)[:, None] * n
    d = CAM.unproject(q)
    assert np.abs(r - d).max() < 1e-12  # reflected direction = the model's ray
    # the reflected line passes through F, which lies behind the mirror point (x = lam d, lam > 0)
    assert np.abs(np.cross(x, r)).max() / h < 1e-12
    assert np.all(np.sum(x * r, axis=1) > 0)
    # the world point lies on the reflected ray, beyond the mirror point
    v = p - x
    assert (np.linalg.norm(np.cross(v, r), axis=1) / np.linalg.norm(v, axis=1)).max() < 1e-9
    assert np.all(np.sum(v * r, axis=1) > 0)
    # light from the point, reflected at x, travels down the axis into the lens (reversibility)
    u_in = -r
    u_out = u_in - 2 * np.sum(u_in * n, axis=1, keepdims=True) * n
    assert np.abs(u_out - [0.0, 0.0, -1.0]).max() < 1e-12


def test_closed_forms_and_round_trips(rng):
    p, q = visible_points(DIST, rng)
    d = DIST.unproject(q)
    pu = p / np.linalg.norm(p, axis=1, keepdims=True)
    assert np.abs(d - pu).max() < 1e-12
    assert np.abs(DIST.project(d) - q).max() < 1e-9
    # the ideal formulas of the shared design
    _, qi = visible_points(CAM, rng)
    u = (qi - [CAM.cx, CAM.cy]) / CAM.gamma
    r2 = np.sum(u * u, axis=1, keepdims=True)
    assert np.abs(CAM.unproject(qi) - np.hstack([2 * u, r2 - 1]) / (r2 + 1)).max() < 1e-14
    ys, xs = np.mgrid[0:1280:9, 0:1280:9]
    qg = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
    for cam in (CAM, DIST):
        dg = cam.unproject(qg)
        ok = np.isfinite(dg[:, 0])
        assert ok.sum() > 1500
        assert np.abs(cam.project(dg[ok]) - qg[ok]).max() < 1e-9


def test_each_visibility_condition():
    cam = CAM
    # the zenith is the one direction the mirror never reflects to the lens
    assert np.isnan(cam.project([0.0, 0.0, 1.0])).all()
    # a point inside the mirror (closer to F than the mirror along its ray) is not seen
    d = np.array([math.cos(-0.3), 0.0, math.sin(-0.3)])
    lam = cam.h / (1 - d[2])
    assert np.isfinite(cam.project(1.01 * lam * d)).all()
    assert np.isnan(cam.project(0.99 * lam * d)).all()
    # the rim: just below the rim elevation is seen, just above is not; the rim is at magnification * r
    eta = cam.rim_elevation
    for de, seen in ((-1e-4, True), (1e-4, False)):
        assert np.isfinite(cam.project([math.cos(eta + de), 0.0, math.sin(eta + de)])).all() == seen
    q_rim = cam.project_ideal([math.cos(eta), 0.0, math.sin(eta)], check=False)
    assert q_rim[0] - cam.cx == pytest.approx(cam.rim_image_radius, rel=1e-12)
    assert cam.rim_image_radius == pytest.approx(cam.magnification * cam.rim_radius)
    # the hole
    eta = cam.hole_elevation
    for de, seen in ((1e-4, True), (-1e-4, False)):
        assert np.isfinite(cam.project([math.cos(eta + de), 0.0, math.sin(eta + de)])).all() == seen
    assert np.isnan(cam.unproject([cam.cx + cam.rim_image_radius + 0.5, cam.cy])).all()
    assert np.isfinite(cam.unproject([cam.cx + cam.rim_image_radius - 0.5, cam.cy])).all()
    assert np.isnan(cam.unproject([cam.cx + 10.0, cam.cy])).all()
    # the horizon is seen at u = 1, i.e. gamma px from the centre; the nadir at the centre
    ideal = ParaboloidCamera(h=cam.h, magnification=cam.magnification, cx=cam.cx, cy=cam.cy)
    assert ideal.project([5.0, 0.0, 0.0])[0] - cam.cx == pytest.approx(cam.gamma)
    assert np.allclose(ideal.project([0.0, 0.0, -1.0]), [cam.cx, cam.cy])
    assert ideal.rim_elevation == pytest.approx(math.pi / 2) and ideal.hole_elevation == -math.pi / 2


@pytest.mark.parametrize("cam", [CAM, DIST], ids=["ideal", "distorted"])
def test_agrees_with_opencv_omnidir_xi_1(rng, cam):
    p, q = visible_points(cam, rng)
    o = cam.opencv_params()
    assert float(o["xi"][0, 0]) == 1.0 and np.array_equal(o["D"][0], cam.distortion)
    q_cv, _ = cv2.omnidir.projectPoints((p @ S_cv_mirror.T).reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                        o["K"], 1.0, o["D"])
    assert np.abs(q_cv.reshape(-1, 2) - q).max() < 1e-6
    if not cam.is_ideal:
        assert np.nanmax(np.abs(q - CAM.project(p))) > 1.0  # the distortion really moved the pixels
        # omnidir's own inverse gives our rays: it returns the sphere point's perspective image (x/z, y/z)
        und = cv2.omnidir.undistortPoints(q.reshape(-1, 1, 2), o["K"], o["D"], o["xi"], np.eye(3)).reshape(-1, 2)
        d_cv = np.hstack([und, np.ones((len(und), 1))])
        d_cv /= np.linalg.norm(d_cv, axis=1, keepdims=True)
        assert np.abs(np.cross(d_cv @ S_cv_mirror.T, cam.unproject(q))).max() < 1e-6


def test_agrees_with_pycolmap_eucm(rng):
    p, q = visible_points(CAM, rng)
    cc = CAM.to_pycolmap(1280, 1280)
    assert cc.model_name == "EUCM"
    fx, fy, _, _, alpha, beta = cc.params
    assert fx == fy
    assert (alpha, beta) == (0.5, 1.0) and fx == pytest.approx(CAM.gamma / 2)
    q_colmap = cc.img_from_cam(p @ S_cv_mirror.T, check_cheirality=False) - 0.5
    assert np.abs(q_colmap - q).max() < 1e-9
    back = ParaboloidCamera.from_pycolmap(cc, h=CAM.h)
    assert np.allclose(back.params, CAM.params, rtol=1e-12)
    with pytest.raises(ParameterError, match="lens distortion|distortion"):
        DIST.to_pycolmap(1280, 1280)


def test_unified_round_trip_and_scale_invariance(rng):
    assert CAM.to_unified() == (1.0, pytest.approx(CAM.magnification * CAM.h))
    back = ParaboloidCamera.from_unified(CAM.gamma, CAM.cx, CAM.cy, h=CAM.h)
    assert np.allclose(back.params, CAM.params, rtol=1e-12)
    rel = ParaboloidCamera.from_unified(CAM.gamma, CAM.cx, CAM.cy)
    assert rel.h == 1.0
    p, q = visible_points(CAM, rng)
    for k in (0.1, 3.0, 50.0):
        scaled = ParaboloidCamera(h=k * CAM.h, magnification=CAM.magnification / k, cx=CAM.cx, cy=CAM.cy)
        assert np.abs(scaled.project_ideal(p, check=False) - q).max() < 1e-9


def test_batches_dicts_and_bad_input(rng):
    p, _ = visible_points(DIST, rng, 400)
    pb = p[:24].reshape(2, 3, 4, 3)
    q = DIST.project(pb)
    loop = np.array([DIST.project(pi) for pi in pb.reshape(-1, 3)]).reshape(q.shape)
    assert np.array_equal(q, loop) and DIST.unproject(q).shape == (2, 3, 4, 3)
    d = DIST.to_dict()
    assert d["mirror"] == {"h": 0.02, "rim_radius": 0.03} and d["units"]["magnification"] == "px/m"
    assert MODELS["paraboloid"].from_dict(d) == DIST
    with pytest.raises(ShapeError, match=r"p_mirror must be \(\.\.\.,3\)"):
        CAM.project(np.zeros((4, 2)))
    with pytest.raises(ParameterError, match="h must be > 0"):
        ParaboloidCamera(h=0.0, magnification=1.0, cx=0.0, cy=0.0)
    with pytest.raises(ParameterError, match="magnification must be > 0"):
        ParaboloidCamera(h=1.0, magnification=-1.0, cx=0.0, cy=0.0)
    with pytest.raises(ParameterError, match="finite"):
        ParaboloidCamera(h=1.0, magnification=float("inf"), cx=0.0, cy=0.0)
    with pytest.raises(ShapeError, match=r"params must be \(4,\) \[h, magnification, cx, cy\]"):
        CAM.with_params([1.0, 2.0, 3.0])


def test_pure_functions_are_the_model(rng):
    from panocal.models import paraboloid_project, paraboloid_unproject
    from panocal.models.paraboloid import paraboloid_visible

    p, q = visible_points(CAM, rng, 500)
    assert np.abs(paraboloid_project(p, CAM.params) - CAM.project_ideal(p, check=False)).max() < 1e-9
    grid = rng.uniform(0, 1280, (2000, 2))
    assert np.array_equal(paraboloid_unproject(grid, CAM.params, CAM.rim_radius, CAM.hole_radius),
                          CAM.unproject(grid), equal_nan=True)
    pts = rng.normal(size=(2000, 3))
    vis = paraboloid_visible(pts, CAM.params, CAM.rim_radius, CAM.hole_radius)
    assert np.array_equal(vis, np.isfinite(CAM.project(pts)[:, 0]))
