"""`panocal capture --driver synthetic --motion loop|corridor --sets N`: a walking synthetic rig
recorded like any other take, one set per pose, with every set's true pose in the session."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from panocal.cli import main
from panocal.rigs.layout import load_layout
from panocal.session import SessionReader
from panocal.session.truth import moving_truth
from panocal.synth.motion import make_moving_world

PANOCAL = str(Path(sys.executable).parent / "panocal")


def test_a_moving_take_records_every_set_at_its_pose_with_its_truth(tmp_path):
    p = subprocess.run([PANOCAL, "capture", "--rig", "vertical-square", "--driver", "synthetic", "--motion", "loop",
                        "--sets", "4", "--size", "256", "-o", "OUT"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr
    assert "complete; 4 sets (0 incomplete)" in p.stderr
    r = SessionReader(tmp_path / "OUT")
    assert len(r) == 4 and r.manifest["status"] == "complete"
    truth = moving_truth(r.manifest)
    assert truth["motion"] == "loop" and sorted(truth["T_world_rig"]) == [0, 1, 2, 3]
    world = make_moving_world("loop", n_sets=4, size=(256, 256), seed=0, layout=load_layout("vertical-square"))
    for k in range(4):
        s = r.read_set(k)
        assert s.complete and all(f.sequence == k for f in s.frames.values())  # set k is pose k's frames
        np.testing.assert_array_equal(truth["T_world_rig"][k], world.T_world_rig[k])
    s = r.read_set(2)
    np.testing.assert_array_equal(s.frames["c"].image, world.images(2)["c"][..., ::-1])  # stored as BGR


@pytest.mark.parametrize("args, message", [
    (["--duration", "3"], "--motion: give the path's length in sets with --sets N"),
    (["--sets", "1"], "--sets: a --motion path has 2 to 100000 sets, got 1"),
    (["--sets", "4", "--trigger", "fake"], "--motion: a moving synthetic rig is triggered by its own"),
    (["--sets", "4", "--size", "8"], "--size: the synthetic images are 32 to 4096 px, got 8"),
])
def test_motion_arguments_are_checked_in_one_line(tmp_path, capsys, args, message):
    assert main(["capture", "--rig", "vertical-square", "--driver", "synthetic", "--motion", "loop", *args,
                 "-o", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("panocal: ") and message in err and "\n" not in err, err
    assert not (tmp_path / "x").exists()


def test_motion_with_a_real_driver_is_one_line_from_the_console_script(tmp_path):
    p = subprocess.run([PANOCAL, "capture", "--rig", "vertical-square", "--driver", "uvc", "--motion", "corridor",
                        "--sets", "4", "-o", "x"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert p.returncode == 1
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("panocal: --motion: only the synthetic driver"), p.stderr
    assert "internal error" not in p.stderr and "Traceback" not in p.stderr


def test_a_moving_take_carries_its_cameras_exact_calibrations(tmp_path, capsys):
    """So that the take can be reprocessed and mapped as it is (a 2-set corridor at 64 px)."""
    from panocal.io import load_calibration

    assert main(["capture", "--rig", "vertical-square", "--driver", "synthetic", "--motion", "corridor",
                 "--sets", "2", "--size", "64", "-o", str(tmp_path / "walk")]) == 0
    assert "rig check" in capsys.readouterr().err
    r = SessionReader(tmp_path / "walk")
    assert sorted(r.calibrations) == ["a", "b", "c", "d"]
    world = make_moving_world("corridor", n_sets=2, size=(64, 64), seed=0, layout=load_layout("vertical-square"))
    for i, name in enumerate(world.rig.names):
        cal = load_calibration(tmp_path / "walk" / "calib" / f"{name}.json")
        np.testing.assert_array_equal(cal.T_rig_cam, world.rig.T_rig_cam[i])
        assert cal.image_size == (64, 64) and cal.model == world.rig.models[i]
