"""The calibration report for every model family, the model selection, and the half-split comparison.

* a paraboloid shows h and the magnification (metric or relative), a unified model xi, gamma, c and
  its distortion and says that it is a generic central model; neither shows a hyperbola's a, b, e, b/a;
* the model selection's candidates in a table, the chosen one marked, with the reasons; no selection
  means the user forced the model;
* the used views split into two halves (alternate views), each refitted with the same model, and the
  difference in projection between the halves mapped after the best-fitting rotation.
"""

import html
import math
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from panocal.calibration.boards import Checkerboard
from panocal.calibration.compare import projection_difference
from panocal.calibration.report import half_split, parameter_rows, write_report
from panocal.calibration.result import CalibResult, ViewResult

from panocal.models import HyperbolicCamera, ParaboloidCamera, UnifiedCamera
from panocal.synth.boards import board_points_px, random_board_poses
from panocal.synth.camera import default_camera

SIZE = (1280, 1280)
BOARD = Checkerboard(9, 6, 0.06)
HYPERBOLA_ROWS = {"a", "b", "e", "b_over_a", "f"}


def _views(truth_models, poses, noise_px, rng, board=BOARD):
    """One used view per pose; view i seen through ``truth_models[i % len(truth_models)]``."""
    views = []
    for i, T in enumerate(poses):
        m = truth_models[i % len(truth_models)]
        q = board_points_px(m, board.object_points(), T, *SIZE)
        ok = np.all(np.isfinite(q), axis=1)
        res = rng.normal(0.0, noise_px, q.shape)
        views.append(ViewResult(file=f"view_{i:02d}.png", used=True, rms_px=noise_px, T_mirror_board=T,
                                corners_px=q[ok] + res[ok], ids=board.corner_ids[ok], residuals_px=res[ok],
                                inliers=np.ones(int(ok.sum()), bool), method="raw"))
    return views


def _result(model, views, **kw):
    return CalibResult(ok=True, message=kw.pop("message", "calibrated"), model=model, rms_px=0.2, views=views,
                       board=BOARD, image_size=SIZE,
                       scale=kw.pop("scale", "absolute, from the datasheet (b = 0.0125 m)"),
                       **kw)


def _page(result, tmp_path, name="rep"):
    return write_report(result, tmp_path / name).read_text()


def _section(page, heading):
    m = re.search(rf"<h2>{re.escape(heading)}</h2>(.*?)</section>", page, re.S)
    assert m, f"no section {heading!r}"
    return m.group(1)


def _rows(result):
    return {r[0]: r for r in parameter_rows(result)}


# ---------------------------------------------------------------------------------------------
# item 1: every family
# ---------------------------------------------------------------------------------------------
PARABOLOID = ParaboloidCamera(h=0.02, magnification=20000.0, cx=639.5, cy=640.0, rim_radius=0.028, hole_radius=80.0)


def test_paraboloid_metric_shows_h_and_magnification_and_no_hyperbola(tmp_path):
    # as the fitter gives them: gamma's sigma goes into h (the rim fixes h = R gamma / its image radius)
    res = _result(PARABOLOID, [], sigma={"h": 4e-5, "magnification": 0.0, "cx": 0.1, "cy": 0.1},
                  scale="absolute, from the datasheet (rim_radius = 0.028 m)", param_names=("gamma", "cx", "cy"),
                  covariance=np.diag([0.64, 0.01, 0.01]))
    rows = _rows(res)
    assert not HYPERBOLA_ROWS & set(rows)
    assert rows["h"][1] == pytest.approx(0.02) and rows["h"][3] == "m" and rows["h"][2] == pytest.approx(4e-5)
    assert "datasheet" in rows["h"][4] and "fitted" not in rows["h"][4]
    assert rows["magnification"][1] == pytest.approx(20000.0) and rows["magnification"][3] == "px/m"
    assert rows["gamma"][1] == pytest.approx(400.0) and rows["gamma"][4] == "fitted"
    assert rows["gamma"][2] == pytest.approx(0.8)  # from the covariance
    assert rows["xi"][1] == 1.0 and "paraboloid" in rows["xi"][4]
    assert rows["rim_radius"][3] == "m" and rows["rim_radius"][4] == "given (datasheet)"
    assert rows["rim_image_radius"][1] == pytest.approx(PARABOLOID.rim_image_radius)
    page = _page(res, tmp_path)
    params = _section(page, "Parameters")
    for name in ("h", "magnification", "gamma", "cx", "cy", "hole_radius"):
        assert f"<td>{name}</td>" in params
    assert "b/a" not in page and "<td>a</td>" not in page and "semi-axis" not in page
    assert "paraboloid" in _section(page, "Summary") and "telecentric" in page


