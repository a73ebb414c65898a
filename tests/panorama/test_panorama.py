"""Hyperbolic image -> panorama: point mapping, image unwarping, caching, tilted cameras, the CLI."""

import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from panocal.errors import ParameterError, PanocalError
from panocal.geometry import rot_x, rot_y
from panocal.io import Calibration, save_calibration
from panocal.panorama import PanoramaSpec, Unwarper, clear_memory_cache, default_width, get_unwarper, table_key
from panocal.synth.camera import default_camera
from panocal.synth.render import ImageEffects, render_mirror_image

CAM = default_camera(640, 640)
SIZE = (640, 640)
SPECS = [PanoramaSpec(width=1024), PanoramaSpec(projection="cylindrical", width=1024),
         PanoramaSpec(projection="perspective", width=400, height=300, azimuth=0.7, elevation=-0.4,
                      fov=math.radians(80))]


def smooth(d):
    """A smooth radiance over directions (N, 3) -> (N,)."""
    az = np.arctan2(d[:, 1], d[:, 0])
    el = np.arcsin(np.clip(d[:, 2], -1, 1))
    return 0.5 + 0.2 * np.sin(3 * az) * np.cos(4 * el) + 0.1 * np.cos(2 * az + 5 * el)


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.projection)
def test_pixel_pano_pixel_round_trip(spec, rng):
    u = Unwarper(CAM, spec, SIZE)
    H, W = u.shape
    q = np.stack([rng.uniform(0, W - 1, 2000), rng.uniform(0, H - 1, 2000)], axis=1)
    qi = u.pixel_from_pano(q)
    ok = np.isfinite(qi[:, 0])
    assert ok.mean() > 0.9
    assert np.abs(u.pano_from_pixel(qi[ok]) - q[ok]).max() < 1e-9
    # and the other way, from mirror pixels
    r = rng.uniform(CAM.hole_radius + 1, CAM.rim_image_radius - 1, 2000)
    t = rng.uniform(0, 2 * np.pi, 2000)
    qm = np.stack([CAM.cx + r * np.cos(t), CAM.cy + r * np.sin(t)], axis=1)
    qp = u.pano_from_pixel(qm)
    okp = np.isfinite(qp[:, 0])
    assert np.abs(u.pixel_from_pano(qp[okp]) - qm[okp]).max() < 1e-9
    # rays: the output pixel's ray is the ray the mirror pixel sees
    d = u.ray_from_pano(qp[okp])
    assert np.abs(d - CAM.unproject(qm[okp])).max() < 1e-12


def test_equirect_layout_follows_spec_section_3():
    u = Unwarper(CAM, PanoramaSpec(width=1024), SIZE)
    f_s = 1024 / (2 * math.pi)
    eta_top, eta_bottom = CAM.rim_elevation, CAM.hole_elevation
    assert u.shape == (math.floor((eta_top - eta_bottom) * f_s), 1024)
    # column i, row j sample phi = -pi + (i + 1/2)/f_s, eta = eta_top - (j + 1/2)/f_s
    i, j = 100, 40
    phi, eta = -math.pi + (i + 0.5) / f_s, eta_top - (j + 0.5) / f_s
    d = [math.cos(eta) * math.cos(phi), math.cos(eta) * math.sin(phi), math.sin(eta)]
    assert np.allclose([u.map_x[j, i], u.map_y[j, i]], CAM.project(d), atol=1e-3)  # float32 maps
    assert default_width(default_camera()) == 3864


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.projection)
def test_smooth_texture_matches_analytic_panorama(spec, rng):
    img = render_mirror_image(CAM, *SIZE, lambda o, d: smooth(d), rng=rng, supersample=1,
                              effects=ImageEffects.ideal())
    u = Unwarper(CAM, spec, SIZE)
    pano = u(img)
    H, W = u.shape
    ys, xs = np.mgrid[0:H, 0:W]
    q = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
    truth = smooth(u.ray_from_pano(q)).reshape(H, W)
    # only where the whole bilinear footprint is inside the mirror
    seen = np.isfinite(CAM.unproject(np.stack(np.meshgrid(np.arange(SIZE[0]), np.arange(SIZE[1])), -1)
                                     .astype(float))[..., 0])
    seen = cv2.erode(seen.astype(np.float32), np.ones((3, 3), np.uint8))
    inner = cv2.remap(seen, u.map_x, u.map_y, cv2.INTER_LINEAR) > 0.999
    err = np.abs(pano - truth)[inner]
    assert inner.mean() > 0.5
    assert np.percentile(err, 99) < 2e-3 and err.max() < 1e-2
    # a half-pixel slip in the tables would show as an error of the order of the gradient
    slipped = cv2.remap(img, u.map_x + 0.5, u.map_y, cv2.INTER_LINEAR)
    assert np.percentile(np.abs(slipped - truth)[inner], 99) > 3 * np.percentile(err, 99)
    assert np.all(pano[~u.mask] == 0)


