"""The Kannala-Brandt fisheye: cv2.fisheye's model, Kalibr's pinhole-equi and COLMAP's OPENCV_FISHEYE in
front of the lens, beyond 90 degrees in panocal's frame; its fold limit, gradients, files and renders
(docs/maths.md §9, "The Kannala-Brandt fisheye model")."""

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest

from panocal.errors import CalibrationFileError, ParameterError, ShapeError
from panocal.geometry.poses import T_from_R_t, transform
from panocal.io import Calibration, load_calibration, save_calibration
from panocal.models import MODELS, KannalaBrandtCamera, S_cv_mirror
from panocal.models.kannala_brandt import kb_fold_theta, kb_theta_d
from panocal.synth.boards import Checkerboard, random_board_poses, render_board_view
from panocal.synth.render import ImageEffects, render_mirror_image

K_REAL = (-0.012, 0.003, -0.0004, 2e-5)  # a real 190-degree lens' size of terms; theta_d increases up to pi


def cam_of(k=K_REAL, **kw):
    args = dict(fx=310.0, fy=305.5, cx=639.5, cy=481.25, k1=k[0], k2=k[1], k3=k[2], k4=k[3])
    args.update(kw)
    return KannalaBrandtCamera(**args)


def points_at(theta, rng, r=(0.3, 5.0)):
    """Points (n, 3) at angles ``theta`` (n,) rad from the axis -z, random azimuths and distances."""
    phi = rng.uniform(-math.pi, math.pi, len(theta))
    R = rng.uniform(*r, len(theta))
    return R[:, None] * np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), -np.cos(theta)], -1)


def angle_from_axis(d):
    return np.arctan2(np.hypot(d[..., 0], d[..., 1]), -d[..., 2])


# ---------------------------------------------------------------------------------------------
# the model itself
# ---------------------------------------------------------------------------------------------
def test_registered():
    assert MODELS["kannala_brandt"] is KannalaBrandtCamera
    assert KannalaBrandtCamera.param_names() == KannalaBrandtCamera.theta_names
    assert KannalaBrandtCamera.theta_names == ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")


@pytest.mark.parametrize("k", [(0.0, 0.0, 0.0, 0.0), K_REAL, (0.05, -0.01, 0.001, -5e-5)])
def test_round_trip_at_many_angles(rng, k):
    """0 to 100 degrees (and a 190-degree lens' edge, 95 degrees), and the axis itself."""
    cam = cam_of(k)
    assert cam.theta_limit > math.radians(100)
    theta = np.concatenate([np.linspace(0.0, math.radians(100), 201), rng.uniform(math.radians(95),
                                                                                 math.radians(100), 200)])
    p = points_at(theta, rng)
    q = cam.project(p)
    assert np.isfinite(q).all()
    d = cam.unproject(q)
    assert np.abs(np.linalg.norm(d, axis=-1) - 1).max() < 1e-15
    assert np.abs(d - p / np.linalg.norm(p, axis=-1, keepdims=True)).max() < 1e-12
    assert np.abs(cam.project(d) - q).max() < 1e-9
    # the axis images at c, and c sees -z
    assert np.array_equal(cam.project([0.0, 0.0, -2.0]), [cam.cx, cam.cy])
    assert np.array_equal(cam.unproject([cam.cx, cam.cy]), [0.0, 0.0, -1.0])
    o, dd = cam.rays(q)
    assert np.array_equal(o, np.zeros_like(o)) and np.array_equal(dd, d)