def test_paraboloid_relative_says_so_for_every_length():
    rel = ParaboloidCamera(h=1.0, magnification=400.0, cx=639.5, cy=640.0, rim_radius=1.4, hole_radius=80.0)
    rows = _rows(_result(rel, [], sigma={"gamma": 0.8}, scale="relative: h = 1 (no datasheet value was given)"))
    assert "relative" in rows["h"][3] and "relative" in rows["rim_radius"][3]
    assert "relative" in rows["magnification"][3] and "px" in rows["magnification"][3]
    assert "given" not in rows["h"][4] and "given" not in rows["rim_radius"][4]
    assert not HYPERBOLA_ROWS & set(rows)


def test_unified_says_generic_central_and_has_no_mirror_numbers(tmp_path):
    uni = UnifiedCamera(xi=1.35, gamma=410.0, cx=641.0, cy=638.5, rim_radius=600.0, hole_radius=85.0,
                        distortion=(-0.05, 0.01, 1e-3, -5e-4))
    res = _result(uni, [], sigma={"xi": 0.01, "gamma": 1.2, "cx": 0.1, "cy": 0.1, "k1": 1e-3, "k2": 1e-3,
                                  "p1": 1e-4, "p2": 1e-4}, scale="no mirror: the unified model has no scale")
    rows = _rows(res)
    assert {"xi", "gamma", "cx", "cy", "k1", "k2", "p1", "p2"} <= set(rows)
    assert not (HYPERBOLA_ROWS | {"h", "magnification"}) & set(rows)
    assert rows["xi"][1] == pytest.approx(1.35) and rows["xi"][4] == "fitted"
    assert rows["rim_radius"][3] == "px" and rows["hole_radius"][3] == "px"
    page = _page(res, tmp_path)
    text = html.unescape(re.sub(r"<[^>]+>", " ", page))
    assert "generic central model" in text and "no mirror numbers" in text
    for word in ("b/a", "semi-axis", "b_over_a", "magnification"):
        assert word not in text
    assert "(b = 1)" not in text and "relative to b" not in text


def test_hyperbolic_keeps_its_mirror_numbers():
    rows = _rows(_result(default_camera(), [], sigma={"xi": 1e-3, "f": 0.5, "b_over_a": 1e-3}))
    assert HYPERBOLA_ROWS <= set(rows) and "h" not in rows and "magnification" not in rows


# ---------------------------------------------------------------------------------------------
# item 2: the model selection
# ---------------------------------------------------------------------------------------------
def _candidate(label, status, rms, cv, bic, n, sig=None, note=""):
    model, *terms = label.split(" + ")
    return {"model": model, "terms": terms, "label": label, "status": status, "rms_px": rms, "cv_rms_px": cv,
            "bic": bic, "n_params": n, "significance": sig or {}, "note": note}


SELECTION = {
    "criterion": "held-out rms (5-fold over views), then BIC",
    "folds": 5,
    "candidates": [
        _candidate("hyperbolic", "unphysical", 2.31, None, 5123.4, 4, note="xi ran to its limit 1"),
        _candidate("hyperbolic + tilt", "ok", 2.02, 2.11, 4890.0, 6, {"tilt_x": 1.4, "tilt_y": 0.6}),
        _candidate("hyperbolic + radial", "ok", 0.52, 0.55, 1203.9, 5, {"k1": 48.2, "k2": 3.1}),
        _candidate("hyperbolic + radial + tangential", "ok", 0.419, 0.447, 980.5, 7,
                   {"p1": 12.5, "p2": 7.7}),
        _candidate("paraboloid", "failed", None, None, None, 3, note="no initial pose"),
        _candidate("hyperbolic + radial + tangential + offset", "not tried", None, None, None, 10,
                   note="needs a datasheet size"),
    ],
    "chosen": "hyperbolic + radial + tangential",
    "reasons": ["the tangential terms lower the held-out rms from 0.55 to 0.447 px (p1 12.5 sigma)",
                "the tilt is not significant (1.4 sigma)"],
}


