"""Unwarp mirror images to panoramas or perspective views.

    panocal unwarp --calib CALIB.json [--projection equirect|cylindrical|perspective] [--width W]
                   INPUT... -o OUTDIR

INPUT is image files or folders of them. Each output keeps the input's bit depth and channels and is
written as OUTDIR/<name>_<projection>.png (16-bit PNG for 16-bit input, TIFF for float input).
Files that cannot be read are reported by name and skipped; the exit status is 0 when every file
was unwarped, 1 when any failed.

A rig calibration file (``panocal rig calibrate``) holds the camera's pose in the rig, T_rig_cam:
its rotation derotates the panorama into the rig frame, so that the panoramas of a slightly tilted
camera are parallel-axis again (``--no-derotate`` to leave it). A tilt beyond 2 degrees is refused.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import cv2
import numpy as np
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from panocal.errors import PanocalError
from panocal.terminal import Console  # emoji codes off: paths print verbatim
from panocal.io import load_calibration
from panocal.io.atomic import atomic_write_bytes
from panocal.panorama import PROJECTION_NAMES, PanoramaSpec, get_unwarper

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".webp", ".exr"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="INPUT", help="image files or folders of images")
    parser.add_argument("--calib", required=True, help="calibration file of the camera that took them")
    parser.add_argument("-o", "--out", required=True, help="output folder")
    parser.add_argument("--projection", choices=PROJECTION_NAMES, default="equirect")
    parser.add_argument("--width", type=int, default=None,
                        help="output width in px (default: the mirror's angular resolution; 640 for perspective)")
    parser.add_argument("--height", type=int, default=None, help="perspective only: output height in px")
    parser.add_argument("--azimuth-deg", type=float, default=0.0, help="perspective only: viewing azimuth")
    parser.add_argument("--elevation-deg", type=float, default=-30.0, help="perspective only: viewing elevation")
    parser.add_argument("--fov-deg", type=float, default=70.0, help="perspective only: horizontal field of view")
    parser.add_argument("--fixed-point", action="store_true", help="fixed-point maps (faster, 1/32 px positions)")
    parser.add_argument("--no-derotate", action="store_true",
                        help="ignore the rig pose in the calibration file (no derotation into the rig frame)")


def derotation(calib, source: str = "calibration") -> np.ndarray | None:
    """(3, 3) ``R_rig_cam`` to unwarp with: the rotation of the calibration's rig pose, or None.

    Raises PanocalError when the camera's axis is tilted beyond the derotation bound."""
    from panocal.rigs.check import axis_tilt_deg
    from panocal.rigs.layout import Tolerances

    if calib.T_rig_cam is None:
        return None
    R = np.asarray(calib.T_rig_cam, float)[:3, :3]
    tilt = axis_tilt_deg(R)
    bound = Tolerances().max_derotation_deg
    if tilt > bound:
        raise PanocalError(f"{source}: the camera's axis is tilted {tilt:.2f} degrees in its rig, beyond the "
                           f"{bound:g} degrees the unwarp derotates; re-level it and re-run panocal rig calibrate, "
                           "or pass --no-derotate")
    return R


def collect_inputs(inputs: list[str]) -> list[Path]:
    """Expand folders into their image files (sorted); keep files as given."""
    files: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            files.extend(sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES))
        else:
            files.append(p)
    return files


def read_image(path: Path) -> np.ndarray:
    """Read an image with its depth and channels, or raise PanocalError naming the file."""
    if not path.exists():
        raise PanocalError(f"{path}: no such file")
    data = np.fromfile(path, dtype=np.uint8) if path.is_file() else None
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data is not None and data.size else None
    if img is None:
        raise PanocalError(f"{path}: cannot read image (corrupt or unsupported format)")
    return img


def write_image(path: Path, img: np.ndarray) -> Path:
    if img.dtype == np.float32 or img.dtype == np.float64:
        path = path.with_suffix(".tiff")
    ok, buf = cv2.imencode(path.suffix, img)
    if not ok:
        raise PanocalError(f"{path}: cannot encode output image")
    return atomic_write_bytes(path, buf.tobytes(), fsync=False)


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    calib = load_calibration(args.calib)
    R = None if args.no_derotate else derotation(calib, args.calib)
    spec = PanoramaSpec(projection=args.projection, width=args.width, height=args.height,
                        azimuth=math.radians(args.azimuth_deg), elevation=math.radians(args.elevation_deg),
                        fov=math.radians(args.fov_deg), R_rig_cam=R)
    if R is not None:
        console.print("derotating into the rig frame by the calibration's T_rig_cam", highlight=False)
    files = collect_inputs(args.inputs)
    if not files:
        raise PanocalError("no input images found in " + ", ".join(args.inputs))
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    failed: list[str] = []
    done = 0
    columns = (TextColumn("unwarp"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
               TextColumn("{task.fields[name]}"))
    with Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task("unwarp", total=len(files), name="")
        for path in files:
            progress.update(task, name=path.name)
            try:
                img = read_image(path)
                size = calib.image_size or (img.shape[1], img.shape[0])
                if (img.shape[1], img.shape[0]) != tuple(size):
                    raise PanocalError(f"{path}: image is {img.shape[1]}x{img.shape[0]} px but {args.calib} is "
                                       f"for {size[0]}x{size[1]}")
                unwarper = get_unwarper(calib.model, spec, size, fixed_point=args.fixed_point)
                write_image(out_dir / f"{path.stem}_{args.projection}.png", unwarper(img))
                done += 1
            except PanocalError as exc:
                failed.append(str(exc))
                progress.console.print(f"[red]skipped[/red] {escape(str(exc))}", soft_wrap=True, highlight=False)
            progress.advance(task)
    console.print(f"unwarped {done} of {len(files)} image(s) into {out_dir}"
                  + (f"; {len(failed)} failed" if failed else ""), soft_wrap=True, highlight=False)
    return 1 if failed else 0
