"""The default calibration chooses the model: known cameras of every family, and the evidence it records."""

import dataclasses
import json
import math

import numpy as np
import pytest

from panocal.calibration.boards import Checkerboard
from panocal.calibration.fit import FitOptions, MirrorPrior, fit_calibration
from panocal.calibration.result import Detection
from panocal.calibration.select import held_out_errors, select_model
from panocal.errors import ParameterError
from panocal.models import ParaboloidCamera, UnifiedCamera
from panocal.synth.boards import board_points_px, random_board_poses
from panocal.synth.camera import default_camera

BOARD = Checkerboard(9, 6, 0.06)
SIZE = (1280, 1280)
PARABOLOID = ParaboloidCamera(h=0.02, magnification=343.0 / 0.02, cx=639.5, cy=639.5, rim_radius=0.035,
                              hole_radius=90.0)


def corners(cam, n, seed, noise=0.2):
    rng = np.random.default_rng(seed)
    T = random_board_poses(cam, BOARD, n, rng=rng, image_size=SIZE, distance=(0.3, 0.8))
    P = BOARD.object_points()
    dets = []
    for i, Ti in enumerate(T):
        q = board_points_px(cam, P, Ti, *SIZE) + rng.normal(scale=noise, size=(len(P), 2))
        ok = np.isfinite(q).all(axis=1)
        dets.append(Detection(file=f"view{i:02d}.png", found=True, corners_px=q[ok], ids=np.flatnonzero(ok),
                              method="truth"))
    return dets


def ray_error_mrad(model, truth, step=20):
    """Median angle (mrad) between the fitted and the true rays over the true mirror image."""
    ys, xs = np.mgrid[0:SIZE[1]:step, 0:SIZE[0]:step]
    q = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    d_true = truth.unproject(q)
    ok = np.isfinite(d_true[:, 0])
    d = model.unproject(q[ok])
    good = np.isfinite(d[:, 0])
    assert good.mean() > 0.95
    c = np.clip(np.sum(d[good] * d_true[ok][good], axis=1), -1, 1)
    return 1e3 * float(np.median(np.arccos(c)))


def chosen(result):
    c = next(c for c in result.selection["candidates"] if c["label"] == result.selection["chosen"])
    return c["model"], set(c["terms"])


def test_an_ideal_hyperbolic_camera_keeps_the_ideal_model_and_says_why_each_term_was_refused():
    dets = corners(default_camera(), 14, 0)
    res = select_model(dets, BOARD, SIZE)
    assert res.ok, res.message
    assert chosen(res) == ("hyperbolic", set())
    refused = [r for r in res.selection["reasons"] if r.startswith(("hyperbolic: + radial", "hyperbolic: + tilt"))]
    assert refused and all("not kept" in r for r in refused), res.selection["reasons"]
    # the other families are not tried when the data give no reason to (xi far from 1, no distortion)
    assert any(r.startswith("paraboloid: not tried") for r in res.selection["reasons"])
    # the generic model is tried (it is cv2.omnidir's) and not chosen: the data do not contradict the mirror
    assert any(r.startswith("unified + radial: not chosen") for r in res.selection["reasons"]), res.selection["reasons"]
    assert json.loads(json.dumps(res.selection, allow_nan=False)) == res.selection  # finite: a file can hold it


def test_a_tilted_lens_keeps_the_tilt_and_nothing_else():
    cam = default_camera(misalignment=(*np.radians([0.5, -0.35]), 0.0, 0.0, 0.0))
    res = select_model(corners(cam, 14, 1), BOARD, SIZE)
    assert res.ok, res.message
    assert chosen(res) == ("hyperbolic", {"tilt"})
    ideal = fit_calibration(corners(cam, 14, 1), BOARD, SIZE)
    assert ray_error_mrad(res.model, cam) < 0.5 * ray_error_mrad(ideal.model, cam)


def test_a_paraboloid_is_recognised_and_no_infinite_hyperbola_is_reported():
    dets = corners(PARABOLOID, 14, 2)
    forced = fit_calibration(dets, BOARD, SIZE)  # the hyperbolic model, as before this change
    assert not forced.ok and "describe no mirror" in forced.message and "b/a =" not in forced.message
    res = select_model(dets, BOARD, SIZE)
    assert res.ok, res.message
    assert chosen(res) == ("paraboloid", set())
    assert isinstance(res.model, ParaboloidCamera)
    assert res.model.magnification * res.model.h == pytest.approx(343.0, rel=2e-3)
    assert "b/a" not in res.message and "f =" not in res.message
    hyper = res.selection["candidates"][0]
    assert hyper["model"] == "hyperbolic" and hyper["status"] == "unphysical"
    assert ray_error_mrad(res.model, PARABOLOID) < 2.0  # 0.2 px of noise on a gamma of 343 px


def test_a_strongly_distorting_lens_gets_radial_distortion_and_rays_as_good_as_the_true_model():
    cam = default_camera(distortion=(-0.25, 0.06, 0.0, 0.0))
    dets = corners(cam, 16, 3)
    res = select_model(dets, BOARD, SIZE)
    assert res.ok, res.message
    assert "radial" in chosen(res)[1]
    best = fit_calibration(dets, BOARD, SIZE, prior=MirrorPrior(b_over_a=cam.b / cam.a),
                           options=FitOptions(distortion=True))
    assert best.ok
    assert ray_error_mrad(res.model, cam) <= 1.2 * ray_error_mrad(best.model, cam) + 0.05
    assert res.rms_px < 1.1 * 0.2 * math.sqrt(2)  # at the noise floor (2-D rms of 0.2 px per axis)