def test_selection_table_lists_every_candidate_and_marks_the_chosen(tmp_path):
    res = _result(default_camera(), [], selection=SELECTION)
    sec = _section(_page(res, tmp_path), "Model selection")
    assert html.escape(SELECTION["criterion"]) in sec and "5-fold" in sec
    rows = re.findall(r"<tr([^>]*)>(.*?)</tr>", sec, re.S)
    body = [(attrs, cells) for attrs, cells in rows if "<td" in cells]
    assert len(body) == len(SELECTION["candidates"])
    chosen = [cells for attrs, cells in body if 'class="chosen"' in attrs]
    assert len(chosen) == 1
    first = html.unescape(re.sub(r"<[^>]+>", "", re.search(r"<td[^>]*>(.*?)</td>", chosen[0], re.S).group(1)))
    assert first == "hyperbolic + radial + tangential (chosen)"
    for c, (_, cells) in zip(SELECTION["candidates"], body):
        tds = [html.unescape(re.sub(r"<[^>]+>", "", t)).strip()
               for t in re.findall(r"<td[^>]*>(.*?)</td>", cells, re.S)]
        assert tds[0].startswith(c["label"]) and tds[1] == c["status"]
        for value, cell in ((c["rms_px"], tds[2]), (c["cv_rms_px"], tds[3]), (c["bic"], tds[4])):
            if value is None:
                assert cell == "\N{EM DASH}"
            else:
                assert float(cell) == pytest.approx(value, rel=1e-3)
        assert int(tds[5]) == c["n_params"]
        for p, s in c["significance"].items():
            assert f"{p} {s:.1f}" in tds[6]
        assert c["note"] in tds[7]
    for r in SELECTION["reasons"]:
        assert f"<li>{html.escape(r)}</li>" in sec


def test_no_selection_says_the_flags_forced_the_model(tmp_path):
    sec = _section(_page(_result(default_camera(), []), tmp_path), "Model selection")
    assert "forced by the user's flags" in sec and "<table" not in sec


# ---------------------------------------------------------------------------------------------
# item 3: the two halves of the views
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def poses():
    return random_board_poses(default_camera(), BOARD, 16, rng=np.random.default_rng(8), image_size=SIZE,
                              distance=(0.3, 0.8))


def test_projection_difference_samples_every_pixel_of_a_relative_calibration():
    """Unit rays of a model at b = 1 lie inside its mirror; the comparison must still see them."""
    m = default_camera()
    rel = HyperbolicCamera(a=m.a / m.b, b=1.0, f=m.f, cx=m.cx, cy=m.cy, rim_radius=m.rim_radius / m.b,
                           hole_radius=m.hole_radius)
    s = projection_difference(rel, rel, SIZE).stats()
    assert s["n_unseen"] == 0 and s["n"] > 1000 and s["max_px"] < 1e-6


def test_halves_of_one_camera_agree_and_of_two_cameras_do_not(tmp_path, poses):
    cam = default_camera()
    same = _result(cam, _views([cam], poses, 0.2, np.random.default_rng(1)))
    split = half_split(same)
    assert split.reason is None, split.reason
    assert split.files == ([f"view_{i:02d}.png" for i in range(0, 16, 2)],
                           [f"view_{i:02d}.png" for i in range(1, 16, 2)])
    # 8 views of 0.2 px noise each: the halves agree to about a pixel over the whole mirror image
    assert split.median_px < 1.0 and split.p90_px < 1.5 and split.p90_px >= split.median_px
    # where the boards went the halves agree better than where they extrapolate
    assert 0 < split.near.sum() < split.near.size and split.median_near_px < split.median_px

    other = HyperbolicCamera(a=cam.a, b=cam.b, f=cam.f * 1.03, cx=cam.cx + 4.0, cy=cam.cy, rim_radius=cam.rim_radius,
                             hole_radius=cam.hole_radius)
    mixed = _result(cam, _views([cam, other], poses, 0.2, np.random.default_rng(1)))
    bad = half_split(mixed)
    assert bad.reason is None, bad.reason
    # the halves are the two cameras: their own difference, after the best rotation
    truth = projection_difference(cam, other, SIZE)
    assert bad.median_px > 5 * split.median_px
    assert bad.median_px == pytest.approx(float(np.median(truth.diff_px[np.isfinite(truth.diff_px)])), rel=0.25)

    page = _page(mixed, tmp_path)
    sec = _section(page, "Two halves of the views")
    assert 'src="halves.png"' in sec
    img = cv2.imread(str(tmp_path / "rep" / "halves.png"))
    assert img is not None and img.std() > 10
    assert f"{bad.median_px:.3g} px" in sec and f"{bad.p90_px:.3g} px" in sec
    assert f"where the boards went: median {bad.median_near_px:.3g} px" in sec
    assert "view_00.png" in sec and "view_01.png" in sec