def test_the_equidistant_law():
    """k = 0: the ray's angle from -z is r/f at every image radius r, to 180 degrees."""
    f = 280.0
    cam = KannalaBrandtCamera(fx=f, fy=f, cx=400.0, cy=300.0, k1=0.0, k2=0.0, k3=0.0, k4=0.0)
    assert cam.is_ideal and cam.theta_limit == math.pi and cam.fold_theta == math.inf
    r = np.linspace(0.0, 0.999 * math.pi * f, 500)
    az = np.linspace(0.0, 20 * math.pi, 500)
    q = np.stack([400.0 + r * np.cos(az), 300.0 + r * np.sin(az)], -1)
    d = cam.unproject(q)
    assert np.abs(np.arccos(np.clip(-d[:, 2], -1, 1)) - r / f).max() < 1e-7  # arccos is poor near 0 and pi
    assert np.abs(angle_from_axis(d) - r / f).max() < 1e-13
    # and the azimuth of the ray is the pixel's
    assert np.abs(np.arctan2(d[1:, 1], d[1:, 0]) - np.arctan2(np.sin(az[1:]), np.cos(az[1:]))).max() < 1e-12
    # beyond 180 degrees there is no ray; +z itself images nowhere
    assert np.isnan(cam.unproject([400.0 + math.pi * f * 1.001, 300.0])).all()
    assert np.isnan(cam.project([0.0, 0.0, 1.0])).all()


def test_the_fold_limit_keeps_the_model_one_to_one(rng):
    """k1 = -0.1: theta_d stops increasing at theta = sqrt(1/0.3) (104.6 degrees); nothing is projected
    or unprojected beyond it, and within it the image is one-to-one."""
    cam = cam_of((-0.1, 0.0, 0.0, 0.0))
    fold = math.sqrt(1.0 / 0.3)
    assert cam.fold_theta == pytest.approx(fold, rel=1e-12) and cam.theta_limit == cam.fold_theta
    assert kb_fold_theta((0.0, 0.0, 0.0, 0.0)) == math.inf
    assert kb_fold_theta(K_REAL) == math.inf  # no fold before pi
    assert kb_fold_theta((0.0, 0.0, 0.0, -1e-4)) == pytest.approx((1 / 9e-4) ** 0.125)
    th = np.array([0.999 * fold, fold * (1 - 1e-12), 1.001 * fold, 1.2 * fold])
    p = np.stack([np.sin(th), np.zeros(4), -np.cos(th)], -1)
    q = cam.project(p)
    assert np.isfinite(q[:2]).all() and np.isnan(q[2:]).all()
    assert np.isfinite(cam.project(p, check=False)).all()  # the smooth formula for optimisers
    # theta_d increases on [0, fold]: the pixels' radius grows with the angle
    t = np.linspace(0, fold, 2001)
    assert np.all(np.diff(kb_theta_d(t, cam.k)) > 0)
    # pixels beyond the fold's image radius see nothing; those within see one ray each
    r_fold = float(kb_theta_d(fold, cam.k)) * cam.fx
    assert np.isnan(cam.unproject([cam.cx + r_fold * 1.0001, cam.cy])).all()
    edge = cam.unproject([cam.cx + r_fold * (1 - 1e-9), cam.cy])
    assert angle_from_axis(edge) == pytest.approx(fold, abs=1e-4)  # a double root: sqrt(1e-9) in angle
    p = points_at(rng.uniform(0, 0.995 * fold, 1000), rng)
    q = cam.project(p)
    assert np.abs(cam.unproject(q) - p / np.linalg.norm(p, axis=-1, keepdims=True)).max() < 1e-10
    # max_theta narrows the view further
    narrow = dataclasses.replace(cam, max_theta=math.radians(80))
    assert narrow.theta_limit == math.radians(80) and narrow.rim_elevation == pytest.approx(math.radians(-10))
    th = np.radians([79.9, 80.1])
    assert np.isfinite(narrow.project(np.stack([np.sin(th), [0, 0], -np.cos(th)], -1))[0]).all()
    assert np.isnan(narrow.project(np.stack([np.sin(th), [0, 0], -np.cos(th)], -1))[1]).all()


