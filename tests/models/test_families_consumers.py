"""Every consumer accepts every catadioptric family (issue 15 item 2): the panorama, the exports
(OCamCalib, Kalibr, OpenCV, COLMAP), the rig calibration and the reconstruction, for the
paraboloid and the unified model as for the hyperbolic one."""

import dataclasses
import importlib.util
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from panocal.calibration.boards import Checkerboard
from panocal.calibration.export import (
    export_colmap,
    export_kalibr,
    export_ocamcalib,
    export_opencv,
    read_colmap,
    read_opencv,
)
from panocal.rigs.calibrate import calibrate_rig

from panocal.errors import ParameterError
from panocal.models import MODELS, S_cv_mirror
from panocal.panorama import PanoramaSpec, Unwarper, default_width, pixel_from_direction
from panocal.synth.camera import default_camera, default_paraboloid, default_unified
from panocal.synth.render import ImageEffects, render_mirror_image


def _load_formats():
    """The independent OCamCalib and Kalibr implementations of tests/calibration/test_export_formats.py."""
    path = Path(__file__).resolve().parents[1] / "calibration" / "test_export_formats.py"
    spec = importlib.util.spec_from_file_location("_export_formats_impl", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


FMT = _load_formats()
SIZE = (640, 640)
FAMILIES = {
    "hyperbolic": default_camera(*SIZE, distortion=(0.012, -0.003, 0.0, 0.0)),
    "paraboloid": default_paraboloid(*SIZE, distortion=(0.02, -0.002, 0.0, 0.0)),
    "unified": default_unified(*SIZE),
}


def test_the_families_are_every_catadioptric_model():
    assert {"hyperbolic", "paraboloid", "unified"} <= set(MODELS)
    for m in FAMILIES.values():
        assert m.rim_elevation > 0 > m.hole_elevation and 0 < m.hole_radius < m.rim_image_radius < SIZE[0] / 2


# ---------------------------------------------------------------------------------------------
# panorama
# ---------------------------------------------------------------------------------------------
def _smooth(d):
    az = np.arctan2(d[:, 1], d[:, 0])
    el = np.arcsin(np.clip(d[:, 2], -1, 1))
    return 0.5 + 0.2 * np.sin(3 * az) * np.cos(4 * el) + 0.1 * np.cos(2 * az + 5 * el)


@pytest.mark.parametrize("family", ["paraboloid", "unified"])
def test_panorama_renders_between_the_rim_and_hole_elevations(family, rng):
    model = FAMILIES[family]
    u = Unwarper(model, PanoramaSpec(width=512), SIZE)
    f_s = 512 / (2 * math.pi)
    assert u.shape == (math.floor((model.rim_elevation - model.hole_elevation) * f_s), 512)
    assert default_width(model) == 8 * math.ceil(2 * math.pi * model.rim_image_radius / 8)
    # a direction far outside the mirror lands where the model puts it
    d = np.array([math.cos(-0.2), 0.0, math.sin(-0.2)])
    assert np.allclose(pixel_from_direction(model, d), model.project(d * 1e3))
    # the image of a smooth world unwarps to the analytic panorama
    img = render_mirror_image(model, *SIZE, lambda o, dd: _smooth(dd), rng=rng, supersample=1,
                              effects=ImageEffects.ideal())
    pano = u(img)
    H, W = u.shape
    ys, xs = np.mgrid[0:H, 0:W]
    truth = _smooth(u.ray_from_pano(np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float))).reshape(H, W)
    grid = np.stack(np.meshgrid(np.arange(SIZE[0]), np.arange(SIZE[1])), -1).astype(float)
    seen = cv2.erode(np.isfinite(model.unproject(grid)[..., 0]).astype(np.float32), np.ones((3, 3), np.uint8))
    inner = cv2.remap(seen, u.map_x, u.map_y, cv2.INTER_LINEAR) > 0.999
    assert inner.mean() > 0.8
    err = np.abs(pano - truth)[inner]
    assert np.percentile(err, 99) < 3e-3 and err.max() < 2e-2
    # the rows above the rim and below the hole see nothing: the band is exactly the mirror's
    assert u.mask[2].mean() > 0.9 and u.mask[-3].mean() > 0.9