def test_halves_against_the_calibrations_own_uncertainty(tmp_path, poses):
    """Fitted calibrations (with their covariance): halves of one camera differ by what the corners'
    noise explains; when every other view comes from a camera with a 1 % longer focal length and the
    principal point 1 px aside, the rms cannot tell (it stays at the noise), the halves can."""
    from panocal.calibration.fit import fit_calibration
    from panocal.calibration.halves import _detections

    cam = default_camera()
    other = HyperbolicCamera(a=cam.a, b=cam.b, f=cam.f * 1.01, cx=cam.cx + 1.0, cy=cam.cy,
                             rim_radius=cam.rim_radius, hole_radius=cam.hole_radius)
    noise = 0.3  # px per coordinate: an rms of 0.42 px
    same = fit_calibration(_detections(_views([cam], poses, noise, np.random.default_rng(1))), BOARD, SIZE)
    mixed = fit_calibration(_detections(_views([cam, other], poses, noise, np.random.default_rng(1))), BOARD, SIZE)
    assert same.ok and mixed.ok and mixed.rms_px < 1.05 * math.sqrt(2) * noise
    a, b = half_split(same), half_split(mixed)
    assert 0.3 < a.sigma_near_px < 1.5 and b.sigma_near_px == pytest.approx(a.sigma_near_px, rel=0.2)
    assert a.median_near_px < 2.0 * a.expected_px
    assert b.median_near_px > 2.0 * b.expected_px

    sec = _section(_page(mixed, tmp_path), "Two halves of the views")
    assert f"about {b.expected_px:.3g} px" in sec and "more than the noise explains" in sec


def test_halves_skipped_with_a_reason(tmp_path, poses):
    cam = default_camera()
    few = _result(cam, _views([cam], poses[:5], 0.2, np.random.default_rng(2)))
    split = half_split(few)
    assert split.reason and "5 views" in split.reason and "6" in split.reason
    sec = _section(_page(few, tmp_path, "few"), "Two halves of the views")
    assert html.escape(split.reason) in sec and "<img" not in sec

    views = _views([cam], poses[:8], 0.2, np.random.default_rng(3))
    for v in views[1::2]:  # the second half keeps 5 corners a view: too few to fit
        v.corners_px, v.ids = v.corners_px[:5], v.ids[:5]
    broken = _result(cam, views)
    split = half_split(broken)
    assert split.reason and "second half" in split.reason
    assert not (tmp_path / "broken" / "halves.png").exists()
    sec = _section(_page(broken, tmp_path, "broken"), "Two halves of the views")
    assert html.escape(split.reason) in sec

    failed = CalibResult(ok=False, message="no fit", views=views, image_size=SIZE, board=BOARD)
    assert "no fitted model" in half_split(failed).reason


# ---------------------------------------------------------------------------------------------
# through the command
# ---------------------------------------------------------------------------------------------
def test_calibrate_command_report_has_the_selection_and_the_halves(tmp_path):
    from panocal.synth.boards import render_board_set

    cam = default_camera(640, 640)
    board = Checkerboard(7, 5, 0.06)
    views = render_board_set(cam, board, 10, rng=np.random.default_rng(5), width=640, height=640,
                             distance=(0.3, 0.7), supersample=2)
    src = tmp_path / "imgs"
    src.mkdir()
    for i, v in enumerate(views):
        cv2.imwrite(str(src / f"v{i}.png"), v.image)
    exe = str(Path(sys.executable).parent / "panocal")
    proc = subprocess.run([exe, "calibrate", "--board", "checkerboard:7x5:0.06", str(src), "-o", "c.json",
                           "--report", "rep", "--distortion"], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "internal error" not in proc.stderr
    page = (tmp_path / "rep" / "index.html").read_text()
    assert "forced by the user" in _section(page, "Model selection")
    halves = _section(page, "Two halves of the views")
    assert 'src="halves.png"' in halves and (tmp_path / "rep" / "halves.png").is_file()
    median = float(re.search(r"median ([0-9.eE+-]+) px", halves).group(1))
    assert math.isfinite(median) and median < 2.0


def test_refits_keep_the_datasheet_shape_but_not_a_held_xi():
    """xi held at the distortion-free fit's value is each half's own to find; xi from the datasheet's
    b/a is the same for both halves."""
    from panocal.calibration.halves import _prior_of

    cam = default_camera()
    held = _result(cam, [], fixed={"xi": "held at 0.908, the value of the distortion-free fit: ...; give the "
                                         "datasheet's b/a (--mirror-ratio) to fix xi from the mirror instead"})
    assert _prior_of(held).b_over_a is None and _prior_of(held).b == pytest.approx(cam.b)
    given = _result(cam, [], fixed={"xi": "from the datasheet b/a = 0.833333 (xi = 0.908)"},
                    scale="relative: a, b, e are given relative to b = 1")
    assert _prior_of(given).b_over_a == pytest.approx(cam.b / cam.a) and _prior_of(given).b is None
