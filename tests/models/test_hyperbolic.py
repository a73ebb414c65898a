"""The hyperbolic camera is physics, not algebra: reflection law, round trips, OpenCV and COLMAP."""

import math

import cv2
import numpy as np
import pytest

from panocal.errors import ParameterError, ShapeError
from panocal.geometry import rot_x
from panocal.models import HyperbolicCamera, S_cv_mirror, hyperbolic_unproject

CAM = HyperbolicCamera(a=0.03, b=0.025, f=1500.0, cx=639.5, cy=641.25, rim_radius=0.045, hole_radius=60.0)


def visible_points(cam, rng, n=4000):
    p = rng.normal(size=(n, 3)) * [2.0, 2.0, 1.0] - [0.0, 0.0, 0.3]
    q = cam.project(p)
    ok = np.isfinite(q[:, 0])
    assert ok.sum() > n // 4
    return p[ok], q[ok]


def lens_ray_mirror_point(cam, q):
    """Independent ray trace: pinhole ray from C through q meets the mirror's upper sheet where?"""
    a, b, e = cam.a, cam.b, cam.e
    C = np.array([0.0, 0.0, -2 * e])
    d = np.concatenate([q - [cam.cx, cam.cy], np.full((len(q), 1), cam.f)], axis=1)
    out = []
    for di in d:
        # (x²+y²)/a² - (z+e)²/b² + 1 = 0 along C + t d, with z + e = -e + t dz
        A = (di[0] ** 2 + di[1] ** 2) / a**2 - di[2] ** 2 / b**2
        B = 2 * e * di[2] / b**2
        Cq = -(e**2) / b**2 + 1
        roots = np.roots([A, B, Cq]).real
        pts = [C + t * di for t in roots if t > 0 and (C + t * di)[2] + e >= b]
        assert len(pts) == 1
        out.append(pts[0])
    return np.array(out)


def test_reflection_law_at_the_mirror(rng):
    p, q = visible_points(CAM, rng, 600)
    x = lens_ray_mirror_point(CAM, q)
    a, b, e = CAM.a, CAM.b, CAM.e
    # x lies on the mirror, on the segment F -> X (the point is outside the mirror)
    assert np.allclose((x[:, 0] ** 2 + x[:, 1] ** 2) / a**2 - (x[:, 2] + e) ** 2 / b**2, -1.0, atol=1e-9)
    s = np.sum(x * p, axis=1) / np.sum(p * p, axis=1)
    assert np.all((s > 0) & (s < 1))
    assert np.abs(np.cross(x, p)).max() / e < 1e-9
    # light from X reflects at x about the normal into the lens centre C
    n = np.stack([x[:, 0] / a**2, x[:, 1] / a**2, -(x[:, 2] + e) / b**2], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    u_in = (x - p) / np.linalg.norm(x - p, axis=1, keepdims=True)
    u_out = u_in - 2 * np.sum(u_in * n, axis=1, keepdims=True) * n
    C = np.array([0.0, 0.0, -2 * e])
    # distance from C to the reflected line, relative to the mirror's scale
    dist = np.linalg.norm(np.cross(C - x, u_out), axis=1)
    assert dist.max() / e < 1e-9
    assert np.all(np.sum((C - x) * u_out, axis=1) > 0)


def test_unproject_project_round_trips(rng):
    p, q = visible_points(CAM, rng)
    d = CAM.unproject(q)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-14)
    pu = p / np.linalg.norm(p, axis=1, keepdims=True)
    assert np.abs(np.cross(d, pu)).max() < 1e-12 and np.all(np.sum(d * pu, axis=1) > 0)
    assert np.abs(CAM.project(d) - q).max() < 1e-9
    # pixels on a grid inside the mirror annulus
    ys, xs = np.mgrid[0:1280:7, 0:1280:7]
    qg = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
    dg = CAM.unproject(qg)
    okg = np.isfinite(dg[:, 0])
    assert okg.sum() > 1000
    assert np.abs(CAM.project(dg[okg]) - qg[okg]).max() < 1e-9


