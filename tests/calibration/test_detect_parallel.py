"""Fast detection (issue 15 item 4): images detected in parallel give exactly the serial
detections, the per-image cache of the first pass changes no result and saves the raw-image work
of the re-detection, progress comes for every image in order from the calling thread, the
expensive detectors run only where the cheap ones fail, and the cheap raw-image detector at half
resolution never lets a misplaced corner through."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from panocal.calibration import circle as C
from panocal.calibration import detect as D
from panocal.calibration.boards import Checkerboard
from panocal.calibration.calibrate import calibrate_images
from panocal.calibration.detect import DetectionCache, detect_all, detect_board, estimate_mirror_circle, rough_model
from panocal.calibration.fit import FitOptions
from panocal.errors import ParameterError
from panocal.synth.boards import environment, random_board_poses, render_board_set, render_board_view
from panocal.synth.camera import default_camera

BOARD = Checkerboard(9, 6, 0.04)
SIZE = 640


@pytest.fixture(scope="module")
def mixed():
    """(camera, images, names): five boards, a board of another size, a blank image."""
    cam = default_camera(SIZE, SIZE)
    views = render_board_set(cam, BOARD, 5, rng=np.random.default_rng(30), width=SIZE, height=SIZE)
    other = render_board_set(cam, Checkerboard(7, 5, 0.05), 1, rng=np.random.default_rng(5), width=SIZE,
                             height=SIZE)[0]
    images = [v.image for v in views] + [other.image, np.zeros((SIZE, SIZE), np.uint8)]
    return cam, images, [f"v{i}" for i in range(len(images))]


def _same(a, b):
    assert [d.file for d in a] == [d.file for d in b]
    for x, y in zip(a, b):
        assert (x.found, x.method, x.reason) == (y.found, y.method, y.reason), (x.file, x.reason, y.reason)
        assert np.array_equal(x.ids, y.ids) and np.array_equal(x.corners_px, y.corners_px), x.file


def test_parallel_detection_is_the_serial_detection(mixed):
    _, images, names = mixed
    serial = detect_all(images, BOARD, files=names, jobs=1)
    parallel = detect_all(images, BOARD, files=names, jobs=3)
    _same(serial, parallel)
    assert sum(d.found for d in serial) == 5
    assert "7x5 checkerboard is visible" in serial[5].reason and "9x6" in serial[5].reason, serial[5].reason
    assert "no checkerboard" in serial[6].reason and "nothing board-like" in serial[6].reason, serial[6].reason


def test_progress_for_every_image_in_order_from_the_calling_thread(mixed):
    _, images, names = mixed
    calls = []
    detect_all(images[:5], BOARD, jobs=2, progress=lambda i, n: calls.append((i, n, threading.get_ident())))
    assert [(i, n) for i, n, _ in calls] == [(i, 5) for i in range(1, 6)]
    assert {t for *_, t in calls} == {threading.get_ident()}


def test_calibration_reports_detection_progress_for_every_image(mixed):
    cam, images, names = mixed
    imgs = {n: im for n, im in zip(names[:5], images[:5])} | {"copy": images[0]}  # one identical image
    calls = []
    res = calibrate_images(imgs, BOARD, options=FitOptions(), min_coverage=0.0, jobs=2,
                           progress=lambda s, i, n: calls.append((s, i, n, threading.get_ident())))
    assert res.model is not None, res.message
    detect = [(i, n) for s, i, n, _ in calls if s == "detect"]
    assert detect == [(i, 6) for i in range(7)]
    assert {t for *_, t in calls} == {threading.get_ident()}
    assert next(v for v in res.views if v.file == "copy").reason.startswith("duplicate of v0")


def test_the_cache_changes_no_result_and_saves_the_raw_image_work(mixed, monkeypatch):
    cam, images, _ = mixed
    images = images[3:]  # two boards, one of another size, a blank image
    rough = rough_model(estimate_mirror_circle(images[:2]), (SIZE, SIZE))
    caches = [DetectionCache() for _ in images]
    quick = {"max_views": 2, "tiling": False}  # fewer views: the test is about the cache
    first = [detect_board(im, BOARD, model=rough, cache=c, **quick) for im, c in zip(images, caches)]
    _same(first[:2], [detect_board(im, BOARD, model=rough, **quick) for im in images[:2]])
    # the second pass, with another model, on the images whose board was not found
    raw_calls = []
    real_sb = cv2.findChessboardCornersSB
    real_meta = cv2.findChessboardCornersSBWithMeta
    real_classic = cv2.findChessboardCorners

    def counted(fn):
        def wrapper(img, *a, **k):
            if img.shape == (SIZE, SIZE):  # the raw image, not a perspective view
                raw_calls.append(fn.__name__)
            return fn(img, *a, **k)
        return wrapper

    missing = [k for k, d in enumerate(first) if not d.found]
    assert missing == [2, 3]
    without = [detect_board(images[k], BOARD, model=cam, **quick) for k in missing]
    for name, fn in (("findChessboardCornersSB", real_sb), ("findChessboardCornersSBWithMeta", real_meta),
                     ("findChessboardCorners", real_classic)):
        monkeypatch.setattr(cv2, name, counted(fn))
    again = [detect_board(images[k], BOARD, model=cam, cache=caches[k], **quick) for k in missing]
    _same(without, again)
    assert raw_calls == []  # the raw-image detectors and the board-size diagnosis ran in the first pass only
    assert all(caches[k].hits >= 2 for k in missing)


def test_a_cache_belongs_to_one_image(mixed):
    _, images, _ = mixed
    cache = DetectionCache()
    detect_board(images[0], BOARD, cache=cache)
    with pytest.raises(ParameterError, match="DetectionCache holds another image"):
        detect_board(images[1], BOARD, cache=cache)
    with pytest.raises(ParameterError, match="one DetectionCache per image"):
        detect_all(images[:2], BOARD, caches=[cache])


def test_the_sector_based_detector_runs_only_where_the_classic_one_fails(mixed, monkeypatch):
    """In the perspective views the classic detector (at half resolution) comes first: the
    sector-based one, ten times slower, runs only in the views where it fails (before: in every
    view, first)."""
    cam, images, _ = mixed
    calls = []
    real = cv2.findChessboardCornersSB

    def counted(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(cv2, "findChessboardCornersSB", counted)
    dets = detect_all(images[:5], BOARD, model=cam, jobs=1)
    assert all(d.found and d.method == "perspective" for d in dets), [d.reason for d in dets]
    assert len(calls) <= 1, len(calls)  # one of the five boards is the classic detector's miss


@pytest.mark.parametrize("jobs", [0, -1, 2000, 1.5, "two", True])
def test_bad_jobs_are_refused(mixed, jobs):
    _, images, _ = mixed
    with pytest.raises(ParameterError, match="jobs must be a whole number of threads from 1 to 1024"):
        detect_all(images[:2], BOARD, jobs=jobs)


@pytest.fixture(scope="module")
def large():
    """Three views of a 1024 px image (half-resolution raw detection applies), ground truth; in the
    second the classic detector puts two corners 3-4 px off at half resolution."""
    w = 1024
    cam = default_camera(w, w)
    board = Checkerboard(9, 6, 0.048)
    rng = np.random.default_rng(1)
    poses = random_board_poses(cam, board, 10, rng=rng, image_size=(w, w), distance=(0.3, 0.8))
    env = environment(rng)
    views = [render_board_view(cam, board, T, w, w, rng=rng, supersample=2, background=env) for T in poses[:3]]
    return cam, board, views


def test_half_resolution_raw_detection_is_as_accurate_as_the_views(large):
    cam, board, views = large
    assert min(views[0].image.shape) >= D.RAW_HALF_MIN_SIDE
    rough = rough_model(estimate_mirror_circle([v.image for v in views]), (1024, 1024))
    dets = detect_all([v.image for v in views], board, model=rough, raw_scale=2)  # half resolution first
    methods = []
    for d, v in zip(dets, views):
        assert d.found, d.reason
        gt = v.corners_px
        e = min((np.linalg.norm(d.corners_px - gt[ids], axis=1) for ids in (d.ids, len(gt) - 1 - d.ids)),
                key=np.median)  # a checkerboard's order is known up to its 180-degree turn
        assert e.max() < 0.5 and np.median(e) < 0.1, (d.method, np.round(np.sort(e)[-4:], 2))
        methods.append(d.method)
    assert "raw" in methods  # the cheap detector did the work where it could
    # where its corners were not all confirmed as saddle points, the views gave the board
    small = cv2.resize(views[1].image, (512, 512), interpolation=cv2.INTER_AREA)
    c, _ = D._find_checkerboard(small, board, sb=False)
    assert c is not None and methods[1] == "perspective"


def test_the_raw_image_is_searched_at_full_resolution_for_small_squares(large):
    """The board's grid step in the first image (about 10 px here) is below RAW_HALF_MIN_STEP: the
    raw images are searched at full resolution first, where the classic detector finds every board
    at once (at half resolution it misplaced two corners of the second), as accurately."""
    cam, board, views = large
    assert D.raw_scale_for(views[0].image, board) == 1
    rough = rough_model(estimate_mirror_circle([v.image for v in views]), (1024, 1024))
    dets = detect_all([v.image for v in views], board, model=rough)
    assert [d.method for d in dets] == ["raw"] * 3
    for d, v in zip(dets, views):
        gt = v.corners_px
        e = min((np.linalg.norm(d.corners_px - gt[ids], axis=1) for ids in (d.ids, len(gt) - 1 - d.ids)),
                key=np.median)
        assert e.max() < 0.5 and np.median(e) < 0.1


def test_classic_corners_in_half_size_views_are_confirmed():
    """Boards of small squares (an 8x6 board of 3 cm squares in a 640x480 image): in a view at half
    resolution the classic detector puts a corner of the second board 2 px off; the corner is not
    confirmed as a saddle point of the mirror image, and the sector-based detector's full view
    gives the board."""
    w, h = 640, 480
    cam = default_camera(w, h)
    board = Checkerboard(8, 6, 0.03)
    rng = np.random.default_rng(4)
    poses = random_board_poses(cam, board, 14, rng=rng, image_size=(w, h), distance=(0.25, 0.6))
    env = environment(rng)
    views = [render_board_view(cam, board, T, w, h, rng=rng, background=env) for T in poses[:2]]
    for v in views:
        d = detect_board(v.image, board, model=cam)
        assert d.found, d.reason
        gt = v.corners_px
        e = min((np.linalg.norm(d.corners_px - gt[ids], axis=1) for ids in (d.ids, len(gt) - 1 - d.ids)),
                key=np.median)
        assert e.max() < 0.5 and np.median(e) < 0.1, (d.method, np.round(np.sort(e)[-4:], 2))


@pytest.mark.parametrize("n", [3, 4])
def test_the_mirror_circle_is_the_same_in_parallel(mixed, n):
    """The circle's grey images and rim scoring run in threads and the median is taken on the uint8
    images: the same numbers as one thread and numpy's float median."""
    _, images, _ = mixed
    imgs = [cv2.cvtColor(im, cv2.COLOR_GRAY2BGR) for im in images[:n]]
    one, two = (estimate_mirror_circle(imgs, jobs=j) for j in (1, 2))
    assert one == two and one.ok
    greys = [D._grey(im) for im in imgs]
    assert np.array_equal(C._median_grey(imgs, greys), np.median(np.stack(greys), axis=0).astype(np.float32))


