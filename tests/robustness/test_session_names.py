"""Names and numbers read from a session (issue 13, items 5 and 11): a camera named ``../../x`` or
``/abs/x`` in the manifest or in a segment is reported by verify and never becomes a path (export
writes nothing outside ``-o``); a crafted manifest (integer camera names, non-numeric ``dropped`` or
``skew_ns``, non-finite or absurd numbers, paths that leave the session) gives one line naming the
manifest for info, verify, repair and export, never an internal error."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

import panocal.session as S
from panocal.session import CaptureSet, Frame, SessionError, SessionReader, SessionWriter, verify_session

from panocal.testing import assert_one_line, run_panocal


def record(path: Path, cams=("a", "b"), n: int = 2) -> Path:
    with SessionWriter(path, cameras=cams) as w:
        for i in range(n):
            rng = np.random.default_rng(i)
            frames = {c: Frame(rng.integers(0, 256, (4, 6), dtype=np.uint8), c, 10**9 + i * 10**8 + k, i)
                      for k, c in enumerate(cams)}
            w.write_set(CaptureSet.from_frames(i, frames, cams, dropped={cams[0]: 1}))
    return path


def files_under(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")}


def run_cli(args, cwd, env=None):
    return run_panocal(cwd, *args, env=env)


# ---- item 5: camera names that would leave the output folder -----------------------------------

@pytest.mark.parametrize("bad", ["../../x", "/abs/x"])
def test_segment_with_traversing_camera_name(tmp_path, monkeypatch, bad):
    """A session written by a writer that did not check (here: its check switched off) names a camera
    ``bad`` in the manifest, the segment's description, its topics and set records."""
    monkeypatch.setattr(S.writer, "_CAMERA_NAME", re.compile(r".*"))
    inside = tmp_path / "deep" / "er"
    inside.mkdir(parents=True)
    s = record(inside / "s", cams=("a", bad))
    monkeypatch.undo()
    before = files_under(tmp_path)
    abs_before = files_under(Path("/abs/x")) if Path("/abs/x").is_dir() else set()
    probs = verify_session(s).problems
    assert any("manifest.json" in p and repr(bad) in p for p in probs), probs
    assert any("segments/000000.mcap" in p and repr(bad) in p for p in probs), probs
    out = inside / "out"
    with pytest.raises(SessionError, match=re.escape(repr(bad))):
        S.export_session(s, out)
    r = run_cli(["session", "export", s, "-o", out], inside)
    assert_one_line(r, "manifest.json", repr(bad))
    created = files_under(tmp_path) - before
    assert all(out in p.parents or p == out for p in created), sorted(created)
    assert not (tmp_path / "x").exists()
    assert (files_under(Path("/abs/x")) if Path("/abs/x").is_dir() else set()) == abs_before
    # repair does not adopt the name either: one line, and nothing leaves the session
    r = run_cli(["session", "repair", s], inside)
    assert_one_line(r, repr(bad))
    assert all(s in p.parents or out in p.parents or p == out for p in files_under(tmp_path) - before)


