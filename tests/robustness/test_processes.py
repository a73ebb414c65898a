"""``panocal reprocess`` and its processes: killed with SIGKILL, it leaves no worker (nor resource
tracker) behind writing into its output folder, and two runs never write one output folder at once
(a lock that dies with its holder)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from panocal.reprocess.synthetic import synthetic_session

PANOCAL = str(Path(sys.executable).parent / "panocal")
pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")


def _stat(pid: int) -> tuple[str, int, int] | None:
    """(state, ppid, pgid) of a process from /proc/PID/stat, None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # after "pid (comm) "
    return fields[0], int(fields[1]), int(fields[2])


def _group(pgid: int) -> dict[int, tuple[str, int]]:
    """Live (not zombie) processes of process group ``pgid``: pid -> (state, ppid)."""
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            st = _stat(int(d))
            if st is not None and st[2] == pgid and st[0] not in ("Z", "X"):
                out[int(d)] = (st[0], st[1])
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _wait(cond, timeout: float, step: float = 0.05):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = cond()
        if v:
            return v
        time.sleep(step)
    return cond()


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("procs")
    with pytest.MonkeyPatch.context() as mp:  # the panorama cache in root while the session is used
        mp.setenv("PANOCAL_CACHE", str(root / "cache"))
        yield synthetic_session(root / "take3", sets=6, size=160, seed=1)


