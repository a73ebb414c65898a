"""Compare two calibrations of one camera: the difference in projection after the best-fitting rotation.

    panocal compare A.json B.json [-o DIR] [--step PX]

Pixels over A's valid image area (where its model sees the mirror) are unprojected with A, rotated
by the rotation that best maps A's rays onto B's (a camera turned on its mount is not a changed
calibration), and projected with B; the distance to the pixel is the difference. Prints its median,
95th percentile and maximum (px) and the rotation (degrees); with -o writes ``diff.png`` (the map)
and ``index.html`` to DIR. This is how a crew checks a calibration before and after a trip, as
mrcal's ``mrcal-show-projection-diff``. The two files must be of one model and one image size.
"""

from __future__ import annotations

import argparse
import json
import math

from panocal.errors import PanocalError
from panocal.io import load_calibration
from panocal.io.outputs import check_output_dir
from panocal.terminal import Console, shown


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("calib_a", metavar="A.json", help="the first calibration (its valid image area is sampled)")
    parser.add_argument("calib_b", metavar="B.json", help="the second calibration of the same camera")
    parser.add_argument("-o", "--out", "--output", metavar="DIR", help="write diff.png (the map) and index.html to DIR")
    parser.add_argument("--step", type=str, default=None, metavar="PX",
                        help="grid spacing of the sampled pixels (default: 1/60 of the image's larger side)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")


def _step(text: str | None) -> float | None:
    if text is None:
        return None
    try:
        v = float(text)
    except ValueError:
        raise PanocalError(f"--step: expected a number of pixels, got {text!r}") from None
    if not (math.isfinite(v) and 1.0 <= v <= 10000.0):
        raise PanocalError(f"--step: must be between 1 and 10000 px, got {text!r}")
    return v


def run(args: argparse.Namespace) -> int:
    from panocal.calibration.compare import compare_calibrations, write_compare_report

    step = _step(args.step)
    out = check_output_dir(args.out, "-o") if args.out else None
    cal_a = load_calibration(args.calib_a)
    cal_b = load_calibration(args.calib_b)
    d = compare_calibrations(args.calib_a, cal_a, args.calib_b, cal_b, step=step)
    s = d.stats()
    files = write_compare_report(d, out, str(args.calib_a), str(args.calib_b)) if out is not None else None
    if args.json:
        print(json.dumps(s | {"files": [str(f) for f in files] if files else []}, allow_nan=False))
        return 0
    console = Console()
    console.print(f"projection difference after the best-fitting rotation, {s['n']} pixels: "
                  f"median {s['median_px']:.3f} px, 95% {s['p95_px']:.3f} px, max {s['max_px']:.3f} px; "
                  f"rotation {s['rotation_deg']:.4f} deg", soft_wrap=True, highlight=False)
    if s["n_unseen"]:
        console.print(f"{s['n_unseen']} pixels of A's area are not seen by B", soft_wrap=True, highlight=False)
    if files:
        console.print(f"map: {shown(files[0].resolve())}", soft_wrap=True, highlight=False)
        console.print(f"page: {shown(files[1].resolve())}", soft_wrap=True, highlight=False)
    return 0
