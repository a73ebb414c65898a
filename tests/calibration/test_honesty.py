"""Honest about what the images cannot tell (issue 23, item 3b; docs/maths.md §12).

A hyperbola's shape and the lens' radial distortion change the image almost alike (docs/maths.md
§2). Before this, the default calibration of a tilted, mildly distorting lens chose "hyperbolic +
tilt" and reported f = 1994.04 ± 10.88 px for a true 1738.2 px: 23 of its own sigmas. Now every
physical number's 1-sigma covers what the held-out views leave open, and a number they do not
determine is reported so, with its range.
"""

import math

import numpy as np
import pytest

from panocal.calibration.boards import Checkerboard
from panocal.calibration.families import physical_range
from panocal.calibration.honesty import UNDETERMINED
from panocal.calibration.select import select_model
from panocal.models import HyperbolicCamera
from panocal.models.hyperbolic import XI_LIMIT, hyperbolic_from_unified
from tests.calibration.test_select import corners as select_corners

BOARD = Checkerboard(9, 6, 0.06)
SIZE = (1280, 1280)


def corners(cam, n, seed, noise=0.15):
    return select_corners(cam, n, seed, noise=noise)


def _covered(res, name, truth):
    """Whether the reported number ``name`` is within 1 % or 3 of its sigmas of the truth, or is
    reported as not determined with a range that holds the truth."""
    value = res.model.f if name == "f" else res.model.b / res.model.a
    sd = res.sigma[name]
    if abs(value / truth - 1) <= 0.01 or abs(value - truth) <= 3 * sd:
        return True
    rng = res.undetermined.get(name, {}).get("range")
    return rng is not None and rng[0] <= truth <= rng[1]


def _camera(b_over_a, k1, tilt_deg):
    """A camera of the independent renderer's kind (a = 23.3 mm, rim 30 mm at 628 px, 1280 px)."""
    a = 0.0233
    probe = HyperbolicCamera(a=a, b=a * b_over_a, f=1000.0, cx=643.3, cy=636.8, rim_radius=0.030)
    f = 1000.0 * 628.0 / probe.rim_image_radius  # the rim at 628 px, as the renderer draws it
    return HyperbolicCamera(a=a, b=a * b_over_a, f=f, cx=643.3, cy=636.8, rim_radius=0.030, hole_radius=60.0,
                            distortion=(k1, 0.0, 0.0, 0.0),
                            misalignment=(*np.radians(tilt_deg), 0.0, 0.0, 0.0))


def test_the_issue_s_tilted_mildly_distorting_lens_is_no_confident_wrong_answer():
    """b/a = 1.219, k1 = -0.06 on the pinhole's plane, a tilted lens, no datasheet value."""
    cam = _camera(1.219, -0.06, (0.3, -0.25))
    res = select_model(corners(cam, 14, 11), BOARD, SIZE)
    assert res.ok, res.message
    assert _covered(res, "f", cam.f), (res.model.f, res.sigma["f"], cam.f, res.undetermined)
    assert _covered(res, "b_over_a", cam.b / cam.a), (res.model.b / res.model.a, res.sigma["b_over_a"])
    # the file says which numbers the views leave open, and what would determine them
    meta = res.to_calibration().metadata
    for name, v in res.undetermined.items():
        assert meta["undetermined"][name]["range"] == v["range"]
        assert "--mirror-ratio" in v["reason"] and "rim" in v["reason"]


