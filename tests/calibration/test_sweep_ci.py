"""The default calibration on 30 random cameras it was never tuned on, each against OpenCV's pipeline.

Every camera is drawn and rendered here (:mod:`panocal.synth.random_cameras`, ``setting="fast"``:
480-800 px wide, 8-12 views, every family, both boards, JPEG, partial, oblique and wrong boards),
calibrated by the installed ``panocal`` console script from a fresh working directory, and by
OpenCV's pipeline in this process (``bench/_opencv.py``). The measures are
``bench/calibrate_sweep.py``'s (imported by path, one definition for the bench and this test);
targets 1-4 and 6 must hold on every camera:

1. no internal error or traceback;
2. panocal succeeds wherever OpenCV does, and says why in one line where it fails;
3. it uses at least as many views as OpenCV;
4. its RMS is no higher than OpenCV's (omnidir's, and cv2.fisheye's for a fisheye);
6. the physical numbers it reports are true (within 1 %, 3 sigma, or a stated range), or it claims
   no mirror (the unified model) or names the ambiguity.

The time ratio (7) and the rays (5) are measured by the bench only. The repository runs tests with
``--dist loadfile`` (one worker per file); ``-n 2 --dist load`` spreads the cameras over two.
"""

import importlib.util
import sys
from pathlib import Path

import pytest

from panocal.synth.random_cameras import draw_case, read_truth, write_case

ROOT = Path(__file__).resolve().parents[2]
#: the cameras: fixed seeds of the fast setting, none chosen for its result
SEEDS = tuple(range(1000, 1030)) + (
    7020,  # a rim cut by the frame on every side, its circle estimated 155 px for 502: every corner dropped
    7015,  # a fisheye called a paraboloid, the fisheye not named (see FULL_SEEDS)
    7006,  # a unified camera of xi 0.55 as a hyperbola of xi 0.42 at 18.5 sigma, the generic model not named
    7001,  # a hyperbola of k1 -0.30 called a Kannala-Brandt fisheye, the hyperbola not named (see FULL_SEEDS)
)
CHECKED = ("internal", "success", "views", "rms", "honest")


