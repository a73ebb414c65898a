"""The calibration report's model-selection table and half-split section with malformed input: markup in
the strings, numbers that are not finite or not numbers, missing keys, entries of the wrong type, views
without corners. The page is written, every string escaped, nothing printed as 'nan'."""

import html
import re

import numpy as np
from panocal.calibration.boards import Checkerboard
from panocal.calibration.report import half_split, write_report
from panocal.calibration.result import CalibResult, ViewResult

from panocal.synth.camera import default_camera

EVIL = '<script>alert("x")</script> & <b>'


def _section(page, heading):
    m = re.search(rf"<h2>{re.escape(heading)}</h2>(.*?)</section>", page, re.S)
    assert m, heading
    return m.group(1)


def test_hostile_selection_is_escaped_and_bad_numbers_shown_as_na(tmp_path):
    selection = {
        "criterion": EVIL, "folds": float("nan"),
        "candidates": [
            {"label": EVIL, "status": EVIL, "rms_px": float("nan"), "cv_rms_px": float("inf"), "bic": "lots",
             "n_params": float("nan"), "significance": {EVIL: float("nan"), "k1": "big"}, "note": EVIL},
            {"label": "hyperbolic"},  # nothing else
            "not a candidate", None, 7,
        ],
        "chosen": EVIL,
        "reasons": [EVIL, 3],
    }
    res = CalibResult(ok=True, message="m", model=default_camera(), image_size=(1280, 1280), selection=selection)
    page = write_report(res, tmp_path / "rep").read_text()
    sec = _section(page, "Model selection")
    assert "<script" not in page and EVIL not in page
    assert html.escape(EVIL) in sec
    assert len(re.findall(r"<tr[^>]*>\s*<td", sec)) == 2  # the two dict candidates
    assert 'class="chosen"' in sec  # the hostile label is the chosen one, marked, escaped
    cells = [re.sub(r"<[^>]+>", "", c) for c in re.findall(r"<td[^>]*>(.*?)</td>", sec, re.S)]
    assert "nan" not in " ".join(cells).lower().replace("n/a", "")
    assert cells.count("n/a") >= 3 and "\N{EM DASH}" in cells  # rms, held-out rms, BIC; no parameter count


def test_selection_of_the_wrong_type_means_no_selection(tmp_path):
    res = CalibResult(ok=True, message="m", model=default_camera(), image_size=(1280, 1280),
                      selection=["not", "a", "dict"])  # type: ignore[arg-type]
    sec = _section(write_report(res, tmp_path / "rep").read_text(), "Model selection")
    assert "forced by the user's flags" in sec


def test_views_without_corners_are_not_split(tmp_path):
    """Used views that carry no corners (or corners and ids of different lengths) cannot be refitted:
    they do not count, and the section says how many could."""
    board = Checkerboard(9, 6, 0.06)
    views = [ViewResult(file=f"v{i}.png", used=True, rms_px=0.2) for i in range(8)]
    views[0] = ViewResult(file="odd.png", used=True, corners_px=np.zeros((10, 2)), ids=np.arange(4))
    res = CalibResult(ok=True, message="m", model=default_camera(), views=views, board=board,
                      image_size=(1280, 1280))
    split = half_split(res)
    assert split.reason.startswith("only 0 views")
    sec = _section(write_report(res, tmp_path / "rep").read_text(), "Two halves of the views")
    assert "Skipped" in sec and html.escape(split.reason) in sec
