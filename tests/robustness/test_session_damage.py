"""Damaged sessions (issue 13, items 1-3): repair resynchronises past a damaged record and keeps every
set whose bytes are intact, never destroys its input (the original segment stays as ``.orig``),
restores an edited calibration or rig file from the segment's own copy instead of blessing it, and
``session export`` writes every good image atomically, names what it skipped and says so in one line
on a full disk."""

from __future__ import annotations

import errno
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

import panocal.session as S
from panocal.session import (CaptureSet, Frame, SessionError, SessionReader, SessionWriter, repair_session,
                             verify_session)

from panocal.testing import assert_one_line, run_panocal
CAMS = ("a", "b")
SET_CHANNEL = len(CAMS) + 1


def make_set(i: int, shape=(6, 8)) -> CaptureSet:
    """Set ``i``: a uint8 image of camera a and a uint16 one of camera b, random from the seed ``i``."""
    rng = np.random.default_rng(i)
    t = 10**9 + i * 10**8
    frames = {"a": Frame(rng.integers(0, 256, shape, dtype=np.uint8), "a", t, 10 * i),
              "b": Frame(rng.integers(0, 65536, shape, dtype=np.uint16), "b", t + 500, 10 * i + 1)}
    return CaptureSet.from_frames(i, frames, CAMS, trigger=i)


def record(path: Path, n: int = 5, *, files: bool = False, shape=(6, 8), **kw) -> list[CaptureSet]:
    """A closed session of ``n`` sets; ``files`` adds a rig layout and a calibration of camera a."""
    if files:
        src = path.parent / f"{path.name}-src"
        src.mkdir()
        (src / "rig.toml").write_text('name = "damage"\n')
        (src / "a.json").write_text(json.dumps({"camera_name": "a", "f": 300.0}))
        kw.update(rig_layout=src / "rig.toml", calibrations={"a": src / "a.json"})
    sets = [make_set(i, shape) for i in range(n)]
    with SessionWriter(path, cameras=CAMS, **kw) as w:
        for cs in sets:
            w.write_set(cs)
    return sets


def same_images(got: CaptureSet, want: CaptureSet) -> bool:
    return (got.index == want.index and set(got.frames) == set(want.frames)
            and all(np.array_equal(got.frames[c].image, f.image) and got.frames[c].image.dtype == f.image.dtype
                    for c, f in want.frames.items()))


def flip(path: Path, at: int, mask: int = 0xFF) -> None:
    data = bytearray(path.read_bytes())
    data[at] ^= mask
    path.write_bytes(bytes(data))


def layout(data: bytes) -> tuple[list[int], list[tuple[int, int, int]]]:
    """An independent walk of a pristine segment: the offsets of every record-header byte (opcode
    and length of every record, the fixed fields and compression name of every chunk, the header of
    the message inside each chunk), and each set's byte range ``(index, start, end)`` from its first
    image chunk to the end of its set record's message index."""
    heads: list[int] = []
    sets: list[tuple[int, int, int]] = []
    pos, set_start, in_set = 8, None, None
    while pos < len(data):
        op, ln = struct.unpack_from("<BQ", data, pos)
        heads += range(pos, pos + 9)
        if op == 0x06:  # chunk: start, end, size, crc, compression, records length; then its message
            clen = struct.unpack_from("<I", data, pos + 9 + 28)[0]
            heads += range(pos + 9, pos + 9 + 32 + clen + 8)
            inner = pos + 9 + 32 + clen + 8
            heads += range(inner, inner + 31)
            ch, seq = struct.unpack_from("<HI", data, inner + 9)
            if set_start is None:
                set_start = pos
            if ch == SET_CHANNEL:
                in_set = seq
        elif op == 0x07 and in_set is not None:  # the set record's message index ends the set
            sets.append((in_set, set_start, pos + 9 + ln))
            set_start = in_set = None
        elif op == 0x02:  # footer
            break
        pos += 9 + ln
    return heads, sets