def _load_sweep():
    path = ROOT / "bench" / "calibrate_sweep.py"
    spec = importlib.util.spec_from_file_location("_panocal_bench_calibrate_sweep", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


SWEEP = _load_sweep()


def _run(seed: int, setting: str, tmp_path):
    """The sweep camera ``seed`` of ``setting`` rendered into ``tmp_path``, and the bench's record of
    panocal and OpenCV on it."""
    images = tmp_path / "images"
    write_case(draw_case(seed, setting), images)
    cam = SWEEP.camera_from_truth(read_truth(images), images)
    return cam, SWEEP.run_camera(cam, tmp_path / "work", in_process_opencv=True)


#: Failures a fresh fast sweep (seed 7000, 24 cameras) found on the final code of issue 23's last
#: stop, not yet fixed: seed -> (setting, the measures that fail, what happens). Each must fail
#: until it is fixed (strict), and then moves to SEEDS or FULL_SEEDS.
KNOWN = {
    # of a fresh full sweep (seed 8000, 50 cameras, issue 23's code of 2026-12-25)
    8013: ("full", ("rays",), "a wrong ChArUco board given: 4 of 9 views kept at rms 0.71 px as a hyperbola "
                              "whose rays are 148 mrad off, 16 times the best candidate's"),
    # of a fresh full sweep (seed 10000, 50 cameras, unloaded, the code of 2026-12-25 03:46)
    10019: ("full", CHECKED, "honest: a tilted hyperbola with distortion as the generic model, xi 0.781 for 0.818 "
                             "at 3.0 sigma, gamma at 3.0 sigma"),
    10036: ("full", CHECKED, "honest: a hyperbola of xi 0.987 seen in 4 views called a paraboloid; the hyperbola "
                             "and the free-xi probe (xi 0.987) predict 2.4 % worse, beyond the 2 % margin"),
    10043: ("full", ("rms",), "rms 0.072 px on 8 views against omnidir's 0.060 on its 7: the held-out rms "
                              "(0.219 px) says one view is predicted three times worse"),
    10025: ("full", ("rays",), "a 1856 px unified camera of xi 0.09 as Kannala-Brandt (the hyperbola named), rays "
                               "6 times the best candidate's on 7 ChArUco views"),
    # of a fresh full sweep (seed 11000, 50 cameras, unloaded, with the free-xi probe)
    11034: ("full", ("success", "views"), "a wrong board given (3x7 for 4x7): OpenCV calibrates 5 views at "
                                          "2.56 px, panocal fails (its best fit 3.20 px, above 3 px)"),
    # of a fresh full sweep of 200 cameras (seed 12000, unloaded, 38.1 min)
    12072: ("full", ("rms",), "an offset lens as a paraboloid, rms 0.069 px against omnidir's 0.062"),
    12082: ("full", ("rms",), "an offset lens as the generic model, rms 0.073 px against omnidir's 0.062"),
    # of a fresh full sweep (seed 17000, 50 cameras, unloaded, issue 23's code of 2026-12-25 09:00)
    17040: ("full", ("rays",), "a 2976 px unified camera of xi 0.80 as a hyperbola on 8 ChArUco views, rays "
                               "3.59 mrad against the best candidate's 0.46 (x7.8)"),
    # of a fresh full sweep (seed 18000, 50 cameras, unloaded, issue 23's code of 2026-12-25 11:55): rays
    # failures whose best candidate predicted the held-out views at most 1.2 % better than the chosen one,
    # or worse (the failures at 1.20-1.30x, 18005, 18012 and 18045, are too near the line to pin)
    18000: ("full", ("rays",), "a paraboloid on 5 of 16 ChArUco views, rays 3.78 mrad against 2.22 (x1.7)"),
    18011: ("full", ("rays",), "a unified camera of xi 0.96 as a hyperbola, rays 0.55 mrad against 0.25 (x2.2)"),
    18013: ("full", ("rays",), "a unified camera of xi 1.04 with k1 +0.05 as a hyperbola, rays 0.86 against 0.46 (x1.9)"),
    18014: ("full", ("rays",), "a paraboloid on a 4x6 board, no distortion kept, rays 1.99 mrad against 0.77 (x2.6)"),
    18019: ("full", ("rays",), "a hyperbola on 4 of 9 ChArUco views, rays 1.99 mrad against 1.03 (x1.9)"),
    18031: ("full", ("rays",), "a tilted hyperbola of k1 +0.09 without its terms, rays 1.52 mrad against 0.93 (x1.6)"),
    18039: ("full", ("rays",), "a hyperbola with its lens off the focus as a paraboloid, rays 10.8 mrad against "
                               "7.8 (another paraboloid fit, held-out views 3 times worse; x1.4)"),
    18040: ("full", ("rays",), "a unified camera of xi 1.38 as Kannala-Brandt, rays 0.10 mrad against 0.025 (x4.1)"),
    # of a fresh full sweep of 200 cameras (seed 19200, unloaded, issue 23's code of 2026-12-25 13:29); of
    # its 65 rays failures the worst and the one whose best candidate the held-out views favoured by 4.8 %
    19365: ("full", CHECKED, "honest: a hyperbola with its lens off the focus called a paraboloid + radial + "
                             "tangential, xi 1 for 0.972 and gamma at 4.9 sigma; the generic model, which nests "
                             "it, predicts 38 % worse on 9 views"),
    19394: ("full", ("rms",), "a unified camera of xi 0.46 as Kannala-Brandt on 8 ChArUco views, rms 0.143 px "
                              "against omnidir's 0.113 on its 3"),
    19339: ("full", ("rays",), "a unified camera of xi 0.14 as a hyperbola, rays 20.4 mrad against 0.099 (x207), "
                               "the best candidate 0.1 % better on the held-out views"),
    19363: ("full", ("rays",), "a hyperbola of k1 -0.28 as a paraboloid without distortion (radial 4.1 % better "
                               "held out, at 1.8 sigma), rays 1.34 mrad against 0.55"),
}

#: Cameras of the full setting a sweep failed on, since fixed (8002: a unified camera of xi 0.97
#: without a hole called a Kannala-Brandt fisheye, fx right to 0.2 sigma, judged a false claim:
#: the bench's rule, see the test below; 10020: a unified camera of xi 1.075 without distortion
#: called a paraboloid with k1 = -0.038, gamma 23 sigma off, nothing named: the free-xi probe of
#: ``select._free_xi_probe`` now names the generic model at xi = 1.075 +- 0.001)
FULL_SEEDS = (8002, 10020,
              # fisheyes of 159-193 degrees called a paraboloid, their Kannala-Brandt fit 2-6 % worse
              # and not named: the paraboloid's projection is a stereographic lens's, and with no dark
              # disc at the centre the lens is named (honesty.honest_result, lens_equivalent); 13039,
              # 13041 and 13047 are of a sweep run before the fix and never tuned to
              9006, 10011, 10022, 12017, 12043, 12086, 12172, 12177, 13039, 13041, 13047,
              # 3 views of 13, nothing held out, a hyperbola of k1 +0.08 fitted without distortion, f
              # 15 % off at 75 sigma: the richer fits now widen the ranges (honesty._alternatives)
              13046,
              # unified cameras of xi 0.59 and 1.07 with k1 +0.09 on their own plane, fitted as
              # hyperbolas of xi 0.40 and 0.80 at 32 and 86 sigma; the generic model predicted alike
              # at xi 0.44 and 0.74 and was not named (honesty.honest_result: a free xi 3 sigma away)
              14025, 14027,
              # hyperbolas (12147, 13034: with the lens 3-4 % of a off the focus; 12046, 12056: central,
              # with k1 -0.15 and a tilt) whose f or b/a was 10-34 % off at 3.6-21 sigma: f and b/a now
              # carry the unseen lens offset (a stated prior, docs/maths.md 12); 14013, a hyperbola with
              # its lens off the axis called a paraboloid, the hyperbola now fitted with radial and
              # tangential as one step and named
              12046, 12056, 12147, 13034, 14013,
              # a hyperbola with its lens off the focus (3.6 % of a) and tilted, f 18.5 % off at 22
              # sigma: the generic model is now chosen (radial with tangential tried as one step)
              11017,
              # hyperbolas of xi 0.93 and 0.95 with their lens off the focus called paraboloids, the
              # generic model named alike at xi 0.95 +- 0.08 and 1.14 +- 0.10 and the hyperbola (2.5-3.7 %
              # worse) not: a generic model whose xi range reaches a device's is that device, now named
              # (honesty._devices_in_range); 15015 is of the fresh sweep 15000, run before the fix
              10039, 15015,
              # a hyperbola with its lens off the focus called a paraboloid + radial + tangential, gamma
              # 7.3 sigma off; the hyperbola with both terms predicted 3.5 % better but its family's
              # search did not keep it (its terms "not significant" at xi near 1), and it was not named
              13036,
              # hyperbolas of k1 -0.26 to -0.35 called Kannala-Brandt fisheyes, the paraboloid named alike
              # and the hyperbola, whose fit ran to xi = 1 (where it is that paraboloid), not: a family run
              # to the limit where it is a named family is named too (honesty.honest_result)
              11001, 12050, 12065,
              # a unified camera of xi 0.48 called a hyperbola of xi 0.456 at 4.5 sigma, the generic model
              # alike at xi 0.462 +- 0.021; a hyperbola with its lens 0.97 off the focus, f 28 % off and its
              # range missing the truth: the chosen device is profiled over the generic model's xi range,
              # and a profile's points now bound b/a (honesty._profile)
              12146, 10027,
              # fisheyes of 157-199 degrees called a hyperbola (19227, 19387, 19397) or, their circle not
              # found, a paraboloid (19235), Kannala-Brandt 24-55 % worse and not named: a hyperbola at its
              # focus is a lens's projection too, and without the circle no disc is seen (docs/maths.md 12)
              19227, 19387, 19397, 19235)


@pytest.mark.parametrize("seed, setting", [(s, "fast") for s in SEEDS] + [(s, "full") for s in FULL_SEEDS])
def test_the_default_calibration_meets_the_targets_on_a_random_camera(seed, setting, tmp_path):
    cam, record = _run(seed, setting, tmp_path)
    failed = [f"{t}: {SWEEP._versus(t, record)}" for t in CHECKED if record["measures"][t]["ok"] is False]
    assert not failed, f"seed {seed} ({cam.describe}): " + "; ".join(failed)


@pytest.mark.parametrize("seed", sorted(KNOWN))
def test_known_sweep_failures_still_fail(seed, tmp_path):
    setting, measures, what = KNOWN[seed]
    _, record = _run(seed, setting, tmp_path)
    failed = [t for t in measures if record["measures"][t]["ok"] is False]
    if failed:
        pytest.xfail(f"seed {seed}: {what} ({', '.join(failed)})")
    pytest.fail(f"seed {seed} now meets {', '.join(measures)}: move it from KNOWN to SEEDS or FULL_SEEDS")


def _kb_claim(fx, sd):
    return {"model": "kannala_brandt", "camera": {"fx": fx, "fy": fx}, "sigma": {"fx": sd, "fy": sd},
            "metadata": {"ambiguous_families": ["kannala_brandt", "paraboloid"]}}


@pytest.mark.parametrize("hole, fx, ok", [(None, 93.49, True), (None, 96.0, False), (20.0, 93.49, False)])
def test_a_lens_claimed_for_a_unified_camera_without_a_hole_is_judged_by_its_focal_length(hole, fx, ok):
    """Sweep camera 8002: a unified camera of xi 0.97 whose images show no lens reflection, called
    a Kannala-Brandt fisheye with fx = 93.49 +- 0.09 px, was a false claim to the bench (a unified
    camera of xi < 1 being a hyperbolic mirror). Without a hole nothing in the images says mirror,
    and the same central projection is a lens's: its focal length on the axis, gamma / (1 + xi) =
    93.47 px, judges the claim. With a hole (the lens' reflection: a mirror) it stays false."""
    from panocal.models import UnifiedCamera

    xi, gamma = 0.9661543538621011, 183.77373569317143
    model = UnifiedCamera(xi=xi, gamma=gamma, cx=259.2, cy=191.4, rim_radius=181.2, hole_radius=hole)
    cam = SWEEP.Camera(seed=8002, source="panocal", folder=Path("."), files=[], spec="", family="unified",
                       truth={"xi": xi, "gamma": gamma}, lens={}, size=(528, 396), wrong_board=False, jpeg=92,
                       model=model, corners=[], describe="", shape="")
    assert SWEEP.honesty(cam, _kb_claim(fx, 0.09))["ok"] is ok
