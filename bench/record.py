"""Benchmark: recording four synthetic 12-megapixel cameras (4000x3000 uint8, bayer-like) to a session.

Measures, in the same run and on the same file system:
  * the disk's own sequential write speed, as the same bytes written in image-sized blocks with an
    fsync after each set's four (the durability the session writer gives), three ways: plain
    os.write (a `dd`-like floor); os.write with the write-back of each block started at once
    (sync_file_range, as the session writer does); O_DIRECT (the device itself, no page cache).
    The fastest of them in each round is "the disk";
  * SessionWriter without compression: sustained sets/s and MB/s, and its ratio to the disk;
  * SessionWriter with zstd and lz4: sets/s, MB/s of image data, and the compression ratio;
  * for each, the CPU time this process spent per set (all its threads, user + system: the copies
    into the page cache, the crc32s, compression), which is what a competing load takes from it.
Each of them twice: on the machine as it is ("idle"), and with a competing load of ``--load``
busy cores (default 1: a process spinning in a loop, as a live view or another program on a field
laptop would), started before and stopped after that condition's turn.
The methods take turns, round after round, so a change in disk or machine load during the run
affects them all alike; each figure is the median over the rounds, the headline the median of the
per-round ratios. The images are generated once (a textured, noisy, bayer-modulated pattern: sensor
noise is what limits lossless compression); only the writing is timed (open and close are not).
"The disk" is always the fastest floor of the same round measured *idle* (the disk's own speed),
so the loaded ratio says how much of the disk the writer keeps while another process takes a core.

    python bench/record.py [--sets 24] [--rounds 4] [--load 1] [--dir DIR] [--no-compression]

--dir defaults to a temporary folder in the repository (the same disk; /tmp may be tmpfs).
The last line is the headline: the uncompressed recording rate over the disk's, idle and loaded.
"""

from __future__ import annotations

import argparse
import contextlib
import mmap
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from panocal.session import CaptureSet, Frame, SessionWriter
from panocal.session.files import _start_writeback as _writeback

CAMERAS = ("cam0", "cam1", "cam2", "cam3")
H, W = 3000, 4000