@pytest.fixture
def cli_env(tmp_path):
    return dict(os.environ, COLUMNS="200", NO_COLOR="1")


def run_cli(args, cwd, env=None):
    return run_panocal(cwd, *args, env=env)


one_line_error = assert_one_line


# ---- item 1: resynchronise past a damaged record -----------------------------------------------

def test_repair_after_a_damaged_first_record_keeps_every_set(tmp_path, cli_env):
    """The issue's reproduction: flip byte 8 (the header record's opcode) of segment 0 and repair."""
    s = tmp_path / "s"
    sets = record(s, 5, shape=(40, 60))
    seg = s / "segments" / "000000.mcap"
    original = seg.read_bytes()
    flip(seg, 8)
    damaged = seg.read_bytes()
    r = run_cli(["session", "repair", s], tmp_path, cli_env)
    assert r.returncode == 0, r.stderr
    assert "salvaged 5 set(s) (sets 0-4), dropped 0" in r.stdout, r.stdout
    assert verify_session(s).ok
    got = list(SessionReader(s))
    assert len(got) == 5 and all(same_images(g, w) for g, w in zip(got, sets))
    # the input is kept beside the repaired segment, byte for byte
    assert (s / "segments" / "000000.mcap.orig").read_bytes() == damaged != original
    assert ".orig" in r.stdout


def test_damaged_chunk_length_loses_only_its_set(tmp_path):
    """Flipping the length of set 2's first chunk lost sets 3 and 4 too."""
    s = tmp_path / "s"
    sets = record(s, 5)
    seg = s / "segments" / "000000.mcap"
    _heads, ranges = layout(seg.read_bytes())
    start = dict((i, a) for i, a, _ in ranges)[2]
    for k, mask in ((1, 0x01), (3, 0xFF)):  # a small change (still inside the file) and a huge one
        c = tmp_path / f"c{k}"
        shutil.copytree(s, c)
        flip(c / "segments" / "000000.mcap", start + k, mask)
        assert not verify_session(c).ok
        rep = repair_session(c)
        assert rep.salvaged == [0, 1, 3, 4], rep.summary()
        assert len(rep.dropped) == 1 and "set 2" in rep.dropped[0], rep.dropped
        assert verify_session(c).ok
        got = {cs.index: cs for cs in SessionReader(c)}
        assert all(same_images(got[i], sets[i]) for i in (0, 1, 3, 4))


def dark_set(i: int, size: int = 256) -> CaptureSet:
    """Images like a catadioptric camera's at night: black (0) outside the mirror's circle, dark noise
    (0-15: bytes that look like MCAP opcodes, with runs of zeros that look like small lengths) inside."""
    rng = np.random.default_rng(100 + i)
    yy, xx = np.mgrid[:size, :size]
    inside = (yy - size / 2) ** 2 + (xx - size / 2) ** 2 < (0.45 * size) ** 2
    t = 10**9 + i * 10**8
    a = np.where(inside, rng.integers(0, 16, (size, size)), 0).astype(np.uint8)
    b = np.where(inside, rng.integers(0, 40, (size, size)), 0).astype(np.uint16)
    return CaptureSet.from_frames(i, {"a": Frame(a, "a", t, i), "b": Frame(b, "b", t + 500, i)}, CAMS)


def test_resync_in_dark_images_finds_the_next_chunk(tmp_path):
    """Dark pixels hold many byte patterns that look like the start of a small record; resync must
    not stop at any of them (it did, and lost the sets after the damage) and must stay fast."""
    s = tmp_path / "s"
    sets = [dark_set(i) for i in range(5)]
    with SessionWriter(s, cameras=CAMS) as w:
        for cs in sets:
            w.write_set(cs)
    seg = s / "segments" / "000000.mcap"
    _heads, ranges = layout(seg.read_bytes())
    start = dict((i, a) for i, a, _ in ranges)[2]
    flip(seg, start + 2)  # the length of set 2's first chunk
    t0 = time.perf_counter()
    probs = verify_session(s).problems
    took = time.perf_counter() - t0
    assert sum("skipped" in p for p in probs) == 1, probs  # one damaged record, one skip
    assert took < 5, took
    rep = repair_session(s)
    assert rep.salvaged == [0, 1, 3, 4], rep.summary()
    got = {cs.index: cs for cs in SessionReader(s)}
    assert all(same_images(got[i], sets[i]) for i in (0, 1, 3, 4))


