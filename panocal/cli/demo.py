"""Run the whole story on built-in synthetic data, and write an HTML page of the results.

    panocal demo [--out DIR] [--seed N] [--size PX] [--sets N] [--executor inline|process|dask]

The paper's rig (four hyperbolic cameras on a vertical square) in a textured synthetic room, taken
through every step a crew and a researcher would take with real hardware:

1. calibrate each camera from views of a checkerboard through its mirror (images in ``boards/``);
2. calibrate the rig from boards seen by several cameras at once (``rig-boards/``), writing one
   calibration file per camera with its pose in the rig (``calib/``);
3. check the rig against its layout (``rig-check/``);
4. capture a session of synchronised sets from the synthetic cameras (``session/``, the same
   format ``panocal capture`` records from real ones);
5. reprocess the session: panoramas, rig check and a point cloud per set (``reprocessed/``), measured
   against the true surfaces of the room;

and ``index.html`` shows all of it. Takes about a minute on 2 cores.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--out", "--output", default="panocal-demo", help="output folder (default: ./panocal-demo)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic world")
    parser.add_argument("--size", type=int, default=640, help="mirror image size in px (square)")
    parser.add_argument("--sets", type=int, default=3, help="synchronised sets to capture")
    parser.add_argument("--views", type=int, default=12, help="board views per camera for its calibration")
    parser.add_argument("--executor", default="process", help="reprocessing executor (inline, process, dask)")


def run(args: argparse.Namespace) -> int:
    from panocal.demo import run_demo

    return run_demo(args.out, seed=args.seed, size=args.size, sets=args.sets, views=args.views,
                    executor=args.executor)
