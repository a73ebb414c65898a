"""Fixed-seed regressions of the failures ``bench/calibrate_sweep.py`` found (issue 23, item 3).

Each is a camera of :func:`panocal.synth.random_cameras.draw_case` at the seed the sweep found it,
taken at the corner level (the true corners of its views with the corner noise of a good detector),
so that the model selection's behaviour on it is tested without the rendering and the detection;
each test says what the sweep saw before the fix.
"""

import math

import cv2
import numpy as np
import pytest

from panocal.calibration.result import Detection
from panocal.calibration.select import select_model
from panocal.synth.boards import board_points_px
from panocal.synth.random_cameras import draw_case


def _corners(case, noise=0.1, seed=0):
    """Detections of the case's views: the true pixels of the corners seen, plus Gaussian noise."""
    rng = np.random.default_rng(seed)
    P = case.board.object_points()
    out = []
    for i, T in enumerate(case.poses):
        q = board_points_px(case.model, P, T, case.width, case.height)
        ok = np.isfinite(q).all(axis=1)
        if ok.sum() < 6:
            continue
        out.append(Detection(file=f"view_{i:02d}", found=True, corners_px=q[ok] + rng.normal(scale=noise, size=(ok.sum(), 2)),
                             ids=np.flatnonzero(ok), method="truth"))
    return out


def _omnidir_rms(case, dets):
    """cv2.omnidir.calibrate's rms on the same corners (the sweep's OpenCV pipeline's fit)."""
    P = case.board.object_points()
    obj = [P[d.ids].reshape(-1, 1, 3).astype(np.float64) for d in dets]
    img = [d.corners_px.reshape(-1, 1, 2).astype(np.float64) for d in dets]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-8)
    rms, *_ = cv2.omnidir.calibrate(obj, img, (case.width, case.height), None, None, None, 0, crit)
    return float(rms)


def _covered(res, name, truth):
    value = {"f": lambda m: m.f, "b_over_a": lambda m: m.b / m.a}[name](res.model)
    if abs(value / truth - 1) <= 0.01 or abs(value - truth) <= 3 * res.sigma[name]:
        return True
    rng = res.undetermined.get(name, {}).get("range")
    return rng is not None and rng[0] <= truth <= rng[1]


def test_2003_a_lens_off_the_focus_gets_the_generic_model_where_it_fits_better_than_the_mirror():
    """Before: the hyperbola kept at rms 0.314 px where cv2.omnidir reached 0.128 px (the generic
    model was not tried once the hyperbola refused radial distortion)."""
    case = draw_case(2003, "full")
    assert case.family == "hyperbolic-offset"
    dets = _corners(case)
    res = select_model(dets, case.board, (case.width, case.height))
    assert res.ok, res.message
    # on the same corners: within 0.5 % of cv2.omnidir's, which also fits a skew and fy apart from fx (two
    # more parameters than panocal's square-pixel unified model; on its own corners panocal is lower)
    assert res.rms_px <= 1.005 * _omnidir_rms(case, dets), (res.selection["chosen"], res.rms_px)
    assert any(c["model"] == "unified" for c in res.selection["candidates"])


def test_2055_few_views_give_sigmas_that_cover_the_truth():
    """Before: f = 389.6 px for a true 312.5 px, 10 of its own sigmas (5 ChArUco views; held-out
    views predicted at 1.08 px against 0.15 px fitted)."""
    case = draw_case(2055, "full")
    dets = _corners(case, noise=0.15)
    res = select_model(dets, case.board, (case.width, case.height))
    assert res.ok, res.message
    if res.model.name == "hyperbolic":
        assert _covered(res, "f", case.truth["f"]) and _covered(res, "b_over_a", case.truth["b_over_a"]), res.message
    else:  # another family: it names the hyperbola as fitting alike, or claims no device
        assert "hyperbolic" in res.ambiguous or not type(res.model).claims_device, res.message


