"""The calibration pipeline end to end: rendered images in, a calibration file out; bad input."""

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import cv2

import numpy as np
import pytest

from panocal.testing import SHARED
from panocal.calibration.boards import Checkerboard
from panocal.calibration.calibrate import CalibrationError, calibrate_images, read_images
from panocal.calibration.select import select_model
from panocal.calibration.fit import FitOptions, fit_calibration
from panocal.calibration.result import Detection
from panocal.io import load_calibration
from panocal.synth.boards import render_board_set
from panocal.synth.camera import default_camera

REAL = SHARED / "data" / "opencv_omnidir_catadioptric"
SIZE = 800
BOARD = Checkerboard(9, 6, 0.06)


@pytest.fixture(scope="module")
def rendered():
    cam = default_camera(SIZE, SIZE)
    views = render_board_set(cam, BOARD, 14, rng=np.random.default_rng(21), width=SIZE, height=SIZE,
                             distance=(0.3, 0.8))
    return cam, {f"view{i:02d}.png": v.image for i, v in enumerate(views)}


def test_rendered_images_give_the_camera_back(rendered):
    cam, images = rendered
    res = calibrate_images(images, BOARD)
    assert res.ok, res.message
    assert sum(v.used for v in res.views) >= 13
    assert abs(res.model.f / cam.f - 1) < 0.01
    assert abs((res.model.b / res.model.a) / (cam.b / cam.a) - 1) < 0.01
    assert math.hypot(res.model.cx - cam.cx, res.model.cy - cam.cy) < 1.5
    assert res.rms_px < 0.5
    # the mirror's image limits come from the rim and hole circles
    assert res.model.hole_radius == pytest.approx(cam.hole_radius, abs=4)
    assert res.model.rim_image_radius == pytest.approx(cam.rim_image_radius, abs=4)


def write_images(images, folder, n):
    """The first ``n`` images as PNG files in ``folder`` (created)."""
    folder.mkdir()
    for name, img in list(images.items())[:n]:
        cv2.imwrite(str(folder / name), img)
    return folder


