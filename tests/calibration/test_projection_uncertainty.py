"""Projection uncertainty over the image (calibration.uncertainty): the propagated 1-sigma agrees
with Monte-Carlo sampling of the parameters, grows where no board went, and ``panocal calibrate``
warns about it in one line."""

import cv2
import numpy as np
import pytest

from panocal.calibration.boards import Checkerboard
from panocal.calibration.fit import FitOptions, MirrorPrior, fit_calibration
from panocal.calibration.result import Detection
from panocal.calibration.uncertainty import (
    base_parameters,
    coverage_warning,
    model_from_parameters,
    points_for_pixels,
    projection_jacobian,
    projection_uncertainty,
)
from panocal.synth.boards import board_points_px, random_board_poses
from panocal.synth.camera import default_camera

BOARD = Checkerboard(9, 6, 0.06)
SIZE = (1280, 1280)


def _fit(poses, cam, rng):
    P = BOARD.object_points()
    dets = []
    for i, T in enumerate(poses):
        q = board_points_px(cam, P, T, *SIZE) + rng.normal(scale=0.2, size=(len(P), 2))
        dets.append(Detection(file=f"v{i:02d}.png", found=True, corners_px=q, ids=np.arange(len(P)), method="truth"))
    # xi from the datasheet, so that k1 and k2 are fitted and the covariance is a fair Gaussian: with xi
    # free beside k1 the two are nearly degenerate, a curved valley that a linear propagation and a
    # Gaussian sample both only approximate (docs/maths.md §2)
    res = fit_calibration(dets, BOARD, SIZE, options=FitOptions(distortion=True),
                          prior=MirrorPrior(b_over_a=cam.b / cam.a))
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
    assert line is not None and line.startswith("the boards covered 0 % of the image ") and " radius " in line
    assert "projection uncertainty there is" in line and "report: r/index.html" in line


def test_without_a_covariance_the_sigmas_serve_and_without_either_it_says_so(fits):
    import dataclasses

    from panocal.errors import ParameterError

    _, _, res = fits
    full = projection_uncertainty(res, 1.0, step_px=160)
    diag = projection_uncertainty(dataclasses.replace(res, covariance=None), 1.0, step_px=160)
    ok = np.isfinite(full.sigma_px)
    assert np.isfinite(diag.sigma_px[ok]).all() and diag.sigma_px[ok].max() > 0
    with pytest.raises(ParameterError, match="neither a covariance nor sigmas"):
        projection_uncertainty(dataclasses.replace(res, covariance=None, sigma={}), 1.0)
    assert coverage_warning(dataclasses.replace(res, covariance=None, sigma={})) is None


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
    """(boards only within 35 % of the image size of the centre, boards anywhere): name -> image."""
    from panocal.synth.boards import environment, render_board_view

    cam = default_camera(640, 640)
    rng = np.random.default_rng(3)
    poses = random_board_poses(cam, BOARD, 60, rng=rng, image_size=(640, 640), distance=(0.25, 0.6))
    P = BOARD.object_points()
    r = [np.nanmax(np.hypot(*(board_points_px(cam, P, T, 640, 640) - [cam.cx, cam.cy]).T)) for T in poses]
    inner = [i for i, ri in enumerate(r) if ri < 0.35 * 640][:8]
    anywhere = list(range(14))
    env = environment(rng)
    img = {i: render_board_view(cam, BOARD, poses[i], 640, 640, rng=rng, supersample=2, background=env).image
           for i in sorted(set(inner) | set(anywhere))}
    return ({f"v{i:02d}.png": img[i] for i in inner}, {f"v{i:02d}.png": img[i] for i in anywhere})


def test_cli_warns_where_the_boards_never_went(rendered, tmp_path):
    inner, _ = rendered
    assert len(inner) >= 6
    res = _run(tmp_path, inner, "--distortion")
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if "the boards covered" in ln]
    assert len(lines) == 1 and "projection uncertainty there is" in lines[0], res.stderr
    assert "Traceback" not in res.stderr and "internal error" not in res.stderr


def test_cli_does_not_warn_when_coverage_is_good(rendered, tmp_path):
    _, images = rendered
    res = _run(tmp_path, images)
    assert res.returncode == 0, res.stderr
    assert "the boards covered" not in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


def test_non_central_model_monte_carlo_and_distance_matter(fits):
    """With a lens offset the camera is not central: the map depends on the distance, and the
    propagated 1-sigma still matches sampling (the reflection-point solver inside project)."""
    import dataclasses

    _, _, res = fits
    base = base_parameters(res)
    base.update(offset_x=0.02, offset_z=0.05)
    names = (*res.param_names, "offset_x", "offset_z")
    n0 = len(res.param_names)
    C = np.zeros((len(names), len(names)))
    C[:n0, :n0] = res.covariance
    C[n0, n0] = C[n0 + 1, n0 + 1] = 0.005**2
    nc = dataclasses.replace(res, model=model_from_parameters(res, base), param_names=names, covariance=C)
    assert not nc.model.central
    near, far = projection_uncertainty(nc, 0.3, step_px=160), projection_uncertainty(nc, None, step_px=160)
    ok = np.isfinite(near.sigma_px) & np.isfinite(far.sigma_px)
    assert ok.sum() > 20 and np.median(np.abs(near.sigma_px[ok] / far.sigma_px[ok] - 1)) > 0.05
    X, Y = np.meshgrid(near.xs, near.ys)
    # not the image's far corners, where the rays graze the mirror: some sampled models' reflection
    # points jump there by hundreds of px (the projection is far from linear over the 1-sigma)
    ok &= np.hypot(X - nc.model.cx, Y - nc.model.cy) < 650
    q = np.stack([X[ok], Y[ok]], -1)
    p = points_for_pixels(nc.model, q, 0.3)
    rng = np.random.default_rng(2)
    theta = rng.multivariate_normal(np.zeros(len(names)), C, size=600)
    qs = np.empty((len(theta), len(q), 2))
    for k, dt in enumerate(theta):
        v = dict(base)
        v.update({n: base[n] + d for n, d in zip(names, dt)})
        qs[k] = model_from_parameters(nc, v).project(p, check=False, q_init=q)
    d = qs - qs.mean(0)
    mc = np.sqrt(np.linalg.eigvalsh(np.einsum("kni,knj->nij", d, d) / (len(theta) - 1))[:, -1])
    ratio = mc / near.sigma_px[ok]
    assert abs(np.median(ratio) - 1) < 0.05 and np.all(np.abs(ratio - 1) < 0.15), ratio
