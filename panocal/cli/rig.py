"""Rigs: calibrate a rig, check it against its layout, map where it can measure.

    panocal rig layouts
    panocal rig calibrate --rig LAYOUT --board SPEC --images IMAGES_DIR --calib CALIB... -o OUT_DIR
    panocal rig check --rig LAYOUT --calib CALIB... [--accept-derotation] [--json FILE]
    panocal rig feasibility --rig LAYOUT -o DIR [--target 0.01] [--noise-px 0.5] [--pano-width 4000]

LAYOUT is a layout file (TOML) or a built-in layout's name (``panocal rig layouts`` lists them).
``calibrate`` reads IMAGES_DIR/<camera>/<set>.<ext>: one folder per camera of the layout, the
images of one synchronised set sharing a file name; it writes OUT_DIR/<camera>.json (the camera's
calibration with its pose in the rig, T_rig_cam, and its 1-sigma), then runs the check
(OUT_DIR/check/: rig-check.json, rig.png and index.html).
``check`` exits with status 1 when a camera is tilted or displaced beyond the layout's tolerances.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from rich.markup import escape
from rich.table import Table

from panocal.errors import PanocalError
from panocal.terminal import Console

def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="rig_command", metavar="SUBCOMMAND", required=True)
    sub.add_parser("layouts", help="list the built-in layouts")

    c = sub.add_parser("calibrate", help="place every camera of a rig from synchronised board images")
    c.add_argument("--images", required=True, metavar="IMAGES_DIR",
                   help="folder with one subfolder of images per camera, sets matched by file name")
    c.add_argument("--rig", required=True, metavar="LAYOUT", help="layout file or built-in layout name")
    c.add_argument("--board", required=True, help="checkerboard:COLSxROWS:SQUARE_M or charuco:...")
    c.add_argument("--calib", nargs="+", required=True, metavar="CALIB", help="each camera's calibration file")
    c.add_argument("-o", "--out", "--output", required=True, metavar="OUT_DIR", help="folder for the rig calibration files")
    c.add_argument("--reference", help="camera that fixes the gauge (default: the one seeing most boards)")
    c.add_argument("--refine-intrinsics", action="store_true",
                   help="also refine every camera's intrinsics (hyperbolic: f, cx, cy, b/a; paraboloid: "
                        "magnification, cx, cy; unified: gamma, cx, cy)")
    c.add_argument("--accept-derotation", action="store_true", help="let derotatable tilts pass the check")
    from panocal.io.images import add_max_pixels_argument

    add_max_pixels_argument(c)

    k = sub.add_parser("check", help="check calibrated camera poses against the layout")
    k.add_argument("--rig", required=True, metavar="LAYOUT", help="layout file or built-in layout name")
    k.add_argument("--calib", nargs="+", required=True, metavar="CALIB",
                   help="rig calibration files (panocal rig calibrate), one per camera")
    k.add_argument("--accept-derotation", action="store_true",
                   help="let tilts above the tolerance but within max_derotation_deg pass (derotated)")
    k.add_argument("--json", metavar="FILE", help="also write the check as JSON")
    k.add_argument("--report", metavar="DIR", help="write a plot of the rig and an HTML page to DIR")

    f = sub.add_parser("feasibility", help="map the conditioning and expected 3-D error around a rig")
    f.add_argument("--rig", required=True, metavar="LAYOUT", help="layout file or built-in layout name")
    f.add_argument("-o", "--out", "--output", required=True, metavar="DIR", help="folder for the plots and numbers")
    f.add_argument("--target", type=float, default=0.01, help="3-D error to find the range for, m (default 0.01)")
    f.add_argument("--noise-px", type=float, default=0.5, help="panorama pixel noise, px (default 0.5)")
    f.add_argument("--pano-width", type=int, default=4000, help="panorama width, px (default 4000)")
    f.add_argument("--extent", type=float, default=10.0, help="half size of the mapped region, m (default 10)")


def _print_check(check, console: Console) -> None:
    style = {"ok": "green", "tilted": "yellow", "refused": "red", "displaced": "red", "missing": "red"}
    t = Table(title=f"rig check: {escape(check.layout.name)}", title_justify="left")
    for col, just in (("camera", "left"), ("status", "left"), ("tilt °", "right"), ("tol °", "right"),
                      ("offset mm", "right"), ("tol mm", "right"), ("± tilt °", "right"), ("± offset mm", "right"),
                      ("note", "left")):
        t.add_column(col, justify=just)

    def fmt(v, nd):
        return "-" if v is None or not np.isfinite(v) else f"{v:.{nd}f}"

    for c in check.cameras:
        t.add_row(escape(c.name), f"[{style[c.status]}]{c.status}[/]", fmt(c.tilt_deg, 3), f"{c.tilt_tol_deg:g}",
                  fmt(c.offset_norm_mm, 2), f"{c.offset_tol_mm:g}", fmt(c.sigma_tilt_deg, 4),
                  fmt(c.sigma_offset_mm, 3), escape(c.note))
    console.print(t)
    for n in check.notes:
        console.print(f"note: {escape(n)}", highlight=False)
    console.print(escape(check.summary()), soft_wrap=True, highlight=False)


def _run_layouts(args) -> int:
    from panocal.rigs.layout import builtin_layouts, load_layout

    for name, path in builtin_layouts().items():
        lay = load_layout(path)
        Console().print(f"{escape(name):18s} {len(lay)} cameras  {escape(lay.description)}  ({escape(str(path))})",
                        soft_wrap=True, highlight=False)
    return 0


def _run_check(args) -> int:
    from panocal.io.atomic import atomic_write_text
    from panocal.rigs.check import check_rig_files
    from panocal.rigs.layout import load_layout

    from panocal.io.outputs import check_output_dir, check_output_file

    if args.json:
        check_output_file(args.json, "--json")
    if args.report:
        check_output_dir(args.report, "--report")
    layout = load_layout(args.rig)
    check = check_rig_files(layout, args.calib, accept_derotation=args.accept_derotation)
    _print_check(check, Console())
    if args.json:
        atomic_write_text(args.json, json.dumps(check.to_json_dict(), indent=2) + "\n")
    if args.report:
        from panocal.rigs.report import write_check_report

        Console().print(f"report: {escape(str(write_check_report(check, args.report)))}", highlight=False)
    return 0 if check.ok else 1


def _sets_by_camera(root: Path, names) -> dict[str, dict[str, Path]]:
    """camera -> {set name (file stem) -> image path}."""
    from panocal.io.images import collect_inputs

    if not root.is_dir():
        raise PanocalError(f"{root}: not a folder (expected one subfolder of images per camera)")
    out = {}
    for n in names:
        d = root / n
        if d.is_dir():
            out[n] = {p.stem: p for p in collect_inputs([str(d)])}
    if not out:
        raise PanocalError(f"{root}: no subfolder named after a camera of the layout ({', '.join(names)})")
    return out


def _run_calibrate(args) -> int:
    from panocal.calibration.boards import parse_board
    from panocal.calibration.detect import detect_board
    from panocal.io import save_calibration
    from panocal.io.calibfile import load_calibrations_by_camera
    from panocal.progress import stage_progress
    from panocal.rigs.calibrate import calibrate_rig
    from panocal.rigs.check import check_rig_calibrations
    from panocal.rigs.layout import load_layout
    from panocal.io.images import parse_max_pixels
    from panocal.io.images import read_image

    console = Console(stderr=True)
    max_pixels = parse_max_pixels(args.max_pixels)
    from panocal.io.outputs import check_output_dir

    check_output_dir(args.out, "-o")
    layout = load_layout(args.rig)
    board = parse_board(args.board)
    calibs = {n: cal for n, (_, cal) in
              load_calibrations_by_camera(args.calib, layout.names, f"the layout {layout.name}").items()}
    missing = [n for n in layout.names if n not in calibs]
    if missing:
        raise PanocalError(f"no calibration for camera(s) {', '.join(missing)} of the layout {layout.name}")
    files = _sets_by_camera(Path(args.images), layout.names)
    set_names = sorted({s for per in files.values() for s in per})
    captures = []
    n_total = sum(len(per) for per in files.values())
    done = 0
    with stage_progress(console) as (bar, progress):
        for s in set_names:
            cap = {}
            for n, per in files.items():
                if s not in per:
                    continue
                done += 1
                try:
                    img = read_image(per[s], max_pixels)
                except PanocalError as exc:
                    bar.console.print(f"[yellow]warning[/yellow] skipped {escape(str(exc))}", soft_wrap=True,
                                      highlight=False)
                    progress("detect", done, n_total)
                    continue
                det = detect_board(img, board, model=calibs[n].model, file=str(per[s]))
                if det.found:
                    cap[n] = det
                progress("detect", done, n_total)
            captures.append(cap)
    shared = sum(1 for cap in captures if len(cap) >= 2)
    console.print(f"{len(set_names)} sets, {shared} with the board seen by two or more cameras", highlight=False)
    result = calibrate_rig({n: calibs[n].model for n in layout.names}, captures, board, reference=args.reference,
                           refine_intrinsics=args.refine_intrinsics, layout=layout, names=layout.names)
    Console().print(escape(result.message), soft_wrap=True, highlight=False)
    if not np.isfinite(result.T_rig_cam).any():
        raise PanocalError(result.message)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    placed = {n: result.calibration(n, calibs[n], layout.name) for n in layout.names
              if np.isfinite(result.pose(n)).all()}
    for n, cal in placed.items():
        save_calibration(out / f"{n}.json", cal)
    Console().print(f"wrote {len(placed)} calibration(s) to {escape(str(out))}", highlight=False)
    check = check_rig_calibrations(layout, placed, accept_derotation=args.accept_derotation)
    _print_check(check, Console())
    from panocal.rigs.report import write_check_report

    # beside, not among, the calibration files (out/*.json)
    page = write_check_report(check, out / "check")
    Console().print(f"report: {escape(str(page))}", highlight=False)
    return 0 if (result.ok and check.ok) else 1


def _run_feasibility(args) -> int:
    from panocal.rigs.feasibility import feasibility_maps, write_feasibility
    from panocal.rigs.layout import load_layout

    from panocal.io.limits import MAX_IMAGE_SIDE, MAX_LENGTH_M, NumberError, check_int, check_number
    from panocal.io.outputs import check_output_dir

    checks = [("--target", args.target, lambda v: check_number(v, low=0, low_open=True, high=MAX_LENGTH_M, unit="m")),
              ("--noise-px", args.noise_px, lambda v: check_number(v, low=0, low_open=True, high=100, unit="px")),
              ("--pano-width", args.pano_width, lambda v: check_int(v, low=16, high=MAX_IMAGE_SIDE, unit="px")),
              ("--extent", args.extent, lambda v: check_number(v, low=0, low_open=True, high=MAX_LENGTH_M, unit="m"))]
    for flag, value, check in checks:
        try:
            check(value)
        except NumberError as exc:
            raise PanocalError(f"{flag} {exc}") from None
    layout = load_layout(args.rig)
    check_output_dir(args.out, "-o")
    err = Console(stderr=True)
    if not err.is_terminal:  # no spinner in a log: one plain line
        err.print(f"mapping {escape(layout.name)} ...", highlight=False)
    with err.status(f"mapping {escape(layout.name)} ..."):
        res = feasibility_maps(layout, extent_m=args.extent, pano_width=args.pano_width, sigma_px=args.noise_px,
                               target_m=args.target)
        paths = write_feasibility(res, args.out)
    crit = "none" if res.critical is None else "yes (drawn on the maps)"
    Console().print(f"{escape(layout.name)}: {1e3 * args.target:g} mm or better out to {res.guaranteed_range_m:.2f} m in every "
                    f"direction (median {res.median_range_m:.2f} m) at {args.noise_px:g} px noise on "
                    f"{args.pano_width} px panoramas; smallest epipolar-plane conditioning {res.min_conditioning:.3g}; "
                    f"critical plane: {crit}; {len(res.circles)} orthogonality circle(s)", soft_wrap=True,
                    highlight=False)
    index = next((p for p in paths if p.name == "index.html"), None)
    Console().print(f"wrote {len(paths)} file(s) to {escape(str(args.out))}" + (f"; open {escape(str(index))}" if index
                                                                                   else ""), highlight=False)
    return 0


def run(args: argparse.Namespace) -> int:
    return {"layouts": _run_layouts, "check": _run_check, "calibrate": _run_calibrate,
            "feasibility": _run_feasibility}[args.rig_command](args)
