"""`panocal info`, `panocal session info --json` and the calibration file's scale (issue 14 item 6)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from panocal.io import Calibration, load_calibration, save_calibration
from panocal.synth.scene import SyntheticRig

PANOCAL = str(Path(sys.executable).parent / "panocal")
RELATIVE_NOTE = "relative: a, b, e are given relative to b = 1 (no datasheet value was given)"


def run(cwd, *args):
    """The installed script, output piped (not a terminal), no $COLUMNS."""
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"} | {"NO_COLOR": "1"}
    return subprocess.run([PANOCAL, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=120, env=env)


def main_out(capsys, monkeypatch, cwd, *args):
    """``panocal ARGS`` in this process (faster than the script); (status, stdout)."""
    from panocal.cli import main

    monkeypatch.chdir(cwd)
    status = main(list(map(str, args)))
    return status, capsys.readouterr().out


def _model():
    return SyntheticRig.vertical_square().models[0]


def _relative_file(path, **kw):
    """A calibration as panocal calibrate writes one without a datasheet value."""
    return save_calibration(path, Calibration(_model(), camera_name="a", sigma={"f": 0.5},
                                              metadata={"scale": RELATIVE_NOTE}, **kw))


def _rows(stdout):
    """parameter name -> its table row (cells), from info's table."""
    rows = {}
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.strip("│┃ ").split("│")]
        if len(cells) == 5:
            rows[(cells[0], cells[1])] = cells
    return rows


def test_the_file_records_its_scale_and_old_files_are_inferred(tmp_path):
    rel = _relative_file(tmp_path / "rel.json")
    d = json.loads(rel.read_text())
    assert d["scale"] == "relative"
    assert load_calibration(rel).relative
    absolute = save_calibration(tmp_path / "abs.json", Calibration(_model(), camera_name="a"))
    assert json.loads(absolute.read_text())["scale"] == "absolute" and not load_calibration(absolute).relative
    # a file written before the field: relative when its metadata note says so, else absolute
    for src, want in ((rel, True), (absolute, False)):
        old = json.loads(src.read_text())
        del old["scale"]
        p = tmp_path / f"old-{src.name}"
        p.write_text(json.dumps(old))
        assert load_calibration(p).relative is want
    # the field wins over the note
    d["scale"] = "absolute"
    (tmp_path / "forced.json").write_text(json.dumps(d))
    assert not load_calibration(tmp_path / "forced.json").relative


def test_a_bad_scale_is_one_line_naming_the_file(tmp_path):
    d = json.loads(_relative_file(tmp_path / "rel.json").read_text())
    d["scale"] = "metres"
    (tmp_path / "bad.json").write_text(json.dumps(d))
    res = run(tmp_path, "info", "bad.json")
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("panocal: bad.json: 'scale'") and "internal error" not in lines[0]


def test_calibrate_result_writes_relative_scale():
    from panocal.calibration.result import CalibResult

    r = CalibResult(ok=True, message="", model=_model(), scale=RELATIVE_NOTE)
    assert r.to_calibration("a").scale == "relative"
    r = CalibResult(ok=True, message="", model=_model(), scale="absolute, from the datasheet (b = 0.0125 m)")
    assert r.to_calibration("a").scale == "absolute"


def test_info_prints_relative_lengths_as_relative(tmp_path):
    _relative_file(tmp_path / "rel.json")
    res = run(tmp_path, "info", "rel.json")
    assert res.returncode == 0, res.stderr
    rows = _rows(res.stdout)
    for name in ("a", "b", "e", "rim_radius"):
        assert rows[("mirror", name)][4] == "relative (b = 1)", rows[("mirror", name)]
    assert "relative (b = 1)" in rows[("camera", "misalignment")][4]
    assert rows[("camera", "f")][4] == "px"
    assert " m " not in res.stdout.replace("│ m ", "")  # no length claims metres
    assert "scale: relative (b = 1)" in res.stdout


def test_info_prints_absolute_lengths_in_metres(tmp_path, capsys, monkeypatch):
    save_calibration(tmp_path / "abs.json", Calibration(_model(), camera_name="a"))
    status, out = main_out(capsys, monkeypatch, tmp_path, "info", "abs.json")
    assert status == 0
    rows = _rows(out)
    assert all(rows[("mirror", n)][4] == "m" for n in ("a", "b", "e", "rim_radius"))
    assert "relative" not in out


