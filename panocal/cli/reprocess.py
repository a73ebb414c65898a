"""Reprocess recorded sessions offline: every set unwarped, rig-checked and reconstructed.

    panocal reprocess SESSION... -o OUT [--executor inline|process|dask|dask://HOST:PORT] [--workers N]
                      [--force] [--redo] [--calib CALIB...] [--rig LAYOUT] [--catalog DB] [--map]

Each session is checked first: every checksum (as ``panocal session verify``), a calibration for its
cameras (the session's copies, or ``--calib`` files replacing them by camera name), its layout
(``rig.toml`` or ``--rig``) and the rig check, which stops the run unless ``--force``. Then every set
is processed into OUT/<session>/sets/<index>/: panoramas/<camera>.png, points.ply, summary.json and
done.json (the sha256 of its inputs and outputs). A rerun skips every set whose done.json matches its
inputs (images, calibrations, layout, options) and whose outputs still match their checksums;
``--redo`` recomputes them all. Per session: OUT/<session>/report.html (table of the sets, points per
set, a top view of the points) and reprocess.json. ``--map`` then maps each session's sets into one
model, OUT/<session>/map/ (as ``panocal map``: trajectory.tum, map.ply, colmap/, summary.json,
report.html), on this machine.

Executors: ``process`` (default: a local process pool, one worker per CPU), ``inline`` (this
process), ``dask`` (a local Dask cluster, started and stopped here) or ``dask://HOST:PORT`` (a
running Dask scheduler whose workers see the same paths). The results are the same whichever runs
them; a set whose worker dies is run again. ``--catalog DB`` registers the sessions and outputs in a
catalogue (``panocal catalog``). Exit status 1 when any set failed (one line per set).

One run at a time writes an OUT: a second run on it is refused with one line naming OUT and the
pid of the run that holds it (``OUT/.panocal-reprocess.lock``, released by the kernel when that run
ends or is killed). The worker processes die with the run, ``kill -9`` included.
"""

from __future__ import annotations

import argparse

from panocal.cli._common import add_reprocess_arguments, run_reprocess


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_reprocess_arguments(parser)


def run(args: argparse.Namespace) -> int:
    return run_reprocess(args)
