"""Reconstruct a synchronised set of rig images into a measured point cloud.

    panocal reconstruct --rig LAYOUT --calib CALIB... IMAGES... -o OUTDIR [--force]

CALIB are the rig calibration files (``panocal rig calibrate``: each with its camera's name and
pose in the rig). IMAGES are one image per camera, matched by camera name: files named
``<camera>.<ext>`` or a folder holding them. The rig check runs first and stops a rig that fails it
(``--force`` goes on anyway, ``--accept-derotation`` lets derotatable tilts pass). Writes
OUTDIR/points.ply (colour, per-point 1-sigma error, views), OUTDIR/colmap/ (a COLMAP sparse model:
equirectangular cameras posed in the rig, images, points and tracks) and OUTDIR/summary.json (counts
and the time of each stage).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from rich.markup import escape

from panocal.errors import PanocalError
from panocal.terminal import Console  # emoji codes off: paths print verbatim

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="*", metavar="IMAGE", help="one image per camera (<camera>.png) or a folder")
    parser.add_argument("--rig", required=True, metavar="LAYOUT", help="layout file or built-in layout name")
    parser.add_argument("--calib", nargs="+", required=True, metavar="CALIB", help="rig calibration files")
    parser.add_argument("-o", "--out", required=True, metavar="OUTDIR", help="output folder")
    parser.add_argument("--force", action="store_true", help="reconstruct even if the rig check fails")
    parser.add_argument("--accept-derotation", action="store_true", help="let derotatable tilts pass the check")
    parser.add_argument("--noise-px", type=float, default=0.5, help="panorama noise for the uncertainties (px)")
    parser.add_argument("--min-views", type=int, default=3, help="cameras a point needs (default 3)")
    from panocal.io.images import add_max_pixels_argument

    add_max_pixels_argument(parser)


def _images_by_camera(inputs, names) -> dict[str, Path]:
    from panocal.unwarp import collect_inputs

    out = {}
    for f in collect_inputs(inputs):
        if f.stem in names:
            if f.stem in out:
                raise PanocalError(f"{f}: a second image for camera {f.stem!r} (also {out[f.stem]})")
            out[f.stem] = f
    return out


def run(args: argparse.Namespace) -> int:
    from panocal.io import load_calibration
    from panocal.io.atomic import atomic_write_text
    from panocal.progress import stage_progress
    from panocal.reconstruct.export import write_ply
    from panocal.reconstruct.matching import MatchOptions
    from panocal.reconstruct.pipeline import reconstruct_set
    from panocal.rigs.check import checked_rig
    from panocal.unwarp import read_image

    console = Console(stderr=True)
    # "--calib CALIB... IMAGES...": what follows --calib is calibration files (.json) then images
    args.images = [a for a in args.calib if not a.lower().endswith(".json")] + list(args.images)
    args.calib = [a for a in args.calib if a.lower().endswith(".json")]
    if not args.images:
        raise PanocalError("no images given: one per camera, named after it (<camera>.png), or a folder of them")
    check = checked_rig(args.rig, args.calib, force=args.force, accept_derotation=args.accept_derotation,
                        warn=lambda m: console.print(f"[yellow]warning[/yellow] {escape(m)}", soft_wrap=True))
    console.print(escape(check.summary()), soft_wrap=True, highlight=False)
    calibs = {c.camera_name: c for c in (load_calibration(p) for p in args.calib)}
    names = [c.name for c in check.cameras if c.name in calibs]
    files = _images_by_camera(args.images, names)
    missing = [n for n in names if n not in files]
    if len(files) < 2:
        raise PanocalError(f"need images of two or more cameras named after them ({', '.join(names)}); found "
                           f"{', '.join(files) or 'none'}")
    if missing:
        console.print(f"[yellow]warning[/yellow] no image for camera(s) {escape(', '.join(missing))}", highlight=False)
    from panocal.io.images import parse_max_pixels

    max_pixels = parse_max_pixels(args.max_pixels)
    images = {n: read_image(p, max_pixels) for n, p in files.items()}
    # the check's derotations put every camera into the layout's frame
    poses = check.poses({n: calibs[n] for n in files})
    with stage_progress(console) as (_, progress):
        pc = reconstruct_set(images, {n: calibs[n].model for n in files}, poses, sigma_px=args.noise_px,
                             options=MatchOptions(min_views=args.min_views), progress=progress)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_ply(out / "points.ply", pc.X, pc.colour, pc.sigma_m, pc.n_views)
    from panocal.reconstruct.colmap import to_pycolmap

    (out / "colmap").mkdir(exist_ok=True)
    to_pycolmap(pc).write(str(out / "colmap"))
    summary = {"format": "panocal.reconstruction-summary", "version": 1, "layout": check.layout.name,
               "rig_check_ok": check.ok, "cameras": list(pc.names), "points": len(pc),
               "by_views": pc.tracks.stats.get("by_views", {}),
               "near_critical": pc.tracks.stats.get("near_critical", 0), "median_sigma_m": float(np.median(pc.sigma_m))
               if len(pc) else None, "median_rms_px": float(np.median(pc.rms_px)) if len(pc) else None,
               "pano_width_px": pc.pano_width, "timings_s": pc.timings_s, "stats": pc.tracks.stats}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    t = ", ".join(f"{k} {v:.2f} s" for k, v in pc.timings_s.items())
    Console().print(f"{len(pc)} points from {len(pc.names)} cameras (median 1-sigma "
                    f"{1e3 * summary['median_sigma_m']:.1f} mm); {t}" if len(pc) else "no points", highlight=False)
    Console().print(f"wrote {escape(str(out / 'points.ply'))}", highlight=False)
    return 0