def test_cli_writes_calibration_report_and_exports_and_skips_corrupt_files(rendered, tmp_path):
    cam, images = rendered
    src = write_images(images, tmp_path / "imgs", 10)
    (src / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    out = tmp_path / "calib.json"
    res = subprocess.run([sys.executable, "-m", "panocal.cli", "calibrate", "--board", "checkerboard:9x6:0.06",
                          str(src), "-o", str(out), "--report", str(tmp_path / "report"), "--mirror-b", "0.0125",
                          "--export-opencv", str(tmp_path / "omnidir.yaml"), "--export-colmap",
                          str(tmp_path / "colmap")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "corrupt.png: cannot read image" in res.stderr and "Traceback" not in res.stderr
    calib = load_calibration(out)
    assert calib.model.b == pytest.approx(0.0125) and abs(calib.model.a / cam.a - 1) < 0.02
    d = json.loads(out.read_text())
    assert {"a", "b", "e"} <= set(d["mirror"]) and {"f", "cx", "cy"} <= set(d["camera"])
    assert {"f", "cx", "cy", "xi", "b_over_a"} <= set(d["sigma"]) and d["rms_px"] < 0.5
    assert len(d["views"]) == 10 and all("rms_px" in v or "reason" in v for v in d["views"])
    assert (tmp_path / "report" / "index.html").exists() and (tmp_path / "report" / "coverage.png").exists()
    fs = cv2.FileStorage(str(tmp_path / "omnidir.yaml"), cv2.FILE_STORAGE_READ)
    assert fs.getNode("K").mat().shape == (3, 3)
    assert (tmp_path / "colmap" / "cameras.txt").exists()


def test_model_flags_force_the_model_and_no_flags_record_the_choice(rendered, tmp_path):
    cam, images = rendered
    write_images(images, tmp_path / "imgs", 8)
    exe = str(Path(sys.executable).parent / "panocal")
    run = lambda *flags, out: subprocess.run([exe, "calibrate", "--board", "checkerboard:9x6:0.06", "imgs",  # noqa: E731
                                              "-o", out, *flags], cwd=tmp_path, capture_output=True, text=True)
    forced = run("--model", "unified", "--distortion", out="forced.json")
    assert forced.returncode == 0, forced.stderr
    d = json.loads((tmp_path / "forced.json").read_text())
    assert d["model"] == "unified" and "model_selection" not in d.get("metadata", {})
    assert not {"a", "b", "e", "h"} & set(d.get("mirror", {}))
    auto = run(out="auto.json")
    assert auto.returncode == 0, auto.stderr
    d = json.loads((tmp_path / "auto.json").read_text())
    sel = d["metadata"]["model_selection"]
    assert d["model"] == "hyperbolic" and sel["chosen"] == "hyperbolic"
    assert [c["label"] for c in sel["candidates"]][:3] == ["hyperbolic", "hyperbolic + tilt", "hyperbolic + radial"]
    bad = run("--model", "paraboloid", "--tilt", out="bad.json")
    assert bad.returncode == 1 and bad.stderr.count("\n") == 1 and "hyperbolic model" in bad.stderr
    assert not (tmp_path / "bad.json").exists()


def test_no_board_anywhere_names_the_files_and_why():
    blank = {"blank0.png": np.full((SIZE, SIZE), 40, np.uint8), "noise1.png":
             np.random.default_rng(0).integers(0, 255, (SIZE, SIZE), dtype=np.uint8)}
    with pytest.raises(CalibrationError, match=r"no board found in any of the 2 images \((blank0|noise1).png: .*"
                                               r"(blank0|noise1).png: "):
        calibrate_images(blank, BOARD)


def test_no_board_in_many_images_is_one_bounded_line(rendered):
    """25 images with no board used to give a line of every image's reason (6,900 characters on sweep
    camera 10003); the images are grouped by their reason, its numbers aside, the commonest first."""
    _, images = rendered
    wrong = {f"v{i:02d}.png": images[sorted(images)[i % len(images)]] for i in range(6)}
    blank = {f"blank{i}.png": np.full((SIZE, SIZE), 40 + i, np.uint8) for i in range(4)}
    with pytest.raises(CalibrationError) as exc:
        calibrate_images(wrong | blank, Checkerboard(7, 5, 0.06), drop_duplicates=False)
    msg = str(exc.value)
    assert "\n" not in msg and len(msg) < 1200, msg
    assert msg.startswith("no board found in any of the 10 images (")
    # the commonest kind first, counted, with its first image and what it showed
    assert re.search(r"\(6 images like v00.png: .*board given is 7x5", msg), msg
    assert "4 images like blank0.png: " in msg and "blank1.png" not in msg, msg


def test_wrong_board_size_says_what_was_seen(rendered):
    _, images = rendered
    subset = dict(list(images.items())[:4])
    with pytest.raises(CalibrationError, match="9x6"):
        calibrate_images(subset, Checkerboard(7, 5, 0.06))


def test_too_few_views_says_so(rendered):
    _, images = rendered
    res = calibrate_images(dict(list(images.items())[:2]), BOARD)
    assert not res.ok and "at least 3 are needed" in res.message


def test_unreadable_files_are_warned_about_by_name(tmp_path):
    (tmp_path / "a.png").write_bytes(b"not an image")
    warnings = []
    assert read_images([tmp_path / "a.png", tmp_path / "missing.png"], warn=warnings.append) == {}
    assert "a.png: cannot read image" in warnings[0] and "missing.png: no such file" in warnings[1]


def test_mixed_image_sizes_are_refused(rendered):
    _, images = rendered
    mixed = dict(list(images.items())[:2])
    mixed["small.png"] = np.zeros((100, 100), np.uint8)
    with pytest.raises(CalibrationError, match="different sizes"):
        calibrate_images(mixed, BOARD)


@pytest.mark.skipif(not REAL.exists(), reason="shared real data not found (../shared/data)")
def test_real_images_rms_no_worse_than_omnidir_on_the_same_corners():
    z = np.load(REAL / "opencv_corners_ours.npz", allow_pickle=False)
    cols, rows = (int(v) for v in z["pattern"])
    board = Checkerboard(cols, rows, float(z["square_mm"]) / 1000)
    dets = [Detection(file=str(n), found=True, corners_px=z["image_points"][i].reshape(-1, 2),
                      ids=np.arange(cols * rows)) for i, n in enumerate(z["names"])]
    obj = [board.object_points().reshape(-1, 1, 3)] * len(dets)
    img = [d.corners_px.reshape(-1, 1, 2) for d in dets]
    rms_cv, *_ = cv2.omnidir.calibrate(obj, img, (1280, 960), None, None, None, 0,
                                       (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 300, 1e-10))
    # forced to a hyperbola, the fit runs xi to 1 (f and b/a to infinity): it fails rather than print them
    forced = fit_calibration(dets, board, (1280, 960), options=FitOptions(distortion=True, tangential=True))
    assert not forced.ok and "describe no mirror" in forced.message and "b/a =" not in forced.message
    res = select_model(dets, board, (1280, 960))
    assert res.ok, res.message
    # omnidir's rms is per corner coordinate pair too: sqrt(mean |r|^2)
    assert res.rms_px <= rms_cv, (res.rms_px, rms_cv)
    assert res.model.name in ("paraboloid", "unified") and res.selection["chosen"].endswith("tangential")


def test_poor_coverage_says_what_to_capture_next():
    from panocal.calibration.calibrate import _check_coverage
    from panocal.synth.boards import board_points_px, random_board_poses

    cam = default_camera()
    rng = np.random.default_rng(4)
    T = random_board_poses(cam, BOARD, 80, rng=rng, image_size=(1280, 1280), distance=(0.3, 0.8))
    P = BOARD.object_points()
    dets = []
    for i, Ti in enumerate(T):
        q = board_points_px(cam, P, Ti, 1280, 1280)
        az = math.degrees(math.atan2(q[:, 1].mean() - cam.cy, q[:, 0].mean() - cam.cx))
        if 0 <= az < 50:  # every board in one sector of the mirror
            dets.append(Detection(file=f"v{i}", found=True, corners_px=q + rng.normal(scale=0.2, size=q.shape),
                                  ids=np.arange(len(P))))
    assert len(dets) >= 4

    class Circle:
        cx, cy, rim_radius_px, hole_radius_px, ok = cam.cx, cam.cy, cam.rim_image_radius, cam.hole_radius, True

    res = fit_calibration(dets, BOARD, (1280, 1280), circle=Circle())
    checked = _check_coverage(res, 0.5)
    # a calibration all the same (cv2.omnidir gives one too): it holds where the boards went, and the
    # warning says so and what to capture next
    assert checked.ok and checked.model is res.model
    (line,) = checked.warnings
    assert "poor coverage" in line and "capture next: no corners between azimuth" in line and "\n" not in line
    assert checked.to_calibration().metadata["warnings"] == [line]
