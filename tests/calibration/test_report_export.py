"""Exports to cv2.omnidir and COLMAP image exactly like the model; the HTML report and its coverage grid."""

import html
import math
import re

import cv2
import numpy as np
import pycolmap
import pytest

from panocal.calibration.boards import Checkerboard
from panocal.calibration.export import export_colmap, export_opencv, read_colmap, read_opencv
from panocal.calibration.report import coverage, coverage_from_points, write_report
from panocal.calibration.result import CalibResult, ViewResult
from panocal.errors import CalibrationFileError, ParameterError
from panocal.models import HyperbolicCamera
from panocal.models.hyperbolic import S_cv_mirror
from panocal.synth.boards import board_points_px, random_board_poses, render_board_view
from panocal.synth.camera import default_camera

SIZE = (1280, 1280)
DISTORTED = default_camera(distortion=(0.012, -0.003, 4e-4, -2.5e-4))


def visible_points(model, n, rng):
    """(n, 3) random mirror-frame points the model sees, at 0.3 to 5 m, spread over the annulus."""
    r = np.sqrt(rng.uniform((model.hole_radius + 2) ** 2, (model.rim_image_radius - 2) ** 2, n))
    az = rng.uniform(-math.pi, math.pi, n)
    q = np.stack([model.cx + r * np.cos(az), model.cy + r * np.sin(az)], axis=-1)
    d = model.unproject(q)
    p = d * rng.uniform(0.3, 5.0, (n, 1))
    p = p[np.all(np.isfinite(model.project(p)), axis=-1)]
    assert len(p) > 0.95 * n
    return p


# ---------------------------------------------------------------------------------------------
# OpenCV
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("model", [default_camera(), DISTORTED], ids=["ideal", "distorted"])
def test_opencv_file_projects_like_the_model(tmp_path, rng, model):
    path = export_opencv(model, tmp_path / "cam.yaml", SIZE)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    K, xi, D = fs.getNode("K").mat(), fs.getNode("xi").mat(), fs.getNode("D").mat()
    size = (int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real()))
    frame = fs.getNode("frame").string()
    fs.release()
    assert K.shape == (3, 3) and xi.shape == (1, 1) and D.shape == (1, 4) and size == SIZE
    assert "S_cv_mirror @ p_mirror" in frame and "diag(1, 1, -1)" in frame
    assert np.any(D != 0) == (not model.is_ideal)

    p = visible_points(model, 2000, rng)
    q_cv, _ = cv2.omnidir.projectPoints((p @ S_cv_mirror.T).reshape(1, -1, 3), np.zeros(3), np.zeros(3), K,
                                        float(xi[0, 0]), D)
    err = np.abs(q_cv.reshape(-1, 2) - model.project(p))
    assert err.max() < 1e-9, err.max()


def test_read_opencv_round_trip(tmp_path):
    path = export_opencv(DISTORTED, tmp_path / "sub" / "cam.yaml", SIZE)
    d = read_opencv(path)
    ref = DISTORTED.opencv_params()
    for key in ("K", "xi", "D", "S_cv_mirror"):
        np.testing.assert_array_equal(d[key], ref[key])
    assert d["image_size"] == SIZE and d["model"] == "hyperbolic"
    assert d["hole_radius_px"] == DISTORTED.hole_radius
    assert d["rim_radius_px"] == pytest.approx(DISTORTED.rim_image_radius)
    assert not list(path.parent.glob(".*"))  # written atomically, no temporary file left