# ---------------------------------------------------------------------------------------------
# exports: each file projects as the model does, by the format's own (independent) implementation
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_ocamcalib_export_of_every_family_projects_like_the_model(tmp_path, rng, family):
    model = FAMILIES[family]
    path, fit_px = export_ocamcalib(model, tmp_path / "calib_results.txt", SIZE)
    assert fit_px < 0.1
    assert f"fitted to a {family} catadioptric calibration" in path.read_text()
    m = FMT.read_ocam(path)
    p = FMT.visible_points(model, 800, rng)
    want = model.project(p)
    rc = FMT.world2cam(m, p[:, [1, 0, 2]])
    assert np.abs(rc[:, ::-1] - want).max() < 0.05
    rays = FMT.cam2world(m, want[:, ::-1])[:, [1, 0, 2]]
    assert np.abs(model.project(rays, check=False) - want).max() < 0.05


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_kalibr_export_of_every_family_projects_like_the_model(tmp_path, rng, family):
    model = dataclasses.replace(FAMILIES[family], distortion=(0.012, -0.002, 4e-4, -2.5e-4))
    cam = yaml.safe_load(export_kalibr(model, tmp_path / "camchain.yaml", SIZE).read_text())["cam0"]
    p = FMT.visible_points(model, 800, rng)
    err = np.abs(FMT.kalibr_project(cam, p @ S_cv_mirror.T) - model.project(p))
    assert err.max() < 1e-6, err.max()


def test_a_kalibr_rig_may_mix_the_families(tmp_path, rng):
    cams = list(FAMILIES.values())
    poses = [FMT.rigid(rng) for _ in cams]
    chain = yaml.safe_load(export_kalibr(cams, tmp_path / "c.yaml", [SIZE] * 3, poses=poses).read_text())
    assert [chain[f"cam{i}"]["intrinsics"][0] for i in range(3)] == pytest.approx([c.to_unified()[0] for c in cams])


@pytest.mark.parametrize("family", ["paraboloid", "unified"])
def test_opencv_and_colmap_exports_of_the_new_families(tmp_path, rng, family):
    model = FAMILIES[family]
    d = read_opencv(export_opencv(model, tmp_path / "cam.yaml", SIZE))
    assert d["model"] == family and float(d["xi"][0, 0]) == pytest.approx(model.to_unified()[0])
    if family == "paraboloid":
        assert d["mirror_h"] == model.h and d["magnification"] == model.magnification
    else:
        assert d["gamma"] == model.gamma and "mirror_a" not in d
    assert d["rim_radius_px"] == pytest.approx(model.rim_image_radius)
    p = FMT.visible_points(model, 500, rng)
    q_cv, _ = cv2.omnidir.projectPoints((p @ d["S_cv_mirror"].T).reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                        d["K"], float(d["xi"][0, 0]), d["D"])
    assert np.abs(q_cv.reshape(-1, 2) - model.project(p)).max() < 1e-6
    ideal = dataclasses.replace(model, distortion=(0.0, 0.0, 0.0, 0.0))
    cam = read_colmap(export_colmap(ideal, tmp_path / "colmap", SIZE)[0].parent)
    assert np.abs(cam.img_from_cam(p @ S_cv_mirror.T, check_cheirality=False) - 0.5 - ideal.project(p)).max() < 1e-8
    back = type(model).from_pycolmap(cam, **({"h": model.h} if family == "paraboloid" else {}))
    assert np.allclose(back.params, ideal.params, rtol=1e-12)
    with pytest.raises(ParameterError, match="lens distortion"):
        export_colmap(model, tmp_path / "colmap2", SIZE)


def test_an_export_refuses_a_model_that_is_no_catadioptric_camera(tmp_path):
    from panocal.models import PanoramaCamera

    with pytest.raises(ParameterError, match="catadioptric camera model"):
        export_kalibr(PanoramaCamera.full_turn(512, 0.3, -1.0), tmp_path / "c.yaml", SIZE)


