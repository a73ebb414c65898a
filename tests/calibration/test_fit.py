"""The calibrator's fit: known cameras come back from their own board corners."""

import math
import re

import numpy as np
import pytest

from panocal.calibration.boards import Checkerboard
from panocal.calibration.fit import FitOptions, MirrorPrior, fit_calibration
from panocal.calibration.fitter import _Fitter, _Layout, _problem
from panocal.calibration.result import Detection
from panocal.calibration.start import init_gamma_from_lines, pose_from_rays
from panocal.errors import ParameterError
from panocal.geometry import T_from_rt, rt_from_T
from panocal.synth.boards import board_points_px, random_board_poses
from panocal.models import MODELS, HyperbolicCamera
from panocal.synth.camera import default_camera

BOARD = Checkerboard(9, 6, 0.06)
SIZE = (1280, 1280)


def corners(cam, n, rng, noise=0.2, board=BOARD):
    T = random_board_poses(cam, board, n, rng=rng, image_size=SIZE, distance=(0.3, 0.8))
    P = board.object_points()
    dets = []
    for i, Ti in enumerate(T):
        q = board_points_px(cam, P, Ti, *SIZE) + rng.normal(scale=noise, size=(len(P), 2))
        dets.append(Detection(file=f"view{i:02d}.png", found=True, corners_px=q, ids=np.arange(len(P)), method="truth"))
    return dets, T


def assert_matches_central_differences(fit, x, J, rtol):
    """Every column of J (2N, n) against central differences of fit.residuals at x."""
    for j in range(len(x)):
        h = 1e-6 * max(abs(x[j]), 1e-2)
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        fd = (fit.residuals(xp) - fit.residuals(xm)) / (2 * h)
        assert np.abs(J[:, j] - fd).max() <= rtol * max(np.abs(fd).max(), 1e-3), f"column {j}"


def err_pct(model, cam):
    return 100 * (model.f / cam.f - 1), 100 * ((model.b / model.a) / (cam.b / cam.a) - 1)


def test_noise_free_corners_give_the_camera_back_exactly():
    cam = default_camera()
    dets, T = corners(cam, 8, np.random.default_rng(0), noise=0.0)
    res = fit_calibration(dets, BOARD, SIZE)
    assert res.ok, res.message
    f_err, ba_err = err_pct(res.model, cam)
    assert abs(f_err) < 1e-4 and abs(ba_err) < 1e-4  # percent: 1e-6 relative
    assert abs(res.model.cx - cam.cx) < 1e-4 and abs(res.model.cy - cam.cy) < 1e-4
    assert res.rms_px < 1e-5
    # the board poses come back too (board points are metric, so poses are whatever the mirror's size)
    for v, Ti in zip(res.views, T):
        assert np.allclose(v.T_mirror_board, Ti, atol=1e-7)
    assert "relative" in res.scale


def test_two_tenths_of_a_pixel_noise(rng):
    cam = default_camera()
    dets, _ = corners(cam, 24, np.random.default_rng(7))
    res = fit_calibration(dets, BOARD, SIZE)
    assert res.ok, res.message
    f_err, ba_err = err_pct(res.model, cam)
    assert abs(f_err) < 0.5 and abs(ba_err) < 0.5
    assert math.hypot(res.model.cx - cam.cx, res.model.cy - cam.cy) < 1.0
    # the RMS is at the noise floor: sqrt(2) * 0.2 px for 2-D residuals, less the fitted dof
    assert 0.9 * 0.2 * math.sqrt(2) < res.rms_px < 1.05 * 0.2 * math.sqrt(2)
    # honest uncertainties: the error is within 3.5 sigma and sigma is not absurdly large
    assert abs(res.model.f - cam.f) < 3.5 * res.sigma["f"] and res.sigma["f"] < 0.01 * cam.f
    assert set(res.sigma) >= {"xi", "f", "cx", "cy", "b_over_a", "a", "e"}


def test_uncertainties_match_the_scatter_over_seeds():
    cam = default_camera()
    z = []
    for seed in range(6):
        dets, _ = corners(cam, 12, np.random.default_rng(100 + seed))
        res = fit_calibration(dets, BOARD, SIZE)
        z.append((res.model.f - cam.f) / res.sigma["f"])
    z = np.array(z)
    assert np.all(np.abs(z) < 3.5)
    assert 0.2 < np.sqrt(np.mean(z**2)) < 2.0  # the sigmas are neither far too small nor far too large


