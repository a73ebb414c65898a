"""Duplicate views must not inflate the confidence of a calibration (issue 13, item 12).

100 copies of 12 board images gave f +-0.42 px against +-0.69 px for the 12: ``calibrate`` now
drops identical images and near-duplicate views (the wizard's rule), uses one of each, and says how
many it dropped.
"""

import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from panocal.calibration.boards import Checkerboard
from panocal.calibration.calibrate import calibrate_images
from panocal.synth.boards import render_board_set
from panocal.synth.camera import default_camera

PANOCAL = str(Path(sys.executable).parent / "panocal")
SIZE = 800
BOARD = Checkerboard(9, 6, 0.06)
N = 12


@pytest.fixture(scope="module")
def originals():
    cam = default_camera(SIZE, SIZE)
    views = render_board_set(cam, BOARD, N, rng=np.random.default_rng(21), width=SIZE, height=SIZE,
                             distance=(0.3, 0.8))
    return {f"view{i:02d}.png": v.image for i, v in enumerate(views)}


@pytest.fixture(scope="module")
def alone(originals):
    res = calibrate_images(originals, BOARD)
    assert res.ok, res.message
    return res


def _noisy(img: np.ndarray, seed: int) -> np.ndarray:
    """The same view again, as a second exposure: +-2 grey levels of noise."""
    noise = np.random.default_rng(seed).integers(-2, 3, img.shape)
    return np.clip(img.astype(int) + noise, 0, 255).astype(img.dtype)


def test_copies_give_the_same_f_and_sigma_as_the_originals_alone(originals, alone):
    images = dict(originals)
    for k in range(3):  # identical copies
        images.update({f"copy{k}_{n}": img for n, img in originals.items()})
    images.update({f"again_{n}": _noisy(img, i) for i, (n, img) in enumerate(originals.items())})  # near copies
    res = calibrate_images(images, BOARD)
    assert res.ok, res.message
    assert alone.n_duplicates == 0
    assert res.n_duplicates == 4 * N
    assert f"{4 * N} duplicate view(s) dropped" in res.message
    assert sum(v.used for v in res.views) == sum(v.used for v in alone.views)
    for v in res.views:
        if not v.file.startswith("view"):
            assert not v.used and v.reason.startswith("duplicate of view"), (v.file, v.reason)
            assert v.file.endswith(v.reason.split()[2])
    assert res.model.f == pytest.approx(alone.model.f, rel=1e-4)
    assert res.model.cx == pytest.approx(alone.model.cx, abs=0.02)
    for name in ("f", "cx", "cy", "b_over_a"):
        assert res.sigma[name] == pytest.approx(alone.sigma[name], rel=0.02), name


def test_cli_says_how_many_duplicates_it_dropped(originals, tmp_path):
    src = tmp_path / "imgs"
    src.mkdir()
    for n, img in list(originals.items())[:10]:
        cv2.imwrite(str(src / n), img)
        cv2.imwrite(str(src / n.replace(".png", "_copy.png")), img)  # the same file twice (sorted after it)
    res = subprocess.run([PANOCAL, "calibrate", "--board", "checkerboard:9x6:0.06", "imgs", "-o", "c.json"],
                         capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert res.returncode == 0, res.stderr
    out = res.stdout + res.stderr
    assert "Traceback" not in out
    assert re.search(r"\b10 duplicate view\(s\) dropped", out), out
    assert "not used: " not in res.stderr  # no line per duplicate
    d = json.loads((tmp_path / "c.json").read_text())
    assert d["metadata"]["duplicate_views_dropped"] == 10
    dups = [v for v in d["views"] if v.get("reason", "").startswith("duplicate of")]
    assert len(dups) == 10 and all(not v["used"] and "_copy" in v["file"] for v in dups)


def test_the_wizard_and_calibrate_use_one_rule():
    from panocal.calibration import duplicates
    from panocal.wizard import coverage

    assert coverage.corner_distance is duplicates.corner_distance
    assert coverage.AutoCaptureRules().duplicate_threshold_px((800, 600)) == duplicates.duplicate_threshold_px(
        (800, 600)) == 12.0
    # calibrate drops repeats of a pose only: a tenth of the wizard's distance
    assert duplicates.duplicate_threshold_px((800, 600), fraction=duplicates.REPEAT_FRACTION) == 1.5


def test_calibrate_keeps_a_near_view_the_wizard_would_refuse(originals):
    """Random sweep camera 1007: a view 10.4 px from another in a 608 px image was dropped as a
    duplicate (2 % of the side), one view fewer than OpenCV's pipeline used. A pose 1.7 % of the
    side away is another view; only a repeat of the pose is dropped."""
    name, img = next(iter(originals.items()))
    h, w = img.shape[:2]
    shift = 0.017 * min(w, h)  # px: inside the wizard's 2 %, far outside a repeat
    M = np.float32([[1, 0, shift], [0, 1, 0]])
    moved = cv2.warpAffine(img, M, (w, h), borderMode=cv2.BORDER_REPLICATE)
    images = dict(originals) | {"moved.png": moved}
    res = calibrate_images(images, BOARD)
    assert res.ok, res.message
    v = next(v for v in res.views if v.file == "moved.png")
    assert v.used, v.reason
    assert res.n_duplicates == 0


def test_find_duplicates_keeps_the_first_of_each_group_and_allows_the_half_turn():
    from panocal.calibration.duplicates import find_duplicates
    from panocal.calibration.result import Detection

    P = BOARD.object_points()[:, :2] * 1000 + 100.0  # (54, 2) px
    ids = np.arange(len(P))
    dets = [Detection("a", True, P, ids), Detection("b", True, P + 0.5, ids),  # b repeats a
            Detection("c", True, P + 40.0, ids),  # elsewhere
            Detection("d", True, P[::-1] + 0.2, ids),  # a, turned by half (checkerboard ids)
            Detection("e", False), Detection("f", True, P[:3], ids[:3])]  # not found; too few corners
    dup = find_duplicates(dets, 5.0, n_corners=len(P))
    assert sorted(dup) == [1, 3] and dup[1][0] == 0 and dup[3][0] == 0
    assert dup[1][1] == pytest.approx(0.5 * np.sqrt(2))
    assert sorted(find_duplicates(dets, 5.0)) == [1]  # ChArUco ids: no half turn
