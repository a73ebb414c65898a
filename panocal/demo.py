"""The demo: the whole story (calibrate the cameras and the rig, check it, capture a session,
reprocess it) on built-in synthetic data, and an HTML page of the results; :func:`run_demo`. The
command is ``panocal demo`` (:mod:`panocal.cli.demo`, whose help tells the steps).
"""

from __future__ import annotations

import html
import json
import os
import shutil
import time
import urllib.parse
from pathlib import Path

import numpy as np

from panocal.calibration.boards import parse_board
from panocal.calibration.calibrate import calibrate_images
from panocal.calibration.detect import detect_board
from panocal.calibration.report import write_report
from panocal.capture.rig import RigCapture
from panocal.capture.synthetic import SyntheticTrigger, synthetic_rig
from panocal.errors import PanocalError
from panocal.io import Calibration, save_calibration
from panocal.io.atomic import atomic_write_text
from panocal.io.images import write_image
from panocal.progress import bar_columns, progress_bar
from panocal.reconstruct.evaluate import ray_surface_error
from panocal.reconstruct.export import read_ply
from panocal.report import agg_figure, camera_markers, error_norm, figure_tag, html_page, img_tag, table_html
from panocal.reprocess import ReprocessOptions, reprocess
from panocal.rigs.calibrate import calibrate_rig
from panocal.rigs.check import check_rig_files
from panocal.rigs.layout import load_layout
from panocal.rigs.report import write_check_report
from panocal.session import SessionReader, SessionWriter
from panocal.synth.boards import render_board_set
from panocal.synth.camera import default_camera
from panocal.synth.render import ImageEffects
from panocal.synth.rigboards import random_rig_board_poses, render_rig_board_sets
from panocal.synth.scene import SyntheticRig
from panocal.terminal import Console  # emoji codes off: paths print verbatim
from panocal.terminal import shown as escape

LAYOUT = "vertical-square"
BOARD = "checkerboard:9x6:0.05"


def _href(path: Path, root: Path) -> str:
    """The link from a page in ``root`` to ``path``: relative, URL-quoted, with ``/``; both are
    resolved first, so that a relative ``--out`` (the default) and absolute outputs mix."""
    rel = os.path.relpath(Path(path).resolve(), Path(root).resolve())
    return urllib.parse.quote(Path(rel).as_posix())


def _to_bgr(img: np.ndarray) -> np.ndarray:
    return img[..., ::-1] if img.ndim == 3 else img


def _write_png(path: Path, img: np.ndarray) -> None:
    write_image(path, _to_bgr(img))


# ---- 1 and 2: calibration ------------------------------------------------------------------------
def calibrate_cameras(rig, board, out: Path, *, views: int, rng, advance) -> dict:
    """Render ``views`` board views per camera, calibrate each camera from them; camera -> CalibResult."""

    results = {}
    for c, name in enumerate(rig.names):
        model = rig.models[c]
        w, h = int(round(2 * model.cx + 1)), int(round(2 * model.cy + 1))
        shots = render_board_set(model, board, views, rng=rng, width=w, height=h,
                                 effects=ImageEffects(dtype="uint8"), supersample=2)
        images = {}
        for k, v in enumerate(shots):
            images[f"{name}_{k:02d}.png"] = v.image
            _write_png(out / "boards" / name / f"{k:02d}.png", v.image)
        results[name] = calibrate_images(images, board)
        if name == rig.names[0]:
            write_report(results[name], out / "calibration-report" / name, images=images,
                         title=f"Calibration of camera {name}")
        advance()
    return results


