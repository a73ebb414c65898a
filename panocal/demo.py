"""Run panocal end to end on built-in synthetic data, and write an HTML page of the results.

    panocal demo [--out DIR] [--seed N] [--size PX]

Renders the paper's rig (four hyperbolic cameras on a vertical square) in a textured synthetic room,
writes each camera's mirror image, calibration file and ground truth, unwarps every image to an
equirectangular panorama, checks the rig against its layout, reconstructs the scene from the four
images (points.ply) and measures it against the ground truth, and writes ``index.html`` showing all
of it. Finishes in well under a minute on 2 cores.
"""

from __future__ import annotations

import argparse
import html
import json
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from panocal.io import Calibration, save_calibration
from panocal.reconstruct.evaluate import surface_error
from panocal.reconstruct.export import write_ply
from panocal.reconstruct.pipeline import reconstruct_set
from panocal.rigs.check import checked_rig
from panocal.panorama import PanoramaSpec, get_unwarper
from panocal.io.atomic import atomic_write_text
from panocal.report import agg_figure, html_page, img_tag
from panocal.synth.camera import default_camera
from panocal.synth.scene import SyntheticRig, make_world


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="panocal-demo", help="output folder (default: ./panocal-demo)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic world")
    parser.add_argument("--size", type=int, default=800, help="mirror image size in px (square)")
    parser.add_argument("--points", type=int, default=300, help="ground-truth points to draw")


def _to_bgr(img: np.ndarray) -> np.ndarray:
    return img[..., ::-1] if img.ndim == 3 else img