def test_closed_form_unified_lift_agrees(rng):
    # docs/maths.md §1: the unified-model lift gives the same ray
    _, q = visible_points(CAM, rng)
    xi, gamma = CAM.to_unified()
    m = (q - [CAM.cx, CAM.cy]) / gamma
    r2 = np.sum(m * m, axis=1)
    k = (xi + np.sqrt(1 + (1 - xi**2) * r2)) / (1 + r2)
    d = np.stack([k * m[:, 0], k * m[:, 1], xi - k], axis=1)
    assert np.abs(d - CAM.unproject(q)).max() < 1e-13


def test_each_visibility_condition(rng):
    cam = CAM
    up = math.radians(2.0)
    # (i) above the asymptote elevation: the ray from F misses the mirror
    eta = cam.asymptote_elevation + up
    assert np.isnan(cam.project([math.cos(eta), 0.0, math.sin(eta)])).all()
    # (ii) inside the mirror's bowl: X closer to F than the mirror along the same ray
    d = np.array([math.cos(-0.3), 0.0, math.sin(-0.3)])
    lam = cam.a**2 / (cam.b * 1.0 - cam.e * d[2])  # mirror point at lam * d
    assert np.isfinite(cam.project(1.01 * lam * d)).all()
    assert np.isnan(cam.project(0.99 * lam * d)).all()
    # (iii) the rim: just below the rim elevation is seen, just above is not
    eta = cam.rim_elevation
    for de, seen in ((-1e-4, True), (1e-4, False)):
        q = cam.project([math.cos(eta + de), 0.0, math.sin(eta + de)])
        assert np.isfinite(q).all() == seen
    # (iv) the hole: just outside the hole elevation is seen, just inside (steeper) is not
    eta = cam.hole_elevation
    for de, seen in ((1e-4, True), (-1e-4, False)):
        q = cam.project([math.cos(eta + de), 0.0, math.sin(eta + de)])
        assert np.isfinite(q).all() == seen
    # the nadir maps to the image centre (without a hole)
    ideal = HyperbolicCamera(a=cam.a, b=cam.b, f=cam.f, cx=cam.cx, cy=cam.cy)
    assert np.allclose(ideal.project([0.0, 0.0, -1.0]), [cam.cx, cam.cy])
    # unproject: outside the rim circle, in the hole, and beyond the mirror's image are NaN
    assert np.isnan(cam.unproject([cam.cx + cam.rim_image_radius + 0.5, cam.cy])).all()
    assert np.isfinite(cam.unproject([cam.cx + cam.rim_image_radius - 0.5, cam.cy])).all()
    assert np.isnan(cam.unproject([cam.cx + 10.0, cam.cy])).all()
    assert np.isnan(ideal.unproject([cam.cx + cam.f * cam.a / cam.b + 1.0, cam.cy])).all()


def test_agrees_with_opencv_omnidir(rng):
    p, q = visible_points(CAM, rng)
    o = CAM.opencv_params()
    q_cv, _ = cv2.omnidir.projectPoints((p @ S_cv_mirror.T).reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                        o["K"], float(o["xi"][0, 0]), o["D"])
    assert np.abs(q_cv.reshape(-1, 2) - q).max() < 1e-9
    # the equivalent call: rvec = (pi, 0, 0) with fy = -gamma
    K2 = o["K"].copy()
    K2[1, 1] *= -1
    q_cv2, _ = cv2.omnidir.projectPoints(p.reshape(-1, 1, 3), np.array([math.pi, 0.0, 0.0]), np.zeros(3),
                                         K2, float(o["xi"][0, 0]), o["D"])
    assert np.abs(q_cv2.reshape(-1, 2) - q).max() < 1e-9
    # a proper rotation with fy = +gamma gives the v-mirrored image: the parity no rotation absorbs
    q_rot, _ = cv2.omnidir.projectPoints((p @ rot_x(math.pi).T).reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                         o["K"], float(o["xi"][0, 0]), o["D"])
    q_rot = q_rot.reshape(-1, 2)
    assert np.abs(q_rot[:, 0] - q[:, 0]).max() < 1e-9
    assert np.abs((2 * CAM.cy - q_rot[:, 1]) - q[:, 1]).max() < 1e-9