def test_export_paths_stay_inside_out_for_a_crafted_manifest(tmp_path):
    """Only the manifest is edited (the segments are sound): its camera list and segment paths. The
    manifest's names are refused; export takes the cameras from the segments instead (and says
    why), so every output is inside ``-o``."""
    s = record(tmp_path / "s")
    man = json.loads((s / "manifest.json").read_text())
    for k, value in enumerate((["a", "../../x"], ["a", "/abs/x"], ["a", ".."])):
        (s / "manifest.json").write_text(json.dumps(dict(man, cameras=value)))
        probs = verify_session(s).problems
        assert probs and probs[0].startswith("manifest.json: ") and repr(value[1]) in probs[0], probs
        with pytest.raises(SessionError, match="manifest.json"):
            SessionReader(s)
        out = tmp_path / f"out{k}"
        before = files_under(tmp_path)
        rep = S.export_session(s, out)
        assert rep.manifest_problem and repr(value[1]) in rep.manifest_problem
        assert rep.images == 4 and sorted(p.name for p in out.iterdir()) == ["a", "b", "timestamps.csv"]
        assert all(out in p.parents or p == out for p in files_under(tmp_path) - before)
        assert not (tmp_path / "x").exists()
        r = run_cli(["session", "export", s, "-o", tmp_path / f"cli{k}"], tmp_path)
        assert_one_line(r, str(s / "manifest.json"), repr(value[1]), "exported the sets the segments hold")
    m = json.loads(json.dumps(man))
    m["segments"][0]["file"] = "../../../etc/passwd"
    (s / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(SessionError, match="manifest.json.*segment file"):
        SessionReader(s)
    assert any("segment file" in p for p in verify_session(s).problems)


# ---- item 11: a crafted manifest gives one line -------------------------------------------------

def _crafted(man: dict, case: str) -> str:
    m = json.loads(json.dumps(man))
    if case == "integer camera names":
        m["cameras"] = [1, 2]
    elif case == "non-numeric dropped":
        m["sets"][0]["dropped"] = {"a": "many"}
    elif case == "non-numeric skew":
        m["sets"][1]["skew_ns"] = "x"
    elif case == "dropped not a mapping":
        m["sets"][1]["dropped"] = [1, 2]
    elif case == "boolean index":
        m["sets"][0]["index"] = True
    elif case == "float timestamp":
        m["sets"][0]["timestamp_ns"] = 1.5e9
    elif case == "negative bytes":
        m["segments"][0]["bytes"] = -5
    elif case == "huge skew":
        m["sets"][0]["skew_ns"] = 10**30
    elif case == "segment out of range":
        m["sets"][0]["segment"] = 7
    elif case == "calibration path":
        m["calibrations"] = {"a": {"file": "../../etc/passwd", "crc32": "00000000"}}
    elif case == "missing not a list":
        m["sets"][0]["missing"] = "b"
    text = json.dumps(m, indent=1)
    before = text
    if case == "NaN skew":
        text = re.sub(r'"skew_ns": \d+', '"skew_ns": NaN', text, count=1)
    elif case == "Infinity bytes":
        text = re.sub(r'"bytes": \d+', '"bytes": Infinity', text, count=1)
    elif case == "5000-digit number":
        text = re.sub(r'"skew_ns": \d+', '"skew_ns": ' + "9" * 5000, text, count=1)
    elif case == "deeply nested":
        text = text.replace('"metadata": {}', '"metadata": ' + "[" * 100_000 + "]" * 100_000, 1)
    assert text != before or case not in ("NaN skew", "Infinity bytes", "5000-digit number", "deeply nested"), case
    return text


CASES = ["integer camera names", "non-numeric dropped", "non-numeric skew", "dropped not a mapping",
         "boolean index", "float timestamp", "negative bytes", "huge skew", "segment out of range",
         "calibration path", "missing not a list", "NaN skew", "Infinity bytes", "5000-digit number",
         "deeply nested"]


@pytest.mark.parametrize("case", CASES)
def test_crafted_manifest_in_process(tmp_path, case):
    s = record(tmp_path / "s")
    man = json.loads((s / "manifest.json").read_text())
    (s / "manifest.json").write_text(_crafted(man, case))
    with pytest.raises(SessionError, match=re.escape(str(s / "manifest.json"))) as info:
        SessionReader(s)
    assert "\n" not in str(info.value) and len(str(info.value)) < 400, str(info.value)
    probs = verify_session(s).problems
    assert probs and probs[0].startswith("manifest.json: "), probs
    assert all("\n" not in p and len(p) < 400 for p in probs)


@pytest.mark.parametrize("case", ["integer camera names", "non-numeric dropped", "non-numeric skew", "NaN skew"])
def test_crafted_manifest_cli(tmp_path, case):
    s = record(tmp_path / "s")
    man = json.loads((s / "manifest.json").read_text())
    text = _crafted(man, case)
    (s / "manifest.json").write_text(text)
    manifest = str(s / "manifest.json")
    assert_one_line(run_cli(["session", "info", s], tmp_path), manifest)
    assert_one_line(run_cli(["session", "export", s, "-o", tmp_path / "out"], tmp_path), manifest)
    r = run_cli(["session", "verify", s], tmp_path)
    assert r.returncode == 1 and "internal error" not in r.stdout + r.stderr and "Traceback" not in r.stderr
    assert r.stdout.splitlines()[0].startswith("manifest.json: "), r.stdout
    # repair rebuilds the manifest from the sound segments, saying why, and keeps the crafted one
    r = run_cli(["session", "repair", s], tmp_path)
    assert r.returncode == 0 and "internal error" not in r.stdout + r.stderr, (r.stdout, r.stderr)
    assert "manifest.json" in r.stdout and "rebuilt" in r.stdout, r.stdout
    assert (s / "manifest.json.orig").read_text() == text
    assert verify_session(s).ok and len(SessionReader(s)) == 2


def test_writer_and_reader_agree_on_names(tmp_path):
    """The writer refuses a name the readers would refuse (one of 65 characters was written, and the
    session could then not be read)."""
    from panocal.io.names import check_name

    with pytest.raises(SessionError, match="camera name"):
        SessionWriter(tmp_path / "long", cameras=["a" * 65])
    s = record(tmp_path / "s", cams=("a" * 64, "b"))
    assert check_name("a" * 64) and len(SessionReader(s)) == 2 and verify_session(s).ok
