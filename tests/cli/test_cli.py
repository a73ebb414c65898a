"""The panocal command: the demo, info, and one-line errors."""

import json
import subprocess
import sys

import cv2
import numpy as np

from panocal.cli import main
from panocal.io import load_calibration, save_calibration
from panocal.synth.camera import default_camera


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "panocal.cli", *args], capture_output=True, text=True)


def test_demo_runs_the_whole_story(tmp_path):
    """Calibration, rig calibration and check, a captured session, reprocessing, and the page."""
    from panocal.session import SessionReader, verify_session
    from panocal.reconstruct.export import read_ply
    from panocal.rigs.layout import load_layout
    from panocal.synth.camera import default_camera
    from panocal.synth.scene import SyntheticRig

    out = tmp_path / "demo"
    res = run_cli("demo", "--out", str(out), "--sets", "2", "--executor", "inline")
    assert res.returncode == 0, res.stderr
    assert "rig check passed" in res.stdout and "index.html" in res.stdout
    page = (out / "index.html").read_text()
    for section in ("1. Camera calibration", "2. Rig calibration", "3. Rig check", "4. Capture", "5. Reprocessing"):
        assert section in page
    # the calibrations came from the board images, not from the truth: close to it, not equal
    rig = SyntheticRig.from_layout(load_layout("vertical-square"), default_camera(640, 640))
    for i, name in enumerate("abcd"):
        cal = load_calibration(out / "calib" / f"{name}.json")
        assert cal.camera_name == name and 0 < abs(cal.model.f / rig.models[i].f - 1) < 0.01
        assert np.linalg.norm(np.array(cal.T_rig_cam)[:3, 3] - rig.T_rig_cam[i][:3, 3]) < 0.005
        assert len(list((out / "boards" / name).glob("*.png"))) == 12
    # a session in the capture format, holding the calibrations, that verifies
    r = SessionReader(out / "session")
    assert len(r) == 2 and set(r.calibrations) == set("abcd") and verify_session(out / "session").ok
    # reprocessed: a point cloud per set, measured against the truth, and a session report
    sets = sorted((out / "reprocessed" / "session" / "sets").iterdir())
    assert len(sets) == 2
    for d in sets:
        cloud = read_ply(d / "points.ply")
        summary = json.loads((d / "summary.json").read_text())
        assert len(cloud) > 300 and np.all(cloud["views"] >= 3)
        assert summary["median_error_m"] < 0.06
        assert len(list((d / "panoramas").glob("*.png"))) == 4
    assert (out / "reprocessed" / "session" / "report.html").exists()
    img = cv2.imread(str(out / "images" / "a.png"))
    assert img.shape == (640, 640, 3) and img.std() > 10


def test_info_prints_parameters_and_unified_values(tmp_path):
    path = save_calibration(tmp_path / "c.json", default_camera())
    res = run_cli("info", str(path))
    assert res.returncode == 0, res.stderr
    assert "hyperbolic" in res.stdout and "xi" in res.stdout and "0.908" in res.stdout


def test_errors_are_one_line_and_debug_shows_the_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "panocal.calibration", "version": 99}')
    assert main(["info", str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.strip() == f"panocal: {bad}: calibration format version 99 is newer than this panocal (it reads version 1)"
    assert main(["--debug", "info", str(bad)]) == 1
    assert "Traceback" in capsys.readouterr().err


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "demo" in capsys.readouterr().out
