"""Benchmark: board detection in mirror images, panocal against OpenCV on the raw image.

For synthetic sets (the default camera, default image effects, wholly visible boards at random
poses; a 9x6 checkerboard of 4 cm squares and a 6x5 ChArUco board of 8 cm squares, 6 cm DICT_4X4_50
markers; 640, 960 and 1280 px; several seeds) it prints the fraction of views found by

  * OpenCV on the raw mirror image: checkerboard ``findChessboardCorners`` (adaptive threshold,
    normalise, fast check) and ``findChessboardCornersSB`` (exhaustive); ChArUco
    ``CharucoDetector`` on the raw and on the flipped image (>= 6 corners);
  * panocal ``detect_board`` with a rough model from the mirror circle (what a first calibration
    round has) and with the true model,

with panocal's corner error against ground truth and its time per image; then the counts on the
shared real images (``../shared/data/opencv_omnidir_catadioptric``) and the agreement with OpenCV's
corners there.

    python bench/detect.py [--views 20] [--seeds 0 1] [--sizes 640 960 1280] [--jobs 2]
    python bench/detect.py --curved [--views 10] [--sizes 640 1024]

``--curved``: strongly curved boards instead (a 9x6 board of 3 cm squares 0.15-0.35 m away, centred
60 to 100 degrees from the axis, every corner in view and some beyond 90 degrees from it) through
fisheyes without a hole: a 200-degree Kannala-Brandt lens and fisheye-like unified cameras (xi 1.2,
1.6, 2.0) seeing 10 degrees above the horizon; boards found and corner errors of panocal (the rough
model of the image circle, and the true model) against OpenCV's findChessboardCorners then
findChessboardCornersSB on the raw image.

The last line is the headline: panocal's detection rate over OpenCV's (the better of its raw-image
detectors per view), pooled over all synthetic views.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from panocal.calibration.boards import CharucoBoard, Checkerboard
from panocal.calibration.detect import detect_all, detect_board, estimate_mirror_circle, find_candidate_views, rough_model
from panocal.calibration.detect_base import _grey, _u8
from panocal.calibration.views import _view_unwarper
from panocal.synth.boards import render_board_set
from panocal.synth.camera import default_camera

BOARDS = {"checkerboard 9x6 4cm": Checkerboard(9, 6, 0.04),
          "charuco 6x5 8cm": CharucoBoard(6, 5, 0.08, 0.06)}
REAL = Path(os.environ.get("PANOCAL_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "data" \
    / "opencv_omnidir_catadioptric"


def opencv_raw(image, board) -> dict[str, bool]:
    """Which of OpenCV's detectors find the board in the raw mirror image."""
    if isinstance(board, Checkerboard):
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
        return {"classic": bool(cv2.findChessboardCorners(image, board.pattern_size, flags)[0]),
                "SB": bool(cv2.findChessboardCornersSB(image, board.pattern_size, cv2.CALIB_CB_EXHAUSTIVE)[0])}
    det = cv2.aruco.CharucoDetector(board.cv_board())
    out = {}
    for name, img in (("raw", image), ("flipped", np.ascontiguousarray(image[:, ::-1]))):
        ids = det.detectBoard(img)[1]
        out[name] = ids is not None and len(ids) >= 6
    return out


def errors(det, gt, board) -> np.ndarray:
    """Corner errors (px), up to the board's 180-degree turn where the detection cannot tell it."""
    e = np.linalg.norm(det.corners_px - gt[det.ids], axis=1)
    # a checkerboard, and a ChArUco board found as a plain chessboard without decodable markers
    # (said in the reason), are known only up to a half turn
    if isinstance(board, Checkerboard) or "without decodable markers" in (det.reason or ""):
        e2 = np.linalg.norm(det.corners_px - gt[len(gt) - 1 - det.ids], axis=1)
        if np.median(e2) < np.median(e):
            e = e2
    return e