def _start(session, out, cwd):
    """``panocal reprocess`` with 2 process workers, in a process group of its own (its pid)."""
    return subprocess.Popen([PANOCAL, "reprocess", str(session), "-o", str(out), "--executor", "process",
                             "--workers", "2"], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("panocal: "), err
    assert "internal error" not in lines[0] and "Traceback" not in err
    return lines[0]


def test_kill_9_of_reprocess_leaves_no_worker_and_its_lock_blocks_a_second_run_only_while_alive(session, tmp_path):
    out = tmp_path / "out"
    parent = _start(session, out, tmp_path)
    pgid = parent.pid
    try:
        # the workers exist and have begun writing sets
        workers = _wait(lambda: [p for p in _group(pgid) if p != parent.pid and "spawn_main" in _cmdline(p)]
                        if (out / session.name / "sets").is_dir() else [], timeout=120)
        assert len(workers) == 2, (parent.poll(), parent.stderr.read() if parent.poll() is not None else "")
        # a second run on the same OUT is refused while the first runs, naming the folder and the
        # holder (the first run's workers are stopped meanwhile, so it cannot finish first)
        for w in workers:
            os.kill(w, signal.SIGSTOP)
        try:
            second = subprocess.run([PANOCAL, "reprocess", str(session), "-o", str(out), "--executor", "inline"],
                                    cwd=tmp_path, capture_output=True, text=True, timeout=120)
        finally:
            for w in workers:
                os.kill(w, signal.SIGCONT)
        assert second.returncode == 1
        line = _one_line(second.stderr)
        assert str(out) in line and f"pid {parent.pid}" in line
        assert parent.poll() is None, "the first run must still be running for this test"
        before = set(_group(pgid)) - {parent.pid}
        assert set(workers) <= before
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        # within a few seconds no process of the run is left (workers, resource tracker)
        left = _wait(lambda: not (set(_group(pgid)) - {parent.pid}), timeout=5.0)
        assert left, {p: _cmdline(p) for p in _group(pgid)}
    finally:
        try:
            os.killpg(pgid, signal.SIGKILL)  # the group we started: clean up whatever survived
        except ProcessLookupError:
            pass
        if parent.poll() is None:
            parent.wait(10)
    # the dead run's lock does not block: a rerun works and finishes every set
    rerun = subprocess.run([PANOCAL, "reprocess", str(session), "-o", str(out), "--executor", "process",
                            "--workers", "2"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert "6 sets:" in rerun.stdout and "0 failed" in rerun.stdout


def test_the_lock_of_the_library_call(session, tmp_path):
    """The lock is taken by :func:`panocal.reprocess.reprocess` (not only the CLI), released when it
    returns, and names the holder."""
    from panocal.errors import PanocalError
    from panocal.reprocess.runner import LOCK, output_lock

    out = tmp_path / "out"
    with output_lock(out):
        assert (out / LOCK).read_text().split()[0] == str(os.getpid())
        # another open file description of the same lock (as a second process would have) is refused
        with pytest.raises(PanocalError, match=rf"{out}: .*pid {os.getpid()}"):
            with output_lock(out):
                pass
    with output_lock(out):  # released: taken again
        pass


_CHILD = """
import sys, time
from panocal.reprocess import executors
if sys.argv[1] == "watchdog-only":
    executors.sys.platform = "elsewhere"  # no prctl: the getppid watchdog alone
executors.die_with_parent(int(sys.argv[2]))
print("ready", flush=True)
time.sleep(60)
"""
_PARENT = """
import os, subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", sys.argv[1], sys.argv[2], str(os.getpid())], stdout=subprocess.PIPE)
child.stdout.readline()
print(child.pid, flush=True)
time.sleep(60)
"""


@pytest.mark.parametrize("how", ["prctl+watchdog", "watchdog-only"])
def test_a_worker_dies_with_its_parent(how, tmp_path):
    """:func:`die_with_parent`: the child of a parent killed with SIGKILL is gone within a second,
    through PR_SET_PDEATHSIG and, where that is missing, the watchdog thread alone."""
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, _CHILD, how], stdout=subprocess.PIPE, text=True,
                              cwd=tmp_path, start_new_session=True)
    try:
        child = int(parent.stdout.readline())
        assert _stat(child) is not None and _stat(child)[1] == parent.pid
        t = time.monotonic()
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        gone = _wait(lambda: _stat(child) is None or _stat(child)[0] in ("Z", "X"), timeout=3.0, step=0.01)
        assert gone, f"child {child} still alive {time.monotonic() - t:.1f} s after its parent was killed"
        assert time.monotonic() - t < (0.3 if how == "prctl+watchdog" else 1.5)
    finally:
        try:
            os.killpg(parent.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_the_writers_crc32_is_zlibs_bit_for_bit_and_several_times_faster(tmp_path, monkeypatch):
    """The recorder's per-image crc32 (48 MB per set of four 12 MP cameras) was its main CPU cost,
    which decides its speed while another process takes a core (bench/record.py). It now goes
    through zlib-ng's vectorised crc32: the same values as zlib's (verify checks those), several
    times faster, and it is what the writer uses for every image."""
    import zlib

    import numpy as np

    import panocal.session as S
    from panocal.session import CaptureSet, Frame

    rng = np.random.default_rng(1)
    for n in (0, 1, 7, 4096, 65537, 1 << 20):
        b = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert S.crc32(b) == zlib.crc32(b)
        assert S.crc32(b[n // 3:], S.crc32(b[:n // 3])) == zlib.crc32(b)  # running values chain alike
        assert S.crc32(b, 0x12345678) == zlib.crc32(b, 0x12345678)
    img16 = rng.integers(0, 65536, (300, 400), dtype=np.uint16)
    assert S.crc32(memoryview(img16).cast("B")) == zlib.crc32(img16.tobytes())

    big = memoryview(rng.integers(0, 256, 12_000_000, dtype=np.uint8)).cast("B")

    def best(fn) -> float:
        out = float("inf")
        for _ in range(5):
            t = time.perf_counter()
            fn(big)
            out = min(out, time.perf_counter() - t)
        return out

    fast, slow = best(S.crc32), best(zlib.crc32)
    assert fast * 2.5 <= slow, f"crc32 of 12 MB: {fast * 1e3:.1f} ms, zlib's {slow * 1e3:.1f} ms"

    # the writer computes every image's crc32 with it, and stores zlib's value
    calls = []
    real = S.format._crc32
    monkeypatch.setattr(S.format, "_crc32", lambda data, value=0: calls.append(memoryview(data).nbytes) or real(data, value))
    cams = ("c0", "c1")
    imgs = [rng.integers(0, 256, (1200, 1000), dtype=np.uint8) for _ in cams]  # above the pool's 1 MiB
    with S.SessionWriter(tmp_path / "s", cameras=cams) as w:
        w.write_set(CaptureSet.from_frames(0, {c: Frame(im, c, 1000, 0, {}) for c, im in zip(cams, imgs)}, cams))
    assert calls.count(imgs[0].nbytes) == len(cams)
    assert S.verify_session(tmp_path / "s").ok
    r = S.SessionReader(tmp_path / "s")
    try:
        cs = r.read_set(0)
        assert all(np.array_equal(cs.frames[c].image, im) for c, im in zip(cams, imgs))
    finally:
        r.close()


def test_the_manifest_is_written_while_the_segment_is_flushed_and_never_lists_a_set_not_on_disk(tmp_path, monkeypatch):
    """Per set the writer fsyncs the segment and writes the manifest at the same time (they share
    the journal commit: ~7 ms less per set measured here), renaming the new manifest in only once
    both are on disk; a failed segment fsync discards the set and leaves the old manifest."""
    import errno
    import json
    import threading

    import numpy as np

    import panocal.session as S
    from panocal.session import CaptureSet, Frame

    cams = ("c0", "c1")
    img = np.arange(64 * 80, dtype=np.uint16).reshape(64, 80)

    def a_set(i):
        return CaptureSet.from_frames(i, {c: Frame(img, c, 1000 + i, i, {}) for c in cams}, cams)

    w = S.SessionWriter(tmp_path / "s", cameras=cams)
    w.write_set(a_set(0))
    events = []
    real_fsync, real_write = os.fsync, S.writer.atomic_write_bytes
    fail = threading.Event()

    def fsync(fd):
        if w._seg is not None and fd == w._seg.fd:
            events.append("segment fsync starts")
            time.sleep(0.3)
            if fail.is_set():
                raise OSError(errno.ENOSPC, "No space left on device")
            real_fsync(fd)
            events.append("segment fsync ends")
        else:
            real_fsync(fd)

    def write(path, data, **kw):
        events.append(f"write {Path(path).name}")
        return real_write(path, data, **kw)

    monkeypatch.setattr(S.writer.os, "fsync", fsync)
    monkeypatch.setattr(S.writer, "atomic_write_bytes", write)
    w.write_set(a_set(1))
    assert events.index("write .manifest.json.next") < events.index("segment fsync ends"), events
    assert [s["index"] for s in S.SessionReader(tmp_path / "s").manifest["sets"]] == [0, 1]
    fail.set()
    with pytest.raises(S.DiskFullError):
        w.write_set(a_set(2))
    man = json.loads((tmp_path / "s" / "manifest.json").read_text())
    assert [s["index"] for s in man["sets"]] == [0, 1] and not (tmp_path / "s" / ".manifest.json.next").exists()
    fail.clear()
    w.write_set(a_set(3))
    monkeypatch.undo()
    w.close()
    assert [cs.index for cs in S.SessionReader(tmp_path / "s")] == [0, 1, 3]
    assert S.verify_session(tmp_path / "s").ok


def test_kill_9_of_reprocess_on_dask_leaves_no_worker(session, tmp_path):
    """The Dask executor's local cluster: its worker processes (distributed's nanny children) go
    with the run too, so ``--executor dask`` leaves nothing behind writing into OUT either."""
    pytest.importorskip("distributed")
    out = tmp_path / "out"
    parent = subprocess.Popen([PANOCAL, "reprocess", str(session), "-o", str(out), "--executor", "dask",
                               "--workers", "2"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, start_new_session=True)
    pgid = parent.pid
    try:
        workers = _wait(lambda: [p for p in _group(pgid) if p != parent.pid]
                        if (out / session.name / "sets").is_dir() else [], timeout=180)
        assert workers, (parent.poll(), parent.stderr.read() if parent.poll() is not None else "")
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        left = _wait(lambda: not (set(_group(pgid)) - {parent.pid}), timeout=10.0)
        assert left, {p: _cmdline(p) for p in _group(pgid)}
    finally:
        try:
            os.killpg(pgid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        if parent.poll() is None:
            parent.wait(10)