def test_sweep_every_record_header_byte(tmp_path, monkeypatch, capsys):
    """Flip every byte of every record header of a small session (5 sets, rig and calibration
    attachments), one at a time, and repair: no set whose bytes were untouched is ever lost, and every
    set kept reads back with its original pixels."""
    monkeypatch.setattr(os, "fsync", lambda fd: None)  # speed: durability is not what is tested here
    shm = Path("/dev/shm")
    if shm.is_dir() and os.access(shm, os.W_OK):  # a RAM file system where there is one: 2-3x faster
        tmp_path = Path(tempfile.mkdtemp(prefix="panocal-sweep-", dir=shm))
    try:
        _sweep(tmp_path, capsys)
    finally:
        if tmp_path.parent == shm:
            shutil.rmtree(tmp_path, ignore_errors=True)


def _sweep(tmp_path: Path, capsys) -> None:
    src = tmp_path / "src"
    sets = record(src, 5, files=True)
    seg_rel = Path("segments") / "000000.mcap"
    pristine = (src / seg_rel).read_bytes()
    heads, ranges = layout(pristine)
    assert len(ranges) == 5 and len(heads) > 500
    offsets = list(range(8)) + heads  # the magic too
    work = tmp_path / "work"
    tried = kept_total = lost_total = 0
    failures = []
    t0 = time.perf_counter()
    for at in offsets:
        for mask in (0xFF,):
            shutil.rmtree(work, ignore_errors=True)
            shutil.copytree(src, work)
            data = bytearray(pristine)
            data[at] ^= mask
            (work / seg_rel).write_bytes(bytes(data))
            tried += 1
            try:
                repair_session(work, discard_original=True)
                got = {cs.index: cs for cs in SessionReader(work)}
            except SessionError as exc:
                failures.append((at, f"repair failed: {exc}"))
                continue
            touched = {i for i, a, b in ranges if a <= at < b}
            lost = [i for i in range(5) if i not in got]
            kept_total += len(got)
            lost_total += len(lost)
            if set(lost) - touched:
                failures.append((at, f"lost untouched sets {sorted(set(lost) - touched)}"))
            wrong = [i for i, cs in got.items() if not same_images(cs, sets[i])]
            if wrong:
                failures.append((at, f"sets {wrong} read back different"))
    took = time.perf_counter() - t0
    with capsys.disabled():
        print(f"\nheader sweep: {tried} flips, {kept_total} sets kept, {lost_total} lost "
              f"(each in the flipped bytes), {len(failures)} failures, {took:.1f} s")
    assert not failures, failures[:10]