def calibrate_rig_from_boards(rig, layout, board, cams: dict, out: Path, *, sets: int, rng, advance):
    """Render boards seen by several cameras at once, place every camera in the rig; write
    ``calib/<camera>.json``. Returns (RigCalibResult, calibration paths, detections used)."""

    T, seen = random_rig_board_poses(rig, board, sets, rng=rng, min_cameras=2)
    rendered = render_rig_board_sets(rig, board, T, rng=rng, effects=ImageEffects(dtype="uint8"), only=seen)
    models = {n: cams[n].model for n in rig.names}
    captures, n_det = [], 0
    for k, imgs in enumerate(rendered):
        cap = {}
        for name, img in imgs.items():
            _write_png(out / "rig-boards" / name / f"{k:02d}.png", img)
            det = detect_board(img, board, model=models[name], file=f"{name}/{k:02d}.png")
            if det.found:
                cap[name] = det
                n_det += 1
        captures.append(cap)
        advance()
    res = calibrate_rig(models, captures, board, layout=layout, names=layout.names, refine_intrinsics=True)
    paths = []
    for n in layout.names:
        cr = cams[n]
        single = Calibration(model=cr.model, camera_name=n, image_size=cr.image_size, sigma=dict(cr.sigma),
                             rms_px=cr.rms_px, metadata={"source": "panocal demo (synthetic boards)"},
                             scale="relative" if cr.relative else "absolute")
        paths.append(save_calibration(out / "calib" / f"{n}.json", res.calibration(n, single, layout.name)))
    return res, paths, n_det


# ---- 4: capture ------------------------------------------------------------------------------------
def capture_session(layout, calib_paths, out: Path, *, size: int, seed: int, sets: int):
    """Record ``sets`` synchronised sets from synthetic cameras into ``out``; returns (world, stats).

    The cameras are triggered by a simulated trigger (one frame per pulse, rendered on demand), so
    every set is complete however loaded the machine is; an incomplete one raises PanocalError."""

    drivers, world = synthetic_rig(layout, size=size, seed=seed, fps=20, noise=1.5)
    calibs = {Path(p).stem: p for p in calib_paths}
    meta = {"driver": "synthetic", "seed": seed, "size": size, "rig": layout.name,
            "ground_truth": {"synthetic_seed": seed}, "source": "panocal demo"}
    with SessionWriter(out, cameras=layout.names, rig_layout=LAYOUT, calibrations=calibs, metadata=meta) as w:
        with RigCapture(drivers, trigger=SyntheticTrigger(drivers), max_skew_ns=5_000_000) as rig:
            for s in rig.sets(n=sets):
                if not s.complete:
                    raise PanocalError(f"demo: set {s.index} of the synthetic capture lacks camera(s) "
                                       f"{', '.join(s.missing)} ({rig.stop_reason or 'no frame'})")
                w.write_set(s)
        stats = rig.stats
        if stats.sets < sets:
            raise PanocalError(f"demo: the synthetic capture ended after {stats.sets} of {sets} sets "
                               f"({rig.stop_reason})")
    return world, stats


# ---- the page ----------------------------------------------------------------------------------------
def _overlay(src: str, q: np.ndarray, size: int, name: str) -> str:
    dots = "".join(f'<circle cx="{x + 0.5:.1f}" cy="{y + 0.5:.1f}" r="{size / 200:.1f}"/>'
                   for x, y in q if np.isfinite(x))
    return (f'<figure class="overlay"><div class="stack">{img_tag(src)}'
            f'<svg viewBox="0 0 {size} {size}" class="dots">{dots}</svg></div>'
            f"<figcaption>camera {html.escape(name)}: red circles mark where the room's "
            f"{int(np.isfinite(q[:, 0]).sum())} "
            f"ground-truth points (<code>ground_truth.json</code>) appear in its image</figcaption></figure>")