@pytest.mark.parametrize("b_over_a, k1, tilt, seed", [
    (0.8, -0.2, (0.2, 0.1), 1), (1.0, -0.22, (-0.35, -0.32), 2), (1.55, -0.21, (0.34, -0.1), 3),
    (1.27, -0.024, (0.05, 0.36), 4), (1.8, 0.05, (0.0, 0.0), 5), (0.9, 0.0, (0.0, 0.0), 6),
])
def test_every_physical_number_covers_the_truth(b_over_a, k1, tilt, seed):
    cam = _camera(b_over_a, k1, tilt)
    res = select_model(corners(cam, 12, seed), BOARD, SIZE)
    assert res.ok, res.message
    if res.model.name != cam.name:  # another family chosen: it must say the images cannot tell them apart
        assert cam.name in res.ambiguous or not type(res.model).claims_device, res.message
        return
    assert _covered(res, "f", cam.f), (res.selection["chosen"], res.model.f, res.sigma["f"], cam.f)
    assert _covered(res, "b_over_a", cam.b / cam.a), (res.model.b / res.model.a, res.sigma["b_over_a"])


def test_a_number_is_not_determined_only_where_its_range_is_wide():
    cam = _camera(1.0, -0.22, (0.0, 0.0))
    res = select_model(corners(cam, 12, 8), BOARD, SIZE)
    for name, v in res.undetermined.items():
        lo, hi = v["range"]
        value = res.model.f if name == "f" else res.model.b / res.model.a
        assert lo <= value <= hi and hi - lo > 2 * UNDETERMINED * abs(value)
        assert res.sigma[name] >= max(hi - value, value - lo) / 3 - 1e-9


def test_the_range_is_exact_at_its_ends_and_cut_at_the_family_s_limit():
    m = HyperbolicCamera.from_unified(0.9, 400.0, 640.0, 640.0, b=1.0)
    values = {"xi": 0.9, "gamma": 400.0, "cx": 640.0, "cy": 640.0}
    names = ["xi", "gamma", "cx", "cy"]
    bounds = {"xi": (1e-3, XI_LIMIT)}
    # a small covariance: the range is the linear +-3 sigma
    C = np.diag([1e-8, 1e-2, 0.1, 0.1])
    lo, hi = physical_range(m, values, names, C, 1.0, False, "f", bounds)
    g = np.array([(hyperbolic_from_unified(0.9 + h, 400.0)[2] - hyperbolic_from_unified(0.9 - h, 400.0)[2]) / (2 * h)
                  for h in [1e-7]] + [1 / math.sqrt(1 - 0.81)])
    sd = math.sqrt(g[0] ** 2 * 1e-8 + g[1] ** 2 * 1e-2)
    assert (hi - lo) / 2 == pytest.approx(3 * sd, rel=1e-3)
    # a wide one: the upper end runs into xi's physical limit, where f is large but finite
    C = np.diag([0.05**2, 1.0, 0.1, 0.1])
    lo, hi = physical_range(m, values, names, C, 1.0, False, "f", bounds)
    f_limit = hyperbolic_from_unified(XI_LIMIT, 400.0)[2]
    assert lo < m.f < hi <= f_limit * 1.01 and hi > 5 * m.f


def test_a_hyperbola_near_a_paraboloid_is_named_where_the_paraboloid_is_chosen():
    """A hyperbola of b/a = 10 (xi = 0.99998) images as a paraboloid: the hyperbolic fit runs to xi -> 1,
    where its numbers describe no mirror, and the paraboloid is chosen; the result says the images
    cannot tell the two apart, and why."""
    cam = _camera(10.0, 0.0, (0.0, 0.0))
    res = select_model(corners(cam, 12, 9), BOARD, SIZE)
    assert res.ok, res.message
    assert res.model.name == "paraboloid" and "hyperbolic" in res.ambiguous, res.message
    assert "whose best fit ran to the limit where it is a paraboloidal mirror" in res.message
    # the paraboloid's own number is the truth's: gamma = f sqrt(1 - xi^2)
    gamma = cam.to_unified()[1]
    assert abs(res.model.gamma - gamma) < max(3 * res.sigma["magnification"] * res.model.h, 0.01 * gamma)