def test_repair_verifies_before_swapping_and_keeps_the_original(tmp_path, monkeypatch, cli_env):
    s = tmp_path / "s"
    record(s, 4, segment_sets=2)
    seg1 = s / "segments" / "000001.mcap"
    flip(seg1, 8)
    before = {p.relative_to(s): p.read_bytes() for p in s.rglob("*") if p.is_file()}
    # a repaired segment that does not verify is never swapped in
    real = S.verify_session

    def fail_on_new(path, **kw):
        rep = real(path, **kw)
        if Path(path).name == S.REPAIR_TMP:
            rep.problems.append("simulated: the new segment does not verify")
        return rep

    monkeypatch.setattr(S.repair, "verify_session", fail_on_new)
    with pytest.raises(SessionError, match="does not verify"):
        repair_session(s)
    monkeypatch.undo()
    after = {p.relative_to(s): p.read_bytes() for p in s.rglob("*") if p.is_file()}
    assert after == before
    # a real repair keeps the damaged segment (and the old manifest) beside the new ones
    rep = repair_session(s)
    assert rep.salvaged == [0, 1, 2, 3]
    assert (s / "segments" / "000001.mcap.orig").read_bytes() == before[Path("segments/000001.mcap")]
    assert not (s / "segments" / "000000.mcap.orig").exists()  # a sound segment is kept as it is
    assert (s / "segments" / "000000.mcap").read_bytes() == before[Path("segments/000000.mcap")]
    assert (s / "manifest.json.orig").read_bytes() == before[Path("manifest.json")]
    assert verify_session(s).ok
    # --discard-original drops them
    c = tmp_path / "c"
    record(c, 4, segment_sets=2)
    flip(c / "segments" / "000001.mcap", 8)
    r = run_cli(["session", "repair", c, "--discard-original"], tmp_path, cli_env)
    assert r.returncode == 0, r.stderr
    assert not list(c.rglob("*.orig")) and verify_session(c).ok


def test_interrupted_swap_rolls_forward(tmp_path, monkeypatch):
    """A repair killed half-way through its swap is finished by the next repair, nothing lost."""
    s = tmp_path / "s"
    sets = record(s, 4, segment_sets=2)
    flip(s / "segments" / "000000.mcap", 8)
    flip(s / "segments" / "000001.mcap", 8)
    damaged = {k: (s / "segments" / f"00000{k}.mcap").read_bytes() for k in (0, 1)}
    real = os.replace
    calls = {"n": 0}

    def dies(a, b):
        if str(a).endswith(".mcap") and S.REPAIR_TMP in str(a):
            calls["n"] += 1
            if calls["n"] == 2:
                raise KeyboardInterrupt  # as if killed after the first segment was swapped in
        return real(a, b)

    monkeypatch.setattr(os, "replace", dies)
    with pytest.raises(KeyboardInterrupt):
        repair_session(s)
    monkeypatch.undo()
    rep = repair_session(s)
    assert sorted(rep.salvaged) == [0, 1, 2, 3] or rep.rewritten is False
    assert verify_session(s).ok
    got = list(SessionReader(s))
    assert len(got) == 4 and all(same_images(g, w) for g, w in zip(got, sets))
    for k in (0, 1):
        assert (s / "segments" / f"00000{k}.mcap.orig").read_bytes() == damaged[k]


# ---- item 2: never bless an altered calibration or layout ---------------------------------------

def test_repair_restores_an_edited_calibration_from_the_segment(tmp_path, cli_env):
    s = tmp_path / "s"
    record(s, 3, files=True)
    recorded = (s / "calib" / "a.json").read_bytes()
    edited = json.dumps({"camera_name": "a", "f": 999.0}).encode()
    (s / "calib" / "a.json").write_bytes(edited)
    (s / "rig.toml").write_text('name = "edited"\n')
    assert any("calib/a.json: checksum mismatch" in p for p in verify_session(s).problems)
    r = run_cli(["session", "repair", s], tmp_path, cli_env)
    assert r.returncode == 0, r.stderr
    assert "calib/a.json" in r.stdout and "restored" in r.stdout, r.stdout
    assert (s / "calib" / "a.json").read_bytes() == recorded          # the recorded copy is back
    assert (s / "calib" / "a.json.orig").read_bytes() == edited        # the edit is not destroyed
    assert (s / "rig.toml").read_text() == 'name = "damage"\n'
    assert verify_session(s).ok
    assert SessionReader(s).calibrations["a"] == recorded.decode()


