"""Unwarp mirror images to panoramas or perspective views.

    panocal unwarp --calib CALIB.json [--projection equirect|cylindrical|perspective] [--width W]
                   INPUT... -o OUTDIR

INPUT is image files or folders of them, or a recorded session's folder (every set's image of
``--camera NAME``, by default the calibration's camera: written as OUTDIR/<camera>/<set>_<projection>.png;
a segment file, ``.mcap``, is refused with a hint to pass the folder). Each output keeps the input's bit depth and channels and is
written as OUTDIR/<name>_<projection>.png (16-bit PNG for 16-bit input, TIFF for float input), in
the input's folder relative to the folder all inputs share: `unwarp shots/` writes OUTDIR/a_equirect.png
for shots/a.png, and `unwarp day1/cam_a day1/cam_b` writes OUTDIR/cam_a/... and OUTDIR/cam_b/..., so
two inputs of the same name never overwrite each other. Two inputs that would still write the same
output (img.png and img.tif side by side) are refused before anything is written.

Images are checked from their header first: one of more than --max-pixels pixels (default 100M) is
not decoded. A file that cannot be read (missing, corrupt, too large, of another size than the
calibration's) is reported by name in one line and skipped; the others are unwarped. The exit status
is 0 when every file was unwarped, 1 when any was skipped (the last line says how many).

A rig calibration file (``panocal rig calibrate``) holds the camera's pose in the rig, T_rig_cam:
its rotation derotates the panorama into the rig frame, so that the panoramas of a slightly tilted
camera are parallel-axis again (``--no-derotate`` to leave it). A tilt beyond 2 degrees is refused.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
from pathlib import Path

import cv2
from rich.markup import escape

from panocal.errors import PanocalError
from panocal.terminal import Console  # emoji codes off: paths print verbatim
from panocal.io import load_calibration
from panocal.io.images import add_max_pixels_argument, collect_inputs, parse_max_pixels, read_image, write_image
from panocal.panorama import PROJECTION_NAMES, PanoramaSpec, get_unwarper


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="INPUT", help="image files or folders of images")
    parser.add_argument("--calib", required=True, help="calibration file of the camera that took them")
    parser.add_argument("-o", "--out", "--output", required=True, help="output folder")
    parser.add_argument("--projection", choices=PROJECTION_NAMES, default="equirect")
    parser.add_argument("--width", type=int, default=None,
                        help="output width in px (default: the mirror's angular resolution; 640 for perspective)")
    parser.add_argument("--height", type=int, default=None, help="perspective only: output height in px")
    parser.add_argument("--azimuth-deg", type=float, default=0.0, help="perspective only: viewing azimuth")
    parser.add_argument("--elevation-deg", type=float, default=-30.0, help="perspective only: viewing elevation")
    parser.add_argument("--fov-deg", type=float, default=70.0, help="perspective only: horizontal field of view")
    parser.add_argument("--fixed-point", action="store_true", help="fixed-point maps (faster, 1/32 px positions)")
    parser.add_argument("--camera", metavar="NAME",
                        help="with a session folder as INPUT: the camera whose images to unwarp (default: the "
                             "calibration's camera, or the session's only one)")
    parser.add_argument("--no-derotate", action="store_true",
                        help="ignore the rig pose in the calibration file (no derotation into the rig frame)")
    add_max_pixels_argument(parser)


#: the largest output side, px (as the largest image side a file may declare)
MAX_SIDE = 100_000


def check_arguments(args: argparse.Namespace, max_pixels: int) -> None:
    """Refuse non-finite or absurd numeric flags, one line naming the flag (PanocalError)."""
    def bad(flag: str, want: str, got) -> PanocalError:
        return PanocalError(f"{flag}: must be {want}, got {got!r}")

    for flag, v in (("--width", args.width), ("--height", args.height)):
        if v is not None and not 2 <= v <= MAX_SIDE:
            raise bad(flag, f"an integer from 2 to {MAX_SIDE} px", v)
    ranges = (("--azimuth-deg", args.azimuth_deg, -360.0, 360.0, "a number of degrees in [-360, 360]"),
              ("--elevation-deg", args.elevation_deg, -90.0, 90.0, "a number of degrees in [-90, 90]"),
              ("--fov-deg", args.fov_deg, 0.0, 180.0, "a number of degrees in (0, 180)"))
    for flag, v, lo, hi, want in ranges:
        if not (math.isfinite(v) and lo <= v <= hi) or (flag == "--fov-deg" and v in (lo, hi)):
            raise bad(flag, want, v)
    if args.width is not None:
        w = args.width
        h = (args.height or w) if args.projection == "perspective" else (args.height or w // 2)
        if w * h > max_pixels:
            raise PanocalError(f"--width: a {w}x{h} px output is over the limit of {max_pixels / 1e6:g} megapixels "
                               f"(--max-pixels)")


def plan_outputs(files: list[Path], out_dir: Path, tag: str) -> list[tuple[Path, Path]]:
    """``(input, output without its suffix)`` per distinct input file, the input tree mirrored under
    ``out_dir`` relative to the folder all inputs share (see the module docstring).

    The same file given twice is planned once; two files that would write the same output raise
    PanocalError naming both, and no output can leave ``out_dir``."""
    seen: set[str] = set()
    unique: list[tuple[Path, Path]] = []
    for f in files:
        key = os.path.realpath(f)
        if key not in seen:  # the file's own name is kept (a link's, not its target's)
            seen.add(key)
            unique.append((f, Path(os.path.realpath(f.parent)) / f.name))
    if not unique:
        return []
    common = Path(os.path.commonpath([str(r.parent) for _, r in unique]))
    real_out = os.path.realpath(out_dir)
    planned: dict[str, Path] = {}
    plan = []
    for f, real in unique:
        rel = real.parent.relative_to(common)
        dst = out_dir.joinpath(*rel.parts, f"{real.stem}_{tag}")
        if os.path.commonpath([real_out, os.path.realpath(dst)]) != real_out:
            raise PanocalError(f"{f}: its output {dst} would leave the output folder {out_dir}")
        key = os.path.normcase(str(dst)).casefold()
        if key in planned:
            raise PanocalError(f"{planned[key]} and {f} would both be written to {dst}.png; "
                               "rename one or unwarp them separately")
        planned[key] = f
        plan.append((f, dst))
    return plan


def _session_items(session: str, args: argparse.Namespace, calib, out_dir: Path, max_pixels: int, console,
                   skipped: list[str]):
    """The unwarp items of a session folder: every set's image of one camera (``--camera``, else the
    calibration's camera when the session has it, else the session's only camera), written as
    ``OUTDIR/<camera>/<set:06d>_<projection>.png``; and their number (the sets that hold it). An
    image the session cannot give (damage) is printed and added to ``skipped``."""
    from panocal.session.inputs import open_session, session_camera_frames
    from panocal.io.names import output_path

    camera = args.camera
    with open_session(session) as r:
        if camera is None and calib.camera_name in r.cameras:
            camera = calib.camera_name
    def warn(msg: str) -> None:
        skipped.append(msg)
        console.print(f"[red]skipped[/red] {escape(msg.removeprefix('skipped '))}", soft_wrap=True, highlight=False)

    cam, frames = session_camera_frames(session, camera, max_pixels=max_pixels, warn=warn)
    with open_session(session) as r:
        n = sum(1 for i in range(len(r)) if cam not in (r.set_info(i).get("missing") or []))
    where = Path(session)
    return ((f"{where.name}: set {index}", f"{where}: set {index} camera {cam}",
             output_path(out_dir, cam, f"{index:06d}_{args.projection}"), lambda img=img: img)
            for index, img in frames), n


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    max_pixels = parse_max_pixels(args.max_pixels)
    check_arguments(args, max_pixels)
    from panocal.session.inputs import is_session, refuse_segment

    for item in args.inputs:
        refuse_segment(item, "--camera NAME")
    calib = load_calibration(args.calib)
    from panocal.rigs.check import derotation

    R = None if args.no_derotate else derotation(calib, args.calib)
    spec = PanoramaSpec(projection=args.projection, width=args.width, height=args.height,
                        azimuth=math.radians(args.azimuth_deg), elevation=math.radians(args.elevation_deg),
                        fov=math.radians(args.fov_deg), R_rig_cam=R)
    if R is not None:
        console.print("derotating into the rig frame by the calibration's T_rig_cam", highlight=False)
    sessions = [a for a in args.inputs if is_session(a)]
    files = collect_inputs([a for a in args.inputs if not is_session(a)])
    for f in files:
        refuse_segment(f, "--camera NAME")
    if not files and not sessions:
        raise PanocalError("no input images found in " + ", ".join(args.inputs))
    if args.camera is not None and not sessions:
        raise PanocalError(f"--camera {args.camera}: only with a session folder as input")
    out_dir = Path(args.out)
    plan = plan_outputs(files, out_dir, args.projection)
    items, total = [(path.name, path, dst, lambda path=path: read_image(path, max_pixels)) for path, dst in plan], len(plan)
    skipped_in_sessions: list[str] = []
    for sp in sessions:
        more, n = _session_items(sp, args, calib, out_dir, max_pixels, console, skipped_in_sessions)
        items, total = itertools.chain(items, more), total + n
    if out_dir.exists() and not out_dir.is_dir():
        raise PanocalError(f"-o {out_dir}: exists and is not a folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PanocalError(f"-o {out_dir}: cannot create the output folder ({exc.strerror or exc})") from None
    failed: list[str] = []
    done = 0
    from panocal.progress import bar_columns, progress_bar

    with progress_bar(console, *bar_columns("unwarp", remaining=True, field="name")) as progress:
        task = progress.add_task("unwarp", total=total, name="")
        for name, path, dst, load in items:
            progress.update(task, name=escape(name))
            try:
                img = load()
                size = calib.image_size or (img.shape[1], img.shape[0])
                if (img.shape[1], img.shape[0]) != tuple(size):
                    raise PanocalError(f"{path}: image is {img.shape[1]}x{img.shape[0]} px but {args.calib} is "
                                       f"for {size[0]}x{size[1]}")
                unwarper = get_unwarper(calib.model, spec, size, fixed_point=args.fixed_point)
                try:
                    pano = unwarper(img)
                except (cv2.error, MemoryError) as exc:
                    raise PanocalError(f"{path}: cannot unwarp it ({type(exc).__name__}: "
                                       f"{str(exc).strip().splitlines()[-1] if str(exc).strip() else ''})") from None
                dst.parent.mkdir(parents=True, exist_ok=True)
                try:
                    write_image(dst.with_name(dst.name + ".png"), pano)
                except OSError as exc:
                    raise PanocalError(f"{dst}: cannot write it ({exc.strerror or exc})") from None
                done += 1
            except PanocalError as exc:
                failed.append(str(exc))
                progress.console.print(f"[red]skipped[/red] {escape(str(exc))}", soft_wrap=True, highlight=False)
            progress.advance(task)
    failed += skipped_in_sessions
    console.print(escape(f"unwarped {done} of {total} image(s) into {out_dir}"
                         + (f"; {len(failed)} skipped" if failed else "")), soft_wrap=True, highlight=False)
    return 1 if failed else 0
