"""Benchmark: panocal's calibrator side by side with cv2.omnidir.calibrate on the same corners.

Synthetic sets (default camera, 1280x1280, 30 wholly visible views of a 9x6 checkerboard with
6 cm squares at 0.3-0.8 m, 0.2 px Gaussian corner noise), several seeds each:

  ideal      no lens distortion, lens at the focus
  tilt       lens tilted by up to 0.5 degree against the mirror axis
  tilt+dist  the same with mild radial distortion (k1 = 0.02 on the pinhole's normalised plane)

and the real images of ../shared/data (OpenCV's own corners, opencv_corners_ours.npz).

For each: f and b/a error (%), principal point error (px), RMS (px), median angular error of the
back-projected rays over the mirror image against ground truth (mrad), and wall time (s).
omnidir is run as its users run it (xi and distortion free), and with distortion fixed at 0.

    python bench/calibrate.py [--seeds 3] [--views 20]

The last line is the headline: panocal's worst f error over the tilted sets against omnidir's.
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
from panocal.models import HyperbolicCamera, S_cv_mirror
from panocal.synth.boards import board_points_px, random_board_poses
from panocal.synth.camera import default_camera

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


def evaluate(name, cam, size, board, dets, rows, options, prior=MirrorPrior()):
    q_grid, d_true = mirror_grid(cam)
    t0 = time.perf_counter()
    res = fit_calibration(dets, board, size, options=options, prior=prior)
    t_ours = time.perf_counter() - t0
    m = res.model
    d_ours = m.unproject(q_grid)
    ok = np.isfinite(d_ours[:, 0])
    rows.append((name, "panocal", 100 * (m.f / cam.f - 1), 100 * ((m.b / m.a) / (cam.b / cam.a) - 1),
                 math.hypot(m.cx - cam.cx, m.cy - cam.cy), res.rms_px,
                 1e3 * float(np.median(angular_error(d_ours[ok], d_true[ok]))), t_ours, res.ok))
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


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--views", type=int, default=30)
    args = ap.parse_args()
    rows = []
    notes = []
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
            res = evaluate(f"{name} #{seed}", cam, (1280, 1280), board, dets, rows, opts, prior)
            if res.fixed and seed == 0:
                notes.append(f"{name}: held fixed: " + "; ".join(f"{k} {v}" for k, v in res.fixed.items()))

    real = SHARED / "opencv_omnidir_catadioptric" / "opencv_corners_ours.npz"
    real_rows = []
    if real.exists():
        z = np.load(real, allow_pickle=False)
        cols, rws = (int(v) for v in z["pattern"])
        board = Checkerboard(cols, rws, float(z["square_mm"]) / 1000.0)
        dets = [Detection(file=str(n), found=True, corners_px=z["image_points"][i].reshape(-1, 2),
                          ids=np.arange(cols * rws), method="opencv") for i, n in enumerate(z["names"])]
        for label, opts in (("no distortion", FitOptions()),
                            ("radial distortion + tilt", FitOptions(distortion=True, tilt=True)),
                            ("radial + tangential distortion", FitOptions(distortion=True, tangential=True))):
            t0 = time.perf_counter()
            res = fit_calibration(dets, board, (1280, 960), options=opts)
            real_rows.append((f"panocal, {label}", res.rms_px, time.perf_counter() - t0, res.ok))
        t, rms, K, xi, D = run_omnidir(board, dets, (1280, 960), 0)
        real_rows.append(("omnidir (xi, D free)", rms, t, True))
    else:
        notes.append(f"real data not found at {real}; skipped")

    print(f"{'set':30s} {'method':22s} {'f err %':>8s} {'b/a err %':>9s} {'c err px':>8s} {'rms px':>7s} "
          f"{'ray mrad':>8s} {'time s':>7s}")
    for name, method, fe, be, ce, rms, ang, t, ok in rows:
        print(f"{name:30s} {method:22s} {fe:8.3f} {be:9.3f} {ce:8.2f} {rms:7.3f} {ang:8.3f} {t:7.3f}"
              + ("" if ok else "  FAILED"))
    print()
    print("summary over seeds (worst |error|, median time):")
    for kind in ("ideal", "tilt", "tilt+dist, datasheet b/a", "tilt+dist, no datasheet"):
        for method in ("panocal", "omnidir (xi, D free)", "omnidir (D = 0)"):
            sel = [r for r in rows if r[0].startswith(kind + " #") and r[1] == method]
            if not sel:
                continue
            print(f"  {kind:26s} {method:22s} |f| {max(abs(r[2]) for r in sel):7.3f} %  "
                  f"|b/a| {max(abs(r[3]) for r in sel):7.3f} %  c {max(r[4] for r in sel):6.2f} px  "
                  f"rms {max(r[5] for r in sel):.3f}  ray {statistics.median(r[6] for r in sel):.3f} mrad  "
                  f"time {statistics.median(r[7] for r in sel):.3f} s")
    for n in notes:
        print("note:", n)
    if real_rows:
        print("real images (OpenCV's corners, 17 views):")
        for label, rms, t, ok in real_rows:
            print(f"  {label:36s} rms {rms:.3f} px  time {t:.3f} s" + ("" if ok else "  FAILED"))
    ours = [abs(r[2]) for r in rows if r[1] == "panocal" and r[0].startswith("tilt #")]
    theirs = [abs(r[2]) for r in rows if r[1] == "omnidir (xi, D free)" and r[0].startswith("tilt #")]
    t_ours = statistics.median(r[7] for r in rows if r[1] == "panocal")
    t_om = statistics.median(r[7] for r in rows if r[1] == "omnidir (xi, D free)")
    print(f"headline: tilted lens, worst f error panocal {max(ours):.3f} % vs omnidir {max(theirs):.2f} %; "
          f"median time panocal {t_ours:.2f} s vs omnidir {t_om:.2f} s ({t_om / t_ours:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