def test_batch_equals_loop(rng):
    cam = cam_of(rim_radius=560.0, hole_radius=5.0)
    p = points_at(rng.uniform(0, math.radians(105), 24), rng)
    q = cam.project(p)
    assert np.array_equal(cam.project(p.reshape(2, 3, 4, 3)).reshape(-1, 2), q, equal_nan=True)
    assert np.array_equal(np.array([cam.project(pi) for pi in p]), q, equal_nan=True)
    qq = cam.cx + rng.uniform(0, 600, (24, 1)) * np.stack([np.cos(a := rng.uniform(0, 7, 24)), np.sin(a)], -1)
    d = cam.unproject(qq.reshape(4, 6, 2))
    loop = np.array([cam.unproject(qi) for qi in qq]).reshape(4, 6, 3)
    assert np.array_equal(d, loop, equal_nan=True)  # Newton stops element by element
    assert np.isnan(d).any() and np.isfinite(d).any()
    g = cam.project_with_gradients(p.reshape(4, 6, 3))
    for a, b in zip(g, zip(*(cam.project_with_gradients(pi) for pi in p))):
        assert np.allclose(a.reshape(24, *a.shape[2:]), np.array(b), rtol=1e-14, atol=0, equal_nan=True)


def test_pixel_limits_rim_and_hole():
    cam = cam_of(rim_radius=300.0, hole_radius=20.0)
    for r, seen in ((10.0, False), (25.0, True), (299.0, True), (301.0, False)):
        d = cam.unproject([cam.cx, cam.cy + r])
        assert np.isfinite(d).all() == seen and np.isnan(d).all() != seen
        if seen:
            assert np.abs(cam.project(d) - [cam.cx, cam.cy + r]).max() < 1e-9
    th = angle_from_axis(cam.unproject([cam.cx, cam.cy + 25.0]))
    p = [0.0, math.sin(th), -math.cos(th)]
    assert np.isnan(cam_of(rim_radius=300.0, hole_radius=30.0).project(p)).all()


def test_what_the_rest_of_panocal_reads():
    """Elevations (atan2(d_z, |d_xy|), the top of the view highest), image radii, no mirror, central."""
    tmax = math.radians(95)
    cam = cam_of(max_theta=tmax)
    assert cam.central and cam.mirror_size is None and not cam.is_ideal
    assert cam.rim_elevation == pytest.approx(math.radians(5)) and cam.hole_elevation == -math.pi / 2
    edge = cam.fx * float(kb_theta_d(tmax, cam.k))  # fx > fy: the larger radius
    assert cam.rim_image_radius == pytest.approx(edge)
    # a rim inside the field: its largest angle is along the smaller focal length (fy)
    rim = dataclasses.replace(cam, rim_radius=400.0, hole_radius=30.0)
    assert rim.rim_image_radius == 400.0
    d_top = rim.unproject([rim.cx, rim.cy + 400.0 * (1 - 1e-12)])
    assert rim.rim_elevation == pytest.approx(math.atan2(d_top[2], math.hypot(d_top[0], d_top[1])), abs=1e-9)
    d_low = rim.unproject([rim.cx + 30.0 * (1 + 1e-12), rim.cy])
    assert rim.hole_elevation == pytest.approx(math.atan2(d_low[2], math.hypot(d_low[0], d_low[1])), abs=1e-9)
    assert rim.hole_elevation < rim.rim_elevation < cam.rim_elevation
    assert dataclasses.replace(cam, rim_radius=1e4).rim_image_radius == pytest.approx(edge)
    assert np.array_equal(cam.params, cam.theta) and cam.params.shape == (8,)