def test_tilted_lens_is_fitted_and_recovered():
    tilt = np.radians([0.5, -0.3])
    cam = default_camera(misalignment=(*tilt, 0.0, 0.0, 0.0))
    dets, _ = corners(cam, 24, np.random.default_rng(3))
    plain = fit_calibration(dets, BOARD, SIZE)
    res = fit_calibration(dets, BOARD, SIZE, options=FitOptions(tilt=True))
    assert res.ok, res.message
    f_err, ba_err = err_pct(res.model, cam)
    assert abs(f_err) < 1.0 and abs(ba_err) < 1.0
    assert np.abs(np.degrees(np.array(res.model.misalignment[:2]) - tilt)).max() < 0.15
    assert math.hypot(res.model.cx - cam.cx, res.model.cy - cam.cy) < 2.0
    # without the tilt the principal point absorbs most of it, and is off by about f * tilt
    assert math.hypot(plain.model.cx - cam.cx, plain.model.cy - cam.cy) > 4.0


def test_distortion_with_datasheet_ratio_and_without():
    cam = default_camera(misalignment=(*np.radians([0.4, 0.2]), 0, 0, 0), distortion=(0.02, 0.0, 0.0, 0.0))
    dets, _ = corners(cam, 24, np.random.default_rng(5))
    opts = FitOptions(tilt=True, distortion=True)
    res = fit_calibration(dets, BOARD, SIZE, options=opts, prior=MirrorPrior(b_over_a=cam.b / cam.a))
    assert res.ok, res.message
    assert abs(err_pct(res.model, cam)[0]) < 1.0
    assert abs(res.model.distortion[0] - 0.02) < 0.01
    assert "datasheet" in res.fixed["xi"]
    # without the datasheet's b/a, xi stays free beside k1 alone (k2 would make them degenerate):
    # the covariance then carries their freedom, and the truth is within 3 of its sigmas
    res2 = fit_calibration(dets, BOARD, SIZE, options=opts)
    assert res2.ok, res2.message
    assert "xi" not in res2.fixed and "xi" in res2.param_names and "k2" not in res2.param_names
    assert abs(res2.model.f - cam.f) < 3 * res2.sigma["f"]
    assert abs(res2.model.b / res2.model.a - cam.b / cam.a) < 3 * res2.sigma["b_over_a"]
    assert abs(res2.model.distortion[0] - 0.02) < 3 * res2.sigma["k1"]


def test_the_degenerate_combinations_are_refused_or_left_out():
    # a hyperbola's radial distortion frees k1 alone while xi is free, k1 and k2 once a datasheet holds xi
    assert HyperbolicCamera.term_names("radial", set()) == ("k1",)
    assert HyperbolicCamera.term_names("radial", {"xi"}) == ("k1", "k2")
    with pytest.raises(ParameterError, match="tangential distortion and the lens tilt"):
        fit_calibration([], BOARD, SIZE, options=FitOptions(distortion=True, tangential=True, tilt=True))
    with pytest.raises(ParameterError, match="needs the mirror's size"):
        fit_calibration([], BOARD, SIZE, options=FitOptions(offset=True))


def test_lens_offset_makes_the_camera_non_central_and_is_recovered_with_a_datasheet_size():
    mis = (math.radians(0.3), math.radians(-0.2), 0.0004, -0.0003, 0.0008)
    cam = default_camera(misalignment=mis)
    board = BOARD
    dets, _ = corners(cam, 20, np.random.default_rng(3), noise=0.05, board=board)
    central = fit_calibration(dets, board, SIZE, options=FitOptions(tilt=True))
    res = fit_calibration(dets, board, SIZE, options=FitOptions(tilt=True, offset=True), prior=MirrorPrior(b=cam.b))
    assert res.ok, res.message
    assert not res.model.central
    # the axial offset and f are strongly correlated, so judge against the reported sigmas
    assert abs(res.model.f - cam.f) < 3.5 * res.sigma["f"] < 0.03 * cam.f
    for k, name in enumerate(("offset_x", "offset_y", "offset_z")):
        assert abs(res.model.misalignment[2 + k] - mis[2 + k]) < 3.5 * res.sigma[name] < 3e-4
    assert res.model.b == pytest.approx(cam.b) and "datasheet" in res.scale
    assert res.rms_px < 0.1
    # a central model cannot absorb it: its focal length is off by many of the offset fit's sigmas
    assert abs(central.model.f - cam.f) > 5 * res.sigma["f"]


@pytest.mark.parametrize("prior, check", [
    (MirrorPrior(b=0.0125), lambda m: m.b == pytest.approx(0.0125)),
    (MirrorPrior(a=0.015), lambda m: m.a == pytest.approx(0.015)),
    (MirrorPrior(e=math.hypot(0.015, 0.0125)), lambda m: m.e == pytest.approx(math.hypot(0.015, 0.0125))),
])
def test_one_datasheet_value_fixes_the_size(prior, check):
    cam = default_camera()
    dets, _ = corners(cam, 10, np.random.default_rng(1), noise=0.0)
    res = fit_calibration(dets, BOARD, SIZE, prior=prior)
    assert res.ok and check(res.model)
    assert res.model.a == pytest.approx(cam.a, rel=1e-6) and res.model.b == pytest.approx(cam.b, rel=1e-6)
    assert "absolute" in res.scale


