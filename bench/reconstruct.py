"""Benchmark: one synchronised set of four images reconstructed end to end, per stage, with the
feature options side by side (issue 17, item 4).

Renders the synthetic room seen by the vertical-square rig (ground truth known) at each size, then
runs, in the same process one after the other (each repeated, the fastest kept):

* **before**: SIFT on the full derotated panoramas, one camera after the other (the path before
  issue 17: ``MatchOptions(detect_scale=1)``, ``threads=1``);
* the same with the cameras in parallel threads;
* SIFT on the panoramas area-averaged to a fraction of their width (0.5, 0.6, 0.7, 0.75), with
  and without threads; **after** is the default (SIFT on about 1,350 px of width:
  ``detect_scale_for``, 0.7 of a 640 px image's panorama and 0.6 of a 1280 px one; threads);
* fewer features (``n_features``), and SIFT with two layers per octave instead of three;
* SIFT on the raw mirror images, keypoints mapped to rig rays (``model.unproject``, rotated by
  ``T_rig_cam``), the same epipolar matching;
* pycolmap's SIFT extractor (``pycolmap.Sift``, CPU) on the panoramas, first octave -1 and 0.

For each: seconds per stage (wall) and the whole set's CPU seconds, the ratio of the whole set's
time to **before**, the points, the fraction of correct correspondences
(:func:`panocal.reconstruct.evaluate.correct_tracks`) and the correct points' median distance to
the true surface (:func:`~panocal.reconstruct.evaluate.surface_error`).

    python bench/reconstruct.py [--sizes 640 1280] [--repeat 3] [--quick]

The last line is the headline: after vs before at each size (time ratio, correct fraction).
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time

import cv2
import numpy as np

from panocal.panorama import PanoramaSpec, clear_memory_cache, default_width, get_unwarper
from panocal.reconstruct.evaluate import correct_tracks, surface_error
from panocal.reconstruct.matching import Features, MatchOptions, build_tracks
from panocal.reconstruct.pipeline import PointCloud, reconstruct_set
from panocal.synth.scene import make_world

BEFORE = "before: full panorama, 1 thread"
AFTER = "after: default scale, threads"


def _pipeline_variants(quick: bool):
    """label -> (MatchOptions, threads) run through reconstruct_set itself."""
    v = {BEFORE: (MatchOptions(detect_scale=1.0), 1),
         "full panorama, threads": (MatchOptions(detect_scale=1.0), None),
         "0.7 width, 1 thread": (MatchOptions(detect_scale=0.7), 1),
         AFTER: (MatchOptions(), None)}
    if not quick:
        v.update({f"{s} width, threads": (MatchOptions(detect_scale=s), None) for s in (0.5, 0.6, 0.7, 0.75)})
        v["full panorama, 2000 features, threads"] = (MatchOptions(detect_scale=1.0, n_features=2000), None)
    return v


class _Custom:
    """A feature extractor outside reconstruct_set, matched and triangulated by the same
    :func:`build_tracks`: ``features(k) -> Features`` for camera k; tables and masks are built
    before timing (as the pipeline's cached tables)."""

    def __init__(self, world, W):
        rig = world.rig
        self.world, self.names, self.W = world, list(rig.names), W
        self.models = dict(zip(rig.names, rig.models))
        self.poses = dict(zip(rig.names, rig.T_rig_cam))
        self.C = np.array([np.asarray(self.poses[n])[:3, 3] for n in self.names])
        self.U = {n: get_unwarper(self.models[n], PanoramaSpec(width=W, R_rig_cam=np.asarray(self.poses[n])[:3, :3]),
                                  (world.images[n].shape[1], world.images[n].shape[0])) for n in self.names}

    def run(self, features, opt=MatchOptions()):
        t = {}
        t0 = time.perf_counter()
        feats = [features(n) for n in self.names]
        t["features"] = time.perf_counter() - t0
        ts = time.perf_counter()
        tracks = build_tracks(feats, self.C, self.W / (2 * math.pi), opt)
        t["match+triangulate"] = time.perf_counter() - ts
        t["total"] = time.perf_counter() - t0
        return PointCloud(tuple(self.names), tracks.X, tracks.colour, np.ones(len(tracks)), tracks.rms_px,
                          tracks.n_views, tracks, self.C, self.W, t, {}, feats)


def _raw_mirror(c: _Custom):
    """SIFT on each raw mirror image (masked to the pixels that see the mirror), rays by the model."""
    sift = cv2.SIFT_create(nfeatures=4000)
    masks = {}
    for n in c.names:
        img = c.world.images[n]
        h, w = img.shape[:2]
        q = np.stack(np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float)), -1).reshape(-1, 2)
        ok = np.isfinite(c.models[n].unproject(q)).all(-1).reshape(h, w)
        masks[n] = cv2.erode(ok.astype(np.uint8) * 255, np.ones((5, 5), np.uint8))

    def features(n):
        img = c.world.images[n]
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
        kps, desc = sift.detectAndCompute(grey, masks[n])
        xy = np.array([k.pt for k in kps], float).reshape(-1, 2)
        rays = c.models[n].unproject(xy) @ np.asarray(c.poses[n])[:3, :3].T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return Features(c.U[n].pano_from_ray(rays), rays, np.asarray(desc, np.float32).reshape(-1, 128),
                        np.zeros((len(xy), 3), np.uint8))
    return features


