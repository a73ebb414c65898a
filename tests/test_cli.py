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


def test_demo_writes_images_calibrations_panoramas_and_a_page(tmp_path):
    out = tmp_path / "demo"
    res = run_cli("demo", "--out", str(out), "--size", "320", "--points", "100")
    assert res.returncode == 0, res.stderr
    assert str(out) in res.stdout and "index.html" in res.stdout
    assert "rig check passed" in res.stdout and "reconstructed" in res.stdout
    from panocal.reconstruct.export import read_ply

    cloud = read_ply(out / "points.ply")
    assert len(cloud) > 50 and np.all(cloud["views"] >= 3) and "Reconstruction" in (out / "index.html").read_text()
    page = (out / "index.html").read_text()
    for name in "abcd":
        img = cv2.imread(str(out / "images" / f"{name}.png"))
        assert img.shape == (320, 320, 3) and img.std() > 10
        assert f"images/{name}.png" in page and f"panoramas/{name}_equirect.png" in page
        assert load_calibration(out / "calib" / f"{name}.json").camera_name == name
        assert cv2.imread(str(out / "panoramas" / f"{name}_equirect.png")) is not None
    truth = json.loads((out / "ground_truth.json").read_text())
    assert len(truth["points_rig_m"]) == 100
    # the ground-truth pixel of a point is where the demo's calibration projects it
    calib = load_calibration(out / "calib" / "a.json")
    T = np.array(truth["T_rig_cam"]["a"])
    p = np.array(truth["points_rig_m"])
    q = np.array([[np.nan, np.nan] if v[0] is None else v for v in truth["pixels"]["a"]], float)
    q_model = calib.model.project((p - T[:3, 3]) @ T[:3, :3])
    seen = np.isfinite(q[:, 0])
    assert seen.sum() > 30 and np.abs(q_model[seen] - q[seen]).max() < 1e-9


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