def test_held_out_views_are_predicted_worse_than_fitted_ones_and_expose_a_missing_term():
    # a decentred telecentric lens, as in the real images of ../shared/data
    cam = dataclasses.replace(PARABOLOID, distortion=(-0.04, 0.01, 0.02, -0.004))
    dets = corners(cam, 12, 4)
    from panocal.calibration.fit import fit_with_state

    ideal, state = fit_with_state(dets, BOARD, SIZE, options=FitOptions(model="paraboloid"))
    good, good_state = fit_with_state(dets, BOARD, SIZE, options=FitOptions(model="paraboloid", distortion=True,
                                                                            tangential=True))
    e_ideal, e_good = held_out_errors(state), held_out_errors(good_state)
    assert len(e_good) == sum(d.n_corners for d in dets)  # every corner of every view was held out once
    rms = lambda e: math.sqrt(np.mean(np.square(list(e.values()))))  # noqa: E731
    assert good.rms_px < rms(e_good) < 1.5 * good.rms_px  # out of sample is a little worse, not much
    assert rms(e_ideal) > 3 * rms(e_good)


def test_options_name_the_family_and_terms_and_refuse_what_a_family_has_not():
    cam = default_camera(misalignment=(0.004, 0.0, 0.0, 0.0, 0.0), distortion=(0.02, 0.0, 0.0, 0.0))
    opts = FitOptions.for_model(cam)
    assert (opts.model, opts.terms) == ("hyperbolic", ("tilt", "radial"))
    assert FitOptions.for_model(UnifiedCamera(xi=1.1, gamma=300.0, cx=1.0, cy=1.0,
                                              distortion=(0.1, 0.0, 0.01, 0.0))).label == \
        "unified + radial + tangential"
    with pytest.raises(ParameterError, match="hyperbolic model"):
        FitOptions(model="paraboloid", tilt=True)
    with pytest.raises(ParameterError, match="unknown model family"):
        FitOptions(model="ellipsoid")
    with pytest.raises(ParameterError, match="paraboloidal mirror has no a, b, e"):
        fit_calibration(corners(PARABOLOID, 4, 5), BOARD, SIZE, prior=MirrorPrior(b_over_a=0.8),
                        options=FitOptions(model="paraboloid"))


@pytest.mark.parametrize("options", [FitOptions(), FitOptions(model="paraboloid"),
                                     FitOptions(model="unified", distortion=True)])
def test_first_order_held_out_errors_agree_with_refitting(options):
    from panocal.calibration.fit import fit_with_state

    cam = default_camera(misalignment=(0.006, -0.004, 0.0, 0.0, 0.0))  # no model here is exact
    _, state = fit_with_state(corners(cam, 10, 6), BOARD, SIZE, options=options)
    fast, exact = held_out_errors(state), held_out_errors(state, exact=True)
    assert fast.keys() == exact.keys()
    a, b = np.array([fast[k] for k in exact]), np.array([exact[k] for k in exact])
    assert math.sqrt(np.mean(a * a)) == pytest.approx(math.sqrt(np.mean(b * b)), rel=0.03)
    assert np.median(np.abs(a - b)) < 0.05 * np.median(b)


def test_the_generic_model_is_chosen_only_where_the_data_contradict_the_mirror():
    # a distorting telecentric lens on a paraboloid: the unified model, whose xi is free, finds xi near 1
    cam = dataclasses.replace(PARABOLOID, distortion=(-0.04, 0.01, 0.02, -0.004))
    res = select_model(corners(cam, 14, 7), BOARD, SIZE)
    assert res.ok, res.message
    assert chosen(res) == ("paraboloid", {"radial", "tangential"})
    why = next(r for r in res.selection["reasons"] if r.startswith("unified"))
    assert "do not contradict the paraboloid" in why, why
    # a hyperbola seen through a strongly distorting lens, with precise corners: the unified model's xi
    # is several sigmas from a paraboloid's 1, and it predicts no worse: no mirror is claimed
    wide = default_camera(distortion=(-0.3, 0.04, 0.002, -0.002))
    res = select_model(corners(wide, 14, 8, noise=0.05), BOARD, SIZE)
    assert res.ok, res.message
    assert res.model.name == "unified", res.selection["reasons"]
    why = next(r for r in res.selection["reasons"] if r.startswith("unified"))
    assert "chosen instead" in why and "sigma from the paraboloid" in why
    assert "b/a" not in res.message and "h =" not in res.message


def test_a_tilted_distorting_lens_keeps_the_tilt_rather_than_the_tangential_terms_that_mimic_it():
    # tangential distortion and a lens tilt change the image alike: the physical one is kept, and the
    # principal point and the rays come out as with the true model forced
    cam = default_camera(misalignment=(*np.radians([0.5, -0.21]), 0.0, 0.0, 0.0), distortion=(0.02, 0.0, 0.0, 0.0))
    prior = MirrorPrior(b_over_a=cam.b / cam.a)
    dets = corners(cam, 20, 9)
    res = select_model(dets, BOARD, SIZE, prior=prior)
    assert res.ok, res.message
    assert chosen(res) == ("hyperbolic", {"tilt", "radial"}), res.selection["reasons"]
    best = fit_calibration(dets, BOARD, SIZE, prior=prior, options=FitOptions(tilt=True, distortion=True))
    assert ray_error_mrad(res.model, cam) <= 1.2 * ray_error_mrad(best.model, cam)
