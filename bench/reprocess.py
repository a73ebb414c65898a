"""Benchmark: offline reprocessing throughput, sets per second with 1 and 2 workers.

Records one synthetic session (the vertical-square rig, four cameras, ``--sets`` sets of
``--size`` px images, each with noise of its own), then reprocesses it with the process pool and a
local Dask cluster, 1 and 2 workers each. Per run the executor is started (timed apart), warmed up
on a two-set session of the same rig (imports, remap tables, the scene for the ground truth), then
timed on every set of the session (``redo``: nothing skipped), ``--repeat`` times, keeping the best
(the machine may be shared). Checks that every run gives the same per-set result checksums as the
in-process reference. Prints a table; the last line is the headline, e.g.
``2 workers / 1 worker: 1.8x (process pool), 1.7x (dask)``.

    python bench/reprocess.py [--sets 16] [--size 400] [--repeat 2]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=int, default=16)
    ap.add_argument("--size", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--keep", action="store_true", help="keep the session and outputs (printed)")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="panocal-bench-reprocess-"))
    os.environ["PANOCAL_CACHE"] = str(tmp / "cache")  # the workers inherit it
    from panocal.reprocess import make_executor, reprocess
    from panocal.capture.synthetic import synthetic_rig
    from panocal.reprocess.synthetic import synthetic_session

    t = time.perf_counter()
    _, world = synthetic_rig("vertical-square", size=args.size, seed=0)
    session = synthetic_session(tmp / "bench", sets=args.sets, size=args.size, seed=0, world=world)
    warm_session = synthetic_session(tmp / "warm", sets=2, size=args.size, seed=0, world=world)
    print(f"recorded {args.sets} sets of 4 x {args.size}x{args.size} px in {time.perf_counter() - t:.1f} s "
          f"({os.cpu_count()} CPUs)")
    t = time.perf_counter()
    ref = reprocess([session], tmp / "inline", executor="inline", report=False)[0]
    t_inline = time.perf_counter() - t
    digests = {r.index: r.result_sha256 for r in ref.results}
    points = sum(r.points for r in ref.results)
    print(f"inline reference: {args.sets / t_inline:.2f} sets/s ({points} points in all, the remap tables built "
          f"on the first set)")

    rows = []
    rate = {}
    for kind in ("process", "dask"):
        for n in (1, 2):
            t = time.perf_counter()
            ex = make_executor(kind, workers=n)
            t_start = time.perf_counter() - t
            try:
                warm = tmp / f"warm-{kind}-{n}"
                reprocess([warm_session], warm, executor=ex, report=False, verify=False)  # every worker warmed
                dt = float("inf")
                for _ in range(max(1, args.repeat)):
                    t = time.perf_counter()
                    run = reprocess([session], tmp / f"{kind}-{n}", executor=ex, report=False, verify=False,
                                    redo=True)[0]
                    dt = min(dt, time.perf_counter() - t)
            finally:
                ex.close()
            same = {r.index: r.result_sha256 for r in run.results} == digests
            ok = all(r.status == "done" for r in run.results)
            rate[kind, n] = args.sets / dt
            rows.append((kind, n, t_start, dt, rate[kind, n], same and ok))
            shutil.rmtree(warm, ignore_errors=True)

    print(f"{'executor':10s} {'workers':>7s} {'start s':>8s} {'run s':>7s} {'sets/s':>7s} {'identical':>9s}")
    for kind, n, ts, dt, r, same in rows:
        print(f"{kind:10s} {n:7d} {ts:8.2f} {dt:7.2f} {r:7.2f} {'yes' if same else 'NO':>9s}")
    if args.keep:
        print(f"kept {tmp}")
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"2 workers / 1 worker: {rate['process', 2] / rate['process', 1]:.2f}x (process pool), "
          f"{rate['dask', 2] / rate['dask', 1]:.2f}x (dask)")


if __name__ == "__main__":
    main()
