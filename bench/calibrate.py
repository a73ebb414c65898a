"""Benchmark: panocal's calibrator side by side with cv2.omnidir.calibrate on the same corners.

Synthetic sets (default camera, 1280x1280, 30 wholly visible views of a 9x6 checkerboard with
6 cm squares at 0.3-0.8 m, 0.2 px Gaussian corner noise), several seeds each:

  ideal      no lens distortion, lens at the focus
  tilt       lens tilted by up to 0.5 degree against the mirror axis
  tilt+dist  the same with mild radial distortion (k1 = 0.02 on the pinhole's normalised plane)

the failure-mode sets of :mod:`panocal.synth.failure_sets` (a paraboloid with a telecentric lens,
the pinhole off the focus, a wide-angle lens, JPEG + low contrast + vignetting, boards cut by the
rim, and ideal / tilt for regression), and the real images of ../shared/data (OpenCV's own corners,
opencv_corners_ours.npz).

For each: f and b/a error (%), principal point error (px), RMS (px), median angular error of the
back-projected rays over the mirror image against ground truth (mrad), and wall time (s).
omnidir is run as its users run it (xi and distortion free), and with distortion fixed at 0.
Every set also gets the default ("auto") row: :func:`panocal.calibration.select.select_model`, what
``panocal calibrate`` does with no model flags, with the model it chose. On the failure-mode sets
the auto row is set against the best explicit model (the true family and terms forced, or the
set's alternatives where the true family cannot be fitted without a datasheet value) and the noise
floor (the true model's RMS on the same corners).

    python bench/calibrate.py [--seeds 3] [--views 20] [--sets NAME,...]

The last line is the headline: the worst ratio of auto's ray error to the best explicit model's
over the sets, and auto's RMS against cv2.omnidir's on the real images.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from panocal.calibration.boards import Checkerboard
from panocal.calibration.fit import FitOptions, MirrorPrior, fit_calibration
from panocal.calibration.result import Detection
from panocal.calibration.select import select_model
from panocal.models import HyperbolicCamera, S_cv_mirror
from panocal.synth.boards import board_points_px, random_board_poses
from panocal.synth.camera import default_camera
from panocal.synth.failure_sets import FAILURE_SETS, make_set, ray_error_mrad

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CRIT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-8)  # as in OpenCV's omnidir sample


def omnidir_rays(K, xi, D, q):
    """Unit rays in the mirror frame of pixels q (N, 2) under cv2.omnidir's model (closed-form lift)."""
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    y = (q[:, 1] - cy) / fy
    x = (q[:, 0] - cx - s * y) / fx
    xd = np.stack([x, y], 1)
    k1, k2, p1, p2 = D.ravel()
    xu = xd.copy()
    for _ in range(30):  # undistort by fixed-point iteration (as OpenCV does)
        X, Y = xu[:, 0], xu[:, 1]
        r2 = X * X + Y * Y
        rad = 1 + k1 * r2 + k2 * r2 * r2
        dx = np.stack([2 * p1 * X * Y + p2 * (r2 + 2 * X * X), p1 * (r2 + 2 * Y * Y) + 2 * p2 * X * Y], 1)
        xu = (xd - dx) / rad[:, None]
    r2 = (xu**2).sum(1)
    xi = float(np.ravel(xi)[0])
    kappa = (xi + np.sqrt(1 + (1 - xi * xi) * r2)) / (1 + r2)
    d_cv = np.stack([kappa * xu[:, 0], kappa * xu[:, 1], kappa - xi], 1)
    d = d_cv @ S_cv_mirror.T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def angular_error(d_est, d_true):
    c = np.clip(np.sum(d_est * d_true, axis=1), -1, 1)
    return np.arccos(c)


def mirror_grid(cam, step=16):
    ys, xs = np.mgrid[0:2 * int(cam.cy) + 1:step, 0:2 * int(cam.cx) + 1:step]
    q = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    d = cam.unproject(q)
    ok = np.isfinite(d[:, 0])
    return q[ok], d[ok]