def test_agrees_with_opencv_omnidir_with_distortion(rng):
    cam = HyperbolicCamera(a=0.03, b=0.025, f=1500.0, cx=639.5, cy=641.25, rim_radius=0.045,
                           distortion=(0.05, -0.01, 0.001, -0.002))
    p, q = visible_points(cam, rng)
    o = cam.opencv_params()
    q_cv, _ = cv2.omnidir.projectPoints((p @ S_cv_mirror.T).reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                        o["K"], float(o["xi"][0, 0]), o["D"])
    assert np.abs(q_cv.reshape(-1, 2) - q).max() < 1e-9
    assert np.abs(cam.project(cam.unproject(q)) - q).max() < 1e-9
    assert np.nanmax(np.abs(q - CAM.project(p))) > 1.0  # distortion really moved the pixels


def test_agrees_with_pycolmap_eucm(rng):
    p, q = visible_points(CAM, rng)
    cam_colmap = CAM.to_pycolmap(1280, 1280)
    assert cam_colmap.model_name == "EUCM"
    q_colmap = cam_colmap.img_from_cam(p @ S_cv_mirror.T, check_cheirality=False) - 0.5
    assert np.abs(q_colmap - q).max() < 1e-9
    back = HyperbolicCamera.from_pycolmap(cam_colmap, b=CAM.b)
    assert np.allclose(back.params, CAM.params, rtol=1e-12)


def test_unified_round_trip_and_values():
    xi, gamma = CAM.to_unified()
    assert xi == pytest.approx(2 * CAM.b * CAM.e / (CAM.e**2 + CAM.b**2))
    assert gamma == pytest.approx(CAM.f * math.sqrt(1 - xi**2))
    back = HyperbolicCamera.from_unified(xi, gamma, CAM.cx, CAM.cy, a=CAM.a)
    assert np.allclose(back.params, CAM.params, rtol=1e-12)
    assert HyperbolicCamera.from_unified(xi, gamma, CAM.cx, CAM.cy, e=CAM.e).b == pytest.approx(CAM.b)
    with pytest.raises(ParameterError, match="xi"):
        HyperbolicCamera.from_unified(1.2, gamma, 0, 0)


@pytest.mark.parametrize("k", [0.1, 0.5, 2.0, 10.0, 100.0])
def test_scale_invariance(rng, k):
    p, q = visible_points(CAM, rng)
    scaled = HyperbolicCamera(a=k * CAM.a, b=k * CAM.b, f=CAM.f, cx=CAM.cx, cy=CAM.cy)
    assert np.abs(scaled.project_ideal(p, check=False) - q).max() < 1e-9
    assert scaled.to_unified() == pytest.approx(CAM.to_unified(), rel=1e-13)


def test_batch_axes_give_the_same_result_as_a_loop(rng):
    p, _ = visible_points(CAM, rng, 400)
    p = p[:24].reshape(2, 3, 4, 3)
    q = CAM.project(p)
    assert q.shape == (2, 3, 4, 2)
    loop = np.array([CAM.project(pi) for pi in p.reshape(-1, 3)]).reshape(q.shape)
    assert np.array_equal(q, loop)
    assert CAM.unproject(q).shape == (2, 3, 4, 3)
    _, J_p, J = CAM.project_with_gradients(p)
    assert J_p.shape == (2, 3, 4, 2, 3) and J.shape == (2, 3, 4, 2, 10)