def make_images(seed: int = 0) -> list[np.ndarray]:
    """Four distinct 4000x3000 uint8 images: smooth texture, edges, a Bayer gain pattern, noise."""
    rng = np.random.default_rng(seed)
    y = np.linspace(0, 1, H, dtype=np.float32)[:, None]
    x = np.linspace(0, 1, W, dtype=np.float32)[None, :]
    base = 110 + 50 * np.sin(23 * x + 3 * np.sin(7 * y)) * np.cos(17 * y) + 30 * (np.sin(90 * x) * np.sin(70 * y) > 0.3)
    gain = np.ones((2, 2), np.float32) * [[0.8, 1.0], [1.0, 0.6]]  # R G / G B
    base = base * np.tile(gain, (H // 2, W // 2))
    noise = rng.normal(0, 2.5, (H, W)).astype(np.float32)
    img = np.clip(base + noise, 0, 255).astype(np.uint8)
    return [np.roll(img, 97 * k, axis=1) for k in range(len(CAMERAS))]


def fs_type(path: Path) -> str:
    """The file system type of ``path`` (Linux /proc/mounts), or '?'."""
    try:
        best, kind = "", "?"
        real = str(path.resolve())
        for line in Path("/proc/mounts").read_text().splitlines():
            parts = line.split()
            mnt = parts[1]
            if (real == mnt or real.startswith(mnt.rstrip("/") + "/")) and len(mnt) > len(best):
                best, kind = mnt, parts[2]
        return kind
    except OSError:
        return "?"


# a busy loop that ends when its parent does (checked every ~10 ms), so a killed bench leaves none
_SPIN = """import os
parent = os.getppid()
while os.getppid() == parent:
    for _ in range(200000):
        pass
"""


@contextlib.contextmanager
def busy_cores(n: int):
    """``n`` processes each spinning on a core for the ``with`` block (a competing CPU load)."""
    procs = [subprocess.Popen([sys.executable, "-c", _SPIN]) for _ in range(n)]
    try:
        time.sleep(0.3 if n else 0)  # running before the timing starts
        yield
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def run_floor(where: Path, images, n_sets: int, mode: str = "plain") -> tuple[float, int, float]:
    """Seconds to write ``n_sets`` sets as raw image-sized blocks with an fsync after each set's four,
    the bytes written and the CPU seconds this process spent (all threads, user + system). ``mode``: "plain" (os.write), "writeback" (os.write, then write-back of
    each block started at once with sync_file_range, as the session writer does) or "direct"
    (O_DIRECT from page-aligned buffers: the device's own speed, no page cache)."""
    p = where / f"floor-{mode}.bin"
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | (os.O_DIRECT if mode == "direct" else 0)
    if mode == "direct":  # page-aligned copies, padded to a multiple of 4096 bytes
        views = []
        for im in images:
            n = -(-im.nbytes // 4096) * 4096
            buf = mmap.mmap(-1, n)
            buf[:im.nbytes] = memoryview(im).cast("B")
            views.append(memoryview(buf))
    else:
        views = [memoryview(im).cast("B") for im in images]
    fd = os.open(p, flags, 0o644)
    n = 0
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n_sets):
            for v in views:
                start = n
                while v:
                    k = os.write(fd, v)
                    n += k
                    v = v[k:]
                if mode == "writeback" and _writeback is not None:
                    _writeback(fd, start, n - start)
            os.fsync(fd)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        os.close(fd)
        p.unlink()
    return dt, n, cpu


def direct_io_works(where: Path) -> bool:
    try:
        run_floor(where, [np.zeros(4096, np.uint8)], 1, "direct")
        return True
    except (OSError, AttributeError):
        return False


def run_record(where: Path, images, n_sets: int, compression: str, start_index: int) -> tuple[float, int, float]:
    """Seconds to write ``n_sets`` sets with SessionWriter (write_set calls only); bytes written;
    CPU seconds of this process meanwhile (all threads: the writer's and its crc32 thread's)."""
    path = where / f"session-{compression}"
    w = SessionWriter(path, cameras=CAMERAS, compression=compression)
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(start_index, start_index + n_sets):
            t = 1_000_000_000 + i * 100_000_000
            frames = {c: Frame(images[k], c, t + k * 1000, i, {"exposure_us": 5000}) for k, c in enumerate(CAMERAS)}
            w.write_set(CaptureSet.from_frames(i, frames, CAMERAS, trigger=i))
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        w.close()
        return dt, w.bytes_written, cpu
    finally:
        w.close()
        shutil.rmtree(path, ignore_errors=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", type=int, default=24, help="sets per method and condition in all (default 24)")
    ap.add_argument("--rounds", type=int, default=4, help="turns the methods take (default 4)")
    ap.add_argument("--load", type=int, default=1, help="busy cores of the competing load (default 1; 0: idle only)")
    ap.add_argument("--dir", type=Path, help="where to write (default: a temporary folder beside the repository)")
    ap.add_argument("--no-compression", action="store_true", help="skip the zstd and lz4 runs")
    args = ap.parse_args()

    repo = Path(__file__).resolve().parents[1]
    base = args.dir or repo
    base.mkdir(parents=True, exist_ok=True)
    where = Path(tempfile.mkdtemp(prefix=".panocal-bench-record-", dir=base))
    kind = fs_type(where)
    print(f"writing to {where} ({kind}), {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start")
    if kind in ("tmpfs", "ramfs"):
        print("warning: that is a RAM file system, not a disk: pass --dir on the disk to record to")
    images = make_images()
    set_bytes = sum(im.nbytes for im in images)
    per_round = max(1, args.sets // args.rounds)
    floors = ["plain"] + (["writeback"] if _writeback is not None else []) + (["direct"] if direct_io_works(where) else [])
    methods = [f"floor-{f}" for f in floors] + ["none"] + ([] if args.no_compression else ["zstd", "lz4"])
    conditions = ["idle"] + ([f"load{args.load}"] if args.load > 0 else [])
    times: dict[tuple[str, str], list[float]] = {(c, m): [] for c in conditions for m in methods}
    written: dict[tuple[str, str], int] = {(c, m): 0 for c in conditions for m in methods}
    cpus: dict[tuple[str, str], list[float]] = {(c, m): [] for c in conditions for m in methods}
    try:
        run_record(where, images, 1, "none", 0)  # warm up (imports, first allocation)
        for r in range(args.rounds):
            for c in conditions:
                with busy_cores(args.load if c != "idle" else 0):
                    for m in methods:
                        if m.startswith("floor-"):
                            dt, n, cpu = run_floor(where, images, per_round, m[len("floor-"):])
                        else:
                            dt, n, cpu = run_record(where, images, per_round, m, r * per_round)
                        times[c, m].append(dt / per_round)
                        cpus[c, m].append(cpu / per_round)
                        written[c, m] += n
    finally:
        shutil.rmtree(where, ignore_errors=True)

    labels = {"floor-plain": "disk: os.write + fsync", "floor-writeback": "disk: + early write-back",
              "floor-direct": "disk: O_DIRECT + fsync"}
    # the disk's speed in each round: the fastest of the floors in that round, idle
    disk = [min(times["idle", f"floor-{f}"][r] for f in floors) for r in range(args.rounds)]
    disk_t = statistics.median(disk)
    print(f"{len(CAMERAS)} cameras x {W}x{H} uint8 = {set_bytes / 1e6:.1f} MB per set; {per_round} sets x "
          f"{args.rounds} rounds per method and condition; medians over the rounds; 'vs disk': against the fastest "
          f"floor, idle; load{args.load}: with {args.load} busy core(s) competing")
    print(f"{'condition':<10}{'method':<28}{'sets/s':>8}{'image MB/s':>12}{'disk MB/s':>11}{'ratio':>8}{'vs disk':>9}"
          f"{'CPU ms/set':>12}")
    for c in conditions:
        for m in methods:
            t = statistics.median(times[c, m])
            raw = set_bytes * len(times[c, m]) * per_round
            comp = raw / written[c, m] if written[c, m] else float("nan")
            label = labels.get(m, f"SessionWriter {m}")
            print(f"{c:<10}{label:<28}{1 / t:>8.2f}{set_bytes / t / 1e6:>12.0f}{set_bytes / comp / t / 1e6:>11.0f}"
                  f"{comp:>7.2f}x{disk_t / t:>8.2f}x{1e3 * statistics.median(cpus[c, m]):>12.1f}")
    ratios = {c: [d / n for d, n in zip(disk, times[c, "none"])] for c in conditions}
    for c in conditions:
        print(f"per-round record/disk (uncompressed, {c}): {', '.join(f'{x:.2f}' for x in ratios[c])}; "
              f"record/plain-write floor ({c}): "
              f"{statistics.median(times[c, 'floor-plain']) / statistics.median(times[c, 'none']):.2f}x")
    head = f"record/disk uncompressed: {statistics.median(ratios['idle']):.2f}x idle"
    if len(conditions) > 1:
        c = conditions[1]
        # the disk as fast as it goes under the same load, same round
        same = [min(times[c, f"floor-{f}"][r] for f in floors) / times[c, "none"][r] for r in range(args.rounds)]
        head += (f", {statistics.median(ratios[c]):.2f}x with {args.load} busy core(s) "
                 f"({statistics.median(same):.2f}x of the disk under that load)")
    print(head)

if __name__ == "__main__":
    main()
