"""Recorded sessions (panocal.session): round trips, MCAP interoperability, crash safety,
full disks, damage detection, repair and export."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

import panocal.session as S
from panocal.capture.base import DeviceLost
from panocal.session import (
    CaptureSet, DiskFullError, Frame, SessionError, SessionReader, SessionWriter, decode_image, encode_image,
    export_session, repair_session, verify_session,
)

CAMS = ("a", "b", "c")


def make_set(index: int, *, shape=(24, 32), missing=(), t0=1_000_000_000) -> CaptureSet:
    """A set of a grey uint8 (a), a BGR uint8 (b) and a uint16 (c) image, all from the set's seed."""
    rng = np.random.default_rng(index)
    h, w = shape

    def img(shape, top, dtype):  # random, in runs of 4 pixels (so that zstd and lz4 compress it)
        return np.repeat(rng.integers(0, top, (shape[0], shape[1] // 4) + shape[2:], dtype=dtype), 4, axis=1)

    imgs = {"a": img((h, w), 256, np.uint8), "b": img((h, w, 3), 256, np.uint8), "c": img((h, w), 65536, np.uint16)}
    t = t0 + index * 100_000_000
    frames = {c: Frame(image=imgs[c], camera=c, timestamp_ns=t + k * 1000, sequence=10 * index + k,
                       metadata={"exposure_us": 1000 + index, "gain": 1.5, "device_id": f"dev-{c}", "tags": [1, 2]})
              for k, c in enumerate(CAMS) if c not in missing}
    return CaptureSet.from_frames(index, frames, CAMS, trigger=100 + index, dropped={"a": index % 2} if index else {})


def assert_same_set(got: CaptureSet, want: CaptureSet) -> None:
    assert got.index == want.index and got.timestamp_ns == want.timestamp_ns and got.skew_ns == want.skew_ns
    assert got.trigger == want.trigger and dict(got.dropped) == dict(want.dropped)
    assert got.cameras == want.cameras and got.missing == want.missing and set(got.frames) == set(want.frames)
    for c, f in want.frames.items():
        g = got.frames[c]
        assert g.image.dtype == f.image.dtype and g.image.shape == f.image.shape
        np.testing.assert_array_equal(g.image, f.image)
        assert (g.camera, g.timestamp_ns, g.sequence) == (f.camera, f.timestamp_ns, f.sequence)
        assert dict(g.metadata) == dict(f.metadata)


def write_session(path: Path, n: int = 6, *, missing_at=(2,), **kw) -> list[CaptureSet]:
    sets = [make_set(i, missing=("b",) if i in missing_at else ()) for i in range(n)]
    with SessionWriter(path, cameras=CAMS, **kw) as w:
        for cs in sets:
            w.write_set(cs)
    return sets


@pytest.fixture
def rig_files(tmp_path):
    rig = tmp_path / "rig-src.toml"
    rig.write_text('name = "test"\n')
    calibs = {}
    for c in ("a", "c"):
        calibs[c] = tmp_path / f"{c}-src.json"
        calibs[c].write_text(json.dumps({"camera_name": c}))
    return rig, calibs


# ---- round trip ------------------------------------------------------------------------------

@pytest.mark.parametrize("compression", ["none", "zstd", "lz4"])
def test_round_trip(tmp_path, rig_files, compression):
    rig, calibs = rig_files
    path = tmp_path / "s"
    sets = [make_set(i, missing=("b",) if i == 2 else ("a", "c") if i == 4 else ()) for i in range(7)]
    with SessionWriter(path, cameras=CAMS, rig_layout=rig, calibrations=calibs, compression=compression,
                       metadata={"operator": "x", "site": {"lat": 1.5}}, segment_sets=3) as w:
        for cs in sets:
            w.write_set(cs)
        assert w.sets_written == 7 and w.bytes_written > 0 and w.path == path
    assert not (path / S.RESERVE).exists()
    r = SessionReader(path)
    assert len(r) == 7 and r.cameras == CAMS and r.status == "complete"
    assert r.rig_layout == 'name = "test"\n'
    assert r.calibrations == {"a": json.dumps({"camera_name": "a"}), "c": json.dumps({"camera_name": "c"})}
    m = r.manifest
    assert m["metadata"] == {"operator": "x", "site": {"lat": 1.5}} and m["compression"] == compression
    assert [s["file"] for s in m["segments"]] == [f"segments/{k:06d}.mcap" for k in range(3)]
    assert all(s["finished"] for s in m["segments"])
    assert [e["complete"] for e in m["sets"]] == [True, True, False, True, False, True, True]
    assert m["sets"][4]["missing"] == ["a", "c"] and m["stats"]["complete_sets"] == 5
    for got, want in zip(r, sets):
        assert_same_set(got, want)
    assert_same_set(r[-1], sets[-1])
    r.close()
    if compression != "none":  # the images really are compressed chunks
        from mcap.reader import make_reader

        with open(path / "segments" / "000000.mcap", "rb") as f:
            kinds = [c.compression for c in make_reader(f).get_summary().chunk_indexes]
        assert kinds.count(compression) >= 3 and len(kinds) == 3 * 3 - 1 + 3
    rep = verify_session(path)
    assert rep.ok, rep.problems
    assert rep.sets_checked == 7 and rep.images_checked == 3 * 7 - 1 - 2


def test_segments_roll_by_bytes(tmp_path):
    sets = write_session(tmp_path / "s", n=4, segment_bytes=10_000)  # a set is ~5 kB: two per segment
    m = SessionReader(tmp_path / "s").manifest
    assert [s["sets"] for s in m["segments"]] == [2, 2] and [e["segment"] for e in m["sets"]] == [0, 0, 1, 1]
    for got, want in zip(SessionReader(tmp_path / "s"), sets):
        assert_same_set(got, want)


def test_writer_refuses_and_checks(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(SessionError, match="not empty"):
        SessionWriter(tmp_path / "full", cameras=CAMS)
    with pytest.raises(SessionError, match="camera name"):
        SessionWriter(tmp_path / "n1", cameras=["a/b"])
    with pytest.raises(SessionError, match="unique"):
        SessionWriter(tmp_path / "n2", cameras=["a", "a"])
    with pytest.raises(SessionError, match="compression"):
        SessionWriter(tmp_path / "n3", cameras=CAMS, compression="gzip")
    with pytest.raises(SessionError, match="no such rig layout"):
        SessionWriter(tmp_path / "n4", cameras=CAMS, rig_layout=tmp_path / "nope.toml")
    w = SessionWriter(tmp_path / "ok", cameras=CAMS)
    w.write_set(make_set(3))
    with pytest.raises(SessionError, match="must increase"):
        w.write_set(make_set(3))
    bad = CaptureSet(index=4, frames={"a": Frame(np.zeros((2, 2), np.float32), "a", 0, 0)}, cameras=CAMS, timestamp_ns=1)
    with pytest.raises(SessionError, match="uint8/uint16"):
        w.write_set(bad)
    other = CaptureSet(index=5, frames={"z": Frame(np.zeros((2, 2), np.uint8), "z", 0, 0)}, cameras=CAMS, timestamp_ns=1)
    with pytest.raises(SessionError, match="not a camera"):
        w.write_set(other)
    w.close()
    with pytest.raises(SessionError, match="closed"):
        w.write_set(make_set(9))
    assert len(SessionReader(tmp_path / "ok")) == 1
    with pytest.raises(SessionError, match=str(tmp_path / "nothing")):
        SessionReader(tmp_path / "nothing")


@pytest.mark.parametrize("exc, status", [(RuntimeError("boom"), "failed"), (KeyboardInterrupt(), "interrupted"),
                                         (DeviceLost("b: unplugged"), "device-lost")])
def test_context_manager_status(tmp_path, exc, status):
    with pytest.raises(type(exc)):
        with SessionWriter(tmp_path / "s", cameras=CAMS) as w:
            w.write_set(make_set(0))
            raise exc
    m = SessionReader(tmp_path / "s").manifest
    assert m["status"] == status and len(m["sets"]) == 1
    assert verify_session(tmp_path / "s").ok


# ---- MCAP interoperability -------------------------------------------------------------------

def test_mcap_reader_lists_topics_and_decodes(tmp_path, rig_files):
    from mcap.reader import NonSeekingReader, make_reader

    rig, calibs = rig_files
    sets = write_session(tmp_path / "s", n=3, rig_layout=rig, calibrations=calibs)
    seg = tmp_path / "s" / "segments" / "000000.mcap"
    with open(seg, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        topics = {c.topic: (c.message_encoding, summary.schemas[c.schema_id]) for c in summary.channels.values()}
        assert set(topics) == {"/a/image", "/b/image", "/c/image", "/panocal/set"}
        for t in ("/a/image", "/b/image", "/c/image"):
            enc, schema = topics[t]
            assert enc == "cdr" and schema.name == "sensor_msgs/msg/Image" and schema.encoding == "ros2msg"
        assert topics["/panocal/set"][0] == "cdr" and topics["/panocal/set"][1].name == "std_msgs/msg/String"
        n_img, records = 0, []
        for schema, channel, msg in reader.iter_messages():
            if channel.topic == "/panocal/set":
                records.append(json.loads(S.set_record_json(msg.data)))
                continue
            cam = channel.topic.split("/")[1]
            want = sets[msg.sequence].frames[cam]
            img = decode_image(msg.data)
            assert img.frame_id == cam and img.stamp_ns == msg.publish_time  # wall clock: tests/session/test_ros2.py
            assert img.stamp_ns - msg.log_time == want.timestamp_ns - sets[msg.sequence].timestamp_ns
            np.testing.assert_array_equal(img.to_array(), want.image)
            assert img.encoding == {"a": "mono8", "b": "bgr8", "c": "mono16"}[cam]
            n_img += 1
        assert n_img == 8 and [r["index"] for r in records] == [0, 1, 2]
        assert records[2]["missing"] == ["b"] and records[0]["frames"]["a"]["crc32"] == zlib.crc32(sets[0].frames["a"].image)
        names = {a.name: a.data for a in reader.iter_attachments()}
        assert names["rig.toml"] == rig.read_bytes() and set(names) == {"rig.toml", "calib/a.json", "calib/c.json"}
        (meta,) = [m for m in reader.iter_metadata() if m.name == "panocal.session"]
        assert json.loads(meta.metadata["cameras"]) == list(CAMS)
    with open(seg, "rb") as f:  # the stream reader also checks the data section's crc
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == 8 + 3


def test_independent_ros2_decoder(tmp_path):
    """mcap-ros2-support, an independent CDR implementation, decodes the images."""
    decoder = pytest.importorskip("mcap_ros2.decoder")
    from mcap.reader import make_reader

    sets = write_session(tmp_path / "s", n=2)
    with open(tmp_path / "s" / "segments" / "000000.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[decoder.DecoderFactory()])
        n = 0
        for _schema, channel, msg, ros in reader.iter_decoded_messages(topics=["/a/image", "/b/image", "/c/image"]):
            cam = channel.topic.split("/")[1]
            want = sets[msg.sequence].frames[cam].image
            assert ros.header.frame_id == cam and (ros.height, ros.width) == want.shape[:2]
            assert ros.step == want.strides[0] and ros.is_bigendian == 0 and bytes(ros.data) == want.tobytes()
            n += 1
        assert n == 6


@pytest.mark.parametrize("frame_id", ["a", "ab", "abc", "abcd", "camera_0"])
@pytest.mark.parametrize("shape, dtype", [((3, 5), np.uint8), ((3, 5, 3), np.uint8), ((2, 7), np.uint16),
                                          ((2, 3, 3), np.uint16), ((2, 3, 4), np.uint8)])
def test_cdr_matches_independent_encoder(frame_id, shape, dtype):
    """Byte for byte what mcap-ros2-support encodes (so the CDR alignment is right)."""
    dyn = pytest.importorskip("mcap_ros2._dynamic")
    img = (np.arange(np.prod(shape)) % 251).astype(dtype).reshape(shape)
    ours = encode_image(img, frame_id, 12_345_678_901)
    enc = dyn.serialize_dynamic("sensor_msgs/msg/Image", S.IMAGE_SCHEMA)["sensor_msgs/msg/Image"]
    theirs = enc({"header": {"stamp": {"sec": 12, "nanosec": 345_678_901}, "frame_id": frame_id},
                  "height": shape[0], "width": shape[1], "encoding": S.image_encoding(img), "is_bigendian": 0,
                  "step": img.strides[0], "data": img.tobytes()})
    assert ours == bytes(theirs)
    np.testing.assert_array_equal(decode_image(ours).to_array(), img)


def test_crc32_combine(rng):
    for _ in range(20):
        a = rng.integers(0, 256, int(rng.integers(0, 3000)), dtype=np.uint8).tobytes()
        b = rng.integers(0, 256, int(rng.integers(0, 70000)), dtype=np.uint8).tobytes()
        assert S.crc32_combine(zlib.crc32(a), zlib.crc32(b), len(b)) == zlib.crc32(a + b)


# ---- crash safety ------------------------------------------------------------------------------

CHILD = textwrap.dedent("""
    import sys
    import numpy as np
    from panocal.session import CaptureSet, Frame, SessionWriter

    path, compression = sys.argv[1], sys.argv[2]
    cams = ("a", "b")
    with SessionWriter(path, cameras=cams, compression=compression, segment_sets=3) as w:
        for i in range(100000):
            rng = np.random.default_rng(i)
            frames = {"a": Frame(rng.integers(0, 65536, (300, 400), dtype=np.uint16), "a", 10**9 + i * 10**6, i),
                      "b": Frame(rng.integers(0, 256, (300, 400, 3), dtype=np.uint8), "b", 10**9 + i * 10**6 + 5, i)}
            w.write_set(CaptureSet.from_frames(i, frames, cams))
            print(i, flush=True)
""")


def child_images(i):
    rng = np.random.default_rng(i)
    return {"a": rng.integers(0, 65536, (300, 400), dtype=np.uint16), "b": rng.integers(0, 256, (300, 400, 3), dtype=np.uint8)}


@pytest.mark.parametrize("seed, compression", [(1, "none"), (2, "none"), (3, "lz4")])
def test_sigkill_loses_at_most_the_set_being_written(tmp_path, seed, compression):
    from mcap.stream_reader import StreamReader

    rng = np.random.default_rng(seed)
    path = tmp_path / "s"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path), compression], stdout=subprocess.PIPE, text=True)
    target = int(rng.integers(2, 9))
    printed = -1
    try:
        while printed < target:
            line = proc.stdout.readline()
            assert line, "the writer process ended early"
            printed = int(line)
        time.sleep(float(rng.uniform(0, 0.03)))
        proc.send_signal(signal.SIGKILL)
        rest = proc.communicate(timeout=30)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    printed = max([printed] + [int(x) for x in rest.split()])
    assert proc.returncode == -signal.SIGKILL

    # before any repair: what the manifest lists reads back intact
    r = SessionReader(path)
    assert r.status == "recording" and len(r) >= printed + 1
    for i in range(len(r)):
        cs = r.read_set(i)
        assert cs.index == i
        for c, img in child_images(i).items():
            np.testing.assert_array_equal(cs.frames[c].image, img)
    # the last segment has no footer, yet mcap's stream reader reads every segment up to its torn
    # end: the set records it finds are the complete sets
    n_records = 0
    for seg in sorted((path / "segments").glob("*.mcap")):
        with open(seg, "rb") as f:
            try:
                for rec in StreamReader(f, validate_crcs=True).records:
                    n_records += type(rec).__name__ == "Message" and rec.channel_id == 3
            except Exception:  # EndOfFile or a torn record at the end
                pass
    assert n_records in (printed + 1, printed + 2)
    r.close()
    rep = verify_session(path)
    assert not rep.ok and any("recording" in p for p in rep.problems)

    repaired = repair_session(path)
    assert repaired.rewritten and repaired.status == "interrupted"
    m = len(repaired.salvaged)
    assert repaired.salvaged == list(range(m)) and m == n_records, (printed, n_records, repaired)
    assert repaired.segments_kept >= 1 or m <= 3
    after = verify_session(path)
    assert after.ok, after.problems
    r = SessionReader(path)
    assert len(r) == m and r.status == "interrupted"
    for i in (0, m - 1):
        cs = r.read_set(i)
        for c, img in child_images(i).items():
            np.testing.assert_array_equal(cs.frames[c].image, img)
    assert not (path / S.REPAIR_BACKUP).exists() and not (path / S.REPAIR_TMP).exists()


def abandon(w: SessionWriter) -> None:
    """Stop a writer the way a crash would: no footer, no final manifest, its lock released."""
    w._seg.close_fd()
    S.files._unlock_session(w._lock)
    w._closed = True


def test_live_session_is_not_repaired(tmp_path):
    w = SessionWriter(tmp_path / "s", cameras=CAMS)
    w.write_set(make_set(0))
    with pytest.raises(SessionError, match="being written"):
        repair_session(tmp_path / "s")
    assert any("being written (a writer holds its lock)" in p for p in verify_session(tmp_path / "s").problems)
    assert len(SessionReader(tmp_path / "s")) == 1  # reading a live session is fine
    w.write_set(make_set(1))
    w.close()
    assert verify_session(tmp_path / "s").ok and repair_session(tmp_path / "s").rewritten is False


def test_repair_manifest_behind_and_ahead(tmp_path):
    # behind: the segment holds a set the manifest does not list (killed between fsync and manifest)
    a = tmp_path / "behind"
    w = SessionWriter(a, cameras=CAMS, segment_sets=10)
    sets = [make_set(i) for i in range(4)]
    for cs in sets[:3]:
        w.write_set(cs)
    before = (a / "manifest.json").read_bytes()
    w.write_set(sets[3])
    abandon(w)
    (a / "manifest.json").write_bytes(before)
    assert len(SessionReader(a)) == 3
    probs = verify_session(a).problems
    assert any("set 3 complete in the segment but not in the manifest" in p for p in probs), probs
    seg_before = (a / "segments" / "000000.mcap").read_bytes()
    rep = repair_session(a)
    assert rep.salvaged == [0, 1, 2, 3] and rep.dropped == []
    assert (a / "segments" / "000000.mcap.orig").read_bytes() == seg_before  # the input is kept
    assert (a / "manifest.json.orig").read_bytes() == before
    assert set(rep.originals) == {a / "segments" / "000000.mcap.orig", a / "manifest.json.orig"}
    assert verify_session(a).ok
    for got, want in zip(SessionReader(a), sets):
        assert_same_set(got, want)

    # ahead: the manifest lists a set whose end is gone from the segment
    b = tmp_path / "ahead"
    w = SessionWriter(b, cameras=CAMS, segment_sets=10)
    for cs in sets:
        w.write_set(cs)
    abandon(w)
    seg = b / "segments" / "000000.mcap"
    os.truncate(seg, seg.stat().st_size - 50)
    probs = verify_session(b).problems
    assert any("truncated" in p for p in probs) and any("set 3 listed in segments/000000.mcap but not found" in p
                                                        for p in probs), probs
    c = tmp_path / "torn-image"  # the same, cut in the middle of set 3's image of camera b
    shutil.copytree(b, c)
    img = sets[3].frames["b"].image.tobytes()
    seg_c = c / "segments" / "000000.mcap"
    os.truncate(seg_c, find(seg_c.read_bytes(), img) + len(img) // 2)
    rep = repair_session(b)
    assert rep.salvaged == [0, 1, 2] and len(rep.dropped) == 1 and "set 3" in rep.dropped[0]
    assert verify_session(b).ok and SessionReader(b).manifest["status"] == "interrupted"
    rep = repair_session(c)
    assert rep.salvaged == [0, 1, 2] and len(rep.dropped) == 1, rep.dropped
    assert rep.dropped[0].startswith("segments/000000.mcap: set 3: incomplete (images of a without a set record")
    assert verify_session(c).ok


def test_repair_without_manifest(tmp_path, rig_files):
    rig, calibs = rig_files
    sets = write_session(tmp_path / "s", n=5, segment_sets=2, rig_layout=rig, calibrations=calibs, compression="zstd")
    uid = SessionReader(tmp_path / "s").manifest["uuid"]
    (tmp_path / "s" / "manifest.json").unlink()
    (tmp_path / "s" / "rig.toml").unlink()
    rep = repair_session(tmp_path / "s")
    assert rep.salvaged == [0, 1, 2, 3, 4] and rep.segments_kept == 3
    assert verify_session(tmp_path / "s").ok
    r = SessionReader(tmp_path / "s")
    assert r.rig_layout == rig.read_text() and r.manifest["compression"] == "zstd"
    assert r.manifest["uuid"] == uid and len(uid) == 36              # the session keeps its identity
    for got, want in zip(r, sets):
        assert_same_set(got, want)


# ---- full disk ---------------------------------------------------------------------------------

class FailAfter:
    """os.writev that writes ``budget`` bytes in all, then (part of a buffer, then) ENOSPC."""

    def __init__(self, budget: int, err: int = errno.ENOSPC):
        self.budget, self.err, self.real = budget, err, os.writev

    def __call__(self, fd, bufs):
        total = sum(memoryview(b).nbytes for b in bufs)
        if total <= self.budget:
            self.budget -= total
            return self.real(fd, bufs)
        if self.budget > 0:  # a partial write first, as a real full disk does
            first = memoryview(bufs[0]).cast("B")[:self.budget]
            n = self.real(fd, [first])
            self.budget -= n
            return n
        raise OSError(self.err, os.strerror(self.err))


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EDQUOT, errno.EFBIG])
def test_disk_full_injected(tmp_path, monkeypatch, err):
    path = tmp_path / "s"
    w = SessionWriter(path, cameras=CAMS, segment_sets=3)
    sets = [make_set(i) for i in range(40)]
    written = []
    monkeypatch.setattr(os, "writev", FailAfter(35_000, err))
    with pytest.raises(DiskFullError) as info:
        for cs in sets:
            w.write_set(cs)
            written.append(cs)
    assert str(info.value).startswith(str(path)) and "discarded" in str(info.value)
    assert 3 <= len(written) < 40 and w.sets_written == len(written)
    with pytest.raises(DiskFullError):  # still full: the writer keeps refusing, cleanly
        w.write_set(sets[len(written)])
    monkeypatch.undo()  # closing writes the footer; with the reserve released there is room for it
    w.close("disk-full", "disk full")
    r = SessionReader(path)
    assert r.status == "disk-full" and len(r) == len(written)
    for got, want in zip(r, written):
        assert_same_set(got, want)
    rep = verify_session(path)
    assert rep.ok, rep.problems


def test_disk_full_while_writing_the_manifest(tmp_path, monkeypatch):
    path = tmp_path / "s"
    w = SessionWriter(path, cameras=CAMS)
    w.write_set(make_set(0))
    size = (path / "segments" / "000000.mcap").stat().st_size

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("panocal.session.writer.atomic_write_bytes", full)
    with pytest.raises(DiskFullError):
        w.write_set(make_set(1))
    assert (path / "segments" / "000000.mcap").stat().st_size == size  # the set was cut off again
    monkeypatch.undo()
    w.write_set(make_set(2))  # space came back
    w.close()
    assert [cs.index for cs in SessionReader(path)] == [0, 2]
    assert verify_session(path).ok


def _mount_tmpfs(where: Path, size: str) -> bool:
    if not sys.platform.startswith("linux") or os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    where.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True)
    return r.returncode == 0


def test_disk_full_real_filesystem(tmp_path):
    mnt = tmp_path / "small"
    if not _mount_tmpfs(mnt, "3m"):
        pytest.skip("cannot mount a small tmpfs here (needs root on Linux)")
    try:
        path = mnt / "s"
        written = []
        with pytest.raises(DiskFullError):
            with SessionWriter(path, cameras=CAMS, segment_sets=4) as w:
                for i in range(1000):
                    cs = make_set(i, shape=(120, 160))
                    w.write_set(cs)
                    written.append(cs)
        assert len(written) >= 5
        r = SessionReader(path)
        assert r.status == "disk-full" and len(r) == len(written) and "DiskFullError" in r.manifest["reason"]
        for got, want in zip(r, written):
            assert_same_set(got, want)
        rep = verify_session(path)
        assert rep.ok, rep.problems
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


# ---- damage ----------------------------------------------------------------------------------

def find(data: bytes, needle: bytes) -> int:
    at = data.find(needle)
    assert at >= 0 and data.find(needle, at + 1) < 0
    return at


@pytest.mark.parametrize("camera, compression", [("b", "none"), ("c", "none"), ("a", "zstd")])
def test_flipped_image_byte_is_named(tmp_path, camera, compression):
    path = tmp_path / "s"
    sets = write_session(path, n=5, missing_at=(), compression=compression)
    seg = path / "segments" / "000000.mcap"
    data = bytearray(seg.read_bytes())
    if compression == "none":
        img = sets[3].frames[camera].image.tobytes()
        at = find(bytes(data), img) + len(img) // 3
    else:  # a byte inside the compressed chunk of set 3's image
        r = SessionReader(path)
        scan = r._scan(0)
        loc = scan.set_by_index()[3].images[camera]
        at = loc.payload_offset + loc.payload_len // 2
    data[at] ^= 0x10
    seg.write_bytes(bytes(data))
    rep = verify_session(path)
    assert not rep.ok
    want = f"segments/000000.mcap: set 3 camera {camera}: "
    named = [p for p in rep.problems if p.startswith(want)]
    assert named and ("checksum mismatch" in named[0] or "undecodable" in named[0] or "decompress" in named[0]), rep.problems
    if compression == "none":
        assert rep.problems[0] == want + "checksum mismatch"
        with pytest.raises(SessionError, match=f"set 3 camera {camera}: checksum mismatch"):
            SessionReader(path).read_set(3)
    rep = repair_session(path)
    assert rep.salvaged == [0, 1, 2, 4] and any("set 3" in d for d in rep.dropped)
    assert verify_session(path).ok


def test_undecompressable_chunk_is_named(tmp_path):
    path = tmp_path / "s"
    write_session(path, n=5, missing_at=(), compression="zstd")
    loc = SessionReader(path)._scan(0).set_by_index()[3].images["a"]
    seg = path / "segments" / "000000.mcap"
    data = bytearray(seg.read_bytes())
    data[loc.payload_offset:loc.payload_offset + 4] = b"\0\0\0\0"  # the zstd frame's magic
    seg.write_bytes(bytes(data))
    probs = verify_session(path).problems
    assert probs[0].startswith("segments/000000.mcap: set 3 camera a: chunk unreadable: cannot decompress it"), probs
    assert len(probs) == 1, probs
    with pytest.raises(SessionError, match="set 3 camera a"):
        SessionReader(path).read_set(3)
    assert repair_session(path).salvaged == [0, 1, 2, 4]


def test_flipped_byte_anywhere_is_detected(tmp_path):
    src = tmp_path / "src"
    write_session(src, n=3)
    size = json.loads((src / "manifest.json").read_text())["segments"][0]["bytes"]
    rng = np.random.default_rng(7)
    for k, at in enumerate([0, 9, 40, 300] + list(rng.integers(0, size, 12))):
        dst = tmp_path / f"c{k}"
        shutil.copytree(src, dst)
        seg = dst / "segments" / "000000.mcap"
        data = bytearray(seg.read_bytes())
        data[int(at)] ^= 0x01
        seg.write_bytes(bytes(data))
        rep = verify_session(dst)
        assert not rep.ok, f"a flipped byte at offset {at} went unnoticed"
        assert all("\n" not in p for p in rep.problems)


def test_missing_truncated_and_manifest_damage(tmp_path):
    src = tmp_path / "src"
    write_session(src, n=6, segment_sets=2)
    a = tmp_path / "missing"
    shutil.copytree(src, a)
    (a / "segments" / "000001.mcap").unlink()
    assert verify_session(a).problems == ["segments/000001.mcap: missing (the manifest lists sets 2-3 in it)"]

    b = tmp_path / "truncated"
    shutil.copytree(src, b)
    seg = b / "segments" / "000002.mcap"
    os.truncate(seg, seg.stat().st_size // 2)
    probs = verify_session(b).problems
    assert any(p.startswith("segments/000002.mcap: truncated") for p in probs), probs

    c = tmp_path / "manifest"
    shutil.copytree(src, c)
    text = (c / "manifest.json").read_text()
    (c / "manifest.json").write_text(text[:len(text) // 2])
    probs = verify_session(c).problems
    assert probs[0].startswith("manifest.json: unreadable") and len(probs) == 1, probs
    with pytest.raises(SessionError, match="manifest.json: unreadable"):
        SessionReader(c)
    rep = repair_session(c)
    assert rep.salvaged == list(range(6)) and verify_session(c).ok

    d = tmp_path / "disagrees"
    shutil.copytree(src, d)
    man = json.loads((d / "manifest.json").read_text())
    man["sets"][1]["timestamp_ns"] += 1
    man["segments"][0]["crc32"] = "00000000"
    (d / "manifest.json").write_text(json.dumps(man))
    probs = verify_session(d).problems
    assert any(p.startswith("manifest.json: set 1: timestamp_ns is") for p in probs), probs
    assert any(p.startswith("segments/000000.mcap: checksum mismatch") for p in probs), probs

    e = tmp_path / "stray"
    shutil.copytree(src, e)
    shutil.copy(e / "segments" / "000000.mcap", e / "segments" / "000009.mcap")
    assert verify_session(e).problems == ["segments/000009.mcap: not listed in the manifest"]


# ---- export ------------------------------------------------------------------------------------

def test_export(tmp_path):
    import cv2

    sets = write_session(tmp_path / "s", n=3)
    calls = []
    rep = export_session(tmp_path / "s", tmp_path / "out", progress=lambda *a: calls.append(a))
    assert rep.sets == 3 and rep.images == 8 and calls[-1] == ("export", 3, 3)
    for cs in sets:
        for c, f in cs.frames.items():
            img = cv2.imread(str(tmp_path / "out" / c / f"{cs.index:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert img.dtype == f.image.dtype
            np.testing.assert_array_equal(img, f.image)
    assert not (tmp_path / "out" / "b" / "000002.png").exists()
    lines = (tmp_path / "out" / "timestamps.csv").read_text().splitlines()
    assert lines[0] == "set,camera,timestamp_ns,sequence,skew_ns,complete" and len(lines) == 1 + 9
    assert lines[1] == f"0,a,{sets[0].frames['a'].timestamp_ns},0,{sets[0].skew_ns},1"
    assert lines[8] == f"2,b,,,{sets[2].skew_ns},0"