def run_set(args):
    """Render one set and evaluate every detector on it (runs in a worker process)."""
    board_name, size, seed, n_views = args
    board = BOARDS[board_name]
    cam = default_camera(size, size)
    t0 = time.perf_counter()
    views = [v for v in render_board_set(cam, board, n_views, rng=np.random.default_rng(seed), width=size,
                                         height=size) if v.wholly_visible]
    t_render = time.perf_counter() - t0
    circle = estimate_mirror_circle([v.image for v in views])
    rough = rough_model(circle, (size, size))
    res = {"board": board_name, "size": size, "seed": seed, "n": len(views), "render_s": t_render,
           "circle_err_px": float(np.hypot(circle.cx - cam.cx, circle.cy - cam.cy)),
           "opencv": [], "rough": [], "true": [], "err": [], "t": [], "t_view": []}
    for v in views:
        res["opencv"].append(opencv_raw(v.image, board))
        for which, model in (("rough", rough), ("true", cam)):
            t = time.perf_counter()
            d = detect_board(v.image, board, model=model)
            dt = time.perf_counter() - t
            res[which].append(d.found)
            if which == "rough":
                res["t"].append(dt)
                if d.found:
                    res["err"].append(errors(d, v.corners_px, board))
        # the cost of one perspective-view pass: build the view, unwarp, detect in it
        cands = find_candidate_views(v.image, rough, board)
        if cands:
            t = time.perf_counter()
            view = _view_unwarper(rough, cands[0], (size, size))(_u8(_grey(v.image)))
            if isinstance(board, Checkerboard):
                cv2.findChessboardCornersSB(view, board.pattern_size, cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
            else:
                cv2.aruco.CharucoDetector(board.cv_board()).detectBoard(view)
            res["t_view"].append(time.perf_counter() - t)
    return res


def curved_cameras(size: int) -> dict:
    """The fisheyes of ``--curved`` filling a ``size`` px image (the circle at 96 % of it)."""
    import math

    from panocal.models import UnifiedCamera

    r_rim, c = 0.96 * size / 2, (size - 1) / 2
    cams = {}
    try:
        from panocal.models import KannalaBrandtCamera
        from panocal.models.kannala_brandt import kb_theta_d

        k, th = (-0.01, 0.002, 0.0, 0.0), math.radians(100.0)
        f = r_rim / float(kb_theta_d(th, k))
        cams["kannala-brandt 200 deg"] = KannalaBrandtCamera(fx=f, fy=f, cx=c, cy=c, k1=k[0], k2=k[1], k3=k[2],
                                                              k4=k[3], rim_radius=r_rim, max_theta=th)
    except ImportError:
        pass
    eta = math.radians(10.0)
    for xi in (1.2, 1.6, 2.0):
        cams[f"unified xi {xi}"] = UnifiedCamera(xi=xi, gamma=r_rim * (xi - math.sin(eta)) / math.cos(eta), cx=c, cy=c,
                                                 rim_radius=r_rim, distortion=(0.02, -0.002, 0.0, 0.0))
    return cams


def run_curved(args) -> dict:
    """One curved set (camera name, size, seed, views): found and corner errors, as :func:`run_set`."""
    import math
    from dataclasses import replace

    from panocal.synth.boards import board_points_px, environment, random_board_poses, render_board_view
    from panocal.synth.render import ImageEffects

    name, size, seed, n_views = args
    cam = curved_cameras(size)[name]
    board = Checkerboard(9, 6, 0.03)
    rng = np.random.default_rng(seed)
    th = math.radians(60.0)  # the poses' centres 60 degrees or more from the axis: drawn with a hole there
    r60 = float(np.hypot(*(cam.project(np.array([math.sin(th), 0.0, -math.cos(th)])) - [cam.cx, cam.cy])))
    T = random_board_poses(replace(cam, hole_radius=r60), board, 400 * n_views, rng=rng, distance=(0.15, 0.35),
                           tilt_deg=(0.0, 45.0), wholly_visible=False)
    q = board_points_px(cam, board.object_points(), T, size, size)
    d = cam.unproject(np.where(np.isfinite(q), q, 0.0).reshape(-1, 2)).reshape(len(T), -1, 3)
    beyond = (np.arccos(np.clip(-d[..., 2], -1.0, 1.0)) > math.pi / 2).any(axis=-1)
    T = T[np.isfinite(q).all(axis=(-1, -2)) & beyond][:n_views]
    env = environment(rng)
    views = [render_board_view(cam, board, t, size, size, rng=rng, effects=ImageEffects(blur_sigma_px=0.8,
                                                                                        read_noise=0.008),
                               supersample=2, background=env) for t in T]
    circle = estimate_mirror_circle([v.image for v in views])
    rough = rough_model(circle, (size, size))
    out = {"name": name, "size": size, "n": len(views), "rough_model": type(rough).__name__}
    for which, model in (("rough", rough), ("true", cam)):
        found, err, t = 0, [], time.process_time()
        for v in views:
            det = detect_board(v.image, board, model=model)
            if det.found:
                found += 1
                err.append(errors(det, v.corners_px, board))
        out[which] = (found, np.concatenate(err) if err else np.full(1, np.nan), time.process_time() - t)
    found, err, t = 0, [], time.process_time()
    for v in views:
        ok, c = cv2.findChessboardCorners(v.image, board.pattern_size, cv2.CALIB_CB_ADAPTIVE_THRESH
                                          | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok:
            ok, c = cv2.findChessboardCornersSB(v.image, board.pattern_size, cv2.CALIB_CB_EXHAUSTIVE)
        if ok:
            found += 1
            err.append(cKDTree(v.corners_px).query(c.reshape(-1, 2))[0])
    out["opencv"] = (found, np.concatenate(err) if err else np.full(1, np.nan), time.process_time() - t)
    return out


def curved_main(args) -> None:
    sizes = [s for s in args.sizes] if args.sizes != [640, 960, 1280] else [640, 1024]
    jobs = [(name, size, 7, args.views) for size in sizes for name in curved_cameras(size)]
    with ProcessPoolExecutor(args.jobs) as ex:
        sets = list(ex.map(run_curved, jobs))
    print(f"\n{'curved set':34s} {'views':>5s} | {'found':^17s} | {'corner error px: median / p95 / max':^58s} |")
    print(f"{'':34s} {'':5s} | {'rough':>5s} {'true':>5s} {'OpenCV':>6s} | {'panocal rough':^18s} {'panocal true':^18s} "
          f"{'OpenCV':^18s} | {'CPU s':>5s}")
    for r in sets:
        cells = [f"{np.median(r[k][1]):5.3f}/{np.percentile(r[k][1], 95):5.3f}/{r[k][1].max():5.2f}"
                 for k in ("rough", "true", "opencv")]
        print(f"{r['name'] + ' @ ' + str(r['size']):34s} {r['n']:5d} | {r['rough'][0]:5d} {r['true'][0]:5d} "
              f"{r['opencv'][0]:6d} | {cells[0]:^18s} {cells[1]:^18s} {cells[2]:^18s} | {r['rough'][2]:5.1f}")
    print("(rough: the rough model of the image circle, " + ", ".join(sorted({r['rough_model'] for r in sets}))
          + "; CPU s: panocal's detection with it, all views)")


def real_images():
    files = sorted(REAL.glob("*.jpg"), key=lambda p: int(p.stem))
    ref = np.load(REAL / "opencv_corners_ours.npz")
    cols, rows = (int(v) for v in ref["pattern"])
    board = Checkerboard(cols, rows, 0.02)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    t = time.perf_counter()
    cv_classic = [bool(cv2.findChessboardCorners(cv2.imread(str(f), 0), (cols, rows), flags)[0]) for f in files]
    t_cv = (time.perf_counter() - t) / len(files)
    cv_sb = [bool(cv2.findChessboardCornersSB(cv2.imread(str(f), 0), (cols, rows), cv2.CALIB_CB_EXHAUSTIVE)[0])
             for f in files]
    t = time.perf_counter()
    dets = detect_all([str(f) for f in files], board, files=[f.name for f in files])
    t_pc = (time.perf_counter() - t) / len(files)
    dist = []
    for name, pts in zip(ref["names"], ref["image_points"]):
        d = next(d for d in dets if d.file == name)
        if d.found:
            dist.append(cKDTree(pts.reshape(-1, 2)).query(d.corners_px)[0])
    dist = np.concatenate(dist) if dist else np.zeros(1)
    return {"n": len(files), "cv_classic": sum(cv_classic), "cv_sb": sum(cv_sb), "panocal": sum(d.found for d in dets),
            "methods": sorted({d.method for d in dets if d.found}), "t_cv": t_cv, "t_pc": t_pc,
            "median": float(np.median(dist)), "within": float(np.mean(dist < 0.5)), "ref_n": len(ref["names"])}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=20, help="poses per set (only wholly visible ones count)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--sizes", type=int, nargs="+", default=[640, 960, 1280])
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--curved", action="store_true", help="strongly curved boards through fisheyes instead")
    args = ap.parse_args()
    print(f"cv2 {cv2.__version__}, cores {os.cpu_count()}, {args.jobs} worker(s)")
    if args.curved:
        if args.views == 20:
            args.views = 10
        curved_main(args)
        return

    jobs = [(b, s, seed, args.views) for b in BOARDS for s in args.sizes for seed in args.seeds]
    with ProcessPoolExecutor(args.jobs) as ex:
        sets = list(ex.map(run_set, jobs))

    print(f"\n{'set':34s} {'views':>5s} | {'OpenCV raw':^34s} | {'panocal':^13s} | {'corner error px':^15s} | "
          f"{'s/image':>7s} {'view s':>6s}")
    print(f"{'':34s} {'':5s} | {'':34s} | {'rough':>6s} {'true':>6s} | {'median':>7s} {'p95':>7s} | {'':7s} {'':6s}")
    pooled = {"n": 0, "cv": 0, "rough": 0, "true": 0}
    by_board: dict[str, dict[str, int]] = {}
    for r in sets:
        n = r["n"]
        names = list(r["opencv"][0]) if r["opencv"] else []
        per = "  ".join(f"{k} {np.mean([o[k] for o in r['opencv']]):.2f}" for k in names)
        cv_any = sum(any(o.values()) for o in r["opencv"])
        e = np.concatenate(r["err"]) if r["err"] else np.full(1, np.nan)
        label = f"{r['board']} @ {r['size']} seed {r['seed']}"
        t_view = statistics.median(r["t_view"]) if r["t_view"] else float("nan")
        print(f"{label:34s} {n:5d} | {per + f'  any {cv_any / n:.2f}':34s} | {np.mean(r['rough']):6.2f} "
              f"{np.mean(r['true']):6.2f} | {np.median(e):7.3f} {np.percentile(e, 95):7.3f} | "
              f"{statistics.median(r['t']):7.3f} {t_view:6.3f}")
        for acc in (pooled, by_board.setdefault(r["board"], {"n": 0, "cv": 0, "rough": 0, "true": 0})):
            acc["n"] += n
            acc["cv"] += cv_any
            acc["rough"] += sum(r["rough"])
            acc["true"] += sum(r["true"])
    print("\n(s/image: panocal detect_board with the rough model, median; view s: one perspective-view pass --"
          " build the view, unwarp, detect in it -- median)")
    for b, acc in by_board.items():
        print(f"{b:24s}: {acc['n']} views; OpenCV raw (any detector) {acc['cv'] / acc['n']:.3f}, "
              f"panocal rough model {acc['rough'] / acc['n']:.3f}, true model {acc['true'] / acc['n']:.3f}")
    circle_err = max(r["circle_err_px"] for r in sets)
    print(f"mirror circle: largest centre error over the sets {circle_err:.3f} px")

    if REAL.is_dir():
        rr = real_images()
        print(f"\nreal images ({rr['n']}, 1280x960, 6x9 checkerboard): OpenCV findChessboardCorners "
              f"{rr['cv_classic']} ({rr['t_cv']:.2f} s/image), findChessboardCornersSB {rr['cv_sb']}, "
              f"opencv_corners_ours.npz {rr['ref_n']}; panocal detect_all {rr['panocal']} ({rr['t_pc']:.2f} s/image, "
              f"circle included; methods {', '.join(rr['methods'])})")
        print(f"real images: panocal vs OpenCV's corners: median {rr['median']:.3f} px, "
              f"{100 * rr['within']:.1f} % within 0.5 px")
    else:
        print(f"\nreal images: not found at {REAL}")
    ratio = pooled["rough"] / max(pooled["cv"], 1)
    print(f"headline: panocal finds {ratio:.2f}x as many boards as OpenCV on the raw image "
          f"({100 * pooled['rough'] / pooled['n']:.1f} % vs {100 * pooled['cv'] / pooled['n']:.1f} % of "
          f"{pooled['n']} wholly visible synthetic views; rough model)")


if __name__ == "__main__":
    main()
