"""Benchmark: vectorised triangulation of four-camera observations against pycolmap, per point.

On docs/maths.md §7's setup (vertical square of 1 m sides, points 1.5-10 m out, Z in [-1.5, 1.5] m, 0.5 px
noise on 4000 px equirectangular panoramas) it times, in the same run:

  * ``pycolmap.triangulate_multi_view_point`` called once per point (as its users call it);
  * panocal's midpoint (a compiled loop over the points, all at once) and the DLT;
  * panocal's Gauss-Newton refinement on panorama pixels from the midpoint: one step (the
    default, which reaches the optimum to well below the noise) and two steps;
  * a memory copy of the observations (the floor),

and prints the accuracy of each (median / p95 3-D error, mm). The last line is the headline: the
throughput ratios against pycolmap.

    python bench/triangulate.py [--points 200000] [--pycolmap-points 10000] [--rounds 7]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import pycolmap

from panocal.geometry.triangulate import azimuth_elevation, refine_gauss_newton, triangulate_dlt, triangulate_midpoint

T = 0.5 / math.sqrt(2)
C = np.array([[T, T, .5], [T, T, -.5], [-T, -T, .5], [-T, -T, -.5]])
S = 4000 / (2 * math.pi)


def data(n, rng):
    r, ph, z = rng.uniform(1.5, 10, n), rng.uniform(-math.pi, math.pi, n), rng.uniform(-1.5, 1.5, n)
    X = np.stack([r * np.cos(ph), r * np.sin(ph), z], -1)
    ae = azimuth_elevation(X[:, None] - C) + rng.normal(scale=0.5 / S, size=(n, 4, 2))
    d = np.stack([np.cos(ae[..., 1]) * np.cos(ae[..., 0]), np.cos(ae[..., 1]) * np.sin(ae[..., 0]),
                  np.sin(ae[..., 1])], -1)
    return X, d


def best_of(fn, repeats=5):
    times = []
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=200_000)
    ap.add_argument("--pycolmap-points", type=int, default=10_000)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    X, d = data(args.points, rng)
    n = len(X)
    triangulate_midpoint(C, d[:10]), refine_gauss_newton(X[:10], C, d[:10], S)  # compiled (or loaded) before timing

    # pycolmap: cams_from_world are [I | -C] (rotation-free rig), rays in each camera's frame.
    # The methods take turns, round after round, and the ratios are per round: the machine's speed
    # drifts (turbo, neighbours) by tens of percent between runs, and so would separate timings.
    poses = [np.hstack([np.eye(3), -c[:, None]]) for c in C]
    m = min(args.pycolmap_points, n)
    names = ["pycolmap.triangulate_multi_view_point (per point)", "memory copy of the rays (floor)",
             "panocal midpoint", "panocal DLT", "panocal Gauss-Newton, 1 step (default)",
             "panocal Gauss-Newton, 2 steps", "panocal midpoint + Gauss-Newton (1 step)"]
    per_round = {k: [] for k in names}
    for _ in range(args.rounds):
        t = time.perf_counter()
        Xc = np.array([np.ravel(pycolmap.triangulate_multi_view_point(poses, d[k])) for k in range(m)])
        per_round[names[0]].append(m / (time.perf_counter() - t))
        per_round[names[1]].append(n / best_of(lambda: d.copy(), 2)[0])
        t_mid, Xm = best_of(lambda: triangulate_midpoint(C, d), 2)
        per_round[names[2]].append(n / t_mid)
        t_dlt, Xd = best_of(lambda: triangulate_dlt(C, d[: n // 10]), 1)
        per_round[names[3]].append(n // 10 / t_dlt)
        t_gn, Xg = best_of(lambda: refine_gauss_newton(Xm, C, d, S, iters=1), 2)
        per_round[names[4]].append(n / t_gn)
        t_gn2, Xg2 = best_of(lambda: refine_gauss_newton(Xm, C, d, S, iters=2), 2)
        per_round[names[5]].append(n / t_gn2)
        t_both, _ = best_of(lambda: refine_gauss_newton(triangulate_midpoint(C, d), C, d, S, iters=1), 2)
        per_round[names[6]].append(n / t_both)
    rate = {k: float(np.median(v)) for k, v in per_round.items()}
    ratio = {k: float(np.median(np.array(v) / np.array(per_round[names[0]]))) for k, v in per_round.items()}
    err = {names[0]: 1e3 * np.linalg.norm(Xc - X[:m], axis=1), names[2]: 1e3 * np.linalg.norm(Xm - X, axis=1),
           names[3]: 1e3 * np.linalg.norm(Xd - X[: n // 10], axis=1), names[4]: 1e3 * np.linalg.norm(Xg - X, axis=1),
           names[5]: 1e3 * np.linalg.norm(Xg2 - X, axis=1), names[6]: 1e3 * np.linalg.norm(Xg - X, axis=1)}
    Xopt = refine_gauss_newton(Xm, C, d, S, iters=6)
    gap1, gap2 = (1e3 * np.linalg.norm(Xq - Xopt, axis=1) for Xq in (Xg, Xg2))
    agree = np.abs(Xc - Xm[:m]).max()
    print(f"{n} points (pycolmap: the first {m}), four cameras, 0.5 px on 4000 px panoramas")
    print(f"{'method':52s} {'points/s':>12s} {'x pycolmap':>10s} {'median mm':>10s} {'p95 mm':>8s}")
    base = rate[names[0]]
    for k, v in rate.items():
        e = err.get(k)
        print(f"{k:52s} {v:12.0f} {ratio[k]:10.1f} " + (f"{np.median(e):10.2f} {np.percentile(e, 95):8.1f}"
                                                        if e is not None else ""))
    print(f"pycolmap and panocal's midpoint agree to {agree:.2e} m; ratios are medians over {args.rounds} rounds")
    print(f"distance to the converged optimum (6 steps), mm: 1 step median {np.median(gap1):.1e} max {gap1.max():.1e}; "
          f"2 steps median {np.median(gap2):.1e} max {gap2.max():.1e}")
    print(f"headline: midpoint {ratio[names[2]]:.1f}x pycolmap per-point, Gauss-Newton refinement "
          f"{ratio[names[4]]:.1f}x (2 steps {ratio[names[5]]:.1f}x; midpoint + Gauss-Newton {ratio[names[6]]:.1f}x; "
          f"pycolmap {base:.0f} points/s)")


if __name__ == "__main__":
    main()