def _pycolmap_sift(c: _Custom, first_octave: int):
    """pycolmap's CPU SIFT (``pycolmap.Sift``) on each panorama, L2-normalised descriptors."""
    import pycolmap

    o = pycolmap.FeatureExtractionOptions()
    o.sift.first_octave = int(first_octave)
    o.sift.max_num_features = 4000
    o.sift.normalization = pycolmap.Normalization.L2
    ex = pycolmap.Sift(o, pycolmap.Device.cpu)
    masks = {n: cv2.erode(c.U[n].mask.astype(np.uint8) * 255, np.ones((9, 9), np.uint8)) > 0 for n in c.names}

    def features(n):
        pano = c.U[n](c.world.images[n])
        grey = np.ascontiguousarray(cv2.cvtColor(pano, cv2.COLOR_BGR2GRAY) if pano.ndim == 3 else pano)
        kp, desc = ex.extract(grey)
        xy = np.asarray(kp, float)[:, :2] - 0.5  # COLMAP puts pixel centres at +0.5
        h, w = grey.shape
        keep = masks[n][np.clip(np.round(xy[:, 1]).astype(int), 0, h - 1), np.clip(np.round(xy[:, 0]).astype(int), 0, w - 1)]
        xy = xy[keep]
        return Features(xy, c.U[n].ray_from_pano(xy), np.asarray(desc, np.float32)[keep], np.zeros((len(xy), 3), np.uint8))
    return features


def _two_layers(c: _Custom):
    """OpenCV SIFT with 2 layers per octave (3 is Lowe's), on the full panoramas."""
    sift = cv2.SIFT_create(nfeatures=4000, nOctaveLayers=2)

    def features(n):
        U = c.U[n]
        pano = U(c.world.images[n])
        grey = cv2.cvtColor(pano, cv2.COLOR_BGR2GRAY)
        kps, desc = sift.detectAndCompute(grey, cv2.erode(U.mask.astype(np.uint8) * 255, np.ones((9, 9), np.uint8)))
        xy = np.array([k.pt for k in kps], float).reshape(-1, 2)
        return Features(xy, U.ray_from_pano(xy), np.asarray(desc, np.float32), np.zeros((len(xy), 3), np.uint8))
    return features


def _best(fn, repeat: int):
    """(cloud, cpu seconds) of the fastest of ``repeat`` runs of ``fn``."""
    best = None
    for _ in range(repeat):
        c0 = time.process_time()
        pc = fn()
        cpu = time.process_time() - c0
        if best is None or pc.timings_s["total"] < best[0].timings_s["total"]:
            best = (pc, cpu)
    return best