def test_rim_radius_prior_fixes_the_size_through_the_rim_circle():
    cam = default_camera()
    dets, _ = corners(cam, 10, np.random.default_rng(1), noise=0.0)

    class Circle:
        cx, cy, rim_radius_px, hole_radius_px, ok = cam.cx, cam.cy, cam.rim_image_radius, cam.hole_radius, True

    res = fit_calibration(dets, BOARD, SIZE, prior=MirrorPrior(rim_radius=cam.rim_radius), circle=Circle())
    assert res.ok
    assert res.model.b == pytest.approx(cam.b, rel=1e-6)
    assert res.model.rim_radius == pytest.approx(cam.rim_radius, rel=1e-6)
    assert res.model.hole_radius == pytest.approx(cam.hole_radius)


def test_bad_priors_are_refused():
    with pytest.raises(ParameterError, match="rim radius or one of a, b, e"):
        MirrorPrior(b=0.01, rim_radius=0.03)
    with pytest.raises(ParameterError, match="must be a positive number"):
        MirrorPrior(a=-1.0)
    with pytest.raises(ParameterError, match="contradicts"):
        MirrorPrior(a=0.015, b=0.0125, b_over_a=0.5)
    assert MirrorPrior(a=0.015, b=0.0125).implied_ratio() == pytest.approx(0.0125 / 0.015)


def test_outlier_corners_and_a_bad_view_are_rejected_with_reasons():
    cam = default_camera()
    rng = np.random.default_rng(11)
    dets, _ = corners(cam, 16, rng)
    dets[2].corners_px[[3, 17, 40]] += [[12.0, -9.0], [-15.0, 4.0], [8.0, 8.0]]  # three gross corner errors
    dets[5].corners_px[:] += rng.normal(scale=4.0, size=dets[5].corners_px.shape)  # a blurred, bad view
    res = fit_calibration(dets, BOARD, SIZE)
    assert res.ok, res.message
    v2, v5 = res.views[2], res.views[5]
    assert v2.used and not v2.inliers[[3, 17, 40]].any() and v2.inliers.sum() == 51
    assert "3 corner(s) rejected" in v2.reason
    assert not v5.used and ("times the median" in v5.reason or "outliers" in v5.reason)
    f_err, ba_err = err_pct(res.model, cam)
    assert abs(f_err) < 0.7 and abs(ba_err) < 0.7


def test_too_few_views_is_a_clear_failure():
    cam = default_camera()
    dets, _ = corners(cam, 2, np.random.default_rng(0))
    dets.append(Detection(file="blank.png", found=False, reason="no checkerboard found"))
    res = fit_calibration(dets, BOARD, SIZE)
    assert not res and not res.ok
    assert "only 2 view(s)" in res.message
    assert res.views[2].reason == "no checkerboard found"


def test_line_initialisation_and_pose_from_rays():
    cam = default_camera()
    dets, T = corners(cam, 6, np.random.default_rng(2), noise=0.0)
    g = init_gamma_from_lines([d.corners_px for d in dets], [d.ids for d in dets], BOARD, np.array([cam.cx, cam.cy]))
    gamma = cam.to_unified()[1]
    assert 0.7 * gamma < g < 1.5 * gamma  # the xi = 1 estimate of a xi = 0.908 mirror
    rt = pose_from_rays(BOARD.object_points(), cam.unproject(dets[0].corners_px))
    assert np.allclose(T_from_rt(rt), T[0], atol=1e-9)
    assert np.allclose(rt, rt_from_T(T[0]), atol=1e-9)


@pytest.mark.parametrize("names", [
    ["xi", "gamma", "cx", "cy"],
    ["xi", "gamma", "axis_x", "axis_y", "tilt_x", "tilt_y"],
    ["gamma", "axis_x", "axis_y", "tilt_x", "tilt_y", "k1", "k2"],
    ["gamma", "cx", "cy", "k1", "k2", "p1", "p2"],
    ["xi", "gamma", "axis_x", "axis_y", "tilt_x", "tilt_y", "k1"],
])
def test_analytic_jacobian_matches_finite_differences(names):
    cam = default_camera()
    dets, T = corners(cam, 3, np.random.default_rng(4), noise=0.0)
    prob = _problem(dets, BOARD, [0, 1, 2], {})
    fixed = {} if "xi" in names else {"xi": 0.9}
    fit = _Fitter(prob, _Layout(names=names, fixed=fixed), HyperbolicCamera.fit_template(1.0))
    values = {"xi": 0.9, "gamma": 376.0, "cx": 640.0, "cy": 639.0, "axis_x": 640.0, "axis_y": 639.0,
              "tilt_x": 0.01, "tilt_y": -0.007, "k1": 0.03, "k2": -0.01, "p1": 0.001, "p2": -0.002}
    x = np.concatenate([[values[n] for n in names], np.concatenate([rt_from_T(Ti) for Ti in T])])
    assert_matches_central_differences(fit, x, fit.jacobian(x).toarray(), rtol=1e-5)