def test_repair_refuses_an_edited_file_it_cannot_restore(tmp_path, cli_env):
    """No segment holds a readable copy: repair says which file differs and changes nothing."""
    s = tmp_path / "s"
    record(s, 2, files=True)
    seg = s / "segments" / "000000.mcap"
    data = bytearray(seg.read_bytes())
    at = data.find(b'"f": 300.0')  # inside the calibration attachment: its CRC no longer holds
    data[at + 5] ^= 0x01
    seg.write_bytes(bytes(data))
    (s / "calib" / "a.json").write_text(json.dumps({"camera_name": "a", "f": 999.0}))
    man = (s / "manifest.json").read_bytes()
    r = run_cli(["session", "repair", s], tmp_path, cli_env)
    err = one_line_error(r)
    assert "calib/a.json" in err and "differs" in err, err
    assert (s / "manifest.json").read_bytes() == man
    assert any("calib/a.json: checksum mismatch" in p for p in verify_session(s).problems)


# ---- item 3: export ------------------------------------------------------------------------------

def test_export_full_disk_is_one_line_and_leaves_no_partial_file(tmp_path, monkeypatch):
    s = tmp_path / "s"
    record(s, 4)
    out = tmp_path / "out"
    real_fdopen = os.fdopen
    files = {"n": 0}

    class Full:  # the third file written runs out of space half-way
        def __init__(self, fh):
            self.fh = fh
            files["n"] += 1

        def write(self, data):
            if files["n"] >= 3:
                self.fh.write(bytes(memoryview(data))[:10])
                self.fh.flush()
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return self.fh.write(data)

        def __getattr__(self, name):
            return getattr(self.fh, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return self.fh.__exit__(*exc)

    def fdopen(fd, mode="r", *a, **k):
        fh = real_fdopen(fd, mode, *a, **k)
        return Full(fh) if "w" in mode else fh

    monkeypatch.setattr(os, "fdopen", fdopen)
    with pytest.raises(SessionError) as info:
        S.export_session(s, out)
    monkeypatch.undo()
    msg = str(info.value)
    assert "\n" not in msg and "disk full" in msg.lower() and str(out) in msg, msg
    import cv2

    pngs = sorted(out.rglob("*.png"))
    assert pngs and all(cv2.imread(str(p), cv2.IMREAD_UNCHANGED) is not None for p in pngs)
    assert not [p for p in out.rglob("*") if p.is_file() and p.suffix not in (".png", ".npy", ".csv")]


def _mount(where: Path, *opts: str, src: str = "tmpfs", fstype: str | None = "tmpfs") -> bool:
    if not sys.platform.startswith("linux") or os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    where.mkdir(exist_ok=True)
    cmd = ["mount"] + (["-t", fstype] if fstype else []) + list(opts) + [src, str(where)]
    return subprocess.run(cmd, capture_output=True).returncode == 0


def test_export_full_disk_subprocess(tmp_path, cli_env):
    s = tmp_path / "s"
    record(s, 30, shape=(120, 160))
    mnt = tmp_path / "small"
    if not _mount(mnt, "-o", "size=200k"):
        pytest.skip("cannot mount a small tmpfs here (needs root on Linux)")
    try:
        r = run_cli(["session", "export", s, "-o", mnt / "out"], tmp_path, cli_env)
        err = one_line_error(r)
        assert "disk full" in err.lower() and "out" in err, err
        import cv2

        pngs = sorted((mnt / "out").rglob("*.png"))
        assert pngs and all(cv2.imread(str(p), cv2.IMREAD_UNCHANGED) is not None for p in pngs)
        assert not [p for p in (mnt / "out").rglob("*") if p.name.endswith(".part")]
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _damage_image(s: Path, index: int, cam: str, sets) -> None:
    seg = s / "segments" / "000000.mcap"
    data = bytearray(seg.read_bytes())
    img = sets[index].frames[cam].image.tobytes()
    at = data.find(img)
    assert at > 0
    data[at + 3] ^= 0x40
    seg.write_bytes(bytes(data))


def test_export_skips_damaged_images_and_says_so(tmp_path, cli_env):
    import cv2

    s = tmp_path / "s"
    sets = record(s, 5, shape=(20, 24))
    _damage_image(s, 1, "b", sets)
    _damage_image(s, 3, "a", sets)
    rep = S.export_session(s, tmp_path / "o1")
    assert rep.images == 8 and len(rep.skipped) == 2
    assert rep.skipped[0].startswith("set 1 camera b: ") and rep.skipped[1].startswith("set 3 camera a: ")
    for cs in sets:
        for c, f in cs.frames.items():
            p = tmp_path / "o1" / c / f"{cs.index:06d}.png"
            if (cs.index, c) in ((1, "b"), (3, "a")):
                assert not p.exists()
            else:
                np.testing.assert_array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), f.image)
    # from read-only media, through the CLI: every good image, what was skipped, exit status 1
    ro = tmp_path / "ro"
    if not (_mount(ro, "--bind", src=str(s), fstype=None) and
            subprocess.run(["mount", "-o", "remount,ro,bind", str(ro)], capture_output=True).returncode == 0):
        ro = s
        for p in sorted(s.rglob("*"), reverse=True) + [s]:
            p.chmod(0o555 if p.is_dir() else 0o444)
    try:
        r = run_cli(["session", "export", ro, "-o", tmp_path / "o2"], tmp_path, cli_env)
        assert r.returncode == 1, (r.stdout, r.stderr)
        assert "skipped: set 1 camera b: checksum mismatch" in r.stdout, r.stdout
        assert "skipped: set 3 camera a: checksum mismatch" in r.stdout
        assert "exported 8 image(s) of 5 set(s)" in r.stdout
        err = r.stderr.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("panocal: ") and "2 image(s) skipped" in err[0], r.stderr
        assert "internal error" not in r.stderr and "Traceback" not in r.stderr
        assert len(list((tmp_path / "o2").rglob("*.png"))) == 8
    finally:
        if ro != s:
            subprocess.run(["umount", "-l", str(ro)], capture_output=True)
        else:
            for p in [s] + sorted(s.rglob("*")):
                p.chmod(0o755 if p.is_dir() else 0o644)


