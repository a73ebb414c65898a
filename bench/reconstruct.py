"""Benchmark: one synchronised set of four 1280x1280 images reconstructed end to end, per stage.

Renders the synthetic room seen by the vertical-square rig (ground truth known), then times
panocal's stages: unwarping to panoramas (tables built cold, then cached), SIFT on the panoramas,
matching and triangulation, uncertainty. Beside them, in the same run, the same SIFT on the raw
mirror images (OpenCV on what it would be given without panocal) and a memory copy of the four
images (the floor). Prints the points, the fraction of correct correspondences and their 3-D error.

    python bench/reconstruct.py [--size 1280]

The last line is the headline: the end-to-end time and its largest stage.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from panocal.panorama import clear_memory_cache
from panocal.reconstruct.evaluate import correct_tracks, surface_error
from panocal.reconstruct.pipeline import reconstruct_set
from panocal.synth.scene import make_world


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1280)
    args = ap.parse_args()
    t = time.perf_counter()
    world = make_world(0, size=(args.size, args.size), n_points=100)
    print(f"rendered 4 x {args.size}x{args.size} in {time.perf_counter() - t:.1f} s")
    rig = world.rig
    models = dict(zip(rig.names, rig.models))
    poses = dict(zip(rig.names, rig.T_rig_cam))
    clear_memory_cache()
    import tempfile, os  # noqa: E401  (a fresh disk cache: the first run builds its tables)

    os.environ["PANOCAL_CACHE"] = tempfile.mkdtemp()
    cold = reconstruct_set(world.images, models, poses)
    warm = reconstruct_set(world.images, models, poses)
    # correctness against the scene
    ok = correct_tracks(world.scene, warm)
    err = 1e3 * surface_error(world.scene, warm)
    sift = cv2.SIFT_create(nfeatures=4000)
    t = time.perf_counter()
    for img in world.images.values():
        sift.detectAndCompute(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img, None)
    t_raw_sift = time.perf_counter() - t
    t = time.perf_counter()
    for img in world.images.values():
        img.copy()
    t_copy = time.perf_counter() - t
    print(f"{len(warm)} points from 4 cameras, by views {warm.tracks.stats['by_views']}; {ok.mean():.1%} correct; "
          f"median distance of the correct ones to the surface along their first ray {np.median(err[ok]):.1f} mm; median 1-sigma "
          f"{1e3 * np.median(warm.sigma_m):.1f} mm; panoramas {warm.pano_width} px wide")
    print(f"{'stage':22s} {'cold s':>8s} {'warm s':>8s}")
    for k in warm.timings_s:
        print(f"{k:22s} {cold.timings_s[k]:8.3f} {warm.timings_s[k]:8.3f}")
    print(f"{'OpenCV SIFT on the 4 raw mirror images':40s} {t_raw_sift:8.3f} s")
    print(f"{'memory copy of the 4 images (floor)':40s} {t_copy:8.4f} s")
    stages = {k: v for k, v in warm.timings_s.items() if k != "total"}
    top = max(stages, key=stages.get)
    print(f"headline: one set of four {args.size}x{args.size} images in {warm.timings_s['total']:.2f} s "
          f"({cold.timings_s['total']:.2f} s with the tables built cold); largest stage {top} "
          f"{stages[top]:.2f} s; {len(warm)} points, {ok.mean():.1%} correct")


if __name__ == "__main__":
    main()