@pytest.mark.parametrize("family,names", [
    ("paraboloid", ["gamma", "cx", "cy", "k1", "k2", "p1", "p2"]),
    ("unified", ["xi", "gamma", "cx", "cy", "k1", "k2", "p1", "p2"]),
    ("unified", ["xi", "gamma", "cx", "cy"]),
    ("kannala_brandt", ["fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"]),
])
def test_analytic_jacobian_of_the_other_families_matches_finite_differences(family, names):
    cam = default_camera()
    dets, T = corners(cam, 3, np.random.default_rng(4), noise=0.0)
    prob = _problem(dets, BOARD, [0, 1, 2], {})
    fit = _Fitter(prob, _Layout(names=names, fixed=dict(MODELS[family].fixed_theta)), MODELS[family].fit_template(1.0))
    values = {"xi": 1.2, "gamma": 376.0, "cx": 640.0, "cy": 639.0, "k1": 0.03, "k2": -0.01, "p1": 0.001, "p2": -0.002,
              "fx": 300.0, "fy": 302.0, "k3": 0.002, "k4": -0.0005}
    x = np.concatenate([[values[n] for n in names], np.concatenate([rt_from_T(Ti) for Ti in T])])
    assert_matches_central_differences(fit, x, fit.jacobian(x).toarray(), rtol=1e-5)


def test_finite_difference_jacobian_reaches_the_same_solution():
    cam = default_camera(misalignment=(*np.radians([0.3, 0.2]), 0, 0, 0))
    dets, _ = corners(cam, 6, np.random.default_rng(8))
    a = fit_calibration(dets, BOARD, SIZE, options=FitOptions(tilt=True))
    b = fit_calibration(dets, BOARD, SIZE, options=FitOptions(tilt=True, jacobian="finite-differences"))
    assert a.ok and b.ok
    # two solvers stop within their tolerances of the same optimum: a thousandth of a pixel
    assert np.allclose(a.model.params, b.model.params, rtol=1e-5, atol=5e-3)
    assert a.sigma["f"] == pytest.approx(b.sigma["f"], rel=1e-3)


def test_implicit_jacobian_of_the_non_central_model_matches_finite_differences():
    mis = (0.004, -0.003, 0.0004, -0.0003, 0.0008)
    cam = default_camera(misalignment=mis)
    dets, T = corners(cam, 2, np.random.default_rng(6), noise=0.0)
    prob = _problem(dets, BOARD, [0, 1], {})
    names = ["xi", "gamma", "axis_x", "axis_y", "tilt_x", "tilt_y", "offset_x", "offset_y", "offset_z"]
    fit = _Fitter(prob, _Layout(names=names), HyperbolicCamera.fit_template(cam.b))
    xi, gamma = cam.to_unified()
    x = np.concatenate([[xi, gamma, cam.cx, cam.cy, *mis], np.concatenate([rt_from_T(Ti) for Ti in T])])
    assert not fit.central
    assert_matches_central_differences(fit, x, fit.jacobian_noncentral(x).toarray(), rtol=1e-3)


def test_starts_that_end_in_one_minimum_end_the_multi_start():
    """A hyperbola (xi < 1) fitted to a camera of xi 1.35 (a fisheye lens, or a mirror seen off its
    focus): every start ends at xi's bound, in one minimum, 0.4 to 0.8 s each on a 13-view sweep
    camera. Once two starts agree, the rest are not tried, and the message says so; the fit is the
    same (the best start's)."""
    from panocal.models import UnifiedCamera

    cam = UnifiedCamera(xi=1.35, gamma=410.0, cx=641.0, cy=638.5, rim_radius=600.0, hole_radius=85.0)
    dets, _ = corners(cam, 8, np.random.default_rng(4), noise=0.1)
    res = fit_calibration(dets, BOARD, SIZE, options=FitOptions(model="hyperbolic"))
    assert not res.ok                                   # no hyperbola at its focus sees like this
    starts = re.findall(r"xi0 = [\d.]+: rms", res.message)
    assert len(starts) == 2, res.message
    assert "the starts left: not tried (two starts ended in the same minimum)" in res.message
    # the generic unified model, whose xi is free above 1, fits it
    assert fit_calibration(dets, BOARD, SIZE, options=FitOptions(model="unified")).rms_px < 0.2
