"""Fisheye lenses (issue 23, item 4): the default calibration of 180-200 degree lenses reaches the
noise floor, says where a mirror fits as well, and its OpenCV fisheye and Kalibr exports are read
back by independent implementations of those formats.

The truths are :class:`panocal.synth.random_cameras.FisheyeLens` (an equidistant, equisolid or
stereographic law with a polynomial), which shares no code with the Kannala-Brandt model fitted.
"""

import math

import cv2
import numpy as np
import pytest
import yaml

from panocal.calibration.boards import Checkerboard
from panocal.calibration.export import export_kalibr, export_opencv, read_opencv
from panocal.calibration.fit import FitOptions, fit_calibration
from panocal.calibration.result import Detection
from panocal.calibration.select import select_model
from panocal.models import KannalaBrandtCamera, S_cv_mirror
from panocal.synth.boards import board_points_px, random_board_poses
from panocal.synth.random_cameras import FisheyeLens

BOARD = Checkerboard(8, 6, 0.05)
SIZE = (1280, 960)
NOISE = 0.15


def _lens(law, fov_deg, poly=(0.0, 0.0)):
    """A lens whose image circle fills 94 % of the shorter side."""
    probe = FisheyeLens(f=1.0, cx=639.5, cy=479.5, law=law, fov_deg=fov_deg, poly=poly)
    return FisheyeLens(f=0.94 * 480 / probe.rim_image_radius, cx=641.2, cy=478.3, law=law, fov_deg=fov_deg,
                       poly=poly)


def _corners(lens, n, seed, noise=NOISE):
    """Noisy corners of ``n`` whole boards spread over the view (half of them beyond 60 degrees from the
    axis), and their noise floor (rms of the noise actually added)."""
    rng = np.random.default_rng(seed)
    T = random_board_poses(lens, BOARD, 6 * n, rng=rng, image_size=SIZE, distance=(0.3, 0.7), tilt_deg=(0.0, 40.0))
    P = BOARD.object_points()
    # half the views the ones reaching farthest from the axis, the others at random
    reach = [np.nanmax(np.arccos(np.clip(-lens.unproject(board_points_px(lens, P, Ti, *SIZE))[:, 2], -1, 1)))
             for Ti in T]
    far = list(np.argsort(reach)[::-1][: n // 2])
    T = T[far + [i for i in range(len(T)) if i not in far][: n - len(far)]]
    dets, noise_all = [], []
    for i, Ti in enumerate(T):
        q = board_points_px(lens, P, Ti, *SIZE)
        e = rng.normal(scale=noise, size=q.shape)
        ok = np.isfinite(q).all(axis=1)
        dets.append(Detection(file=f"v{i:02d}.png", found=True, corners_px=(q + e)[ok], ids=np.flatnonzero(ok),
                              method="truth"))
        noise_all.append(e[ok])
    e = np.concatenate(noise_all)
    return dets, float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def _ray_error_deg(model, lens):
    """Median angle (deg) between the model's and the lens' rays over 90 % of the image circle."""
    q = np.stack(np.meshgrid(np.arange(80, 1200, 40.0), np.arange(60, 900, 40.0)), -1).reshape(-1, 2)
    d_true = lens.rays(q)[1]
    seen = np.isfinite(d_true[:, 0]) & (np.hypot(q[:, 0] - lens.cx, q[:, 1] - lens.cy) < 0.9 * lens.rim_image_radius)
    d_fit = model.rays(q[seen])[1]
    ang = np.degrees(np.arccos(np.clip(np.sum(d_fit * d_true[seen], axis=1), -1, 1)))
    assert np.isfinite(ang).mean() > 0.98
    return float(np.nanmedian(ang))


def _max_angle_deg(lens, dets):
    d = np.concatenate([lens.unproject(x.corners_px) for x in dets])
    return float(np.degrees(np.nanmax(np.arccos(np.clip(-d[:, 2], -1, 1)))))


@pytest.mark.parametrize("law, fov, poly, seed", [
    ("equidistant", 180.0, (0.0, 0.0), 1), ("equisolid", 190.0, (0.02, -0.004), 2),
    ("stereographic", 200.0, (-0.03, 0.005), 3), ("equidistant", 195.0, (0.03, 0.0), 4),
])
def test_the_default_reaches_the_noise_floor_on_180_to_200_degree_fisheyes(law, fov, poly, seed):
    lens = _lens(law, fov, poly)
    dets, floor = _corners(lens, 14, seed)
    assert _max_angle_deg(lens, dets) > fov / 2 - 12.0  # boards out to the image circle
    res = select_model(dets, BOARD, SIZE)
    assert res.ok, res.message
    # the noise floor: a model that fits as well as the truth has rms sqrt(1 - p/n) of the noise's
    assert res.rms_px <= 1.05 * floor, (res.selection["chosen"], res.rms_px, floor)
    assert sum(v.used for v in res.views) == len(dets)
    # its rays are as good as those of the lens model forced, and within the noise's reach (the
    # principal point's 1-sigma of 0.3 px is 0.1 degree at f = 200 px)
    forced = fit_calibration(dets, BOARD, SIZE, options=FitOptions(model="kannala_brandt"))
    e_auto, e_forced = _ray_error_deg(res.model, lens), _ray_error_deg(forced.model, lens)
    assert e_auto <= 1.2 * e_forced and e_auto < 0.3, (res.selection["chosen"], e_auto, e_forced)
    # a mirror family that fits as well is named, never claimed alone
    if res.model.name != "kannala_brandt" and type(res.model).claims_device:
        assert "kannala_brandt" in res.ambiguous, res.message


def test_a_fisheye_s_focal_length_is_honest():
    lens = _lens("equidistant", 190.0, (0.02, 0.0))
    dets, _ = _corners(lens, 14, 7)
    res = fit_calibration(dets, BOARD, SIZE, options=FitOptions(model="kannala_brandt"))
    assert res.ok, res.message
    for n in ("fx", "fy"):
        assert abs(getattr(res.model, n) - lens.f) < max(3 * res.sigma[n], 0.01 * lens.f), (n, res.sigma[n])


# ---------------------------------------------------------------------------------------------
# the exports, read back by independent implementations of their formats
# ---------------------------------------------------------------------------------------------
CAM = KannalaBrandtCamera(fx=301.5, fy=300.2, cx=641.2, cy=478.3, k1=-0.012, k2=0.0021, k3=-3e-4, k4=2e-5,
                          rim_radius=470.0)


def _points_within(deg, n, rng):
    """Points (n, 3) in the mirror frame up to ``deg`` from the axis (-z), 1 to 5 m away."""
    t = np.radians(rng.uniform(0, deg, n))
    a = rng.uniform(-np.pi, np.pi, n)
    d = np.stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), -np.cos(t)], axis=1)
    return d * rng.uniform(1.0, 5.0, (n, 1))