@pytest.mark.parametrize("dtype, channels", [(np.uint8, None), (np.uint16, None), (np.uint8, 3), (np.uint16, 3),
                                             (np.float32, None), (np.uint8, 6)])
def test_depth_and_channels_are_kept(dtype, channels, rng):
    shape = SIZE[::-1] + (() if channels is None else (channels,))
    hi = 1.0 if dtype == np.float32 else np.iinfo(dtype).max
    img = (rng.random(shape) * hi).astype(dtype)
    u = get_unwarper(CAM, PanoramaSpec(width=512), SIZE, cache_dir=False)
    pano = u(img)
    assert pano.dtype == dtype and pano.shape == u.shape + (() if channels is None else (channels,))
    if channels is not None:  # every channel is unwarped as it would be alone
        k = channels - 1
        assert np.array_equal(pano[..., k], u(np.ascontiguousarray(img[..., k])))


def test_wrong_image_size_is_refused():
    u = Unwarper(CAM, PanoramaSpec(width=256), SIZE)
    with pytest.raises(PanocalError, match="image is 320x320 px but the calibration is for 640x640"):
        u(np.zeros((320, 320), np.uint8))


def test_bad_spec_is_refused():
    with pytest.raises(ParameterError, match="projection must be one of"):
        PanoramaSpec(projection="fisheye")
    with pytest.raises(ParameterError, match="width must be an integer"):
        PanoramaSpec(width=1)
    with pytest.raises(ParameterError, match="R_rig_cam must be a"):
        PanoramaSpec(R_rig_cam=np.diag([1.0, 1.0, -1.0]))


def test_tables_are_cached_in_memory_and_on_disk(tmp_path):
    clear_memory_cache()
    spec = PanoramaSpec(width=512)
    u1 = get_unwarper(CAM, spec, SIZE, cache_dir=tmp_path)
    assert get_unwarper(CAM, spec, SIZE, cache_dir=tmp_path) is u1
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1
    clear_memory_cache()
    u2 = get_unwarper(CAM, spec, SIZE, cache_dir=tmp_path)
    assert u2 is not u1 and np.array_equal(u2.map_x, u1.map_x) and np.array_equal(u2.map_y, u1.map_y)
    # the key changes with the calibration, the spec and the image size
    other = default_camera(640, 640, f=CAM.f + 1.0)
    keys = {table_key(CAM, spec, SIZE), table_key(other, spec, SIZE),
            table_key(CAM, PanoramaSpec(width=513), SIZE), table_key(CAM, spec, (640, 641))}
    assert len(keys) == 4
    # a corrupt cache file is rebuilt, not trusted
    files[0].write_bytes(b"garbage")
    clear_memory_cache()
    u3 = get_unwarper(CAM, spec, SIZE, cache_dir=tmp_path)
    assert np.array_equal(u3.map_x, u1.map_x)


def test_fixed_point_maps_cost_under_a_fiftieth_of_a_pixel(rng):
    img = render_mirror_image(CAM, *SIZE, lambda o, d: smooth(d), rng=rng, supersample=1,
                              effects=ImageEffects.ideal())
    exact = Unwarper(CAM, PanoramaSpec(width=1024), SIZE)
    fixed = Unwarper(CAM, PanoramaSpec(width=1024), SIZE, fixed_point=True)
    m1, m2 = fixed._fixed
    pos_err = np.hypot(m1[..., 0] + (m2 & 31) / 32 - exact.map_x, m1[..., 1] + (m2 >> 5) / 32 - exact.map_y)
    assert pos_err[exact.mask].max() <= 1 / 32 * math.sqrt(2) / 2 + 1e-6
    assert np.abs(fixed(img) - exact(img))[exact.mask].max() < 0.01


def test_tilted_camera_is_derotated_into_the_rig_frame(rng):
    R = rot_x(math.radians(0.4)) @ rot_y(math.radians(-0.3))  # R_rig_cam
    d_rig = np.array([[math.cos(-0.2) * math.cos(a), math.cos(-0.2) * math.sin(a), math.sin(-0.2)]
                      for a in rng.uniform(-3, 3, 50)])
    upright = Unwarper(CAM, PanoramaSpec(width=1024), SIZE)
    tilted = Unwarper(CAM, PanoramaSpec(width=1024, R_rig_cam=R), SIZE)
    # the tilted camera sees the rig direction d_rig at d_cam = R^T d_rig
    q_tilted_img = CAM.project(d_rig @ R)
    assert np.abs(tilted.pano_from_pixel(q_tilted_img) - upright.pano_from_ray(d_rig)).max() < 1e-9
    # without the derotation the same pixels land elsewhere
    assert np.abs(upright.pano_from_pixel(q_tilted_img) - upright.pano_from_ray(d_rig)).max() > 1.0


def _write_calib(tmp_path):
    return save_calibration(tmp_path / "cam.json", Calibration(model=CAM, image_size=SIZE))


