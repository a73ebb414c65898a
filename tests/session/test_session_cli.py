"""`panocal session info|verify|repair|export`."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

import panocal.cli
from panocal.session import CaptureSet, Frame, SessionWriter
from panocal.cli import main


@pytest.fixture(autouse=True)
def only_session_command(monkeypatch):
    """The real entry point, with only this command registered (others may be work in progress)."""
    monkeypatch.setattr(panocal.cli, "COMMANDS", {"session": "panocal.cli.session"})


def _session(path, n=4, close=True):
    cams = ("left", "right")
    w = SessionWriter(path, cameras=cams, segment_sets=2)
    for i in range(n):
        rng = np.random.default_rng(i)
        frames = {"left": Frame(rng.integers(0, 256, (20, 30), dtype=np.uint8), "left", 10**9 + i * 10**8, i),
                  "right": Frame(rng.integers(0, 65536, (20, 30), dtype=np.uint16), "right", 10**9 + i * 10**8 + 2000, i + 1)}
        if i == 1:
            del frames["right"]
        w.write_set(CaptureSet.from_frames(i, frames, cams, dropped={"left": 2} if i == 3 else {}))
    if close:
        w.close()
    else:
        w._seg.close_fd()  # as if the recorder was killed
        os.close(w._lock)
        w._closed = True
    return path


def test_info(tmp_path, capsys):
    s = _session(tmp_path / "s")
    assert main(["session", "info", str(s)]) == 0
    out = capsys.readouterr().out
    assert "status:     complete" in out and "left, right (2)" in out
    assert "4 (3 complete, 1 incomplete)" in out and "right: 1 set(s)" in out
    assert "dropped:    2 frame(s) (left: 2)" in out and "max skew:   0.002 ms" in out
    assert "10.00 sets/s" in out and "in 2 segment(s)" in out


def test_verify_ok_and_problems(tmp_path, capsys):
    s = _session(tmp_path / "s")
    assert main(["session", "verify", str(s)]) == 0
    assert capsys.readouterr().out.strip().endswith("checked")
    bad = tmp_path / "bad"
    shutil.copytree(s, bad)
    (bad / "segments" / "000001.mcap").unlink()
    text = (bad / "manifest.json").read_text()
    seg0 = bad / "segments" / "000000.mcap"
    data = bytearray(seg0.read_bytes())
    img = np.random.default_rng(0).integers(0, 256, (20, 30), dtype=np.uint8).tobytes()
    data[data.find(img) + 7] ^= 0xFF
    seg0.write_bytes(bytes(data))
    assert text
    assert main(["session", "verify", str(bad)]) == 1
    cap = capsys.readouterr()
    lines = cap.out.strip().splitlines()
    assert lines[:-1] == ["segments/000000.mcap: set 0 camera left: checksum mismatch",
                          "segments/000001.mcap: missing (the manifest lists sets 2-3 in it)"]
    assert "2 problem(s)" in lines[-1] and "Traceback" not in cap.out + cap.err


def test_repair_and_export(tmp_path, capsys):
    s = _session(tmp_path / "s", n=3, close=False)
    assert main(["session", "verify", str(s)]) == 1
    capsys.readouterr()
    assert main(["session", "repair", str(s)]) == 0
    out = capsys.readouterr().out
    assert "salvaged 3 set(s) (sets 0-2), dropped 0; status interrupted" in out
    assert main(["session", "verify", str(s)]) == 0
    capsys.readouterr()
    assert main(["session", "export", str(s), "-o", str(tmp_path / "out")]) == 0
    assert "exported 5 image(s) of 3 set(s)" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "out" / "right").iterdir()) == ["000000.png", "000002.png"]
    assert (tmp_path / "out" / "timestamps.csv").read_text().count("\n") == 1 + 3 * 2


def test_errors_are_one_line(tmp_path, capsys):
    assert main(["session", "info", str(tmp_path / "none")]) == 1
    err = capsys.readouterr().err
    assert err.strip() == f"panocal: {tmp_path / 'none'}: no such session folder"
    s = _session(tmp_path / "s", n=1)
    (s / "manifest.json").write_text("{")
    assert main(["session", "export", str(s), "-o", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "manifest.json: unreadable" in err and "repair" in err