# ---------------------------------------------------------------------------------------------
# gradients
# ---------------------------------------------------------------------------------------------
def _central_differences(f, x, h):
    cols = []
    for j in range(x.shape[-1]):
        dx = np.zeros_like(x)
        dx[..., j] = h[..., j] if np.ndim(h) else h
        cols.append((f(x + dx) - f(x - dx)) / (2 * (h[..., j] if np.ndim(h) else h))[..., None])
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("k", [K_REAL, (0.05, -0.01, 0.001, -5e-5)])
def test_gradients_match_finite_differences(rng, k):
    cam = cam_of(k)
    p = np.concatenate([points_at(rng.uniform(0, math.radians(100), 400), rng),
                        [[0.0, 0.0, -2.0], [1e-9, 0.0, -1.0], [0.0, -3e-7, -0.7], [2e-5, 1e-5, -1.5]]])
    q, dq_dp, dq_dt = cam.project_with_gradients(p)
    assert np.array_equal(q, cam.project(p))
    assert dq_dp.shape == (len(p), 2, 3) and dq_dt.shape == (len(p), 2, 8)
    R = np.linalg.norm(p, axis=-1, keepdims=True)
    num = _central_differences(lambda x: cam.project(x, check=False), p, 1e-5 * np.broadcast_to(R, p.shape))
    scale = np.abs(dq_dp).max(axis=(1, 2), keepdims=True)
    assert np.abs(num - dq_dp).max(axis=(1, 2)).max() / scale.min() < 1e-6
    assert (np.abs(num - dq_dp) / scale).max() < 1e-6
    # on the axis the derivative is f / R [I | 0]
    assert np.allclose(dq_dp[-4], [[cam.fx / 2, 0, 0], [0, cam.fy / 2, 0]], rtol=1e-15, atol=0)
    t0 = cam.theta
    h = 1e-6 * np.maximum(np.abs(t0), 1e-3)
    num_t = np.stack([(cam.with_theta(t0 + h[j] * np.eye(8)[j]).project(p, check=False)
                       - cam.with_theta(t0 - h[j] * np.eye(8)[j]).project(p, check=False)) / (2 * h[j])
                      for j in range(8)], axis=-1)
    for j in range(8):
        col_scale = np.abs(dq_dt[:, :, j]).max()
        assert np.abs(num_t[:, :, j] - dq_dt[:, :, j]).max() / col_scale < 1e-6, cam.theta_names[j]


def test_gradients_beyond_the_view_and_the_solver_interface(rng):
    cam = cam_of((-0.1, 0.0, 0.0, 0.0))  # fold at 104.6 degrees
    p = points_at(np.radians([30.0, 110.0]), rng)
    q, dq_dp, dq_dt = cam.project_with_gradients(p)
    assert np.isfinite(q[0]).all() and np.isnan(q[1]).all()
    q2, dq_dp2, dq_dt2 = cam.project_with_gradients(p, check=False)
    assert np.isfinite(q2).all() and np.array_equal(dq_dp, dq_dp2) and np.array_equal(dq_dt, dq_dt2)
    back = cam.with_theta(cam.theta + 0.001)
    assert np.array_equal(back.theta, cam.theta + 0.001)
    opts = dict(rim_radius=500.0, hole_radius=3.0, max_theta=1.5)
    withopts = dataclasses.replace(cam, **opts).with_theta(cam.theta)
    assert all(getattr(withopts, n) == v for n, v in opts.items())
    with pytest.raises(ParameterError, match=r"theta must be \(8,\) finite \[fx, fy"):
        cam.with_theta(np.zeros(7))
    with pytest.raises(ParameterError, match="theta must be"):
        cam.with_theta([1, 1, 1, 1, np.nan, 0, 0, 0])
    with pytest.raises(ParameterError, match="fx must be > 0 px, got -1.0"):
        cam.with_theta([-1.0, 300, 640, 480, 0, 0, 0, 0])