def test_cli_unwarps_files_and_folders_and_reports_bad_files(tmp_path, rng):
    calib = _write_calib(tmp_path)
    src = tmp_path / "in"
    src.mkdir()
    img8 = render_mirror_image(CAM, *SIZE, lambda o, d: smooth(d), rng=rng, supersample=1,
                               effects=ImageEffects(dtype="uint8"))
    img16 = render_mirror_image(CAM, *SIZE, lambda o, d: smooth(d), rng=rng, supersample=1,
                                effects=ImageEffects(dtype="uint16"))
    cv2.imwrite(str(src / "a.png"), img8)
    cv2.imwrite(str(src / "b.png"), np.dstack([img16] * 3))
    (src / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\nthis is not a png")
    cv2.imwrite(str(tmp_path / "small.png"), img8[:320, :320])
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "panocal.cli", "unwarp", "--calib", str(calib), str(src),
                          str(tmp_path / "small.png"), "--width", "512", "-o", str(out)],
                         capture_output=True, text=True)
    assert res.returncode == 1
    assert "broken.png: cannot read image" in res.stderr + res.stdout
    assert "small.png: image is 320x320 px" in res.stderr + res.stdout
    assert "Traceback" not in res.stderr + res.stdout
    # the input tree is mirrored relative to the inputs' common folder (tmp_path)
    a = cv2.imread(str(out / "in" / "a_equirect.png"), cv2.IMREAD_UNCHANGED)
    b = cv2.imread(str(out / "in" / "b_equirect.png"), cv2.IMREAD_UNCHANGED)
    assert a.dtype == np.uint8 and a.ndim == 2 and a.shape[1] == 512
    assert b.dtype == np.uint16 and b.shape[2] == 3
    # every good file gives exit status 0
    res = subprocess.run([sys.executable, "-m", "panocal.cli", "unwarp", "--calib", str(calib), str(src / "a.png"),
                          "--projection", "perspective", "-o", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert cv2.imread(str(out / "a_perspective.png")).shape[:2] == (640, 640)


def test_cli_bad_calibration_is_one_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    res = subprocess.run([sys.executable, "-m", "panocal.cli", "unwarp", "--calib", str(bad), "x.png", "-o",
                          str(tmp_path)], capture_output=True, text=True)
    assert res.returncode == 1
    assert res.stderr.strip().count("\n") == 0 and "bad.json: not valid JSON" in res.stderr


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.projection)
def test_rendered_3d_points_land_at_their_analytic_panorama_position(spec, rng):
    """Point lights at known 3-D positions, ray-traced through the mirror and unwarped, land where
    the same lights ray-traced directly through the output view's own model land, within 0.05 px.

    Both images are measured with the same centroid estimator, so its small bias from the view's
    non-linearity cancels and what remains is what the unwarping moved."""
    u = Unwarper(CAM, spec, SIZE)
    H, W = u.shape
    # points spread over what the view sees, far enough apart not to overlap
    gx, gy = np.meshgrid(np.linspace(0.1, 0.9, 8), np.linspace(0.15, 0.85, 4))
    q_target = np.stack([gx.ravel() * W, gy.ravel() * H], axis=1) + rng.uniform(-0.5, 0.5, (32, 2))
    P = u.ray_from_pano(q_target) * rng.uniform(2.0, 8.0, (32, 1))  # metres from F, rig frame
    scale = getattr(u.target, "f_s", getattr(u.target, "f", None))
    sigma = 1.6 / scale  # angular size of each light: 1.6 output px

    def shade(o, d):
        v = P[None, :, :] - o[:, None, :]
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
        cosang = np.clip(np.einsum("nk,nmk->nm", d, v), -1, 1)
        return 0.05 + np.exp(-np.arccos(cosang) ** 2 / (2 * sigma**2)).sum(axis=1)

    class OutputView:  # the output view as a camera, so the same ray tracer renders it directly
        def rays(self, q):
            d = u.ray_from_pano(q)
            return np.zeros_like(d), d

    img = render_mirror_image(CAM, *SIZE, shade, rng=rng, supersample=5, effects=ImageEffects.ideal(),
                              edge_threshold=0.002)
    unwarped = u(img).astype(float) - 0.05
    direct = render_mirror_image(OutputView(), W, H, shade, rng=rng, supersample=1,
                                 effects=ImageEffects.ideal()).astype(float) - 0.05
    truth = u.pano_from_ray(P / np.linalg.norm(P, axis=1, keepdims=True))

    def centroid(im, q0, r=6):
        x0, y0 = np.rint(q0).astype(int)
        ys, xs = np.mgrid[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1]
        w = np.clip(im[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1], 0, None)
        return np.array([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])

    c_unwarped = np.array([centroid(unwarped, t) for t in truth])
    c_direct = np.array([centroid(direct, t) for t in truth])
    moved = np.linalg.norm(c_unwarped - c_direct, axis=1)
    print(f"{spec.projection}: moved max {moved.max():.4f} px, median {np.median(moved):.4f} px")
    assert moved.max() < 0.05, f"max {moved.max():.3f} px, median {np.median(moved):.3f} px"
    # and the estimator itself finds the lights where the view's model puts them
    assert np.linalg.norm(c_direct - truth, axis=1).max() < 0.5
