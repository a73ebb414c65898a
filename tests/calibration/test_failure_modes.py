"""The default calibration (model selection, no model flags) on the synthetic failure-mode sets and on real images.

Issue 15's targets: on every synthetic set the default succeeds, reaches the noise floor (the true
model's RMS on the same corners), and its back-projected rays are within 1.2 times the angular
error of the best explicit model (the true family and terms forced); on ../shared/data its RMS is
no worse than cv2.omnidir's on the same corners. The fit-level tests use the sets' corner
detections (fast); one rendered set goes through the installed ``panocal calibrate`` command.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from panocal.calibration.boards import Checkerboard
from panocal.calibration.fit import FitOptions, fit_calibration
from panocal.calibration.result import Detection
from panocal.calibration.select import select_model
from panocal.io import load_calibration, save_calibration
from panocal.synth.failure_sets import FAILURE_SETS, make_set, ray_error_mrad

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "opencv_omnidir_catadioptric"
SEED = 1
N_VIEWS = 14


@pytest.fixture(scope="module")
def fits():
    """name -> (set, default result, best explicit result, its ray error in mrad), once per set.

    The best explicit model is the true family with the true terms forced; where that cannot be
    fitted without a datasheet value the user lacks (the hyperbola's xi with free lens distortion),
    the best of it and the set's ``alternatives`` (the unified model with the same distortion terms)."""
    cache = {}

    def get(name):
        if name not in cache:
            s = make_set(name, seed=SEED, n_views=N_VIEWS)
            auto = select_model(s.detections, s.board, s.image_size, prior=s.prior)
            explicit = [fit_calibration(s.detections, s.board, s.image_size, prior=s.prior, options=FitOptions(**o))
                        for o in (s.explicit, *s.alternatives)]
            scored = [(ray_error_mrad(r.model, s.model, s.image_size), k, r) for k, r in enumerate(explicit) if r.ok]
            assert scored, [r.message for r in explicit]
            e_best, _, best = min(scored)
            cache[name] = (s, auto, best, e_best)
        return cache[name]

    return get


@pytest.mark.parametrize("name", list(FAILURE_SETS))
def test_default_reaches_the_noise_floor_and_the_best_explicit_rays(fits, name):
    s, auto, best, e_best = fits(name)
    assert auto.ok, auto.message
    sel = auto.selection
    assert sel is not None and sel["chosen"] in [c["label"] for c in sel["candidates"]]
    assert all(v.used for v in auto.views), [v.reason for v in auto.views if not v.used]
    # the noise floor: what the true model itself leaves on these corners
    floor = s.true_rms_px
    assert auto.rms_px == pytest.approx(floor, rel=0.10), (sel["chosen"], auto.rms_px, floor)
    e_auto = ray_error_mrad(auto.model, s.model, s.image_size)
    assert e_auto <= 1.2 * e_best, (sel["chosen"], e_auto, best.message)


def test_default_on_a_paraboloid_says_so_and_reports_no_hyperbola(fits, tmp_path):
    s, auto, _, _ = fits("paraboloid-telecentric")
    # the hyperbola's xi runs to 1 here (f 300,000 px, b/a 18.79): the calibrator moves to a family that fits
    assert auto.model.name in ("paraboloid", "unified"), auto.selection["chosen"]
    assert auto.selection["reasons"]
    path = save_calibration(tmp_path / "c.json", auto.to_calibration())
    doc = json.loads(path.read_text())
    assert doc["metadata"]["model_selection"]["chosen"] == auto.selection["chosen"]
    assert "NaN" not in path.read_text() and "Infinity" not in path.read_text()


def _real_corners():
    path = SHARED / "opencv_corners_ours.npz"
    if not path.exists():
        pytest.skip(f"real data not found at {path} (../shared/data is not in this checkout)")
    z = np.load(path, allow_pickle=False)
    cols, rows = (int(v) for v in z["pattern"])
    board = Checkerboard(cols, rows, float(z["square_mm"]) / 1000.0)
    dets = [Detection(file=str(n), found=True, corners_px=z["image_points"][i].reshape(-1, 2),
                      ids=np.arange(cols * rows), method="opencv") for i, n in enumerate(z["names"])]
    return board, dets


def _omnidir_rms(board, dets, size):
    """cv2.omnidir.calibrate as its users run it (xi and distortion free), and its RMS (px) over
    the views it used, recomputed with panocal's definition (sqrt of the mean squared distance)."""
    obj = [board.object_points()[d.ids].reshape(-1, 1, 3).astype(np.float64) for d in dets]
    img = [d.corners_px.reshape(-1, 1, 2).astype(np.float64) for d in dets]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-8)
    rms, K, xi, D, rvecs, tvecs, idx = cv2.omnidir.calibrate(obj, img, size, None, None, None, 0, crit)
    r = []
    for j, i in enumerate(np.ravel(idx)):
        q, _ = cv2.omnidir.projectPoints(obj[i], rvecs[j], tvecs[j], K, float(np.ravel(xi)[0]), D)
        r.append(q.reshape(-1, 2) - img[i].reshape(-1, 2))
    r = np.concatenate(r)
    ours = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
    assert ours == pytest.approx(rms, rel=1e-3)  # the two definitions agree
    return ours, len(np.ravel(idx))