def test_the_opencv_fisheye_export_is_read_back_by_cv2(tmp_path, rng):
    path = export_opencv(CAM, tmp_path / "fish.yaml", SIZE)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)  # OpenCV's own reader, not panocal's
    K, D = fs.getNode("K").mat(), fs.getNode("D").mat()
    assert fs.getNode("opencv_model").string() == "fisheye" and fs.getNode("xi").empty()
    assert (int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real())) == SIZE
    fs.release()
    p = _points_within(85.0, 500, rng)
    q_cv, _ = cv2.fisheye.projectPoints((p @ S_cv_mirror.T).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K,
                                        D.reshape(4, 1))
    assert np.abs(q_cv.reshape(-1, 2) - CAM.project(p)).max() < 1e-6
    back = read_opencv(path)
    assert back["opencv_model"] == "fisheye" and "xi" not in back
    assert KannalaBrandtCamera.from_opencv(back["K"], back["D"]).theta == pytest.approx(CAM.theta)


def _pinhole_equi(cam, P):
    """Kalibr's pinhole camera with equidistant distortion, from its documentation: (n, 3) points in
    the camera frame -> (n, 2) pixels."""
    assert cam["camera_model"] == "pinhole" and cam["distortion_model"] == "equidistant"
    fu, fv, pu, pv = cam["intrinsics"]
    k1, k2, k3, k4 = cam["distortion_coeffs"]
    x, y = P[:, 0] / P[:, 2], P[:, 1] / P[:, 2]
    r = np.hypot(x, y)
    th = np.arctan(r)
    thd = th * (1 + k1 * th**2 + k2 * th**4 + k3 * th**6 + k4 * th**8)
    s = np.where(r > 1e-12, thd / np.maximum(r, 1e-300), 1.0)
    return np.stack([fu * s * x + pu, fv * s * y + pv], axis=1)


def test_the_kalibr_export_is_read_back_by_an_independent_pinhole_equi(tmp_path, rng):
    chain = yaml.safe_load(export_kalibr(CAM, tmp_path / "camchain.yaml", SIZE).read_text())
    cam = chain["cam0"]
    assert cam["resolution"] == list(SIZE)
    p = _points_within(85.0, 500, rng)
    err = np.abs(_pinhole_equi(cam, p @ S_cv_mirror.T) - CAM.project(p))
    assert err.max() < 1e-6, err.max()