def test_bad_input_gives_clear_errors():
    with pytest.raises(ShapeError, match=r"p_mirror must be \(\.\.\.,3\), got \(4, 2\)"):
        CAM.project(np.zeros((4, 2)))
    with pytest.raises(ParameterError, match="a and b must be > 0"):
        HyperbolicCamera(a=-1.0, b=1.0, f=1.0, cx=0.0, cy=0.0)
    with pytest.raises(ParameterError, match="finite"):
        HyperbolicCamera(a=1.0, b=float("nan"), f=1.0, cx=0.0, cy=0.0)
    with pytest.raises(ShapeError, match=r"params must be \(5,\) \[a, b, f, cx, cy\], got \(4,\)"):
        CAM.with_params([1.0, 2.0, 3.0, 4.0])


def test_misaligned_camera_is_non_central_and_consistent(rng):
    p, q0 = visible_points(CAM, rng, 1500)
    cam = HyperbolicCamera(a=CAM.a, b=CAM.b, f=CAM.f, cx=CAM.cx, cy=CAM.cy, rim_radius=CAM.rim_radius,
                           hole_radius=CAM.hole_radius, misalignment=(0.01, -0.005, 0.0005, -0.0003, 0.001))
    assert not cam.central
    q = cam.project(p)
    ok = np.isfinite(q[:, 0])
    assert ok.mean() > 0.95
    o, d = cam.rays(q[ok])
    v = p[ok] - o
    assert (np.linalg.norm(np.cross(d, v), axis=1) / np.linalg.norm(v, axis=1)).max() < 1e-9
    # the reflection law holds at the traced mirror point for the misaligned lens too
    a, b, e = cam.a, cam.b, cam.e
    n = np.stack([o[:, 0] / a**2, o[:, 1] / a**2, -(o[:, 2] + e) / b**2], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.allclose((o[:, 0] ** 2 + o[:, 1] ** 2) / a**2 - (o[:, 2] + e) ** 2 / b**2, -1.0, atol=1e-9)
    lens = np.array([0.0005, -0.0003, 0.001 - 2 * e])
    u_in = -d
    u_out = u_in - 2 * np.sum(u_in * n, axis=1, keepdims=True) * n
    assert (np.linalg.norm(np.cross(lens - o, u_out), axis=1) / e).max() < 1e-9
    # non-central: the reflected rays do not meet in one point
    assert np.abs(np.cross(o, d)).max() > 1e-6
    # the pixels moved by a physically sensible amount for this misalignment
    assert 1.0 < np.nanmax(np.abs(q[ok] - q0[ok])) < 100.0


def test_misalignment_tracer_matches_ideal_model(rng):
    _, q = visible_points(CAM, rng, 1000)
    # an offset too small to matter sends the exact tracer through the same rays as the formula
    cam = HyperbolicCamera(a=CAM.a, b=CAM.b, f=CAM.f, cx=CAM.cx, cy=CAM.cy, misalignment=(0, 0, 0, 0, 1e-15))
    o, d = cam.rays(q)
    assert np.abs(d - hyperbolic_unproject(q, CAM.params)).max() < 1e-12
    assert np.abs(np.cross(o, d)).max() < 1e-12  # the origins lie on the rays through F


def test_tilted_lens_is_central_and_matches_the_exact_tracer(rng):
    """A lens tilted about its own centre (no offset) keeps the camera central: the closed form
    (ideal projection, then the tilt's homography and the distortion) equals the exact ray trace."""
    p, _ = visible_points(CAM, rng, 1500)
    kw = dict(a=CAM.a, b=CAM.b, f=CAM.f, cx=CAM.cx, cy=CAM.cy, rim_radius=CAM.rim_radius,
              distortion=(0.02, -0.003, 0.0005, 0.0002))
    tilted = HyperbolicCamera(**kw, misalignment=(0.008, -0.006, 0.0, 0.0, 0.0))
    traced = HyperbolicCamera(**kw, misalignment=(0.008, -0.006, 0.0, 0.0, 1e-15))
    assert tilted.central and not traced.central
    q = tilted.project(p)
    ok = np.isfinite(q[:, 0])
    assert ok.mean() > 0.95
    assert np.nanmax(np.abs(traced.project(p[ok]) - q[ok])) < 1e-6
    d = tilted.unproject(q[ok])
    pu = p[ok] / np.linalg.norm(p[ok], axis=1, keepdims=True)
    assert np.abs(np.cross(d, pu)).max() < 1e-12
    assert np.abs(traced.unproject(q[ok]) - d).max() < 1e-9
    # the tilt really moves pixels: about f * tilt
    assert 5.0 < np.nanmax(np.abs(q - HyperbolicCamera(**kw).project(p))) < 30.0


@pytest.mark.parametrize("ratio", [0.6, 1.0, 1.5, 2.0])
def test_a_lens_off_the_focus_reads_as_the_central_camera_offset_direction_predicts(ratio):
    """docs/maths.md §12 (an unseen lens offset): a hyperbola whose lens sits 6 % of a off the second
    focus along the axis, projecting board points 25 a away (the non-central forward projection), is
    fitted by the unified model (another class, the closed form of Mei's model) to a fraction of a
    pixel, at the (xi, gamma) that offset_direction's first-order direction predicts."""
    from scipy.optimize import least_squares

    from panocal.models import UnifiedCamera
    from panocal.models.hyperbolic import offset_direction

    a = 0.02
    cam0 = HyperbolicCamera(a=a, b=a * ratio, f=500.0, cx=0.0, cy=0.0)
    xi0, g0 = cam0.to_unified()
    direction = offset_direction(xi0, g0)
    assert direction is not None
    top = min(math.atan(ratio) - math.radians(6.0), math.radians(35.0))
    el = np.linspace(math.radians(-40.0), top, 40)
    p = 25 * a * np.stack([np.cos(el), np.zeros_like(el), np.sin(el)], axis=-1)
    for delta in (0.06, -0.06):
        cam = HyperbolicCamera(a=a, b=a * ratio, f=500.0, cx=0.0, cy=0.0, misalignment=(0, 0, 0, 0, delta * a))
        q = cam.project(p)
        assert np.isfinite(q).all()

        def residual(x):
            return (UnifiedCamera(xi=x[0], gamma=x[1], cx=0.0, cy=0.0).project(p) - q).ravel()

        fit = least_squares(residual, [xi0, g0])
        assert math.sqrt(np.mean(fit.fun ** 2)) < 1.0  # px: the images cannot tell it from a central camera
        want = np.array([xi0, g0]) + delta * np.array(direction)
        assert abs(fit.x[0] - xi0) > 1e-3  # the offset moves xi: the effect is there to predict
        assert abs(fit.x[0] - want[0]) < 0.25 * abs(fit.x[0] - xi0)
        assert abs(fit.x[1] - want[1]) < 0.25 * abs(fit.x[1] - g0)


def test_the_unseen_lens_offset_widens_the_physical_numbers_only_where_nothing_fits_it():
    cam = HyperbolicCamera(a=0.02, b=0.02, f=500.0, cx=0.0, cy=0.0)
    xi, gamma = cam.to_unified()
    values = {"xi": xi, "gamma": gamma, "cx": 0.0, "cy": 0.0}
    names = ["xi", "gamma", "cx", "cy"]
    cov = cam.assumed_covariance(values, names, ())
    assert cov.shape == (4, 4) and np.linalg.matrix_rank(cov) == 1
    assert cov[0, 0] > 0 and cov[2, 2] == 0 and cov[3, 3] == 0
    assert cam.assumed_covariance(values, names, ("offset",)) is None  # fitted: nothing assumed
    assert cam.assumed_covariance(values, ["gamma", "cx", "cy"], ()) is None  # xi from the datasheet's b/a