def test_opencv_refuses_a_misaligned_model_and_reports_bad_files(tmp_path):
    tilted = default_camera(misalignment=(0.01, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ParameterError, match="misalignment"):
        export_opencv(tilted, tmp_path / "cam.yaml", SIZE)
    assert not (tmp_path / "cam.yaml").exists()
    with pytest.raises(ParameterError, match="image_size"):
        export_opencv(default_camera(), tmp_path / "cam.yaml", (1280,))
    with pytest.raises(CalibrationFileError, match="no such file"):
        read_opencv(tmp_path / "missing.yaml")
    (tmp_path / "broken.yaml").write_text("K: [1, 2\n")
    with pytest.raises(CalibrationFileError, match="not an OpenCV FileStorage file"):
        read_opencv(tmp_path / "broken.yaml")
    fs = cv2.FileStorage(str(tmp_path / "k_only.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("K", np.eye(3))
    fs.write("opencv_model", "omnidir")
    fs.release()
    with pytest.raises(CalibrationFileError, match="missing node 'D'"):
        read_opencv(tmp_path / "k_only.yaml")
    fs = cv2.FileStorage(str(tmp_path / "k_only.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("K", np.eye(3))
    fs.write("D", np.zeros((1, 4)))
    fs.write("opencv_model", "omnidir")
    fs.release()
    with pytest.raises(CalibrationFileError, match="missing node 'xi'"):
        read_opencv(tmp_path / "k_only.yaml")


# ---------------------------------------------------------------------------------------------
# COLMAP
# ---------------------------------------------------------------------------------------------
def test_colmap_camera_projects_like_the_model(tmp_path, rng):
    model = default_camera()
    paths = export_colmap(model, tmp_path / "colmap", SIZE, camera_id=3)
    assert paths[0].name == "cameras.txt" and all(p.is_file() for p in paths)
    assert "EUCM" in paths[0].read_text()

    rec = pycolmap.Reconstruction(str(tmp_path / "colmap"))
    cam = rec.cameras[3]
    assert cam.model_name == "EUCM" and (cam.width, cam.height) == SIZE
    p = visible_points(model, 2000, rng)
    # points above the mirror horizon have z_cv < 0: skip COLMAP's cheirality test
    q_colmap = cam.img_from_cam(p @ S_cv_mirror.T, check_cheirality=False)
    err = np.abs(q_colmap - 0.5 - model.project(p))  # COLMAP's (0, 0) is the top-left pixel's corner
    assert err.max() < 1e-9, err.max()

    back = HyperbolicCamera.from_pycolmap(read_colmap(tmp_path / "colmap"), b=model.b)
    np.testing.assert_allclose(back.params, model.params, rtol=1e-12)


def test_colmap_refuses_what_eucm_cannot_hold(tmp_path):
    with pytest.raises(ParameterError, match="distortion"):
        export_colmap(DISTORTED, tmp_path, SIZE)
    with pytest.raises(ParameterError, match="misalignment"):
        export_colmap(default_camera(misalignment=(0, 0, 1e-4, 0, 0)), tmp_path, SIZE)
    with pytest.raises(CalibrationFileError, match="no COLMAP model"):
        read_colmap(tmp_path)
    export_colmap(default_camera(), tmp_path, SIZE, camera_id=1)
    with pytest.raises(CalibrationFileError, match="no camera with id 2"):
        read_colmap(tmp_path, camera_id=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cameras.txt", "frames.txt", "images.txt",
                                                           "points3D.txt", "rigs.txt"]


# ---------------------------------------------------------------------------------------------
# a realistic result
# ---------------------------------------------------------------------------------------------
ODD_NAME = 'lost <view> & "friends".png'


def synthetic_result(seed=7, n=14, noise_px=0.2) -> CalibResult:
    """Boards at random poses through the default camera; detections = truth + noise; a few outliers."""
    rng = np.random.default_rng(seed)
    model = default_camera()
    board = Checkerboard(9, 6, 0.04)
    poses = random_board_poses(model, board, n, rng=rng, image_size=SIZE)
    truth = board_points_px(model, board.object_points(), poses, *SIZE)
    views, used_res = [], []
    for i in range(n):
        res = rng.normal(0.0, noise_px, truth[i].shape)
        inl = np.ones(len(res), dtype=bool)
        if i % 5 == 2:
            k = rng.choice(len(res), 2, replace=False)
            res[k] += rng.normal(0.0, 5.0, (2, 2))
            inl[k] = False
        rms = float(np.sqrt(np.mean(np.sum(res[inl] ** 2, axis=1))))
        used_res.append(res[inl])
        views.append(ViewResult(file=f"view_{i:02d}.png", used=True, rms_px=rms, T_mirror_board=poses[i],
                                corners_px=truth[i] + res, ids=board.corner_ids, residuals_px=res, inliers=inl,
                                method="raw", reason=None if inl.all() else f"{(~inl).sum()} corners rejected"))
    views.insert(4, ViewResult(file=ODD_NAME, used=False, reason="board not found"))
    views.append(ViewResult(file="partial.png", used=False, reason="only 10 of 54 corners found",
                            corners_px=truth[0, :10] + 25.0, ids=np.arange(10), method="perspective"))
    all_res = np.concatenate(used_res)
    names = ("xi", "f", "cx", "cy")
    sd = np.array([3e-4, 0.9, 0.07, 0.08])
    corr = np.eye(4)
    corr[0, 1] = corr[1, 0] = 0.6
    return CalibResult(
        ok=True, message=f"Fitted xi, f, cx, cy to {n} views at {noise_px} px. Lens distortion held at zero.",
        model=model, sigma={"xi": 3e-4, "b_over_a": 1.5e-3, "f": 0.9, "cx": 0.07, "cy": 0.08},
        rms_px=float(np.sqrt(np.mean(np.sum(all_res**2, axis=1)))), views=views, board=board, image_size=SIZE,
        fixed={"k1": "distortion held at zero (docs/maths.md §2: xi, f and k1 are not separable)"},
        scale="mirror b = 0.0125 m (datasheet)", param_names=names, covariance=corr * np.outer(sd, sd))


@pytest.fixture(scope="module")
def result():
    return synthetic_result()


@pytest.fixture(scope="module")
def report(result, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    v1 = next(v for v in result.views if v.file == "view_01.png")
    rendered = render_board_view(result.model, result.board, v1.T_mirror_board, *SIZE, rng=np.random.default_rng(1),
                                 supersample=1)
    thumbs = {"view_01.png": rendered.image,  # (H, W) uint8
              "partial.png": np.random.default_rng(0).random((SIZE[1], SIZE[0], 3))}  # float RGB
    return write_report(result, out, images=thumbs)


def _check_png(path, min_side=200):
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"{path} is not a PNG"
    assert min(img.shape[:2]) >= min_side
    packed = img[..., 0].astype(np.int64) << 16 | img[..., 1].astype(np.int64) << 8 | img[..., 2]
    assert img.std() > 10 and len(np.unique(packed)) > 20  # not blank


def test_report_writes_a_self_contained_page(report, result):
    out = report.parent
    assert report.name == "index.html"
    page = report.read_text()
    srcs = re.findall(r'<img src="([^"]+)"', page)
    assert {"residuals.png", "view_rms.png", "coverage.png", "view_001.png", "view_015.png"} <= set(srcs)
    for src in srcs:
        assert "/" not in src and ":" not in src  # relative, next to index.html
        _check_png(out / src, min_side=200 if src.startswith(("res", "cov", "view_rms")) else 100)
    assert "http" not in page and "<script" not in page

    for name in ("xi", "b_over_a", "f", "cx", "cy", "gamma", "rim_radius", "hole_radius", "k1"):
        assert f"<td>{name}</td>" in page
    assert "held fixed: distortion held at zero" in page
    assert html.escape(result.scale) in page and "1-sigma" in page
    for v in result.views:
        assert f"<td>{html.escape(v.file)}</td>" in page
    assert ODD_NAME not in page  # escaped, never raw
    assert "board not found" in page and "only 10 of 54 corners found" in page

    hints = coverage(result).hints
    assert hints, "the synthetic boards never reach the outer ring, so there is something to capture"
    for h in hints:
        assert html.escape(h) in page
    assert any("outer ring" in h and "place the board" in h for h in hints)


def test_report_of_a_failed_result(tmp_path, result):
    failed = CalibResult(ok=False, message="Poor coverage: every board is <left> of the camera & too far.",
                         views=result.views[4:8], image_size=SIZE)
    page = write_report(failed, tmp_path / "failed").read_text()
    assert "Calibration failed" in page
    assert html.escape(failed.message) in page
    for v in failed.views:
        assert html.escape(v.file) in page
    assert "No model was fitted" in page
    _check_png(tmp_path / "failed" / "residuals.png")

    bare = write_report(CalibResult(ok=False, message="no images in the folder"), tmp_path / "bare").read_text()
    assert "no images in the folder" in bare and "No views" in bare
    assert sorted(p.name for p in (tmp_path / "bare").iterdir()) == ["index.html"]


# ---------------------------------------------------------------------------------------------
# coverage
# ---------------------------------------------------------------------------------------------
def _view(q):
    return ViewResult(file="v.png", used=True, rms_px=0.2, corners_px=q, ids=np.arange(len(q)),
                      residuals_px=np.zeros_like(q), inliers=np.ones(len(q), bool))


def _polar(model, r, az_deg):
    r, az = np.meshgrid(r, np.radians(az_deg))
    return np.stack([model.cx + r.ravel() * np.cos(az.ravel()), model.cy + r.ravel() * np.sin(az.ravel())], -1)


def test_coverage_finds_the_empty_sectors():
    model = default_camera()
    r_in, r_out = model.hole_radius, model.rim_image_radius
    # all corners between azimuth 95 and 130 deg (below-left of the centre), middle and outer rings
    q = _polar(model, np.linspace(r_in + 0.4 * (r_out - r_in), r_out - 5, 12), np.linspace(95, 130, 10))
    res = CalibResult(ok=True, message="", model=model, views=[_view(q)], image_size=SIZE)
    cov = coverage(res)
    assert cov.counts.shape == (3, 8) and cov.counts.sum() == len(q) == cov.n_points
    assert cov.counts[1:, 2].sum() == len(q) and cov.fraction == pytest.approx(2 / 24)
    np.testing.assert_allclose(cov.radius_edges_px[[0, -1]], [r_in, r_out])
    assert len(cov.empty_cells) == 22
    text = "\n".join(cov.hints)
    # the rest of the middle and outer rings, and the whole inner ring
    assert "no corners between azimuth 135-360 and 0-90 deg at radius" in text
    assert "no corners at any azimuth at radius 90-265 px (inner ring, elevation -64 to -23 deg)" in text
    assert all("place the board" in h for h in cov.hints)

    # a finer grid, and a threshold: a sector with a single corner still counts as empty
    fine = coverage(res, n_azimuth=12, n_radius=2, min_corners=2)
    assert fine.counts.shape == (2, 12) and fine.min_corners == 2


def test_full_coverage_reports_nothing():
    model = default_camera()
    q = _polar(model, np.linspace(model.hole_radius + 3, model.rim_image_radius - 3, 15), np.arange(0, 360, 4.5))
    cov = coverage(CalibResult(ok=True, message="", model=model, views=[_view(q)], image_size=SIZE))
    assert cov.fraction == 1.0 and cov.hints == () and cov.empty_cells == []
    # unused views do not count ...
    unused = ViewResult(file="u.png", used=False, corners_px=q, ids=np.arange(len(q)))
    cov = coverage(CalibResult(ok=False, message="", model=model, views=[unused], image_size=SIZE))
    assert cov.fraction == 0.0 and cov.hints[0].startswith("no corners anywhere")
    # ... unless asked for
    assert coverage(CalibResult(ok=False, message="", model=model, views=[unused]), used_only=False).fraction == 1.0


def test_coverage_without_a_model_and_cells_outside_the_image():
    q = np.array([[10.0, 10.0], [600.0, 300.0]])
    cov = coverage(CalibResult(ok=False, message="", views=[_view(q)], image_size=(1200, 600)))
    np.testing.assert_allclose(cov.centre_px, [599.5, 299.5])
    assert cov.radius_edges_px[0] == 0 and cov.radius_edges_px[-1] == pytest.approx(300.0)
    with pytest.raises(ParameterError, match="neither a model nor an image size"):
        coverage(CalibResult(ok=False, message="", views=[_view(q)]))
    # a rim circle larger than a landscape image: the cells cut off at top and bottom are unreachable
    cov = coverage_from_points(q, (599.5, 299.5), 50, 550, image_size=(1200, 600))
    assert not cov.reachable[-1, 2] and not cov.reachable[-1, 6] and cov.reachable[-1, 0]
    assert not any("bottom of the image" in h and "outer ring" in h for h in cov.hints)