# ---------------------------------------------------------------------------------------------
# the libraries
# ---------------------------------------------------------------------------------------------
def test_agrees_with_opencv_fisheye(rng):
    cam = cam_of()
    p = points_at(rng.uniform(0, math.radians(85), 2000), rng)
    q = cam.project(p)
    o = cam.opencv_params()
    assert o["model"] == "fisheye" and o["D"].shape == (4, 1) and np.array_equal(o["S_cv_mirror"], S_cv_mirror)
    p_cv = p @ o["S_cv_mirror"].T
    q_cv, _ = cv2.fisheye.projectPoints(p_cv.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), o["K"], o["D"])
    assert np.abs(q_cv.reshape(-1, 2) - q).max() < 1e-6
    q_cv2, _ = cv2.fisheye.projectPoints(p_cv.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), o["K"], o["D"].T)
    assert np.abs(q_cv2.reshape(-1, 2) - q).max() < 1e-6  # (1, 4) too
    # cv2's undistortion of our pixels gives our rays (as normalised points x/z, y/z in its frame)
    xy = cv2.fisheye.undistortPoints(q.reshape(-1, 1, 2), o["K"], o["D"]).reshape(-1, 2)
    d = cam.unproject(q) @ o["S_cv_mirror"].T
    assert np.abs(xy - d[:, :2] / d[:, 2:]).max() < 1e-6
    assert KannalaBrandtCamera.from_opencv(o["K"], o["D"]) == cam
    back = KannalaBrandtCamera.from_opencv(o["K"], o["D"].ravel(), rim_radius=500.0)
    assert back == dataclasses.replace(cam, rim_radius=500.0)
    with pytest.raises(ParameterError, match="skew"):
        KannalaBrandtCamera.from_opencv(o["K"] + [[0, 0.5, 0], [0, 0, 0], [0, 0, 0]], o["D"])
    with pytest.raises(ParameterError, match="D must hold 4 coefficients"):
        KannalaBrandtCamera.from_opencv(o["K"], np.zeros(5))
    with pytest.raises(ParameterError, match=r"K must be \(3,3\)"):
        KannalaBrandtCamera.from_opencv(np.eye(2), o["D"])


def kalibr_pinhole_equi(p_cv, intrinsics, distortion):
    """Kalibr's PinholeProjection<EquidistantDistortion>::euclideanToKeypoint, from its documented
    formulas: normalise by z, r, theta = atan(r), theta_d, scale theta_d / r (1 below r = 1e-8), K."""
    fu, fv, pu, pv = intrinsics
    k1, k2, k3, k4 = distortion
    x, y = p_cv[:, 0] / p_cv[:, 2], p_cv[:, 1] / p_cv[:, 2]
    r = np.sqrt(x * x + y * y)
    theta = np.arctan(r)
    theta_d = theta * (1 + k1 * theta**2 + k2 * theta**4 + k3 * theta**6 + k4 * theta**8)
    scale = np.where(r > 1e-8, theta_d / np.where(r > 1e-8, r, 1.0), 1.0)
    return np.stack([fu * x * scale + pu, fv * y * scale + pv], axis=-1)


def test_agrees_with_kalibr_pinhole_equi(rng):
    cam = cam_of()
    kal = cam.kalibr_intrinsics()
    assert kal == {"camera_model": "pinhole", "distortion_model": "equidistant",
                   "intrinsics": [cam.fx, cam.fy, cam.cx, cam.cy], "distortion_coeffs": list(cam.k)}
    json.dumps(kal)  # plain numbers, as a camchain YAML holds them
    p = np.concatenate([points_at(rng.uniform(0, math.radians(85), 2000), rng), [[0.0, 0.0, -1.0]]])
    q = kalibr_pinhole_equi(p @ S_cv_mirror.T, kal["intrinsics"], kal["distortion_coeffs"])
    assert np.abs(q - cam.project(p)).max() < 1e-6


