"""Calibrate a catadioptric camera from images of a board seen through its mirror.

    panocal calibrate --board checkerboard:COLSxROWS:SQUARE_M IMAGES... -o calib.json [--report DIR]
    panocal calibrate --board charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT IMAGES... -o calib.json

COLS x ROWS count inner corners for checkerboards and squares for ChArUco; sizes in metres.
Without model flags the model is chosen from the data (held-out views, see
panocal.calibration.select): a hyperbolic mirror seen by a pinhole at its focus, a paraboloid seen by
a telecentric lens, or the generic central (unified) model, each with the lens terms (tilt, radial
and tangential distortion, the lens offset) that the data support; the file and the report say which
were tried and why each was kept. --model and the term flags force a model instead.
Images determine the mirror's shape (b/a) and the camera (f, cx, cy), not its size: give one
datasheet value (--mirror-a, --mirror-b, --mirror-e or --rim-radius, metres) for absolute a, b, e;
without one they are reported relative to b = 1. --mirror-ratio gives the datasheet's b/a, which
lets a hyperbolic model fit lens distortion with xi fixed (distortion and xi are degenerate together).

IMAGES may be a recorded session's folder (``panocal capture``): every set's image of the camera
``--camera NAME`` (not needed when the session has one camera), which is then the calibration's
camera name unless --camera-name says otherwise. A segment file (``segments/000000.mcap``) is
refused with a hint to pass the session folder.

Unreadable images are skipped with a warning; the exit status is 0 when the calibration succeeded.
Images are checked from their header before decoding: one of more than --max-pixels pixels (default
100M) is skipped. Duplicate views (identical images, or the board where another view has it: mean
corner distance within 2 % of the image's shorter side, the wizard's rule) would make the fit look
surer than it is: one view of each is used, and the output says how many were dropped.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.markup import escape

from panocal.calibration.boards import parse_board
from panocal.cli._common import add_mirror_arguments
from panocal.calibration.fit import FAMILIES, FitOptions, MirrorPrior
from panocal.errors import PanocalError
from panocal.io import save_calibration
from panocal.io.images import add_max_pixels_argument, parse_max_pixels
from panocal.progress import stage_progress
from panocal.terminal import Console


#: the largest mirror size (a, b, e, rim radius) and b/a the datasheet options accept
MAX_MIRROR_M = 1.0
MAX_MIRROR_RATIO = 1e3


def check_mirror_arguments(args: argparse.Namespace) -> None:
    """The datasheet options finite, > 0 and within :data:`MAX_MIRROR_M` (sizes, m) or
    :data:`MAX_MIRROR_RATIO` (b/a); else PanocalError, one line naming the flag."""
    from panocal.io.limits import NumberError, check_number

    for flag, value, high, unit in (("--mirror-a", args.mirror_a, MAX_MIRROR_M, "m"),
                                    ("--mirror-b", args.mirror_b, MAX_MIRROR_M, "m"),
                                    ("--mirror-e", args.mirror_e, MAX_MIRROR_M, "m"),
                                    ("--rim-radius", args.rim_radius, MAX_MIRROR_M, "m"),
                                    ("--mirror-ratio", args.mirror_ratio, MAX_MIRROR_RATIO, "")):
        if value is not None:
            try:
                check_number(value, low=0.0, low_open=True, high=high, unit=unit)
            except NumberError as exc:
                raise PanocalError(f"{flag}: {exc}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="+", metavar="IMAGE", help="board images (files or folders)")
    parser.add_argument("--board", required=True, help="checkerboard:COLSxROWS:SQUARE_M or "
                                                       "charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT]")
    parser.add_argument("-o", "--out", "--output", required=True, help="calibration file to write (JSON)")
    parser.add_argument("--report", metavar="DIR", help="write an HTML report with plots to DIR")
    parser.add_argument("--camera-name", help="name of the camera in its rig")
    parser.add_argument("--camera", metavar="NAME",
                        help="with a session folder as IMAGE: calibrate this camera from every set's image of it "
                             "(not needed for a session of one camera); also the default --camera-name")
    add_mirror_arguments(parser)
    m = parser.add_argument_group("model (default: chosen from the data; any of these forces a model)")
    m.add_argument("--model", choices=("auto",) + FAMILIES, default="auto",
                   help="the model family: hyperbolic mirror (a pinhole at its focus), paraboloid (a telecentric "
                        "lens), kannala_brandt (a fisheye lens, as cv2.fisheye) or unified (a generic central "
                        "camera, no mirror numbers); auto, the default, chooses the family and its terms from "
                        "held-out views")
    m.add_argument("--distortion", action="store_true",
                   help="fit radial lens distortion (k1 with a free mirror shape, k1 and k2 where the shape is "
                        "fixed)")
    m.add_argument("--tangential", action="store_true", help="also fit tangential distortion p1, p2")
    m.add_argument("--tilt", action="store_true", help="fit the lens tilt against the mirror axis")
    m.add_argument("--offset", action="store_true",
                   help="fit the lens offset from the mirror's focus (non-central; needs a datasheet size)")
    e = parser.add_argument_group("exports")
    e.add_argument("--export-opencv", metavar="YAML", help="also write cv2.omnidir's K, xi, D (FileStorage YAML)")
    e.add_argument("--export-colmap", metavar="DIR", help="also write a COLMAP EUCM camera (cameras.txt)")
    e.add_argument("--export-ocamcalib", metavar="FILE",
                   help="also write OCamCalib's calib_results.txt (polynomials fitted to the model, within 0.1 px)")
    e.add_argument("--export-kalibr", metavar="FILE", help="also write a Kalibr camchain YAML (omni + radtan)")
    add_max_pixels_argument(parser)


def _check_outputs(args: argparse.Namespace) -> None:
    """Every output argument, before any work: -o and --export-opencv are files, --report and
    --export-colmap folders, and --camera-name a safe name."""
    from panocal.io.names import check_name
    from panocal.io.outputs import check_output_dir, check_output_file

    check_output_file(args.out, "-o")
    if args.export_opencv:
        check_output_file(args.export_opencv, "--export-opencv")
    _check_format_exports(args)
    for value, flag in ((args.report, "--report"), (args.export_colmap, "--export-colmap")):
        if value:
            check_output_dir(value, flag)
    if args.camera_name is not None:
        check_name(args.camera_name, "camera name", "--camera-name")


def _check_format_exports(args: argparse.Namespace) -> None:
    """--export-ocamcalib and --export-kalibr: writable files, and no model term the format would lose."""
    from panocal.io.outputs import check_output_file

    lost = {"--export-ocamcalib": (("tilt", "the lens tilt"), ("offset", "the lens offset"),
                                   ("tangential", "the tangential distortion")),
            "--export-kalibr": (("tilt", "the lens tilt"), ("offset", "the lens offset"))}
    for flag, terms in lost.items():
        value = getattr(args, flag[2:].replace("-", "_"), None)
        if not value:
            continue
        check_output_file(value, flag)
        for attr, what in terms:
            if getattr(args, attr, False):
                fmt = "OCamCalib's polynomial model" if flag == "--export-ocamcalib" else "Kalibr's omni model"
                raise PanocalError(f"{flag} {value}: {fmt} cannot hold {what} that --{attr} fits (it would be lost); "
                                   f"drop --{attr} or the export")


def _read_inputs(args: argparse.Namespace, max_pixels: int, warn) -> dict:
    """label -> image of every input: image files, folders of them, and session folders (every
    set's image of ``--camera``, labelled ``<session>/set <N>/<camera>``). A session's segment file
    (``.mcap``) is refused with a hint to pass its folder. Sets ``args.camera_name`` to the session's
    camera when it is not given."""
    from panocal.calibration.calibrate import read_images
    from panocal.session.inputs import is_session, refuse_segment, session_camera_images
    from panocal.io.images import collect_inputs

    files, images, cams = [], {}, set()
    for item in args.images:
        refuse_segment(item, "--camera NAME")
        if is_session(item):
            cam, got = session_camera_images(item, args.camera, max_pixels=max_pixels, warn=warn)
            if not got:
                raise PanocalError(f"{item}: no set holds an image of camera {cam}")
            cams.add(cam)
            images.update(got)
        else:
            for f in collect_inputs([item]):
                refuse_segment(f, "--camera NAME")
                files.append(f)
    if args.camera is not None and not cams:
        raise PanocalError(f"--camera {args.camera}: only with a session folder as input (plain images are all "
                           "of the one camera calibrated)")
    if not files and not images:
        raise PanocalError("no input images found in " + ", ".join(args.images))
    if args.camera_name is None and len(cams) == 1:
        args.camera_name = next(iter(cams))
    return read_images(files, warn=warn, max_pixels=max_pixels) | images


def fit_options(args: argparse.Namespace) -> FitOptions | None:
    """The model the flags force, or None (choose it from the data) when none is given."""
    terms = args.distortion or args.tangential or args.tilt or args.offset
    if args.model == "auto" and not terms:
        return None
    return FitOptions(model=FAMILIES[0] if args.model == "auto" else args.model,
                      distortion=args.distortion or args.tangential, tangential=args.tangential, tilt=args.tilt,
                      offset=args.offset)


def run(args: argparse.Namespace) -> int:
    from panocal.calibration.calibrate import calibrate_images

    console = Console(stderr=True)
    max_pixels = parse_max_pixels(args.max_pixels)
    check_mirror_arguments(args)
    board = parse_board(args.board)
    _check_outputs(args)
    prior = MirrorPrior(a=args.mirror_a, b=args.mirror_b, e=args.mirror_e, rim_radius=args.rim_radius,
                        b_over_a=args.mirror_ratio)
    options = fit_options(args)
    def warn(msg: str) -> None:
        console.print(f"[yellow]warning[/yellow] {escape(msg)}", soft_wrap=True, highlight=False)

    images = _read_inputs(args, max_pixels, warn)
    with stage_progress(console) as (_, progress):
        result = calibrate_images(images, board, prior=prior, options=options, progress=progress, warn=warn)

    if args.report:
        from panocal.calibration.report import write_report

        index = write_report(result, args.report, images=images)
        console.print(f"report: {escape(str(index))}", soft_wrap=True, highlight=False)
    for v in result.views:
        if not v.used and not (v.reason or "").startswith("duplicate of "):
            console.print(f"  not used: {escape(v.file)}: {escape(v.reason or '')}", soft_wrap=True, highlight=False)
    if result.n_duplicates:
        console.print(f"  dropped {result.n_duplicates} duplicate view(s): copies of another view's board position, "
                      "one of each used (each named in the calibration file's views)", soft_wrap=True, highlight=False)
    for line in result.warnings:
        warn(line)
    if result.ok:
        from panocal.calibration.uncertainty import coverage_warning

        line = coverage_warning(result, report=str(index) if args.report else None)
        if line:
            warn(line)
    if not result.ok:
        raise PanocalError(result.message)
    path = save_calibration(args.out, result.to_calibration(camera_name=args.camera_name))
    if args.export_opencv:
        from panocal.calibration.export import export_opencv

        export_opencv(result.model, args.export_opencv, result.image_size)
    if args.export_colmap:
        from panocal.calibration.export import export_colmap

        export_colmap(result.model, args.export_colmap, result.image_size)
    if getattr(args, "export_ocamcalib", None):
        from panocal.calibration.export import export_ocamcalib

        _, fit_px = export_ocamcalib(result.model, args.export_ocamcalib, result.image_size)
        console.print(f"OCamCalib polynomials fit the model to {fit_px:.3g} px at worst", highlight=False)
    if getattr(args, "export_kalibr", None):
        from panocal.calibration.export import export_kalibr

        export_kalibr(result.model, args.export_kalibr, result.image_size)
    Console().print(escape(result.message), soft_wrap=True, highlight=False)
    Console().print(f"wrote {escape(str(Path(path)))}", soft_wrap=True, highlight=False)
    return 0
