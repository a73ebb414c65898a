"""Benchmark: a 1280x1280 mirror image to a 2048-wide panorama, per frame, all in one run.

Compares, on the same frames:
  * panocal with its cached table (equirectangular, the default; and cylindrical);
  * cv2.omnidir.undistortImage(..., RECTIFY_CYLINDRICAL) called per frame, as its users call it;
  * a bare cv2.remap with the same precomputed maps (the practical floor for a gather);
  * np.copyto of an array of the output's size (the physical floor).
Also reports the table build time (cold and from the disk cache), the accuracy cost of fixed-point
maps, and the throughput for a batch of frames on all cores.

    python bench/unwarp.py [--frames 60] [--channels 1|3]

The last line is the headline: how many times faster than omnidir panocal is per frame.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from panocal.panorama import PanoramaSpec, Unwarper, clear_memory_cache, get_unwarper
from panocal.synth.camera import default_camera
from panocal.synth.render import ImageEffects, render_mirror_image


def median_times(methods, frames, rounds=5, warmup=3):
    """Median per-frame time of each method; the methods take turns, round after round, so a
    change in machine load during the run affects them all alike."""
    times = {name: [] for name, _ in methods}
    for name, fn in methods:
        for i in range(warmup):
            fn(frames[i % len(frames)])
    for _ in range(rounds):
        for name, fn in methods:
            for f in frames:
                t0 = time.perf_counter()
                fn(f)
                times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(t) for name, t in times.items()}


def make_frames(n, channels, seed=0):
    cam = default_camera()
    rng = np.random.default_rng(seed)

    def shade(o, d):
        az = np.arctan2(d[:, 1], d[:, 0])
        el = np.arcsin(np.clip(d[:, 2], -1, 1))
        v = 0.5 + 0.25 * np.sin(9 * az) * np.cos(7 * el) + 0.2 * np.sign(np.sin(40 * az) * np.sin(40 * el))
        return v if channels == 1 else np.stack([v, v[::-1] * 0 + 0.5 * v, 1 - v], axis=1)

    base = render_mirror_image(cam, 1280, 1280, shade, rng=rng, supersample=1,
                               channels=None if channels == 1 else 3, effects=ImageEffects(dtype="uint8"))
    frames = []
    for k in range(n):  # distinct frames, so no cache helps across iterations
        noise = rng.integers(0, 4, base.shape, dtype=np.uint8)
        frames.append(cv2.add(base, noise))
    return cam, frames


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--channels", type=int, default=1, choices=(1, 3))
    ap.add_argument("--width", type=int, default=2048)
    args = ap.parse_args()

    print(f"cv2 {cv2.__version__}, threads {cv2.getNumThreads()}, cores {os.cpu_count()}")
    cam, frames = make_frames(args.frames, args.channels)
    W = args.width
    spec = PanoramaSpec(width=W)

    with tempfile.TemporaryDirectory() as cache:
        clear_memory_cache()
        t0 = time.perf_counter()
        unwarper = get_unwarper(cam, spec, (1280, 1280), cache_dir=cache)
        t_build = time.perf_counter() - t0
        clear_memory_cache()
        t0 = time.perf_counter()
        get_unwarper(cam, spec, (1280, 1280), cache_dir=cache)
        t_disk = time.perf_counter() - t0
        t0 = time.perf_counter()
        get_unwarper(cam, spec, (1280, 1280), cache_dir=cache)
        t_mem = time.perf_counter() - t0
    H = unwarper.shape[0]
    print(f"output {W}x{H} px ({'grey' if args.channels == 1 else 'colour'} uint8), {len(frames)} frames")
    print(f"table build: {t_build * 1e3:.1f} ms cold, {t_disk * 1e3:.1f} ms from disk cache, "
          f"{t_mem * 1e6:.1f} us from memory")

    # omnidir, as its users call it: per frame, maps rebuilt inside
    o = cam.opencv_params()
    f_s = W / (2 * math.pi)
    Knew = np.array([[f_s, 0, W / 2], [0, f_s, H / 2], [0, 0, 1.0]])

    def omnidir(img):
        return cv2.omnidir.undistortImage(img, o["K"], o["D"], o["xi"], cv2.omnidir.RECTIFY_CYLINDRICAL,
                                          Knew=Knew, new_size=(W, H), R=np.eye(3))

    mx, my = unwarper.map_x.copy(), unwarper.map_y.copy()
    out = np.empty((H, W) + frames[0].shape[2:], np.uint8)

    def bare(img):
        return cv2.remap(img, mx, my, cv2.INTER_LINEAR, dst=out, borderMode=cv2.BORDER_CONSTANT)

    def panocal(img):
        return get_unwarper(cam, spec, (1280, 1280), cache_dir=False)(img, out=out)

    cyl = get_unwarper(cam, PanoramaSpec(projection="cylindrical", width=W), (1280, 1280), cache_dir=False)

    def panocal_cyl(img):
        return cyl(img)

    fixed = get_unwarper(cam, spec, (1280, 1280), fixed_point=True, cache_dir=False)

    def panocal_fixed(img):
        return fixed(img, out=out)

    src = np.zeros_like(out)

    def copy(_img):
        np.copyto(out, src)

    get_unwarper(cam, spec, (1280, 1280), cache_dir=False)  # table built before timing
    omni_frames = frames[: max(10, len(frames) // 5)]  # omnidir is slow; fewer frames per round
    results = median_times([("np.copyto (physical floor)", copy), ("bare cv2.remap (same maps)", bare),
                            ("panocal equirect (cached table)", panocal),
                            ("panocal equirect fixed-point", panocal_fixed),
                            ("panocal cylindrical (cached table)", panocal_cyl)], frames)
    results.update(median_times([("cv2.omnidir.undistortImage CYLINDRICAL", omnidir)], omni_frames))
    t_pan = results["panocal equirect (cached table)"]
    print(f"{'method':42s} {'median ms':>10s} {'x panocal':>10s}")
    for name, t in results.items():
        print(f"{name:42s} {t * 1e3:10.3f} {t / t_pan:10.2f}")

    # accuracy cost of fixed-point maps: positions are quantised to 1/32 px
    m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    back_x = m1[..., 0] + (m2 & 31) / 32.0
    back_y = m1[..., 1] + (m2 >> 5) / 32.0
    valid = unwarper.mask
    err = np.hypot(back_x - mx, back_y - my)[valid]
    img = frames[0].astype(np.float32)
    diff = np.abs(cv2.remap(frames[0], m1, m2, cv2.INTER_LINEAR).astype(np.float32)
                  - cv2.remap(img, mx, my, cv2.INTER_LINEAR))[valid]
    print(f"fixed-point maps: position error max {err.max():.4f} px, mean {err.mean():.4f} px; "
          f"intensity vs float maps max {diff.max():.2f}, mean {diff.mean():.3f} grey levels (of 255)")

    # throughput for a batch on all cores: OpenCV threads inside remap, and frames across threads
    for workers in (1, 2):
        t0 = time.perf_counter()
        with ThreadPoolExecutor(workers) as ex:
            list(ex.map(lambda f: unwarper(f), frames))
        dt = time.perf_counter() - t0
        print(f"batch of {len(frames)} frames, {workers} thread(s): {len(frames) / dt:.0f} frames/s")

    print(f"panocal / bare remap: {t_pan / results['bare cv2.remap (same maps)']:.2f}x (target <= 1.2)")
    print(f"headline: panocal is {results['cv2.omnidir.undistortImage CYLINDRICAL'] / t_pan:.1f}x faster than "
          f"cv2.omnidir.undistortImage per frame (target >= 15)")


if __name__ == "__main__":
    main()