def test_agrees_with_pycolmap_opencv_fisheye(rng):
    pycolmap = pytest.importorskip("pycolmap")
    cam = cam_of()
    cc = cam.to_pycolmap(1280, 960)
    assert cc.model_name == "OPENCV_FISHEYE" and (cc.width, cc.height) == (1280, 960)
    assert list(cc.params) == [cam.fx, cam.fy, cam.cx + 0.5, cam.cy + 0.5, *cam.k]
    p = points_at(rng.uniform(0, math.radians(85), 2000), rng)
    p_cv = p @ S_cv_mirror.T
    q = cam.project(p)
    assert np.abs(cc.img_from_cam(p_cv) - 0.5 - q).max() < 1e-6
    xy = cc.cam_from_img(q + 0.5)
    assert np.abs(xy - p_cv[:, :2] / p_cv[:, 2:]).max() < 1e-6
    assert KannalaBrandtCamera.from_pycolmap(cc) == cam
    assert KannalaBrandtCamera.from_pycolmap(cc, max_theta=1.6).max_theta == 1.6
    other = pycolmap.Camera(model="OPENCV", width=10, height=10, params=[1, 1, 5, 5, 0, 0, 0, 0])
    with pytest.raises(ParameterError, match="must be OPENCV_FISHEYE, got 'OPENCV'"):
        KannalaBrandtCamera.from_pycolmap(other)


# ---------------------------------------------------------------------------------------------
# files and parameters
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("opts", [{}, {"rim_radius": 612.25, "hole_radius": 0.0, "max_theta": math.radians(97.5)}])
def test_dict_and_file_round_trips(tmp_path, opts):
    cam = cam_of(**opts)
    d = cam.to_dict()
    assert d["model"] == "kannala_brandt" and set(d["camera"]) == {f.name for f in cam.fields_info()}
    assert d["units"] == {"fx": "px", "fy": "px", "cx": "px", "cy": "px", "k1": "1", "k2": "1", "k3": "1", "k4": "1",
                          "rim_radius": "px", "hole_radius": "px", "max_theta": "rad"}
    back = KannalaBrandtCamera.from_dict(json.loads(json.dumps(d)))
    assert back == cam and np.array_equal(back.params, cam.params)
    calib = Calibration(model=cam, camera_name="fish", image_size=(1280, 960), rms_px=0.2)
    loaded = load_calibration(save_calibration(tmp_path / "fish.json", calib))
    assert loaded.model == cam and loaded.image_size == (1280, 960) and loaded.camera_name == "fish"
    # a file without a coefficient, or with a wrong unit or value, is refused with the key named
    for change, msg in ((lambda c: c.pop("k3"), "camera.k3"), (lambda c: c.update(fx=-3.0), "fx.? must be > 0"),
                        (lambda c: c.update(k1=50.0), r"k1.? must be (within \+-10|<= 10)")):
        bad = json.loads(json.dumps(calib.to_json_dict()))
        change(bad["camera"])
        path = tmp_path / "bad.json"
        path.write_text(json.dumps(bad))
        with pytest.raises(CalibrationFileError, match=msg):
            load_calibration(path)


@pytest.mark.parametrize("change, msg", [
    ({"fx": 0.0}, "kannala_brandt: fx must be > 0 px, got 0.0"),
    ({"fy": -1.0}, "kannala_brandt: fy must be > 0 px, got -1.0"),
    ({"cx": math.nan}, "kannala_brandt: cx must be finite, got nan"),
    ({"k4": math.inf}, "kannala_brandt: k4 must be finite"),
    ({"k2": -11.0}, r"kannala_brandt: k2 must be within \+-10, got -11.0"),
    ({"rim_radius": 0.0}, "kannala_brandt: rim_radius must be > 0 px, got 0.0"),
    ({"hole_radius": -2.0}, "kannala_brandt: hole_radius must be >= 0 px, got -2.0"),
    ({"hole_radius": 50.0, "rim_radius": 40.0}, "hole_radius must be below rim_radius"),
    ({"max_theta": 0.0}, r"kannala_brandt: max_theta must be in \(0, pi\] rad, got 0.0"),
    ({"max_theta": 3.5}, r"max_theta must be in \(0, pi\] rad, got 3.5"),
])
def test_bad_parameters_raise(change, msg):
    with pytest.raises(ParameterError, match=msg):
        cam_of(**change)


def test_bad_shapes_raise():
    cam = cam_of()
    with pytest.raises(ShapeError, match="p_mirror"):
        cam.project(np.zeros((4, 2)))
    with pytest.raises(ShapeError, match="q"):
        cam.unproject(np.zeros((4, 3)))
    with pytest.raises(ShapeError, match="p_mirror"):
        cam.project_with_gradients(np.zeros(2))