def bench_size(size: int, repeat: int, quick: bool) -> dict:
    t = time.perf_counter()
    world = make_world(0, size=(size, size), n_points=100)
    print(f"\n== 4 x {size}x{size} (rendered in {time.perf_counter() - t:.1f} s)")
    rig = world.rig
    models = dict(zip(rig.names, rig.models))
    poses = dict(zip(rig.names, rig.T_rig_cam))
    W = max(default_width(m) for m in rig.models)
    clear_memory_cache()
    os.environ["PANOCAL_CACHE"] = tempfile.mkdtemp()  # a fresh disk cache: the first run builds its tables
    cold = reconstruct_set(world.images, models, poses)
    rows = {}
    for label, (opt, threads) in _pipeline_variants(quick).items():
        rows[label] = _best(lambda o=opt, k=threads: reconstruct_set(world.images, models, poses, options=o, threads=k),
                            repeat)
    custom = _Custom(world, W)
    extra = {"raw mirror images, rays by the model": _raw_mirror(custom),
             "full panorama, 2 layers per octave": _two_layers(custom),
             "pycolmap SIFT, first octave 0": _pycolmap_sift(custom, 0)}
    if size <= 640 and not quick:
        extra["pycolmap SIFT, first octave -1"] = _pycolmap_sift(custom, -1)
    for label, fn in extra.items():
        rows[label] = _best(lambda f=fn: custom.run(f), 1 if "pycolmap" in label else repeat)
    base = rows[BEFORE][0].timings_s["total"]
    print(f"panoramas {W} px wide; cold tables: total {cold.timings_s['total']:.2f} s, unwarp {cold.timings_s['unwarp']:.2f} s; "
          f"the fastest of {repeat} runs each (pycolmap: 1); CPU cores {os.cpu_count()}")
    print(f"{'variant':42s} {'unwarp':>7s} {'feat':>7s} {'match':>7s} {'total':>7s} {'cpu':>7s} {'speed-up':>8s} "
          f"{'points':>6s} {'correct':>7s} {'err mm':>6s}")
    out = {}
    for label, (pc, cpu) in rows.items():
        ok = correct_tracks(world.scene, pc)
        err = 1e3 * surface_error(world.scene, pc)
        ts = pc.timings_s
        med = float(np.median(err[ok])) if ok.any() else float("nan")
        print(f"{label:42s} {ts.get('unwarp', 0.0):7.3f} {ts['features']:7.3f} {ts['match+triangulate']:7.3f} "
              f"{ts['total']:7.3f} {cpu:7.3f} {base / ts['total']:7.2f}x {len(pc):6d} {ok.mean():7.1%} {med:6.1f}")
        out[label] = (ts["total"], ok.mean(), len(pc), med)
    t = time.perf_counter()
    for img in world.images.values():
        img.copy()
    print(f"{'memory copy of the 4 images (floor)':42s} {time.perf_counter() - t:7.4f} s")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[640, 1280], help="image sizes, px (default 640 1280)")
    ap.add_argument("--size", type=int, help="one size only (the old flag)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each variant, the fastest kept (default 3)")
    ap.add_argument("--quick", action="store_true", help="only before/after and the main alternatives")
    args = ap.parse_args()
    sizes = [args.size] if args.size else args.sizes
    res = {s: bench_size(s, max(1, args.repeat), args.quick) for s in sizes}
    parts = []
    for s, r in res.items():
        (tb, cb, pb, eb), (ta, ca, pa, ea) = r[BEFORE], r[AFTER]
        parts.append(f"{s} px {ta:.2f} s vs {tb:.2f} s ({tb / ta:.2f}x), {ca:.1%} vs {cb:.1%} correct, "
                     f"{pa} vs {pb} points, {ea:.1f} vs {eb:.1f} mm")
    print("headline: one set of four images, after (SIFT at the default scale, cameras in threads) vs before: "
          + "; ".join(parts))


if __name__ == "__main__":
    main()