@pytest.mark.parametrize("seed", [2053, 2056, 2062, 2064, 2066])
def test_a_claim_names_the_true_family_or_holds_for_its_numbers(seed):
    """Before: 'false claim' (a device family other than the truth's, named alone): a generic
    camera with xi < 1 is a hyperbola exactly (its numbers must then cover the truth's equivalent),
    one with xi > 1 fits a fisheye lens, and a near-paraboloid a hyperbola."""
    case = draw_case(seed, "full")
    dets = _corners(case)
    res = select_model(dets, case.board, (case.width, case.height))
    assert res.ok, res.message
    truth = case.truth
    if not type(res.model).claims_device or case.family.startswith(res.model.name):
        pass
    elif case.family == "unified" and res.model.name == "hyperbolic" and truth["xi"] < 1:
        # the generic camera is this hyperbola: f = gamma / sqrt(1 - xi^2), xi's b/a
        from panocal.models.hyperbolic import hyperbolic_from_unified

        a, b, f = hyperbolic_from_unified(truth["xi"], truth["gamma"])
        assert _covered(res, "f", f) and _covered(res, "b_over_a", b / a), res.message
    else:
        names = {"unified": set(), "hyperbolic-offset": {"hyperbolic"}, "fisheye": {"kannala_brandt"}}
        family = {case.family} | names.get(case.family, set())
        assert res.ambiguous and family & set(res.ambiguous) or case.family == "unified", res.message


@pytest.mark.parametrize("seed", [4033, 4039])
def test_a_paraboloid_chosen_for_a_unified_camera_of_xi_above_1_names_the_unified_model(seed):
    """Sweep cameras 4033 (xi 1.034, 8 views of a 5x6 board) and 4039 (xi 1.49, rim cut): before,
    "paraboloid" with gamma 1.8 % off at 15.7 sigma and 19 % off at 14 sigma, naming only the
    hyperbola that ran to xi = 1 (where it is a paraboloid). The generic model fits xi = 1.0000 ±
    1.6 on 4033: the views do not determine xi, so the paraboloid's xi = 1 is an assumption, and the
    result names the unified model with it (or chooses a model whose numbers hold)."""
    case = draw_case(seed, "full")
    assert case.family == "unified" and case.truth["xi"] > 1
    res = select_model(_corners(case), case.board, (case.width, case.height))
    assert res.ok, res.message
    if res.model.name == "paraboloid":
        assert "unified" in res.ambiguous, res.message
    elif res.model.name == "unified":
        assert abs(res.model.xi - case.truth["xi"]) <= max(0.01 * case.truth["xi"], 3 * res.sigma["xi"]), res.message
    else:
        assert "unified" in res.ambiguous or res.model.name == "kannala_brandt", res.message


def test_5142_without_views_to_hold_out_the_bic_keeps_a_term_that_fits_six_times_better():
    """Sweep camera 5142 (a 167-degree equisolid fisheye, 3 of 9 ChArUco views found): with fewer
    than 4 views none can be held out, and the base paraboloid was kept at rms 1.03 px where radial
    distortion gave 0.16 px (its rays 145 times the best candidate's). The fitted views' BIC now
    decides a term there, with its margin."""
    case = draw_case(5142, "full")
    dets = _corners(case)[:3]
    res = select_model(dets, case.board, (case.width, case.height))
    assert res.ok, res.message
    best = min(c["rms_px"] for c in res.selection["candidates"] if c["status"] == "ok" and c["rms_px"])
    assert res.rms_px <= 1.2 * best, (res.selection["chosen"], res.rms_px, best)


def test_5111_a_generic_model_that_predicts_far_better_replaces_the_mirror_it_does_not_refute_by_xi():
    """Sweep camera 5111 (a 186-degree stereographic fisheye): the generic model predicted the
    held-out views 11 % better than the paraboloid, but its xi (1.12 ± 10) did not differ from 1 by
    3 sigma, so the paraboloid was kept: a mirror claimed for a lens, the fisheye not named. A gain
    above STRONG_GAIN refutes the device whatever its xi."""
    case = draw_case(5111, "full")
    assert case.family == "fisheye"
    res = select_model(_corners(case), case.board, (case.width, case.height))
    assert res.ok, res.message
    assert res.model.name in ("unified", "kannala_brandt") or "kannala_brandt" in res.ambiguous, res.message
