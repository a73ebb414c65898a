"""Projection uncertainty over the image (calibration.uncertainty): the propagated 1-sigma agrees
with Monte-Carlo sampling of the parameters, grows where no board went, and ``panocal calibrate``
warns about it in one line."""

import cv2
import numpy as np
import pytest

from panocal.calibration.boards import Checkerboard
from panocal.calibration.fit import FitOptions, fit_calibration
from panocal.calibration.result import Detection
from panocal.calibration.uncertainty import (
    base_parameters,
    coverage_warning,
    model_from_parameters,
    points_for_pixels,
    projection_jacobian,
    projection_uncertainty,
)
from panocal.synth.boards import board_points_px, random_board_poses, render_board_set
from panocal.synth.camera import default_camera

BOARD = Checkerboard(9, 6, 0.06)
SIZE = (1280, 1280)


def _fit(poses, cam, rng, options=FitOptions(distortion=True)):
    P = BOARD.object_points()
    dets = []
    for i, T in enumerate(poses):
        q = board_points_px(cam, P, T, *SIZE) + rng.normal(scale=0.2, size=(len(P), 2))
        dets.append(Detection(file=f"v{i:02d}.png", found=True, corners_px=q, ids=np.arange(len(P)), method="truth"))
    res = fit_calibration(dets, BOARD, SIZE, options=options)
    assert res.ok, res.message
    return res


@pytest.fixture(scope="module")
def fits():
    """(camera, fit with boards everywhere, fit with boards only within 450 px of the centre)."""
    cam = default_camera()
    rng = np.random.default_rng(0)
    T = random_board_poses(cam, BOARD, 60, rng=rng, image_size=SIZE, distance=(0.3, 0.8))
    P = BOARD.object_points()
    r = [np.nanmax(np.hypot(*(board_points_px(cam, P, Ti, *SIZE) - [cam.cx, cam.cy]).T)) for Ti in T]
    inner = [Ti for Ti, ri in zip(T, r) if ri < 450][:12]
    return cam, _fit(T[:12], cam, rng), _fit(inner, cam, rng)


def test_parameters_rebuild_the_fitted_model(fits):
    _, res, _ = fits
    m = model_from_parameters(res, base_parameters(res))
    q = np.array([[700.0, 640.0], [300.0, 500.0], [640.0, 1000.0]])
    p = points_for_pixels(res.model, q, 1.0)
    assert np.abs(m.project(p, check=False) - q).max() < 1e-6


@pytest.mark.parametrize("distance", [1.0, None])
def test_propagated_sigma_matches_monte_carlo(fits, distance):
    _, _, res = fits
    umap = projection_uncertainty(res, distance, step_px=160)
    X, Y = np.meshgrid(umap.xs, umap.ys)
    ok = np.isfinite(umap.sigma_px)
    q = np.stack([X[ok], Y[ok]], -1)
    p = points_for_pixels(res.model, q, distance)
    names = res.param_names
    rng = np.random.default_rng(1)
    theta = rng.multivariate_normal(np.zeros(len(names)), res.covariance, size=2000)
    base = base_parameters(res)
    qs = np.empty((len(theta), len(q), 2))
    for k, dt in enumerate(theta):
        v = dict(base)
        v.update({n: base[n] + d for n, d in zip(names, dt)})
        qs[k] = model_from_parameters(res, v).project(p, check=False)
    S = np.einsum("kni,knj->nij", qs - qs.mean(0), qs - qs.mean(0)) / (len(theta) - 1)
    mc = np.sqrt(np.linalg.eigvalsh(S)[:, -1])
    ratio = mc / umap.sigma_px[ok]
    assert len(q) > 20
    assert np.all(np.abs(ratio - 1) < 0.10), ratio
    # and the map is the J C J^T of the Jacobian
    J = projection_jacobian(res, p, q)
    assert np.allclose(np.einsum("nip,pq,njq->nij", J, res.covariance, J), umap.cov_px[ok], rtol=1e-6, atol=1e-12)


def test_no_board_views_means_larger_uncertainty(fits):
    cam, _, inner = fits
    for distance in (1.0, None):
        u = projection_uncertainty(inner, distance)
        X, Y = np.meshgrid(u.xs, u.ys)
        r = np.hypot(X - cam.cx, Y - cam.cy)
        covered, beyond = np.nanmedian(u.sigma_px[r < 400]), np.nanmedian(u.sigma_px[(r > 600) & (r < 900)])
        assert beyond > 2.5 * covered, (covered, beyond)
    line = coverage_warning(inner, report="r/index.html")
    assert line is not None and line.startswith("the boards covered 0 % of the image beyond radius ")
    assert "projection uncertainty there is" in line and "report: r/index.html" in line


def test_report_has_the_uncertainty_map(fits, tmp_path):
    from panocal.calibration.report import write_report

    _, _, inner = fits
    index = write_report(inner, tmp_path / "rep")
    page = index.read_text()
    assert "Projection uncertainty" in page and "uncertainty.png" in page and "at infinity" in page
    assert "the boards covered 0 %" in page
    assert cv2.imread(str(tmp_path / "rep" / "uncertainty.png")) is not None


def _run(tmp_path, images, *flags):
    from panocal.testing import run_panocal

    src = tmp_path / "imgs"
    src.mkdir(exist_ok=True)
    for name, img in images.items():
        cv2.imwrite(str(src / name), img)
    return run_panocal(tmp_path, "calibrate", "--board", "checkerboard:9x6:0.06", src, "-o", tmp_path / "c.json",
                       *flags)


@pytest.fixture(scope="module")
def rendered():
    cam = default_camera(640, 640)
    views = render_board_set(cam, BOARD, 40, rng=np.random.default_rng(3), width=640, height=640,
                             distance=(0.25, 0.6), supersample=2)
    c = np.array([cam.cx, cam.cy])
    r = [np.nanmax(np.linalg.norm(v.corners_px - c, axis=1)) for v in views]
    return cam, views, r


def test_cli_warns_where_the_boards_never_went(rendered, tmp_path):
    cam, views, r = rendered
    inner = {f"v{i:02d}.png": v.image for i, (v, ri) in enumerate(zip(views, r)) if ri < 0.35 * 640}
    assert len(inner) >= 6
    res = _run(tmp_path, inner, "--distortion")
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if "the boards covered" in ln]
    assert len(lines) == 1 and "projection uncertainty there is" in lines[0], res.stderr
    assert "Traceback" not in res.stderr and "internal error" not in res.stderr


def test_cli_does_not_warn_when_coverage_is_good(rendered, tmp_path):
    cam, views, r = rendered
    images = {f"v{i:02d}.png": v.image for i, v in enumerate(views[:14])}
    res = _run(tmp_path, images)
    assert res.returncode == 0, res.stderr
    assert "the boards covered" not in res.stderr, res.stderr
    assert "Traceback" not in res.stderr