# ---------------------------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------------------------
W = H = 480
TMAX = math.radians(95)  # a 190-degree lens


def fisheye_190():
    k = (-0.015, 0.002, 0.0, 0.0)
    f = 225.0 / float(kb_theta_d(TMAX, k))  # the image circle 225 px
    return KannalaBrandtCamera(fx=f, fy=f * 1.002, cx=239.5, cy=240.25, k1=k[0], k2=k[1], k3=0.0, k4=0.0,
                               rim_radius=226.0, max_theta=TMAX)


def _facing_pose(board, eta, phi, dist):
    """A board whose centre is at elevation ``eta``, azimuth ``phi`` (rad) and ``dist`` (m) from the
    centre of projection, its print facing it, its x axis horizontal."""
    z0 = np.array([math.cos(eta) * math.cos(phi), math.cos(eta) * math.sin(phi), math.sin(eta)])
    x0 = np.array([-math.sin(phi), math.cos(phi), 0.0])
    R = np.stack([x0, np.cross(z0, x0), z0], axis=-1)
    return T_from_R_t(R, dist * z0 - R @ board.centre())


def _subpixel_corners(img, q, cols):
    """The checkerboard's X-corners found in the image by cv2.cornerSubPix from 0.7 px off, with a
    window within half the shortest distance between neighbouring corners (rows of ``cols``)."""
    grid = q.reshape(-1, cols, 2)
    spacing = min(np.hypot(*np.diff(grid, axis=1).T).min(), np.hypot(*np.diff(grid, axis=0).T).min())
    win = int(np.clip(spacing // 2 - 1, 2, 5))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    start = (q + 0.7).astype(np.float32).reshape(-1, 1, 2)
    return cv2.cornerSubPix(img, start, (win, win), (-1, -1), crit).reshape(-1, 2)


def test_renders_a_board_through_a_190_degree_lens():
    cam = fisheye_190()
    assert cam.rim_elevation == pytest.approx(math.radians(5))
    board = Checkerboard(6, 3, 0.04)
    # one board straddling the lens' plane (up to 95 degrees from the axis), one at a random pose
    T_behind = _facing_pose(board, math.radians(1.0), 0.4, 0.6)
    T_random = random_board_poses(cam, board, 1, rng=np.random.default_rng(3), distance=(0.3, 0.4),
                                  image_size=(W, H))[0]
    for T, seed in ((T_behind, 4), (T_random, 5)):
        view = render_board_view(cam, board, T, W, H, rng=np.random.default_rng(seed))
        p = transform(T, board.object_points())
        assert view.visible.all()
        assert np.array_equal(view.corners_px, cam.project(p))
        err = np.hypot(*(_subpixel_corners(view.image, view.corners_px, board.cols) - view.corners_px).T)
        assert np.median(err) < 0.15 and err.max() < 0.4, err  # the image's corners are where project puts them
        if T is T_behind:
            assert (angle_from_axis(p) > math.pi / 2).sum() >= 6  # corners behind the lens' plane
    # the image circle: black (the housing) outside the rim, the world inside; vignetting reads the rim
    img = render_mirror_image(cam, W, H, lambda o, d: np.full(len(d), 0.8), rng=np.random.default_rng(6),
                              supersample=1, effects=ImageEffects(blur_sigma_px=0.0, read_noise=0.0, shot_noise=0.0,
                                                                  dtype="float32"))
    ys, xs = np.mgrid[0:H, 0:W]
    r = np.hypot(xs - cam.cx, ys - cam.cy)
    assert img[r > cam.rim_image_radius + 1].max() <= 0.02  # the housing (dimmed by the vignetting too)
    inner = img[r < 0.5 * cam.rim_image_radius]
    assert inner.min() > 0.75 and img[r < cam.rim_image_radius - 2].min() < 0.65  # the vignetting falls off
