"""One candidate's failure never ends the calibration (issue 23, item 1).

The model selection fits many candidates (families and their terms). A candidate that cannot be
fitted (a parameter outside its domain, a singular start, a NaN, no held-out error) is recorded as
failed with its reason, and the selection goes on; when every candidate fails, the one line names
the best candidate's rms and what to try.
"""

import math

import numpy as np
import pytest

from panocal.calibration import select
from panocal.calibration.result import Detection
from panocal.calibration.select import select_model
from panocal.models import UnifiedCamera
from tests.calibration.test_select import BOARD, SIZE, corners

#: a fisheye-like central camera: cv2.omnidir puts such cameras at xi = 1.34 (issue 23)
WIDE = UnifiedCamera(xi=1.34, gamma=900.0, cx=639.5, cy=639.5, rim_radius=600.0, distortion=(0.05, 0.0, 0.0, 0.0))


def test_a_previous_model_outside_a_family_s_domain_starts_that_family_afresh():
    """The re-detection round passes the first pass's model on: a unified xi of 1.34 started the
    hyperbolic family at xi > 1, where sqrt(1 - xi²) raised 'math domain error' (issue 23)."""
    res = select_model(corners(WIDE, 12, 3), BOARD, SIZE, init_model=WIDE)
    assert res.ok, res.message
    labels = [c["label"] for c in res.selection["candidates"]]
    assert "hyperbolic" in labels, labels  # the hyperbolic family was tried, not skipped by a crash


def test_a_candidate_that_raises_is_recorded_as_failed_and_the_selection_goes_on(monkeypatch):
    real = select.fit_with_state

    def flaky(detections, board, image_size, *, options, **kw):
        if options.model == "paraboloid" and "radial" in options.terms:
            raise ValueError("math domain error")
        return real(detections, board, image_size, options=options, **kw)

    monkeypatch.setattr(select, "fit_with_state", flaky)
    res = select_model(corners(WIDE, 12, 4), BOARD, SIZE)
    assert res.ok, res.message
    failed = [c for c in res.selection["candidates"] if c["label"].startswith("paraboloid + radial")]
    assert failed and all(c["status"] == "failed" for c in failed)
    assert all("could not be fitted (ValueError: math domain error)" in c["note"] for c in failed), failed


def test_three_views_give_no_held_out_error_and_say_so():
    """With fewer than 4 views no view can be held out: the message said 'held-out rms None'
    (a TypeError: 'unsupported format string passed to NoneType.__format__', issue 23)."""
    from panocal.synth.camera import default_camera

    res = select_model(corners(default_camera(), 3, 5), BOARD, SIZE)
    assert res.ok, res.message
    assert "no held-out rms: fewer than 4 views" in res.message
    assert "None" not in res.message


def test_when_every_candidate_fails_the_one_line_names_the_best_rms_and_what_to_try():
    """Corners that belong to no board (ids shuffled within each view): every family fails."""
    from panocal.synth.camera import default_camera

    rng = np.random.default_rng(7)
    dets = []
    for d in corners(default_camera(), 8, 6):
        dets.append(Detection(file=d.file, found=True, corners_px=d.corners_px, ids=rng.permutation(d.ids),
                              method="truth"))
    res = select_model(dets, BOARD, SIZE)
    assert not res.ok
    line = res.message
    assert "\n" not in line
    assert line.startswith("FAILED: no model")
    assert "reached rms" in line and "px" in line, line
    assert "--board" in line, line  # what to try
    rms = float(line.split("reached rms ")[1].split(" px")[0])
    assert math.isfinite(rms) and rms > 1.0


@pytest.mark.parametrize("xi", [0.3, 0.95, 1.34, 1.6])
def test_every_warm_start_family_combination_ends_in_a_result(xi):
    """Whatever model the previous round found (any xi), the selection ends in a result, never an
    exception, and every candidate it tried is in the table with a status."""
    truth = UnifiedCamera(xi=xi, gamma=700.0 if xi < 1 else 900.0, cx=639.5, cy=639.5,
                          rim_radius=600.0 if xi > 1 else None)
    dets = corners(truth, 10, 8)
    res = select_model(dets, BOARD, SIZE, init_model=truth)
    assert res.selection is not None
    assert all(c["status"] in ("ok", "failed", "unphysical") for c in res.selection["candidates"])
    assert res.ok, res.message