@pytest.mark.parametrize("xi, k1, n, seed", [(1.26, 0.067, 10, 2), (1.2, 0.03, 10, 7), (1.5, 0.0, 14, 5)])
def test_a_paraboloid_s_fixed_xi_is_no_claim_where_the_views_fit_another_xi_alike(xi, k1, n, seed):
    """A unified camera of xi > 1 (a lens, no mirror) images much as a paraboloid with radial
    distortion: sweep cameras 2094, 2115, 2194 and 2197 (xi 1.26-1.55) were called paraboloids with
    gamma 11-21 % off at 126-299 of its sigmas, the file naming no family of xi far from 1 (before,
    only other devices were named: the hyperbola and the fisheye lens). Where the paraboloid is
    chosen, the unified model, which fits xi = 1.2-1.3 alike, is named with it now; whatever is
    chosen, its numbers hold or the ambiguity is named."""
    from panocal.models import UnifiedCamera

    cam = UnifiedCamera(xi=xi, gamma=520.0, cx=641.0, cy=637.0, rim_radius=600.0, hole_radius=40.0,
                        distortion=(k1, 0.0, 0.0, 0.0))
    res = select_model(corners(cam, n, seed), BOARD, SIZE)
    assert res.ok, res.message
    name = res.model.name
    if name == "paraboloid":
        assert "unified" in res.ambiguous, res.message
        assert "with xi = " in res.message, res.message
    elif name == "unified":
        assert abs(res.model.xi - xi) <= max(0.01 * xi, 3 * res.sigma["xi"]), (res.model.xi, res.sigma["xi"])
    elif name == "kannala_brandt":  # on the axis r = gamma theta / (1 + xi)
        fx = cam.gamma / (1 + xi)
        assert abs(res.model.fx - fx) <= max(0.01 * fx, 3 * res.sigma["fx"]) or len(res.ambiguous) > 1, res.message
    else:
        assert len(res.ambiguous) > 1, res.message


def test_a_profile_alike_up_to_the_family_s_bound_ends_there():
    """A profile whose step reaches the family's bound while still predicting alike ends at the
    bound (it raised KeyError before: the range's end was set only when a point was worse or the
    steps ran out)."""
    from types import SimpleNamespace

    from panocal.calibration.fit import FitOptions
    from panocal.calibration.honesty import _profile

    fam = SimpleNamespace(theta_names=("xi", "gamma"), fixed_theta={}, theta_bounds={"xi": (1e-3, 1.2)},
                          physical_bounds={}, claims_device=False)
    fixed = SimpleNamespace(fixed_theta={"xi": 1.0}, claims_device=True)
    model = SimpleNamespace(unified_theta=lambda: {"xi": 1.15, "gamma": 300.0})
    chosen = SimpleNamespace(family=fam, result=SimpleNamespace(model=model), options=FitOptions(model="unified"),
                             status=lambda: "ok", label="unified")
    other = SimpleNamespace(family=fixed, status=lambda: "ok", label="paraboloid")

    def refit(options):
        return SimpleNamespace(options=options, status=lambda: "ok", note="")

    reasons = []
    points, ends = _profile(chosen, [chosen, other], {"xi": 0.01}, refit, 0.02, lambda a, b: (1.0, 1.0, 0.0),
                            reasons)
    assert sorted(ends["xi"]) == [1.0, 1.2]
    assert [dict(c.options.hold)["xi"] for c in points] == [1.2, 1.0]
    assert "alike from 1 to 1.2" in reasons[0]