def test_a_rig_camchain_may_mix_a_mirror_and_a_fisheye(tmp_path):
    from panocal.synth.camera import default_camera

    T1 = np.eye(4)
    T1[:3, 3] = [0.2, 0.0, 0.0]
    chain = yaml.safe_load(export_kalibr([default_camera(), CAM], tmp_path / "rig.yaml", [(1280, 1280), SIZE],
                                         poses=[np.eye(4), T1]).read_text())
    assert chain["cam0"]["camera_model"] == "omni" and chain["cam1"]["camera_model"] == "pinhole"
    assert np.allclose(np.array(chain["cam1"]["T_cn_cnm1"])[:3, 3], [0.2, 0.0, 0.0])


def test_the_calibrate_command_exports_a_fisheye(tmp_path):
    """``panocal calibrate --model kannala_brandt --export-opencv --export-kalibr`` on rendered images."""
    import subprocess
    import sys
    from pathlib import Path

    from panocal.synth.boards import render_board_set

    lens = _lens("equisolid", 185.0)
    size = (800, 600)
    small = FisheyeLens(f=lens.f * 600 / 960, cx=401.0, cy=299.0, law="equisolid", fov_deg=185.0)
    views = render_board_set(small, BOARD, 10, rng=np.random.default_rng(5), width=size[0], height=size[1],
                             distance=(0.25, 0.5), supersample=2)
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i, v in enumerate(views):
        cv2.imwrite(str(folder / f"v{i:02d}.png"), v.image)
    exe = str(Path(sys.executable).parent / "panocal")
    r = subprocess.run([exe, "calibrate", "--board", "checkerboard:8x6:0.05", "imgs", "-o", "c.json", "--model",
                        "kannala_brandt", "--export-opencv", "fish.yaml", "--export-kalibr", "chain.yaml"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "kannala_brandt" in (tmp_path / "c.json").read_text()
    fs = cv2.FileStorage(str(tmp_path / "fish.yaml"), cv2.FILE_STORAGE_READ)
    K = fs.getNode("K").mat()
    fs.release()
    assert abs(K[0, 0] / small.f - 1) < 0.02
    assert yaml.safe_load((tmp_path / "chain.yaml").read_text())["cam0"]["distortion_model"] == "equidistant"
    assert math.isfinite(K[0, 2])


def test_where_a_mirror_fits_as_well_no_lens_reflection_decides_for_the_lens():
    """A paraboloidal mirror seen by a telecentric lens images exactly as a stereographic fisheye
    (the unified model at xi = 1: r = 2 h tan(theta/2) magnified): the corners cannot tell them
    apart. Where the image's circle shows no dark disc at the centre (a mirror camera's lens seeing
    itself), the lens is chosen and the mirror named as fitting alike; with a dark disc, the lens is
    not tried."""
    from panocal.calibration.circle import MirrorCircle

    lens = _lens("stereographic", 170.0)
    dets, _ = _corners(lens, 14, 9)
    plain = select_model(dets, BOARD, SIZE)
    assert plain.model.name == "paraboloid" and "kannala_brandt" in plain.ambiguous, plain.message
    circle = MirrorCircle(cx=lens.cx, cy=lens.cy, rim_radius_px=lens.rim_image_radius, hole_radius_px=None, ok=True)
    res = select_model(dets, BOARD, SIZE, circle=circle)
    assert res.ok and res.model.name == "kannala_brandt", res.message
    assert "no dark disc" in " ".join(res.selection["reasons"]) and "paraboloid" in res.ambiguous
    holed = MirrorCircle(cx=lens.cx, cy=lens.cy, rim_radius_px=lens.rim_image_radius, hole_radius_px=40.0, ok=True)
    res = select_model(dets, BOARD, SIZE, circle=holed)
    assert res.model.name == "paraboloid", res.message
    assert any(r.startswith("kannala_brandt: not tried: the images show a dark disc") for r in res.selection["reasons"])


def test_with_three_views_a_lens_that_fits_as_well_is_named():
    """With 3 views nothing can be held out, and the first family that fits is kept (here the
    paraboloid with radial distortion, for a 180-degree equisolid fisheye). Kannala-Brandt fits the
    views as well (rms 0.202 px against 0.220), and the images cannot tell which: it is named."""
    lens = _lens("equisolid", 180.0)
    dets, _ = _corners(lens, 3, 4)
    res = select_model(dets, BOARD, SIZE)
    assert res.ok and res.model.name == "paraboloid", res.selection["chosen"]
    assert "kannala_brandt" in res.ambiguous, res.message
    assert any("too few to hold any out" in r for r in res.selection["reasons"]), res.selection["reasons"]
    assert "no view held out" in res.message, res.message