def test_rim_scoring_in_two_stages_finds_the_same_circle(large, monkeypatch):
    """The rim hypotheses are scored on a quarter of the edge points first, the best again on all:
    the same circle as scoring every hypothesis on every point."""
    cam, _, views = large
    imgs = [v.image for v in views]
    calls = []
    real = C._in_order
    monkeypatch.setattr(C, "_in_order", lambda fn, items, *a, **k: calls.append(len(list(items))) or
                        real(fn, items, *a, **k))
    quick = estimate_mirror_circle(imgs, jobs=1)
    assert len(calls) >= 3  # the grey images, then two scorings: the rescoring was used
    monkeypatch.setattr(C, "RIM_RESCORED", 10**6)  # every hypothesis on every point
    assert estimate_mirror_circle(imgs, jobs=1) == quick
    assert abs(quick.cx - cam.cx) < 1 and abs(quick.rim_radius_px - cam.rim_image_radius) < 1


def test_the_redetection_reuses_what_the_first_pass_learnt(mixed, monkeypatch):
    """With a poor rough model (the mirror's centre taken 60 px off) the first pass misses boards;
    the re-detection with the fitted model finds them, from each image's cache of the first pass."""
    import panocal.calibration.calibrate as cal
    from dataclasses import replace

    _, images, names = mixed
    real_rough = cal.rough_model
    monkeypatch.setattr(cal, "rough_model", lambda c, size, **k: real_rough(
        replace(c, cx=c.cx + 60.0), size, **k))
    reused = []
    real_memo = DetectionCache.memo

    def memo(self, key, compute):
        before = self.hits
        out = real_memo(self, key, compute)
        if self.hits > before:
            reused.append(key)
        return out

    monkeypatch.setattr(DetectionCache, "memo", memo)
    calls = []
    res = calibrate_images(dict(zip(names[:5], images[:5])), BOARD, options=FitOptions(), min_coverage=0.0,
                           progress=lambda s, i, n: calls.append((s, i, n)))
    redetect = [(i, n) for s, i, n in calls if s == "re-detect"]
    assert redetect and redetect[0][0] == 0 and redetect[-1][0] == redetect[-1][1] > 0, calls
    assert res.ok and all(v.used for v in res.views), res.message
    assert "saddles" in reused  # the saddle points of the first pass, not computed again