def synthetic_set(cam, n_views, rng, noise=0.2, board=Checkerboard(9, 6, 0.06)):
    T = random_board_poses(cam, board, n_views, rng=rng, image_size=(1280, 1280), distance=(0.3, 0.8))
    P = board.object_points()
    dets = []
    for i, Ti in enumerate(T):
        q = board_points_px(cam, P, Ti, 1280, 1280) + rng.normal(scale=noise, size=(len(P), 2))
        dets.append(Detection(file=f"view{i:02d}", found=True, corners_px=q, ids=np.arange(len(P)), method="truth"))
    return board, dets


def run_omnidir(board, dets, size, flags):
    obj = [board.object_points()[d.ids].reshape(-1, 1, 3).astype(np.float64) for d in dets]
    img = [d.corners_px.reshape(-1, 1, 2).astype(np.float64) for d in dets]
    t0 = time.perf_counter()
    rms, K, xi, D, _, _, _ = cv2.omnidir.calibrate(obj, img, size, None, None, None, flags, CRIT)
    return time.perf_counter() - t0, rms, K, xi, D


def omnidir_to_model(K, xi, D, b=1.0):
    xi = float(np.ravel(xi)[0])
    if not 0 < xi < 1:
        return None
    gamma = 0.5 * (K[0, 0] + K[1, 1])
    return HyperbolicCamera.from_unified(xi, gamma, K[0, 2], K[1, 2], b=b)


def hyperbolic_errors(m, cam):
    """(f error %, b/a error %) of a fitted model against the truth; NaN unless both are hyperbolic."""
    if m is None or getattr(m, "name", "") != "hyperbolic" or getattr(cam, "name", "") != "hyperbolic":
        return float("nan"), float("nan")
    return 100 * (m.f / cam.f - 1), 100 * ((m.b / m.a) / (cam.b / cam.a) - 1)


def evaluate(name, cam, size, board, dets, rows, options, prior=MirrorPrior(), chosen=None):
    q_grid, d_true = mirror_grid(cam)
    for method in ("panocal", "panocal auto"):
        t0 = time.perf_counter()
        if method == "panocal":
            res = fit_calibration(dets, board, size, options=options, prior=prior)
        else:
            res = select_model(dets, board, size, prior=prior)
            if chosen is not None:
                chosen[name] = res.selection["chosen"] if res.selection else "-"
        t_ours = time.perf_counter() - t0
        m = res.model
        if m is None:
            rows.append((name, method, *(float("nan"),) * 3, res.rms_px or float("nan"), float("nan"), t_ours, False))
            continue
        d_ours = m.unproject(q_grid)
        ok = np.isfinite(d_ours[:, 0])
        rows.append((name, method, *hyperbolic_errors(m, cam), math.hypot(m.cx - cam.cx, m.cy - cam.cy), res.rms_px,
                     1e3 * float(np.median(angular_error(d_ours[ok], d_true[ok]))), t_ours, res.ok))
        if method == "panocal":
            first = res
    res = first
    for label, flags in (("omnidir (xi, D free)", 0),
                         ("omnidir (D = 0)", cv2.omnidir.CALIB_FIX_K1 | cv2.omnidir.CALIB_FIX_K2
                          | cv2.omnidir.CALIB_FIX_P1 | cv2.omnidir.CALIB_FIX_P2)):
        t, rms, K, xi, D = run_omnidir(board, dets, size, flags)
        om = omnidir_to_model(K, xi, D)
        d_om = omnidir_rays(K, xi, D, q_grid)
        f_err = 100 * (om.f / cam.f - 1) if om else float("nan")
        ba_err = 100 * ((om.b / om.a) / (cam.b / cam.a) - 1) if om else float("nan")
        rows.append((name, label, f_err, ba_err, math.hypot(K[0, 2] - cam.cx, K[1, 2] - cam.cy), rms,
                     1e3 * float(np.median(angular_error(d_om, d_true))), t, True))
    return res


class OmnidirRays:
    """cv2.omnidir's calibration as a model with ``rays(q)`` (for :func:`ray_error_mrad`)."""

    def __init__(self, K, xi, D):
        self.K, self.xi, self.D = K, xi, D

    def rays(self, q):
        d = omnidir_rays(self.K, self.xi, self.D, np.asarray(q, dtype=float).reshape(-1, 2))
        return np.zeros_like(d), d