def _plot_cloud(X, centres, err, path: Path, names=None) -> None:
    """Top (x-y) and side (x-z) views of the points X (N, 3) (rig frame, m), coloured by their error
    err (N,) (m) on a log scale spanning the errors' 1-99 % range, with every camera named."""

    names = list(names) if names is not None else [str(i) for i in range(len(centres))]
    err_mm = np.clip(np.asarray(err, float), 1e-7, None) * 1e3
    norm = error_norm(err_mm)
    fig = agg_figure(13, 6.2)
    axs = fig.subplots(1, 2)
    for ax, dims, title in ((axs[0], (0, 1), "top view"), (axs[1], (0, 2), "side view")):
        sc = ax.scatter(X[:, dims[0]], X[:, dims[1]], c=err_mm, s=5, cmap="viridis", norm=norm, linewidths=0)
        camera_markers(ax, centres, names, dims)
        ax.set_aspect("equal")
        ax.set_xlabel(f"{'xyz'[dims[0]]} (m)")
        ax.set_ylabel(f"{'xyz'[dims[1]]} (m)")
        ax.set_title(f"{len(X)} reconstructed points of set 0, {title}")
        ax.legend(loc="upper right", fontsize=8)
    fig.colorbar(sc, ax=axs, extend="both", shrink=0.9,
                 label="error (mm): distance to the true surface along the nearest camera's ray")
    fig.savefig(path, dpi=100, facecolor="white")


def _calibration_rows(rig, cams, rig_res) -> list[list[object]]:
    rows = []
    for c, n in enumerate(rig.names):
        true, cr, m = rig.models[c], cams[n], rig_res.models[n]
        s = cr.sigma
        rows.append([n, f"{cr.model.f:.2f} ± {s.get('f', float('nan')):.2f}", f"{m.f:.2f}", f"{true.f:.2f}",
                     f"{cr.model.b / cr.model.a:.4f} ± {s.get('b_over_a', float('nan')):.4f}", f"{true.b / true.a:.4f}",
                     f"({cr.model.cx:.2f}, {cr.model.cy:.2f})", f"({true.cx:.2f}, {true.cy:.2f})",
                     f"{cr.rms_px:.3f}"])
    return rows


def _rig_rows(layout, rig, rig_res) -> list[list[object]]:
    rows = []
    for i, n in enumerate(layout.names):
        t = rig_res.T_rig_cam[i][:3, 3]
        e = 1e3 * np.linalg.norm(t - rig.T_rig_cam[i][:3, 3])
        rows.append([n, "(" + ", ".join(f"{v:+.4f}" for v in t) + ")",
                     "(" + ", ".join(f"{v:+.3f}" for v in layout.centres[i]) + ")", f"{e:.2f}",
                     f"{np.linalg.norm(rig_res.sigma_pos_mm[i]):.2f}"])
    return rows


