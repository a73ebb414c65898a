"""Reconstruct a synchronised set of rig images into a measured point cloud.

    panocal reconstruct --rig LAYOUT --calib CALIB... IMAGES... -o OUTDIR [--force]
    panocal reconstruct --session SESSION --set N -o OUTDIR       (or: SESSION --set N)
    panocal reconstruct --rig LAYOUT --calib CALIB... EXPORTED --set N -o OUTDIR

CALIB are the rig calibration files (``panocal rig calibrate``: each with its camera's name and
pose in the rig). IMAGES are one image per camera, matched by camera name: files named
``<camera>.<ext>`` or a folder holding them. A recorded session (``panocal capture``) is read
directly, set N of it (no --set for a session of one set), with the session's rig.toml and
calib/*.json unless --rig and --calib are given; an exported session (``panocal session export``:
``EXPORTED/<camera>/<set>.png``) is read with --set N. The rig check runs first and stops a rig
that fails it (``--force`` goes on anyway, ``--accept-derotation`` lets derotatable tilts pass).

Writes OUTDIR/points.ply (colour, per-point 1-sigma error, views), OUTDIR/colmap/ (a COLMAP sparse
model: one rig of the cameras, one frame, equirectangular cameras, images, points with tracks and
reprojection errors, see :mod:`panocal.reconstruct.colmap`), OUTDIR/panoramas/<camera>.png (the
full-sphere panoramas the model's cameras describe: COLMAP's image folder) and OUTDIR/summary.json
(counts and the time of each stage). A result without points is a failure (exit 1) that says why,
e.g. ``2 cameras given (a, b); tracks need 3 (--min-views 3)``, and writes nothing.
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
    parser.add_argument("images", nargs="*", metavar="IMAGE",
                        help="one image per camera (<camera>.png), a folder of them, a session folder or an "
                             "exported session (<camera>/<set>.png, with --set N)")
    parser.add_argument("--session", metavar="SESSION", help="read the images of one set of this recorded session")
    parser.add_argument("--set", type=int, metavar="N", dest="set_index",
                        help="the set to reconstruct (its number, as session info shows it) of a session or an "
                             "exported session")
    parser.add_argument("--rig", metavar="LAYOUT",
                        help="layout file or built-in layout name (default with a session: the session's rig.toml)")
    parser.add_argument("--calib", nargs="+", metavar="CALIB",
                        help="rig calibration files (default with a session: the session's calib/*.json)")
    parser.add_argument("-o", "--out", "--output", required=True, metavar="OUTDIR", help="output folder")
    parser.add_argument("--force", action="store_true", help="reconstruct even if the rig check fails")
    parser.add_argument("--accept-derotation", action="store_true", help="let derotatable tilts pass the check")
    parser.add_argument("--noise-px", type=float, default=0.5, help="panorama noise for the uncertainties (px)")
    parser.add_argument("--min-views", type=int, default=3, help="cameras a point needs (default 3)")
    from panocal.io.images import add_max_pixels_argument

    add_max_pixels_argument(parser)


def _images_by_camera(inputs, names) -> dict[str, Path]:
    from panocal.session.inputs import refuse_segment
    from panocal.io.images import collect_inputs

    out = {}
    for f in collect_inputs(inputs):
        refuse_segment(f, "--set N (or --session SESSION --set N)")
        if f.stem in names:
            if f.stem in out:
                raise PanocalError(f"{f}: a second image for camera {f.stem!r} (also {out[f.stem]})")
            out[f.stem] = f
    return out


def _session_defaults(args: argparse.Namespace) -> None:
    """``--session`` (or one positional session folder): the session's rig layout and calibration
    files stand in for ``--rig`` and ``--calib`` when those are not given."""
    from panocal.session.inputs import InputError, is_session, open_session

    if args.session is None and len(args.images) == 1 and is_session(args.images[0]):
        args.session, args.images = args.images[0], []
    if args.session is None:
        if args.rig is None or not args.calib:
            raise PanocalError("--rig LAYOUT and --calib CALIB... are needed (or --session SESSION, whose rig.toml "
                               "and calib/*.json are used)")
        return
    if args.images:
        raise PanocalError(f"--session {args.session}: the images come from the session; drop "
                           f"{', '.join(args.images)}")
    with open_session(args.session) as r:
        root = Path(args.session)
        if args.rig is None:
            rig = (r.manifest.get("rig_layout") or {}).get("file")
            if not rig or not (root / rig).is_file():
                raise InputError(f"--session {root}: holds no rig layout; give --rig LAYOUT")
            args.rig = str(root / rig)
        if not args.calib:
            files = [root / e["file"] for e in (r.manifest.get("calibrations") or {}).values()]
            files = [str(f) for f in files if f.is_file()]
            if not files:
                raise InputError(f"--session {root}: holds no calibrations; give --calib CALIB...")
            args.calib = files


def _load_images(args: argparse.Namespace, names: list[str], max_pixels: int) -> tuple[dict, str]:
    """camera -> image (BGR, as read) for the cameras of ``names`` that have one, and where they came from."""
    from panocal.session.inputs import exported_set_files, is_export_layout, session_set_images
    from panocal.io.images import read_image

    if args.session is not None:
        index, images = session_set_images(args.session, args.set_index, names, max_pixels=max_pixels)
        return images, f"set {index} of {args.session}"
    if len(args.images) == 1 and is_export_layout(args.images[0], names):
        files = exported_set_files(args.images[0], args.set_index, names)
    else:
        if args.set_index is not None:
            raise PanocalError(f"--set {args.set_index}: needs --session SESSION or an exported session folder "
                               "(<camera>/<set>.png)")
        files = _images_by_camera(args.images, names)
    return {n: read_image(p, max_pixels) for n, p in files.items()}, ", ".join(str(p) for p in files.values())


def run(args: argparse.Namespace) -> int:
    from panocal.io import load_calibration
    from panocal.io.atomic import atomic_write_text
    from panocal.io.images import parse_max_pixels
    from panocal.io.limits import NumberError, check_int
    from panocal.progress import stage_progress
    from panocal.reconstruct.colmap import write_model
    from panocal.reconstruct.export import write_ply
    from panocal.reconstruct.matching import MatchOptions
    from panocal.reconstruct.pipeline import EmptyReconstructionError, reconstruct_set, require_points, views_shortfall
    from panocal.rigs.check import checked_rig

    console = Console(stderr=True)
    from panocal.io.limits import check_number
    from panocal.io.outputs import check_output_dir

    for flag, check in (("--min-views", lambda: check_int(args.min_views, low=2, high=64)),
                        ("--noise-px", lambda: check_number(args.noise_px, low=0, low_open=True, high=100, unit="px"))):
        try:
            check()
        except NumberError as exc:
            raise PanocalError(f"{flag}: {exc}") from None
    check_output_dir(args.out, "-o")
    # "--calib CALIB... IMAGES...": what follows --calib is calibration files (.json) then images
    calib = list(args.calib or [])
    args.images = [a for a in calib if not a.lower().endswith(".json")] + list(args.images)
    args.calib = [a for a in calib if a.lower().endswith(".json")]
    _session_defaults(args)
    if not args.images and args.session is None:
        raise PanocalError("no images given: one per camera, named after it (<camera>.png), a folder of them, or "
                           "--session SESSION --set N")
    max_pixels = parse_max_pixels(args.max_pixels)
    warnings: list[str] = []
    check = checked_rig(args.rig, args.calib, force=args.force, accept_derotation=args.accept_derotation,
                        warn=warnings.append)
    calibs = {c.camera_name: c for c in (load_calibration(p) for p in args.calib)}
    names = [c.name for c in check.cameras if c.name in calibs]
    images, source = _load_images(args, names, max_pixels)
    found = [n for n in names if n in images]
    if len(found) < 2:
        hint = ""
        if args.session is None and len(args.images) == 1 and Path(args.images[0]).is_dir():
            hint = " (an exported session, <camera>/<set>.png, is read with --set N; a session folder directly)"
        raise PanocalError(f"need images of two or more cameras named after them ({', '.join(names)}); found "
                           f"{', '.join(found) or 'none'} in {source or ', '.join(args.images)}{hint}")
    short = views_shortfall(found, args.min_views)
    if short:  # before any work and any output: an empty result is a failure, not an empty file
        raise EmptyReconstructionError(short)
    for m in warnings:
        console.print(f"[yellow]warning[/yellow] {escape(m)}", soft_wrap=True, highlight=False)
    console.print(escape(check.summary()), soft_wrap=True, highlight=False)
    missing = [n for n in names if n not in images]
    if missing:
        console.print(f"[yellow]warning[/yellow] no image for camera(s) {escape(', '.join(missing))}", highlight=False)
    # the check's derotations put every camera into the layout's frame
    poses = check.poses({n: calibs[n] for n in found})
    images = {n: images[n] for n in found}
    models = {n: calibs[n].model for n in found}
    with stage_progress(console) as (_, progress):
        pc = reconstruct_set(images, models, poses, sigma_px=args.noise_px,
                             options=MatchOptions(min_views=args.min_views), progress=progress)
    require_points(pc, args.min_views)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PanocalError(f"-o {out}: cannot create the output folder ({exc.strerror or exc})") from None
    write_ply(out / "points.ply", pc.X, pc.colour, pc.sigma_m, pc.n_views)
    write_model(out, pc, images, models, poses)
    summary = {"format": "panocal.reconstruction-summary", "version": 1, "layout": check.layout.name,
               "rig_check_ok": check.ok, "cameras": list(pc.names), "input": source, "points": len(pc),
               "by_views": pc.tracks.stats.get("by_views", {}),
               "near_critical": pc.tracks.stats.get("near_critical", 0), "median_sigma_m": float(np.median(pc.sigma_m)),
               "median_rms_px": float(np.median(pc.rms_px)), "pano_width_px": pc.pano_width,
               "panoramas": {n: f"panoramas/{n}.png" for n in pc.names}, "timings_s": pc.timings_s,
               "stats": pc.tracks.stats}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    t = ", ".join(f"{k} {v:.2f} s" for k, v in pc.timings_s.items())
    Console().print(f"{len(pc)} points from {len(pc.names)} cameras (median 1-sigma "
                    f"{1e3 * summary['median_sigma_m']:.1f} mm); {t}", highlight=False)
    Console().print(f"wrote {escape(str(out / 'points.ply'))}, {escape(str(out / 'colmap'))} and "
                    f"{escape(str(out / 'panoramas'))}", highlight=False)
    return 0