def label_of(options):
    """'unified + radial + tangential' for FitOptions keyword arguments."""
    terms = [t for t, k in (("tilt", "tilt"), ("radial", "distortion"), ("tangential", "tangential"),
                            ("offset", "offset")) if options.get(k)]
    return " + ".join([options.get("model", "hyperbolic"), *terms])


def failure_rows(name, seed, n_views, rows):
    """The auto row, every explicit model's row and omnidir's for one failure-mode set."""
    s = make_set(name, seed=seed, n_views=n_views)
    floor = s.true_rms_px
    key = f"{name} #{seed}"

    def add(method, model_label, res, t):
        m = res.model
        ray = ray_error_mrad(m, s.model, s.image_size) if m is not None else float("nan")
        rows.append(dict(set=key, kind=name, method=method, model=model_label, rms=res.rms_px or float("nan"),
                         floor=floor, ray=ray, errs=hyperbolic_errors(m, s.model), time=t, ok=bool(res.ok)))

    t0 = time.perf_counter()
    auto = select_model(s.detections, s.board, s.image_size, prior=s.prior)
    add("auto", (auto.selection or {}).get("chosen") or "-", auto, time.perf_counter() - t0)
    for opts in (s.explicit, *s.alternatives):
        t0 = time.perf_counter()
        res = fit_calibration(s.detections, s.board, s.image_size, prior=s.prior, options=FitOptions(**opts))
        add("explicit", label_of(opts), res, time.perf_counter() - t0)
    try:
        t, rms, K, xi, D = run_omnidir(s.board, s.detections, s.image_size, 0)
    except cv2.error as exc:  # omnidir gives up on some sets
        rows.append(dict(set=key, kind=name, method="omnidir", model=f"failed: {str(exc).splitlines()[0][:40]}",
                         rms=float("nan"), floor=floor, ray=float("nan"), errs=(float("nan"),) * 2, time=0.0,
                         ok=False))
        return
    om = omnidir_to_model(K, xi, D)
    errs = hyperbolic_errors(om, s.model) if om is not None and not np.any(D) else (float("nan"),) * 2
    rows.append(dict(set=key, kind=name, method="omnidir", model=f"xi {float(np.ravel(xi)[0]):.3f}, D free",
                     rms=rms, floor=floor, ray=ray_error_mrad(OmnidirRays(K, xi, D), s.model, s.image_size),
                     errs=errs, time=t, ok=True))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--views", type=int, default=30)
    ap.add_argument("--sets", default=",".join(FAILURE_SETS),
                    help="failure-mode sets to run (comma-separated; default all), or 'none'")
    args = ap.parse_args()
    failure_names = [] if args.sets == "none" else [n.strip() for n in args.sets.split(",") if n.strip()]
    for n in failure_names:
        if n not in FAILURE_SETS:
            ap.error(f"--sets: unknown failure set {n!r}; known: {', '.join(FAILURE_SETS)}")
    rows = []
    notes = []
    chosen = {}
    for seed in range(args.seeds):
        rng = np.random.default_rng(100 + seed)
        tilt = rng.uniform(-0.5, 0.5, 2)
        tilt *= 0.5 / max(np.abs(tilt).max(), 1e-9)  # the larger tilt is exactly 0.5 degree
        sets = [
            ("ideal", default_camera(), FitOptions(), MirrorPrior()),
            ("tilt", default_camera(misalignment=(*np.radians(tilt), 0, 0, 0)), FitOptions(tilt=True), MirrorPrior()),
        ]
        cam_d = default_camera(misalignment=(*np.radians(tilt), 0, 0, 0), distortion=(0.02, 0.0, 0.0, 0.0))
        sets.append(("tilt+dist, datasheet b/a", cam_d, FitOptions(tilt=True, distortion=True),
                     MirrorPrior(b_over_a=cam_d.b / cam_d.a)))
        sets.append(("tilt+dist, no datasheet", cam_d, FitOptions(tilt=True, distortion=True), MirrorPrior()))
        for name, cam, opts, prior in sets:
            board, dets = synthetic_set(cam, args.views, np.random.default_rng(1000 * seed + len(name)))
            res = evaluate(f"{name} #{seed}", cam, (1280, 1280), board, dets, rows, opts, prior, chosen)
            if res.fixed and seed == 0:
                notes.append(f"{name}: held fixed: " + "; ".join(f"{k} {v}" for k, v in res.fixed.items()))

    frows = []
    for seed in range(args.seeds):
        for name in failure_names:
            failure_rows(name, seed, args.views, frows)

    real = SHARED / "opencv_omnidir_catadioptric" / "opencv_corners_ours.npz"
    real_rows = []
    if real.exists():
        z = np.load(real, allow_pickle=False)
        cols, rws = (int(v) for v in z["pattern"])
        board = Checkerboard(cols, rws, float(z["square_mm"]) / 1000.0)
        dets = [Detection(file=str(n), found=True, corners_px=z["image_points"][i].reshape(-1, 2),
                          ids=np.arange(cols * rws), method="opencv") for i, n in enumerate(z["names"])]
        t0 = time.perf_counter()
        res = select_model(dets, board, (1280, 960))
        real_rows.append((f"panocal auto: {(res.selection or {}).get('chosen') or '-'}", res.rms_px,
                          time.perf_counter() - t0, res.ok, len(res.used_views)))
        for label, opts in (("no distortion", FitOptions()),
                            ("radial distortion + tilt", FitOptions(distortion=True, tilt=True)),
                            ("radial + tangential distortion", FitOptions(distortion=True, tangential=True)),
                            ("unified + radial + tangential", FitOptions(model="unified", distortion=True,
                                                                         tangential=True))):
            t0 = time.perf_counter()
            res = fit_calibration(dets, board, (1280, 960), options=opts)
            real_rows.append((f"panocal, {label}", res.rms_px, time.perf_counter() - t0, res.ok, len(res.used_views)))
        t, rms, K, xi, D = run_omnidir(board, dets, (1280, 960), 0)
        real_rows.append(("omnidir (xi, D free)", rms, t, True, len(dets)))
    else:
        notes.append(f"real data not found at {real}; skipped")

    print(f"{'set':30s} {'method':22s} {'f err %':>8s} {'b/a err %':>9s} {'c err px':>8s} {'rms px':>7s} "
          f"{'ray mrad':>8s} {'time s':>7s}")
    for name, method, fe, be, ce, rms, ang, t, ok in rows:
        print(f"{name:30s} {method:22s} {fe:8.3f} {be:9.3f} {ce:8.2f} {rms:7.3f} {ang:8.3f} {t:7.3f}"
              + ("" if ok else "  FAILED") + (f"  [{chosen[name]}]" if method == "panocal auto" else ""))
    print()
    print("summary over seeds (worst |error|, median time):")
    for kind in ("ideal", "tilt", "tilt+dist, datasheet b/a", "tilt+dist, no datasheet"):
        for method in ("panocal", "panocal auto", "omnidir (xi, D free)", "omnidir (D = 0)"):
            sel = [r for r in rows if r[0].startswith(kind + " #") and r[1] == method]
            if not sel:
                continue
            print(f"  {kind:26s} {method:22s} |f| {max(abs(r[2]) for r in sel):7.3f} %  "
                  f"|b/a| {max(abs(r[3]) for r in sel):7.3f} %  c {max(r[4] for r in sel):6.2f} px  "
                  f"rms {max(r[5] for r in sel):.3f}  ray {statistics.median(r[6] for r in sel):.3f} mrad  "
                  f"time {statistics.median(r[7] for r in sel):.3f} s")
    for n in notes:
        print("note:", n)

    ratios = []
    if frows:
        print()
        print("failure-mode sets (panocal.synth.failure_sets; corner level, "
              f"{args.views} views, 1280 px): auto = the default, no model flags")
        print(f"{'set':34s} {'method':9s} {'model':34s} {'f err %':>8s} {'b/a err %':>9s} {'rms px':>7s} "
              f"{'floor':>6s} {'ray mrad':>8s} {'time s':>7s}")
        for r in frows:
            print(f"{r['set']:34s} {r['method']:9s} {r['model'][:34]:34s} {r['errs'][0]:8.3f} {r['errs'][1]:9.3f} "
                  f"{r['rms']:7.3f} {r['floor']:6.3f} {r['ray']:8.3f} {r['time']:7.2f}"
                  + ("" if r["ok"] else "  FAILED"))
        print()
        print("per set (over seeds): auto's choice; worst auto rms / floor; median ray error (mrad) of auto, the best "
              "explicit model and omnidir; worst auto / best explicit ray ratio")
        for name in failure_names:
            for seed in range(args.seeds):
                key = f"{name} #{seed}"
                auto = next(r for r in frows if r["set"] == key and r["method"] == "auto")
                expl = [r for r in frows if r["set"] == key and r["method"] == "explicit" and r["ok"]]
                best = min(expl, key=lambda r: r["ray"]) if expl else None
                ratio = auto["ray"] / best["ray"] if best and auto["ok"] and best["ray"] > 0 else float("inf")
                ratios.append((ratio, key, auto, best))
            mine = [x for x in ratios if x[1].startswith(name + " #")]
            choices = sorted({x[2]["model"] for x in mine})
            om = [r["ray"] for r in frows if r["kind"] == name and r["method"] == "omnidir"]
            best_rays = [x[3]["ray"] for x in mine if x[3] is not None]
            print(f"  {name:28s} auto: {', '.join(choices):40s} rms/floor "
                  f"{max(x[2]['rms'] / x[2]['floor'] for x in mine):.3f}  ray auto "
                  f"{statistics.median(x[2]['ray'] for x in mine):.3f} best explicit "
                  f"{statistics.median(best_rays) if best_rays else float('nan'):.3f} omnidir "
                  f"{statistics.median(om) if om else float('nan'):.3f}  ratio {max(x[0] for x in mine):.3f}"
                  + ("" if all(x[2]["ok"] for x in mine) else "  AUTO FAILED"))
    real_auto = real_om = None
    if real_rows:
        print("real images (OpenCV's corners, 17 views):")
        for label, rms, t, ok, n_used in real_rows:
            print(f"  {label:44s} rms {rms:.3f} px  views {n_used:2d}  time {t:.3f} s" + ("" if ok else "  FAILED"))
        real_auto, real_om = real_rows[0], real_rows[-1]
    ours = [abs(r[2]) for r in rows if r[1] == "panocal" and r[0].startswith("tilt #")]
    theirs = [abs(r[2]) for r in rows if r[1] == "omnidir (xi, D free)" and r[0].startswith("tilt #")]
    t_ours = statistics.median(r[7] for r in rows if r[1] == "panocal")
    t_om = statistics.median(r[7] for r in rows if r[1] == "omnidir (xi, D free)")
    print(f"tilted lens: worst f error panocal {max(ours):.3f} % vs omnidir {max(theirs):.2f} %; "
          f"median time panocal {t_ours:.2f} s vs omnidir {t_om:.2f} s ({t_om / t_ours:.2f}x)")
    # the classic sets: their explicit model is the "panocal" row (the true terms forced)
    for r in rows:
        if r[1] != "panocal auto":
            continue
        expl = next(x for x in rows if x[0] == r[0] and x[1] == "panocal")
        auto = dict(model=chosen.get(r[0], "-"), ok=r[8], ray=r[6])
        ratio = r[6] / expl[6] if r[8] and expl[8] and expl[6] > 0 else float("inf")
        ratios.append((ratio, r[0], auto, None))
    classic = [x for x in ratios if x[3] is None]
    if classic:
        worst_c = max(classic, key=lambda x: x[0])
        print(f"classic sets: auto / explicit ray error at worst {worst_c[0]:.2f}x "
              f"({worst_c[1]}: {worst_c[2]['model']})")
    head = "headline:"
    if ratios:
        worst = max(ratios, key=lambda x: x[0])
        n_fail = sum(not x[2]["ok"] for x in ratios)
        head += (f" auto's ray error at worst {worst[0]:.2f}x the best explicit model's ({worst[1]}: "
                 f"{worst[2]['model']}) over {len(ratios)} sets and seeds, {len(ratios) - n_fail} of which "
                 "auto fitted;")
    if real_auto is not None:
        head += (f" real images: auto rms {real_auto[1]:.3f} px ({real_auto[0].split(': ', 1)[1]}) vs omnidir "
                 f"{real_om[1]:.3f} px")
    print(head)
    return 0


if __name__ == "__main__":
    sys.exit(main())