def run(args: argparse.Namespace) -> int:
    console = Console()
    out = Path(args.out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "calib").mkdir(exist_ok=True)
    (out / "panoramas").mkdir(exist_ok=True)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    model = default_camera(args.size, args.size)
    rig = SyntheticRig.vertical_square(model=model)

    columns = (TextColumn("{task.description:<28}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
               TimeElapsedColumn())
    with Progress(*columns, console=console) as progress:
        task = progress.add_task("render the rig's images", total=1)
        t0 = time.perf_counter()
        world = make_world(seed=args.seed, rig=rig, n_points=args.points, size=(args.size, args.size))
        timings["render"] = time.perf_counter() - t0
        progress.advance(task)

        task = progress.add_task("write images and ground truth", total=len(rig))
        for name, model_i, T in zip(rig.names, rig.models, rig.T_rig_cam):
            cv2.imwrite(str(out / "images" / f"{name}.png"), _to_bgr(world.images[name]))
            save_calibration(out / "calib" / f"{name}.json",
                             Calibration(model=model_i, camera_name=name, image_size=(args.size, args.size),
                                         metadata={"source": "panocal demo (synthetic, exact)"}, T_rig_cam=T,
                                         rig={"layout": "vertical-square"}))
            progress.advance(task)
        obs = world.observations
        truth = {"points_rig_m": world.points.tolist(),
                 "pixels": {n: np.where(np.isnan(obs.pixels(n)), None, obs.pixels(n)).tolist() for n in rig.names},
                 "T_rig_cam": {n: T.tolist() for n, T in zip(rig.names, rig.T_rig_cam)}}
        atomic_write_text(out / "ground_truth.json", json.dumps(truth))

        task = progress.add_task("unwarp to panoramas", total=len(rig))
        t0 = time.perf_counter()
        panos = {}
        for name, model_i in zip(rig.names, rig.models):
            unwarper = get_unwarper(model_i, PanoramaSpec(width=4 * args.size), (args.size, args.size))
            panos[name] = unwarper(world.images[name])
            cv2.imwrite(str(out / "panoramas" / f"{name}_equirect.png"), _to_bgr(panos[name]))
            progress.advance(task)
        timings["unwarp"] = time.perf_counter() - t0

        task = progress.add_task("rig check and reconstruction", total=1)
        t0 = time.perf_counter()
        check = checked_rig("vertical-square", sorted((out / "calib").glob("*.json")))
        cloud = reconstruct_set(world.images, dict(zip(rig.names, rig.models)), dict(zip(rig.names, rig.T_rig_cam)))
        write_ply(out / "points.ply", cloud.X, cloud.colour, cloud.sigma_m, cloud.n_views)
        err = surface_error(world.scene, cloud)
        timings["reconstruct"] = time.perf_counter() - t0
        progress.advance(task)
    _plot_cloud(cloud, err, out / "reconstruction.png")

    seen = obs.visible
    sections = [
        ("The rig", f"<p>The paper's four cameras on a vertical square, centres (±0.3, ±0.3, ±0.3) m, "
                    f"parallel axes. Mirror a = {model.a * 1e3:.1f} mm, b = {model.b * 1e3:.1f} mm "
                    f"(b/a = {model.b / model.a:.3f}, xi = {model.to_unified()[0]:.4f}), f = {model.f:.1f} px, "
                    f"{args.size}×{args.size} px images. {len(world.points)} ground-truth points, "
                    f"seen by {seen.sum(axis=0).mean():.2f} cameras on average.</p>"),
        ("Mirror images with ground truth",
         "<p>Each camera's image as it comes off the sensor (mirrored by the mirror), with the true "
         "pixel of every ground-truth point seen by it.</p>"
         + "".join(_overlay(f"images/{n}.png", obs.pixels(n), args.size, n) for n in rig.names)),
        ("Panoramas",
         "<p>Each image unwarped to an equirectangular panorama (the paper's eq. 4): azimuth across, "
         "elevation from the rim (top) to the lens' hole (bottom). The vertical pair a–b sees every point "
         "in the same column.</p>"
         + "".join(f"<figure>{img_tag(f'panoramas/{n}_equirect.png', width='100%')}"
                   f"<figcaption>camera {n}</figcaption></figure>" for n in rig.names)),
        ("Rig check", f"<p>{html.escape(check.summary())}</p>"),
        ("Reconstruction",
         f"<p>{len(cloud)} points from the four images (SIFT on the panoramas, matched along the rig's "
         f"epipolar planes, tracks of three or four cameras, rays triangulated and refined on panorama "
         f"pixels; <code>points.ply</code>). Against the true surfaces: median error "
         f"{1e3 * np.median(err):.1f} mm, 90th percentile {1e3 * np.percentile(err, 90):.1f} mm, "
         f"{np.mean(err < 3 * cloud.sigma_m):.1%} within three times their expected error (1-sigma at "
         f"0.5 px noise, median {1e3 * np.median(cloud.sigma_m):.1f} mm).</p>"
         + img_tag("reconstruction.png", "top view of the reconstructed points, coloured by their error")),
    ]
    total = time.perf_counter() - t_start
    timing_text = ", ".join(f"{k} {v:.1f} s" for k, v in timings.items())
    page = html_page("panocal demo", sections, footer=f"seed {args.seed}; {timing_text}; total {total:.1f} s")
    index = atomic_write_text(out / "index.html", page)
    console.print(f"{check.summary()}")
    console.print(f"reconstructed {len(cloud)} points: median error {1e3 * np.median(err):.1f} mm against the true "
                  f"surfaces, {np.mean(err < 3 * cloud.sigma_m):.1%} within three times their expected error")
    console.print(f"wrote {len(rig)} mirror images, calibrations, panoramas, ground truth and points.ply to {out}/")
    console.print(f"open {index.resolve()}")
    return 0


def _overlay(src: str, q: np.ndarray, size: int, name: str) -> str:
    dots = "".join(f'<circle cx="{x + 0.5:.1f}" cy="{y + 0.5:.1f}" r="{size / 200:.1f}"/>'
                   for x, y in q if np.isfinite(x))
    return (f'<figure class="overlay"><div class="stack">{img_tag(src)}'
            f'<svg viewBox="0 0 {size} {size}" class="dots">{dots}</svg></div>'
            f"<figcaption>camera {name}</figcaption></figure>")


def _plot_cloud(cloud, err, path: Path) -> None:
    from matplotlib.colors import LogNorm

    fig = agg_figure(7, 6)
    ax = fig.subplots()
    sc = ax.scatter(cloud.X[:, 0], cloud.X[:, 1], c=np.clip(err, 1e-4, None) * 1e3, s=4, cmap="viridis",
                    norm=LogNorm(vmin=1, vmax=100))
    ax.plot(cloud.centres[:, 0], cloud.centres[:, 1], "r^", ms=8, label="cameras")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{len(cloud)} reconstructed points, top view")
    ax.legend(loc="upper right")
    fig.colorbar(sc, ax=ax, label="error against the true surface (mm)")
    fig.savefig(path, dpi=100, facecolor="white")