# ---------------------------------------------------------------------------------------------
# rig calibration
# ---------------------------------------------------------------------------------------------
def test_rig_of_paraboloid_cameras_calibrates_and_refines_its_intrinsics():
    from panocal.synth.rigboards import random_rig_board_poses, rig_board_captures
    from panocal.synth.scene import SyntheticRig

    board = Checkerboard(9, 6, 0.04)
    rig = SyntheticRig.vertical_square(model=default_paraboloid()).with_tilt("b", np.radians(0.3))
    T, _ = random_rig_board_poses(rig, board, 24, rng=np.random.default_rng(0))
    caps = rig_board_captures(rig, board, T, noise_px=0.2, rng=np.random.default_rng(1))
    models = dict(zip(rig.names, rig.models))
    true = models["c"]
    models["c"] = dataclasses.replace(true, magnification=true.magnification * 1.004, cx=true.cx + 1.5)
    fixed = calibrate_rig(models, caps, board)
    res = calibrate_rig(models, caps, board, refine_intrinsics=True)
    assert fixed.ok and res.ok, res.message
    assert set(res.sigma_intrinsics["c"]) == {"magnification", "cx", "cy"}  # h only scales gamma with it
    got = res.models["c"]
    assert got.h == true.h and type(got).__name__ == "ParaboloidCamera"
    assert abs(got.magnification - true.magnification) < 0.3 * abs(models["c"].magnification - true.magnification)
    assert abs(got.magnification - true.magnification) < 4 * res.sigma_intrinsics["c"]["magnification"]
    assert abs(got.cx - true.cx) < 0.3 and res.rms_px < fixed.rms_px
    # the poses come back: camera centres within 1 mm of the truth, relative to the reference
    ref = rig.index(res.reference)
    C_true = (np.linalg.inv(rig.T_rig_cam[ref]) @ rig.T_rig_cam)[:, :3, 3]
    assert 1e3 * np.abs(res.T_rig_cam[:, :3, 3] - C_true).max() < 1.0


# ---------------------------------------------------------------------------------------------
# reconstruction
# ---------------------------------------------------------------------------------------------
def test_rays_of_a_mixed_rig_triangulate_to_the_points(rng):
    """Pixels of each family, back through its rays into the rig frame, meet at the point."""
    from panocal.geometry.triangulate import triangulate_midpoint
    from panocal.synth.scene import SyntheticRig

    rig = SyntheticRig.vertical_square(model=[FAMILIES["hyperbolic"], FAMILIES["paraboloid"], FAMILIES["unified"],
                                              default_paraboloid(*SIZE)])
    X = rng.normal(size=(400, 3)) * [3.0, 3.0, 0.3]
    X = X[np.linalg.norm(X[:, :2], axis=1) > 1.5]
    rays, seen = [], []
    for T, model in zip(rig.T_rig_cam, rig.models):
        p_cam = (X - T[:3, 3]) @ T[:3, :3]
        q = model.project(p_cam)
        o, d = model.rays(q)
        assert np.abs(o[np.isfinite(o)]).max(initial=0.0) == 0.0  # central: rays from the focus
        rays.append(d @ T[:3, :3].T)
        seen.append(np.isfinite(q[:, 0]))
    seen = np.array(seen).T
    assert all(seen[:, k].mean() > 0.3 for k in range(4))
    d = np.stack(rays, axis=1)  # (N, cameras, 3)
    Xt = triangulate_midpoint(rig.T_rig_cam[:, :3, 3], d, seen)
    two = seen.sum(axis=1) >= 2
    assert two.mean() > 0.5
    assert np.abs(Xt[two] - X[two]).max() < 1e-8


def test_reconstruction_of_a_paraboloid_rig():
    from panocal.reconstruct.evaluate import correct_tracks
    from panocal.reconstruct.pipeline import reconstruct_set
    from panocal.synth.scene import SyntheticRig, make_world

    rig = SyntheticRig.vertical_square(model=default_paraboloid(*SIZE))
    world = make_world(0, rig=rig, size=SIZE, n_points=50, supersample=1)
    pc = reconstruct_set(world.images, dict(zip(rig.names, rig.models)), dict(zip(rig.names, rig.T_rig_cam)))
    ok = correct_tracks(world.scene, pc)
    print(f"paraboloid rig: {len(pc)} points, {ok.mean():.1%} correct, median rms {np.median(pc.rms_px):.3f} px")
    assert len(pc) >= 500 and ok.mean() >= 0.88 and np.median(pc.rms_px) < 0.5


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_a_pixel_that_sees_nothing_does_not_change_the_rays_of_the_others(rng, family):
    """Undistortion is one Newton iteration over the batch: a NaN pixel (a point out of view) must not
    stop it for the rest (it did: the rays of a distorted model came back 1e-5 rad off)."""
    model = FAMILIES[family]
    p = FMT.visible_points(model, 300, rng)
    q = model.project(p)
    alone = model.unproject(q)
    with_nan = model.unproject(np.vstack([[np.nan, np.nan], q]))[1:]
    assert np.abs(with_nan - alone).max() < 1e-14
    assert np.abs(alone - p / np.linalg.norm(p, axis=1, keepdims=True)).max() < 1e-12


