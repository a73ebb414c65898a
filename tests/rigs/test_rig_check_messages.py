"""The rig check's messages when calibrations are missing or belong to another layout (issue 14 item 8)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from panocal.errors import RigCheckError
from panocal.io import Calibration, save_calibration
from panocal.rigs.check import check_rig_files
from panocal.rigs.layout import load_layout
from panocal.synth.scene import SyntheticRig

PANOCAL = str(Path(sys.executable).parent / "panocal")


def _rig_files(tmp_path, names="abcd", layout="vertical-square"):
    rig = SyntheticRig.vertical_square()
    out = []
    for n, T, m in zip(rig.names, rig.T_rig_cam, rig.models):
        if n in names:
            out.append(save_calibration(tmp_path / f"{n}.json",
                                        Calibration(m, camera_name=n, T_rig_cam=T, rig={"layout": layout,
                                                                                         "reference": "a"})))
    return out


def _run(tmp_path, *args):
    return subprocess.run([PANOCAL, *map(str, args)], capture_output=True, text=True, cwd=tmp_path, timeout=120,
                          env={k: v for k, v in __import__("os").environ.items() if k != "COLUMNS"} | {"NO_COLOR": "1"})


def test_a_camera_without_a_file_is_said_to_have_none_given(tmp_path):
    check = check_rig_files(load_layout("vertical-square"), _rig_files(tmp_path, "ab"))
    c = check.camera("c")
    assert c.status == "missing" and not check.ok
    assert "no calibration was given for c" in c.note
    assert "the layout vertical-square has 4 cameras, 2 calibrations were given (none for c, d)" in check.summary()
    with pytest.raises(RigCheckError) as err:
        check.require()
    msg = str(err.value)
    assert "re-level" not in msg and "re-mount" not in msg and "--calib" in msg


def test_a_tilted_camera_still_gets_the_re_level_advice(tmp_path):
    rig = SyntheticRig.vertical_square().with_tilt("b", np.radians(1.0))
    paths = [save_calibration(tmp_path / f"{n}.json", Calibration(m, camera_name=n, T_rig_cam=T))
             for n, T, m in zip(rig.names, rig.T_rig_cam, rig.models)]
    with pytest.raises(RigCheckError, match="re-level or re-mount"):
        check_rig_files(load_layout("vertical-square"), paths).require()


def test_files_of_another_layout_are_refused_with_the_counts(tmp_path):
    with pytest.raises(RigCheckError) as err:
        check_rig_files(load_layout("box"), _rig_files(tmp_path))
    msg = str(err.value)
    assert "the layout box has 8 cameras, 4 calibrations were given" in msg
    assert "vertical-square" in msg and "none for e, f, g, h" in msg


def test_cli_rig_check_of_four_files_against_box(tmp_path):
    files = _rig_files(tmp_path)
    res = _run(tmp_path, "rig", "check", "--rig", "box", "--calib", *files)
    assert res.returncode == 1, res
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("panocal: ") and "internal error" not in lines[0], res.stderr
    assert "the layout box has 8 cameras, 4 calibrations were given" in lines[0]
    assert "124" not in res.stdout and "refused" not in res.stdout


def test_cli_rig_check_with_two_of_four_files(tmp_path):
    files = _rig_files(tmp_path, "ab")
    res = _run(tmp_path, "rig", "check", "--rig", "vertical-square", "--calib", *files)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res
    out = res.stdout
    assert "no calibration was given for c" in out and "no calibration was given for d" in out
    assert "re-level" not in out and "re-mount" not in out
    # piped: nothing is wrapped or cut with an ellipsis
    assert "\N{HORIZONTAL ELLIPSIS}" not in out
    assert "the layout vertical-square has 4 cameras, 2 calibrations were given (none for c, d)" in out


def test_a_name_the_layout_lacks_is_named_with_the_layout_cameras(tmp_path):
    rig = SyntheticRig.vertical_square()
    p = save_calibration(tmp_path / "z.json", Calibration(rig.models[0], camera_name="z", T_rig_cam=rig.T_rig_cam[0]))
    res = _run(tmp_path, "rig", "check", "--rig", "vertical-square", "--calib", p, *_rig_files(tmp_path, "bcd"))
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("panocal: ") and "internal error" not in lines[0], res.stderr
    assert "z" in lines[0] and "a, b, c, d" in lines[0] and "no calibration was given for a" in lines[0]