def test_export_skips_a_set_missing_from_its_segment(tmp_path):
    s = tmp_path / "s"
    record(s, 4, segment_sets=2)
    (s / "segments" / "000001.mcap").unlink()
    rep = S.export_session(s, tmp_path / "o")
    assert rep.images == 4 and any("set 2" in x for x in rep.skipped) and any("set 3" in x for x in rep.skipped)
    assert len(list((tmp_path / "o").rglob("*.png"))) == 4


def test_export_with_a_truncated_manifest_on_read_only_media(tmp_path, cli_env):
    """Repair cannot run on read-only media; export still gets every image, from the segments."""
    import cv2

    s = tmp_path / "s"
    sets = record(s, 4, segment_sets=2)
    text = (s / "manifest.json").read_text()
    (s / "manifest.json").write_text(text[:len(text) // 2])
    ro = tmp_path / "ro"
    mounted = (_mount(ro, "--bind", src=str(s), fstype=None) and
               subprocess.run(["mount", "-o", "remount,ro,bind", str(ro)], capture_output=True).returncode == 0)
    try:
        r = run_cli(["session", "export", ro if mounted else s, "-o", tmp_path / "o"], tmp_path, cli_env)
        err = one_line_error(r)
        assert "manifest.json: unreadable" in err and "exported the sets the segments hold" in err, err
        assert "exported 8 image(s) of 4 set(s)" in r.stdout, r.stdout
        for cs in sets:
            for c, f in cs.frames.items():
                got = cv2.imread(str(tmp_path / "o" / c / f"{cs.index:06d}.png"), cv2.IMREAD_UNCHANGED)
                np.testing.assert_array_equal(got, f.image)
        assert (tmp_path / "o" / "timestamps.csv").read_text().count("\n") == 1 + 4 * 2
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(ro)], capture_output=True)