# ---------------------------------------------------------------------------------------------
# projection uncertainty and comparison
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("family", ["paraboloid", "unified"])
def test_projection_uncertainty_of_the_new_families(family):
    """With the covariance of (gamma, cx, cy) diag(1, 0.25, 0.25) and no distortion, a pixel moves by
    u d gamma + d c: its 1-sigma is sqrt(0.25 + |u|²), u the unified-plane point."""
    from panocal.calibration.result import CalibResult
    from panocal.calibration.uncertainty import (
        base_parameters,
        model_from_parameters,
        projection_uncertainty,
    )

    model = dataclasses.replace(FAMILIES[family], distortion=(0.0, 0.0, 0.0, 0.0))
    res = CalibResult(ok=True, message="", model=model, image_size=SIZE, param_names=("gamma", "cx", "cy"),
                      covariance=np.diag([1.0, 0.25, 0.25]))
    base = base_parameters(res)
    assert base["xi"] == model.to_unified()[0] and base["gamma"] == pytest.approx(model.to_unified()[1])
    q = np.array([[400.0, 330.0], [200.0, 250.0]])
    p = model.unproject(q) * 1e3
    assert np.abs(model_from_parameters(res, base).project(p, check=False) - q).max() < 1e-9
    umap = projection_uncertainty(res, None, step_px=40)
    X, Y = np.meshgrid(umap.xs, umap.ys)
    ok = np.isfinite(umap.sigma_px)
    assert ok.sum() > 50
    u = np.hypot(X[ok] - model.cx, Y[ok] - model.cy) / model.to_unified()[1]
    assert np.abs(umap.sigma_px[ok] - np.sqrt(0.25 + u**2)).max() < 1e-4
    # with distortion the model's coefficients are omnidir's: base_parameters passes them through
    res_d = dataclasses.replace(res, model=FAMILIES[family])
    assert [base_parameters(res_d)[k] for k in ("k1", "k2", "p1", "p2")] == list(FAMILIES[family].distortion)


def test_calibrations_of_one_camera_in_two_families_compare():
    """Model selection may pick another family after a trip: the comparison is of projections, so a
    hyperbolic calibration and its unified twin differ by nothing, and a real change shows."""
    from panocal.calibration.compare import CompareError, compare_calibrations

    from panocal.io import Calibration
    from panocal.models import PanoramaCamera, UnifiedCamera

    hyp = FAMILIES["hyperbolic"]
    xi, gamma = hyp.to_unified()
    s = math.sqrt(1 - xi * xi)
    k1, k2 = hyp.distortion[:2]
    twin = UnifiedCamera(xi=xi, gamma=gamma, cx=hyp.cx, cy=hyp.cy, distortion=(k1 * s**2, k2 * s**4, 0.0, 0.0),
                         rim_radius=hyp.rim_image_radius, hole_radius=hyp.hole_radius)
    ca = Calibration(model=hyp, image_size=SIZE)
    d = compare_calibrations("a.json", ca, "b.json", Calibration(model=twin, image_size=SIZE))
    st = d.stats()
    assert st["max_px"] < 1e-6 and st["rotation_deg"] < 1e-6 and st["n"] > 500
    moved = dataclasses.replace(twin, gamma=gamma * 1.002)
    st = compare_calibrations("a.json", ca, "b.json", Calibration(model=moved, image_size=SIZE)).stats()
    assert 0.05 < st["max_px"] < 1.0
    par = FAMILIES["paraboloid"]
    st = compare_calibrations("a.json", Calibration(model=par, image_size=SIZE), "b.json",
                              Calibration(model=UnifiedCamera(xi=1.0, gamma=par.gamma, cx=par.cx, cy=par.cy,
                                                              distortion=par.distortion), image_size=SIZE)).stats()
    assert st["max_px"] < 1e-6
    with pytest.raises(CompareError, match="different camera models"):
        compare_calibrations("a.json", ca, "b.json",
                             Calibration(model=PanoramaCamera(f_s=100.0, eta_top=0.5, width=640.0, height=480.0),
                                         image_size=SIZE))


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_ros_camera_info_of_every_family_images_like_the_model(rng, family):
    """A session's CameraInfo (Mei model, fy = -gamma in the right-handed camera frame (x, -y, -z))
    is written for every family, not only the hyperbolic one."""
    import panocal.session as S

    model = dataclasses.replace(FAMILIES[family], distortion=(0.012, -0.002, 4e-4, -2.5e-4))
    info = S.camera_info(model, *SIZE)
    assert info is not None and info["distortion_model"] == "mei"
    K = np.array(info["k"]).reshape(3, 3)
    p = FMT.visible_points(model, 300, rng)
    q, _ = cv2.omnidir.projectPoints((p * [1.0, -1.0, -1.0]).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K,
                                     info["d"][0], np.array(info["d"][1:]))
    assert np.abs(q.reshape(-1, 2) - model.project(p)).max() < 1e-6