def test_default_on_real_images_is_no_worse_than_omnidir():
    board, dets = _real_corners()
    size = (1280, 960)
    rms_cv, n_cv = _omnidir_rms(board, dets, size)
    auto = select_model(dets, board, size)
    assert auto.ok, auto.message
    assert auto.rms_px <= rms_cv, (auto.selection["chosen"], auto.rms_px, rms_cv)
    assert len(auto.used_views) >= n_cv - 1


def test_calibrate_command_without_model_flags_succeeds_on_rendered_paraboloid(tmp_path):
    s = make_set("paraboloid-telecentric", seed=SEED, n_views=12, width=640, height=640, render=True)
    folder = tmp_path / "images"
    s.write_images(folder)
    exe = str(Path(sys.executable).parent / "panocal")
    proc = subprocess.run([exe, "calibrate", "--board", "checkerboard:9x6:0.06", "images", "-o", "c.json"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "internal error" not in proc.stderr
    doc = json.loads((tmp_path / "c.json").read_text())
    text = json.dumps(doc)
    assert "paraboloid" in text or "unified" in text
    assert "model_selection" in text
    cal = load_calibration(tmp_path / "c.json")
    assert cal.rms_px < 1.0
    assert ray_error_mrad(cal.model, s.model, s.image_size) < 10.0


def _check_targets(s, dets, auto, floor):
    """Issue 15's targets for a default fit ``auto`` of detections ``dets`` of set ``s``."""
    assert auto.ok, auto.message
    assert auto.rms_px == pytest.approx(floor, rel=0.10), (auto.selection["chosen"], auto.rms_px, floor)
    explicit = [fit_calibration(dets, s.board, s.image_size, prior=s.prior, options=FitOptions(**o))
                for o in (s.explicit, *s.alternatives)]
    e_best = min(ray_error_mrad(r.model, s.model, s.image_size) for r in explicit if r.ok)
    e_auto = ray_error_mrad(auto.model, s.model, s.image_size)
    assert e_auto <= 1.2 * e_best, (auto.selection["chosen"], e_auto, e_best)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 2, 3])
@pytest.mark.parametrize("name", list(FAILURE_SETS))
def test_default_targets_hold_for_other_seeds(name, seed):
    s = make_set(name, seed=seed, n_views=N_VIEWS)
    auto = select_model(s.detections, s.board, s.image_size, prior=s.prior)
    _check_targets(s, s.detections, auto, s.true_rms_px)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["jpeg-lowcontrast-vignetting", "rim-cut", "wide-angle", "offset-focus"])
def test_default_pipeline_reaches_the_targets_on_rendered_images(name):
    """Detection included: the default calibrate_images on the rendered set, against the truth on
    the corners it detected (the floor: the detected corners against the true model's pixels)."""
    from panocal.calibration.calibrate import calibrate_images
    from panocal.geometry.poses import transform

    s = make_set(name, seed=SEED, n_views=12, width=640, height=640, render=True)
    auto = calibrate_images(s.images, s.board, prior=s.prior)
    assert auto.ok, auto.message
    index = {d.file: k for k, d in enumerate(s.detections)}
    used = [v for v in auto.views if v.used]
    assert len(used) >= 9
    dets, resid = [], []
    n_obj = len(s.board.object_points())
    for v in used:
        k = index[v.file]
        q_true = s.model.project(transform(s.poses[k], s.board.object_points()[v.ids]))
        if isinstance(s.board, Checkerboard):  # a checkerboard is the same turned half a turn: ids up to that
            q_turned = s.model.project(transform(s.poses[k], s.board.object_points()[n_obj - 1 - v.ids]))
            if np.nanmedian(np.linalg.norm(q_turned - v.corners_px, axis=1)) < \
                    np.nanmedian(np.linalg.norm(q_true - v.corners_px, axis=1)):
                q_true = q_turned
        keep = v.inliers if len(v.inliers) == len(v.ids) else np.ones(len(v.ids), bool)
        dets.append(Detection(file=v.file, found=True, corners_px=v.corners_px[keep], ids=v.ids[keep], method=v.method))
        resid.append(v.corners_px[keep] - q_true[keep])
    r = np.concatenate(resid)
    floor = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
    _check_targets(s, dets, auto, floor)