def test_info_shows_the_rig_pose_and_its_sigma_and_json(tmp_path, capsys, monkeypatch):
    rig = SyntheticRig.vertical_square().with_tilt("b", np.radians(0.3))
    T = rig.T_rig_cam[1]
    save_calibration(tmp_path / "b.json", Calibration(rig.models[1], camera_name="b", T_rig_cam=T,
                                                      rig={"layout": "vertical-square", "reference": "a",
                                                           "sigma_rotation_deg": [0.01, 0.02, 0.03],
                                                           "sigma_position_mm": [0.1, 0.2, 0.3]}))
    res = run(tmp_path, "info", "b.json")
    assert res.returncode == 0, res.stderr
    rows = _rows(res.stdout)
    pos = rows[("rig pose", "position")]
    assert [float(v) for v in pos[2].split(",")] == pytest.approx(T[:3, 3], abs=1e-6)
    assert [float(v) for v in pos[3].split(",")] == pytest.approx([1e-4, 2e-4, 3e-4]) and pos[4] == "m"
    tilt = rows[("rig pose", "axis tilt")]
    assert float(tilt[2]) == pytest.approx(0.3, abs=1e-6) and float(tilt[3]) == pytest.approx(np.hypot(0.01, 0.02), rel=1e-4)
    assert "vertical-square" in res.stdout
    status, out = main_out(capsys, monkeypatch, tmp_path, "info", "--json", "b.json")
    assert status == 0
    (info,) = json.loads(out)
    assert info["camera_name"] == "b" and info["scale"] == "absolute"
    assert np.allclose(info["rig"]["T_rig_cam"], T) and info["rig"]["sigma_position_mm"] == [0.1, 0.2, 0.3]
    assert info["rig"]["axis_tilt_deg"] == pytest.approx(0.3, abs=1e-6)
    f = next(p for p in info["parameters"] if p["name"] == "f")
    assert f["unit"] == "px" and f["value"] == rig.models[1].f


def test_info_json_of_a_relative_calibration(tmp_path, capsys, monkeypatch):
    _relative_file(tmp_path / "rel.json")
    (info,) = json.loads(main_out(capsys, monkeypatch, tmp_path, "info", "rel.json", "--json")[1])
    assert info["scale"] == "relative" and info["length_unit"] == "relative (b = 1)" and info["rig"] is None
    units = {p["name"]: p["unit"] for p in info["parameters"]}
    assert units["a"] == units["rim_radius"] == "relative (b = 1)"


def test_report_says_relative_for_the_rim_radius_and_never_given_when_it_was_not():
    from panocal.calibration.report import parameter_rows
    from panocal.calibration.result import CalibResult

    rows = {r[0]: r for r in parameter_rows(CalibResult(ok=True, message="", model=_model(), scale=RELATIVE_NOTE,
                                                        sigma={"f": 0.5}))}
    assert rows["rim_radius"][3] == "relative (b = 1)" and "given" not in rows["rim_radius"][4]
    assert all(rows[n][3] == "relative (b = 1)" for n in ("a", "b", "e"))
    rows = {r[0]: r for r in parameter_rows(CalibResult(ok=True, message="", model=_model(),
                                                        scale="absolute, from the datasheet (rim_radius = 0.035 m)"))}
    assert rows["rim_radius"][3] == "m" and rows["rim_radius"][4] == "given (datasheet)"
    rows = {r[0]: r for r in parameter_rows(CalibResult(ok=True, message="", model=_model(),
                                                        scale="absolute, from the datasheet (b = 0.0125 m)"))}
    assert rows["rim_radius"][3] == "m" and "given" not in rows["rim_radius"][4]


def test_session_info_json(tmp_path):
    from panocal.session import CaptureSet, Frame, SessionWriter

    cams = ("left", "right")
    w = SessionWriter(tmp_path / "s", cameras=cams, segment_sets=2)
    for i in range(3):
        frames = {c: Frame(np.full((8, 8), i, np.uint8), c, 10**9 + i * 10**8, i) for c in cams}
        w.write_set(CaptureSet.from_frames(i, frames, cams, dropped={"left": 2} if i == 2 else {}))
    w.close()
    res = run(tmp_path, "session", "info", "s", "--json")
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    assert d["cameras"] == ["left", "right"] and d["sets"] == {"total": 3, "complete": 3, "incomplete": 0}
    assert d["status"] == "complete" and d["dropped"] == {"left": 2}
    assert d["duration_s"] == pytest.approx(0.2) and d["rate_sets_per_s"] == pytest.approx(10.0)
    assert d["segments"] == 2 and d["bytes"] > 0