def test_a_generic_model_alike_over_a_wider_xi_profiles_the_chosen_device_there():
    """Sweep camera 12146: a unified camera of xi 0.476 called a hyperbola of xi 0.456 ± 0.003 (4.5
    sigma off); the generic model predicted the held-out views alike at xi 0.462 ± 0.021. The
    hyperbola is refitted with xi held toward both ends of the generic model's 3-sigma range, and
    the points that still predict alike (here within 0.04 of 0.46) bound the range: before, nothing
    was profiled and the range stayed the covariance's."""
    from types import SimpleNamespace

    from panocal.calibration.fit import FitOptions
    from panocal.calibration.honesty import _profile

    hyp = SimpleNamespace(theta_names=("xi", "gamma", "cx"), fixed_theta={}, theta_bounds={"xi": (1e-3, 1.0)},
                          physical_bounds={"xi": (1e-3, 1 - 1e-4)}, claims_device=True)
    gen = SimpleNamespace(fixed_theta={}, claims_device=False)
    chosen = SimpleNamespace(family=hyp, options=FitOptions(model="hyperbolic"), status=lambda: "ok",
                             label="hyperbolic", result=SimpleNamespace(
                                 model=SimpleNamespace(unified_theta=lambda: {"xi": 0.456, "gamma": 128.0, "cx": 5.0})))
    generic = SimpleNamespace(family=gen, status=lambda: "ok", label="unified", cv=0.05, result=SimpleNamespace(
        rms_px=0.05, sigma={"xi": 0.021, "cx": 1.0},
        model=SimpleNamespace(unified_theta=lambda: {"xi": 0.462, "gamma": 129.0, "cx": 9.0})))

    def refit(options):
        return SimpleNamespace(options=options, status=lambda: "ok", note="")

    def gain_of(a, b):
        held = dict(getattr(b.options, "hold", ()) or ()) if hasattr(b, "options") else {}
        return 1.0, 1.0, (0.0 if abs(held.get("xi", 0.46) - 0.46) < 0.04 else -0.5)

    reasons = []
    points, ends = _profile(chosen, [chosen, generic], {"xi": 0.003, "gamma": 0.2, "cx": 0.03}, refit, 0.02,
                            gain_of, reasons)
    held = sorted(dict(c.options.hold)["xi"] for c in points)
    # the generic range 0.462 ± 3 x 0.021 = 0.399 to 0.525: half way from 0.456 to each end alike, the ends worse
    assert held == pytest.approx([0.4275, 0.4905], abs=1e-4)
    assert set(ends) == {"xi"}  # the centre cx is no shape number: not profiled
    assert 0.399 < min(ends["xi"]) < 0.4275 and 0.4905 < max(ends["xi"]) < 0.525
    assert "xi profiled" in reasons[0]


@pytest.mark.parametrize("k1", [0.08, -0.06])
def test_three_views_leave_the_distortion_open_and_the_numbers_say_so(k1):
    """With 3 views nothing can be held out, and the simplest model is kept (a hyperbola without
    distortion). Its covariance knows nothing of the distortion the views allow: sweep camera 13046
    (3 of 13 ChArUco views, a hyperbola of b/a 0.62 with k1 +0.08) reported f = 107.3 +- 0.26 px for
    127.1, at 75 sigma. The richer fits of the family, which fit these views as well, now widen the
    ranges, as held-out views that allow them do."""
    cam = _camera(0.9, k1, (0.0, 0.0))
    res = select_model(corners(cam, 3, 23), BOARD, SIZE)
    assert res.ok and res.selection["chosen"] == "hyperbolic", res.selection["chosen"]
    assert _covered(res, "f", cam.f), (res.model.f, res.sigma["f"], cam.f, res.undetermined)
    assert _covered(res, "b_over_a", cam.b / cam.a), (res.model.b / res.model.a, res.sigma["b_over_a"])
    assert any("too few to hold any out" in r for r in res.selection["reasons"]), res.selection["reasons"]


@pytest.mark.parametrize("sd", [3.1e-4, 2.0e-5, 0.03, 0.13])
def test_a_printed_one_sigma_is_never_rounded_to_zero(sd):
    """The ambiguity note printed a hyperbola's xi as 0.934 ± 0.000 (a 1-sigma of 0.0003)."""
    from panocal.calibration.honesty import _pm

    value, _, printed = _pm(0.9336812, sd).partition(" ± ")
    assert float(printed) > 0 and abs(float(printed) - sd) <= 0.05 * sd + 1e-12
    assert abs(float(value) - 0.9336812) <= sd
