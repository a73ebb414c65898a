"""The synthetic failure-mode sets: deterministic, their truth is what they claim, their images agree with it."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from panocal.calibration.boards import CharucoBoard
from panocal.geometry.poses import transform
from panocal.synth.failure_sets import FAILURE_SETS, make_set, ray_error_mrad

ALL = list(FAILURE_SETS)


def test_every_set_the_issue_names_is_there():
    assert set(ALL) == {"ideal", "tilt", "paraboloid-telecentric", "offset-focus", "wide-angle",
                        "jpeg-lowcontrast-vignetting", "rim-cut"}


@pytest.mark.parametrize("name", ALL)
def test_deterministic_per_seed(name):
    a = make_set(name, seed=4, n_views=4)
    b = make_set(name, seed=4, n_views=4)
    c = make_set(name, seed=5, n_views=4)
    assert a.model == b.model and a.prior == b.prior and a.explicit == b.explicit
    np.testing.assert_array_equal(a.poses, b.poses)
    for da, db in zip(a.detections, b.detections):
        assert da.file == db.file
        np.testing.assert_array_equal(da.ids, db.ids)
        np.testing.assert_array_equal(da.corners_px, db.corners_px)
    assert not np.allclose(a.poses, c.poses)


@pytest.mark.parametrize("name", ALL)
def test_truth_projects_the_corners_it_claims(name):
    s = make_set(name, seed=2, n_views=8, width=960, height=800)
    assert s.image_size == (960, 800)
    P = s.board.object_points()
    w, h = s.image_size
    for T, q_true, det in zip(s.poses, s.truth_px, s.detections):
        assert len(det.ids) >= 6 and len(np.unique(det.ids)) == len(det.ids)
        # the true model sends the claimed board corners to the claimed pixels, and they are in the image
        q = s.model.project(transform(T, P[det.ids]))
        np.testing.assert_allclose(q, q_true, atol=1e-6)
        assert np.all((q_true >= 0) & (q_true <= [w - 1, h - 1]))
        # and the rays of those pixels pass through the corners (exact for the non-central model too)
        o, d = s.model.rays(q_true)
        p = transform(T, P[det.ids])
        miss = np.linalg.norm(np.cross(p - o, d), axis=1)
        assert miss.max() < 1e-9
    # the detections carry the stated Gaussian noise: RMS distance sqrt(2) sigma within 15 %
    n = sum(len(d.ids) for d in s.detections)
    assert n > 200
    assert s.true_rms_px == pytest.approx(math.sqrt(2) * s.noise_px, rel=0.15)
    assert ray_error_mrad(s.model, s.model, s.image_size) == 0.0


def test_each_set_has_its_failure_mode():
    s = make_set("paraboloid-telecentric", seed=0, n_views=4)
    assert s.model.name == "paraboloid" and s.explicit == {"model": "paraboloid"}
    assert s.model.rim_image_radius == pytest.approx(0.96 * 640, rel=1e-6)

    s = make_set("offset-focus", seed=0, n_views=4)
    t = np.array(s.model.misalignment[2:])
    assert not s.model.central and 1.5e-3 <= np.linalg.norm(t) <= 3e-3
    assert s.prior.has_scale and s.explicit == {"model": "hyperbolic", "offset": True}
    assert (s.prior.a, s.prior.b) == (s.model.a, s.model.b)

    s = make_set("wide-angle", seed=0, n_views=4)
    k1, k2, p1, p2 = s.model.distortion
    assert -0.3 <= k1 <= -0.24 and k2 > 0 and 1e-3 <= abs(p1) <= 3e-3 and 1e-3 <= abs(p2) <= 3e-3
    # the distorted rim still fills the image
    rim = s.model.project([math.cos(s.model.rim_elevation) * (1 - 1e-9), 0.0, math.sin(s.model.rim_elevation)],
                          check=False)
    assert rim[0] - s.model.cx == pytest.approx(0.96 * 640, rel=0.02)
    # without a datasheet b/a the hyperbola cannot hold xi with free distortion: the unified model is the alternative
    assert s.alternatives == ({"model": "unified", "distortion": True, "tangential": True},)

    s = make_set("jpeg-lowcontrast-vignetting", seed=0, n_views=4)
    assert s.look.jpeg_quality == 60 and s.look.contrast == 0.3 and s.look.effects.vignetting == 0.6
    assert s.noise_px > make_set("ideal", seed=0, n_views=4).noise_px

    s = make_set("rim-cut", seed=0, n_views=10)
    assert isinstance(s.board, CharucoBoard)
    n_all = len(s.board.object_points())
    cut = [k for k, d in enumerate(s.detections) if len(d.ids) < n_all]
    assert len(cut) == 5
    P = s.board.object_points()
    for k in cut:
        missing = np.setdiff1d(np.arange(n_all), s.detections[k].ids)
        p = transform(s.poses[k], P[missing])
        elevation = np.arcsin(p[:, 2] / np.linalg.norm(p, axis=1))
        assert np.all(elevation > s.model.rim_elevation - 0.02)  # lost beyond the rim, not in the hole


def _subpix_error(img, truth):
    """|cornerSubPix started 0.9 px off the truth - truth| (N,) px, windows fitted to the local spacing."""
    nn = cKDTree(truth).query(truth, k=2)[0][:, 1]
    win = np.clip((0.3 * nn).astype(int), 2, 8)
    out = np.empty_like(truth)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    for w in np.unique(win):
        sel = win == w
        start = (truth[sel] + [0.7, -0.5]).astype(np.float32).reshape(-1, 1, 2)
        out[sel] = cv2.cornerSubPix(img, start, (int(w), int(w)), (-1, -1), crit).reshape(-1, 2)
    return np.linalg.norm(out - truth, axis=1)


@pytest.mark.parametrize("name", ALL)
def test_rendered_corners_match_the_truth_within_the_noise(name):
    # ChArUco's markers sit 1/8 square from each corner and pull cornerSubPix off it in small images
    size = 640 if name == "rim-cut" else 448
    s = make_set(name, seed=1, n_views=2, width=size, height=size, render=True)
    assert list(s.images) == [d.file for d in s.detections]
    err = []
    for view, det, truth in zip(s.views, s.detections, s.truth_px):
        assert view.image.shape == (size, size) and view.image.dtype == np.uint8
        np.testing.assert_array_equal(view.corner_ids[view.visible], det.ids)
        np.testing.assert_allclose(view.corners_px[view.visible], truth, atol=1e-9)
        err.append(_subpix_error(view.image, truth))
    err = np.concatenate(err)
    # the image's corners are where the truth says, to within the corner noise the set claims
    assert np.median(err) <= s.noise_px
    assert np.percentile(err, 90) <= 2.5 * s.noise_px


def test_jpeg_set_looks_degraded():
    clean = make_set("ideal", seed=1, n_views=1, width=400, height=400, render=True).views[0].image
    bad = make_set("jpeg-lowcontrast-vignetting", seed=1, n_views=1, width=400, height=400, render=True).views[0]
    img = bad.image.astype(float)
    c, r_rim = 199.5, 0.96 * 200
    yy, xx = np.mgrid[0:400, 0:400]
    r = np.hypot(xx - c, yy - c)
    inner = (r > 0.2 * r_rim) & (r < 0.4 * r_rim)
    rim = (r > 0.85 * r_rim) & (r < 0.95 * r_rim)
    # vignetting: the rim is darker than the middle by more than the clean render's
    assert img[rim].mean() / img[inner].mean() < 0.8 * clean[rim].mean() / clean[inner].mean()
    # contrast: the board's dark and light squares are closer together
    board = bad.corners_px[bad.visible]
    x0, y0 = np.floor(board.min(0)).astype(int)
    x1, y1 = np.ceil(board.max(0)).astype(int)
    patch = img[y0:y1, x0:x1]
    assert np.percentile(patch, 95) - np.percentile(patch, 5) < 0.45 * 255