def run_demo(out, *, seed: int = 0, size: int = 640, sets: int = 3, views: int = 12,
             executor: str = "process") -> int:
    """Run the demo into the folder ``out`` (see :mod:`panocal.cli.demo`, ``panocal demo``): ``seed`` of the
    synthetic world, ``size`` of the mirror images (px, square), ``sets`` synchronised sets to capture,
    ``views`` board views per camera, ``executor`` of the reprocessing; 0 when every step passed,
    PanocalError (one line) otherwise."""

    console = Console()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for sub in ("session", "reprocessed"):  # a demo run replaces the previous run's
        p = out / sub
        if p.exists():
            shutil.rmtree(p)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    layout = load_layout(LAYOUT)
    rig = SyntheticRig.from_layout(layout, default_camera(size, size))
    board = parse_board(BOARD)
    rng = np.random.default_rng(seed)
    rig_sets = 12

    with progress_bar(console, *bar_columns("{task.description:<34}")) as progress:
        def stage(name, total):
            task = progress.add_task(name, total=total)
            return lambda: progress.advance(task)

        t0 = time.perf_counter()
        cams = calibrate_cameras(rig, board, out, views=views, rng=rng,
                                 advance=stage("1 calibrate each camera", len(rig)))
        timings["calibrate cameras"] = time.perf_counter() - t0
        failed = [n for n, r in cams.items() if not r.ok]
        if failed:
            raise PanocalError(f"demo: calibration failed for camera(s) {', '.join(failed)}: "
                               f"{cams[failed[0]].message}")

        t0 = time.perf_counter()
        rig_res, calib_paths, n_det = calibrate_rig_from_boards(rig, layout, board, cams, out, sets=rig_sets, rng=rng,
                                                                advance=stage("2 calibrate the rig", rig_sets))
        timings["calibrate rig"] = time.perf_counter() - t0

        advance = stage("3 check the rig", 1)
        check = check_rig_files(layout, calib_paths)
        check_page = write_check_report(check, out / "rig-check")
        advance()

        advance = stage("4 capture a session", 1)
        t0 = time.perf_counter()
        world, cap_stats = capture_session(layout, calib_paths, out / "session", size=size, seed=seed,
                                           sets=sets)
        timings["capture"] = time.perf_counter() - t0
        advance()

        t0 = time.perf_counter()
        advance = stage("5 reprocess the session", sets)
        runs = reprocess([out / "session"], out / "reprocessed", executor=executor,
                         workers=min(2, sets), options=ReprocessOptions(), on_result=lambda r: advance())
        timings["reprocess"] = time.perf_counter() - t0
    run0 = runs[0]
    results = sorted(run0.results, key=lambda r: r.index)
    bad = [r for r in results if r.status == "failed"]
    good = [r for r in results if r.status != "failed"]
    if not good:  # nothing to show: say why, in one line
        raise PanocalError(f"demo: {failure_reason(results, check)}")
    set_dir = out / "reprocessed" / run0.plan.name / "sets" / f"{good[0].index:06d}"
    ply = read_ply(set_dir / "points.ply")
    pts = np.stack([ply["x"], ply["y"], ply["z"]], axis=1).astype(float)
    err = ray_surface_error(world.scene, pts, rig.centres)
    _plot_cloud(pts, rig.centres, err, out / "reconstruction.png", names=rig.names)
    reader = SessionReader(out / "session")
    for name in layout.names:
        _write_png(out / "images" / f"{name}.png", world.images[name])
    panos = sorted((set_dir / "panoramas").glob("*.png"))

    obs = world.observations
    truth = {"points_rig_m": world.points.tolist(),
             "pixels": {n: np.where(np.isnan(obs.pixels(n)), None, obs.pixels(n)).tolist() for n in rig.names},
             "T_rig_cam": {n: T.tolist() for n, T in zip(rig.names, rig.T_rig_cam)}}
    atomic_write_text(out / "ground_truth.json", json.dumps(truth))
    model = rig.models[0]
    medians = [r.median_error_m for r in results if r.median_error_m is not None]
    report_rel = _href(run0.report, out) if run0.report else None
    sections = [
        ("The rig", f"<p>The paper's four cameras on a vertical square, centres (±0.3, ±0.3, ±0.3) m, "
                    f"parallel axes. Mirror a = {model.a * 1e3:.1f} mm, b = {model.b * 1e3:.1f} mm "
                    f"(b/a = {model.b / model.a:.3f}), f = {model.f:.1f} px, {size}×{size} px images, "
                    f"in a textured synthetic room with ground truth. The red circles on each camera's "
                    f"mirror image mark where the room's ground-truth points (<code>ground_truth.json</code>) "
                    f"appear in it.</p>"
                    + "".join(_overlay(f"images/{n}.png", obs.pixels(n), size, n) for n in rig.names)),
        ("1. Camera calibration",
         f"<p>Each camera calibrated from {views} views of a {html.escape(BOARD)} board through its mirror "
         f"(<code>boards/</code>; the same as <code>panocal calibrate --board {BOARD} boards/a -o a.json</code>). "
         f"f, b/a and c with their 1-sigma, against the truth; the rig calibration (step 2) refines f, c and b/a "
         f"with every board the rig saw. <a href='calibration-report/{html.escape(rig.names[0])}/index.html'>Camera "
         f"{html.escape(rig.names[0])}'s calibration report</a>.</p>"
         + table_html(["camera", "f (px)", "f after rig step", "true f", "b/a", "true b/a", "c (px)", "true c",
                       "rms (px)"], _calibration_rows(rig, cams, rig_res))),
        ("2. Rig calibration",
         f"<p>{rig_sets} sets of boards seen by two or more cameras at once (<code>rig-boards/</code>), "
         f"{n_det} detections; every camera's pose in the layout's frame (<code>calib/*.json</code>). "
         f"{html.escape(rig_res.message)}</p>"
         + table_html(["camera", "centre (m)", "layout (m)", "error against truth (mm)", "1-sigma (mm)"],
                      _rig_rows(layout, rig, rig_res))),
        ("3. Rig check", f"<p>{html.escape(check.summary())} "
                         f"<a href='{html.escape(_href(check_page, out))}'>Report</a>.</p>"),
        ("4. Capture",
         f"<p>{len(reader)} synchronised sets recorded from the synthetic cameras (with sensor noise) into "
         f"<code>session/</code>: MCAP segments readable by Foxglove and a manifest, with the layout and the "
         f"calibrations inside; max skew {cap_stats.max_skew_ns / 1e6:.2f} ms, "
         f"{cap_stats.dropped} dropped frames. <code>panocal session info {html.escape(str(out / 'session'))}</code> "
         "lists it.</p>"),
        ("5. Reprocessing",
         f"<p>Every set unwarped to derotated panoramas, checked and reconstructed ({html.escape(run0.executor)}); "
         f"{sum(r.points for r in results)} points in all, median error per set "
         + ", ".join(f"{1e3 * m:.1f}" for m in medians) + " mm against the true surfaces"
         + (f"; {len(bad)} set(s) failed" if bad else "")
         + (f". <a href='{html.escape(report_rel)}'>Session report</a>" if report_rel else "") + ".</p>"
         + figure_tag("reconstruction.png", "Set 0's points from above and from the side, coloured by their "
                                            "error against the true surfaces (log scale; the triangles are "
                                            "the cameras, named, with the height the top view hides)")
         + "".join(f"<figure>{img_tag(_href(p, out), width='100%')}<figcaption>panorama of camera "
                   f"{html.escape(p.stem)}</figcaption></figure>" for p in panos)),
    ]
    total = time.perf_counter() - t_start
    timing_text = ", ".join(f"{k} {v:.1f} s" for k, v in timings.items())
    page = html_page("panocal demo", sections, footer=f"seed {seed}; {timing_text}; total {total:.1f} s")
    index = atomic_write_text(out / "index.html", page)
    worst_f = max(abs(rig_res.models[n].f / rig.models[i].f - 1) for i, n in enumerate(rig.names))
    worst_c = max(1e3 * np.linalg.norm(rig_res.T_rig_cam[i][:3, 3] - rig.T_rig_cam[i][:3, 3])
                  for i in range(len(rig)))
    console.print(f"calibrated {len(rig)} cameras and the rig: f within {100 * worst_f:.2f} % and centres within "
                  f"{worst_c:.2f} mm of the truth")
    console.print(escape(check.summary()))
    console.print(f"captured {len(reader)} sets into {escape(str(out / 'session'))}; reprocessed: "
                  f"{sum(r.points for r in results)} points, median error "
                  + ", ".join(f"{1e3 * m:.1f}" for m in medians) + " mm per set")
    console.print(f"open {escape(str(index.resolve()))}")
    reason = failure_reason(results, check)
    if reason:
        raise PanocalError(f"demo: {reason}; the page {index} shows the rest")
    return 0


def failure_reason(results, check) -> str | None:
    """Why the demo failed, in one line (None if it did not): the reprocessed sets that failed,
    with the first one's message, and a rig check that did not pass."""
    parts = []
    bad = [r for r in results if r.status == "failed"]
    if bad:
        parts.append(f"{len(bad)} of {len(results)} sets failed reprocessing (set {bad[0].index}: "
                     f"{bad[0].message or 'no reason given'})")
    if not check.ok:
        parts.append(check.summary())
    return "; ".join(parts) or None

