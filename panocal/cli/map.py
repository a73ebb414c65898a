"""Map a moving rig's session into one model: the rig's path and one point cloud.

    panocal map SESSION -o OUT [--executor inline|process|dask|dask://HOST:PORT] [--workers N]
                [--no-bundle] [--loop-radius M] [--window N] [--links N] [--refine-rig]
                [reprocess's options]

Every set is reconstructed as ``panocal reprocess`` does (on its executors; a rerun skips the
finished sets), then the sets are registered to their neighbours (matched points, a rigid transform:
the rig's baselines make every set metric, so there is no scale drift), loops are closed where the
rig comes back to a place it has seen, and one bundle adjustment refines every set's rig pose and
every point, the rig's own geometry held (``--refine-rig``: refined too, held to the rig
calibration's 1-sigmas). OUT/<session>/map/ gets trajectory.tum (the rig's pose per
set, TUM format), map.ply, colmap/ (one rig, a frame per set), summary.json and report.html; where
the session carries its ground truth (a synthetic walk), the trajectory's error against it.
This is ``panocal reprocess SESSION -o OUT --map``.
"""

from __future__ import annotations

import argparse

from panocal.cli._common import add_reprocess_arguments, run_reprocess


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_reprocess_arguments(parser)
    parser.set_defaults(map=True)


def run(args: argparse.Namespace) -> int:
    return run_reprocess(args)  # with args.map, set by add_arguments
