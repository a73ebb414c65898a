"""Tests of panocal.synth.scene: the textured room, the rigs, ground truth and rendering."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from panocal.errors import ParameterError
from panocal.geometry.poses import rot_y, rotate, transform
from panocal.synth.camera import default_camera
from panocal.synth.render import ImageEffects
from panocal.synth.scene import (
    ROOM_HI,
    Scene,
    SyntheticRig,
    make_scene,
    make_world,
    observe,
    render_rig,
)

SIZE = 640


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene.default(0)


@pytest.fixture(scope="module")
def rig() -> SyntheticRig:
    return SyntheticRig.vertical_square(model=default_camera(SIZE, SIZE))


@pytest.fixture(scope="module")
def world():
    return make_world(0, n_points=300, size=(SIZE, SIZE))


def traced_rays(rig: SyntheticRig, i: int, q):
    """World-frame origins and directions of pixels q (N, 2) of camera i, computed independently of observe()."""
    o, d = rig.models[i].rays(q)
    T = rig.T_rig_cam[i]
    return transform(T, o), rotate(T, d)


# ---------------------------------------------------------------------------------------------
# determinism
# ---------------------------------------------------------------------------------------------
def test_same_seed_same_world_other_seed_differs():
    kw = dict(n_points=60, size=(320, 320))
    w1, w2, w3 = make_world(3, **kw), make_world(3, **kw), make_world(4, **kw)
    assert w1.rig.names == ("a", "b", "c", "d")
    for name in w1.rig.names:
        assert w1.images[name].shape == (320, 320, 3) and w1.images[name].dtype == np.uint8
        np.testing.assert_array_equal(w1.images[name], w2.images[name])
        assert np.mean(w1.images[name] != w3.images[name]) > 0.3
    np.testing.assert_array_equal(w1.points, w2.points)
    np.testing.assert_array_equal(w1.observations.q, w2.observations.q)
    assert not np.allclose(w1.points, w3.points)
    # make_world keeps only points seen by at least two cameras
    assert w1.points.shape == (60, 3) and np.all(w1.observations.n_views >= 2)
    # the scene is Scene.default(seed)
    np.testing.assert_array_equal(w1.scene.atlas, Scene.default(3).atlas)


# ---------------------------------------------------------------------------------------------
# geometry against independent computations
# ---------------------------------------------------------------------------------------------
def test_intersect_matches_brute_force(scene):
    rng = np.random.default_rng(1)
    n = 20000
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.where(rng.random((n, 1)) < 0.5, [0.3, 0.3, 0.3], rng.uniform(scene.box_lo[0], scene.box_hi[0], (n, 3)))
    t, s, uv = scene.intersect(o, d)
    # brute force: every face as a rectangle
    t_ref, s_ref = np.full(n, np.inf), np.full(n, -1)
    for si in range(scene.n_surfaces):
        b, k, side, ua, va = (int(x) for x in Scene.surface_axes(si))
        plane = (scene.box_hi if side else scene.box_lo)[b, k]
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = (plane - o[:, k]) / d[:, k]
        p = o + tt[:, None] * d
        on = (tt > 1e-9)
        for ax in (ua, va):
            on &= (p[:, ax] >= scene.box_lo[b, ax] - 1e-12) & (p[:, ax] <= scene.box_hi[b, ax] + 1e-12)
        better = on & (tt < t_ref)
        t_ref[better], s_ref[better] = tt[better], si
    # random origins may lie inside an object: the ray then leaves through the object's face, as brute force says
    hit = np.isfinite(t_ref)
    assert hit.mean() > 0.99
    np.testing.assert_array_equal(s[hit], s_ref[hit])
    np.testing.assert_allclose(t[hit], t_ref[hit], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(scene.surface_point(s[hit], uv[hit]), o[hit] + t[hit, None] * d[hit], atol=1e-12)


@pytest.mark.parametrize("tilted", [False, True])
def test_observed_pixels_trace_back_to_the_points(scene, rig, tilted):
    if tilted:
        rig = rig.with_tilt("c", 0.05, (1.0, 1.0, 0.0))
    P = scene.feature_points(400, np.random.default_rng(2))
    obs = observe(scene, rig, P)
    for i in range(len(rig)):
        vis = obs.visible[i]
        assert vis.sum() > 150, rig.names[i]
        assert np.all(np.isfinite(obs.q[i, vis])) and np.all(np.isnan(obs.q[i, ~vis]))
        o, d = traced_rays(rig, i, obs.q[i, vis])
        v = P[vis] - o
        dist = np.linalg.norm(v, axis=-1)
        assert np.all(np.linalg.norm(np.cross(d, v), axis=-1) < 1e-9 * dist)
        assert np.all(np.sum(d * v, axis=-1) > 0)
        # the scene is hit at the point itself: it is not occluded
        t, _, _ = scene.intersect(o, d)
        np.testing.assert_array_less(np.linalg.norm(o + t[:, None] * d - P[vis], axis=-1), 1e-9 * dist)
        # the observed rays are the unit rays from the centre, in both frames
        np.testing.assert_allclose(obs.v_rig[i, vis], d, atol=1e-12)
        np.testing.assert_allclose(obs.v_cam[i, vis], rig.models[i].unproject(obs.q[i, vis]), atol=1e-9)


def test_point_behind_a_pillar_is_occluded():
    rng = np.random.default_rng(5)
    pillar = ((2.0, 0.1, -1.6), (2.4, 0.5, 2.4))
    rig = SyntheticRig.vertical_square(model=default_camera(320, 320))
    # on the wall x = 6.4, straight out from camera a (0.3, 0.3, 0.3) through the pillar; c and d pass beside it
    wall_point = np.array([[ROOM_HI[0], 0.3, 0.3]])
    on_pillar = np.array([[2.0, 0.3, 0.0]])  # on the pillar's face towards the rig
    with_pillar = make_scene(rng, objects=[pillar], texel_size=0.02)
    without = make_scene(rng, objects=[], texel_size=0.02)

    obs = observe(with_pillar, rig, np.concatenate([wall_point, on_pillar]))
    assert obs.in_view.all()
    assert obs.occluded[:, 0].tolist() == [True, True, False, False]
    assert np.all(np.isnan(obs.pixels("a")[0])) and np.all(np.isnan(obs.rays("b")[0]))
    assert np.all(np.isfinite(obs.pixels("c")[0])) and np.all(np.isfinite(obs.pixels("d")[0]))
    assert obs.visible[:, 1].all()
    assert observe(without, rig, wall_point).visible.all()


# ---------------------------------------------------------------------------------------------
# rigs
# ---------------------------------------------------------------------------------------------
def test_rig_layouts():
    tx, ty, tz = 0.3, 0.25, 0.2
    v = SyntheticRig.vertical_square(tx, ty, tz)
    assert v.names == ("a", "b", "c", "d")
    np.testing.assert_array_equal(v.centres, [[tx, ty, tz], [tx, ty, -tz], [-tx, -ty, tz], [-tx, -ty, -tz]])
    np.testing.assert_array_equal(v.R_rig_cam, np.tile(np.eye(3), (4, 1, 1)))
    assert all(m == default_camera() for m in v.models)
    h = SyntheticRig.horizontal_square(tx, ty)
    np.testing.assert_array_equal(h.centres, [[tx, ty, 0], [-tx, ty, 0], [-tx, -ty, 0], [tx, -ty, 0]])
    b = SyntheticRig.box(tx, ty, tz)
    assert b.names == tuple("abcdefgh")
    np.testing.assert_array_equal(b.centres[:4], h.centres + [0, 0, tz])
    np.testing.assert_array_equal(b.centres[4:], h.centres - [0, 0, tz])
    np.testing.assert_array_equal(b.R_rig_cam, np.tile(np.eye(3), (8, 1, 1)))
    with pytest.raises(ParameterError, match="no camera 'x'"):
        v.index("x")


def test_vertical_pairs_share_azimuth(scene, rig):
    tx, ty, tz = rig.centres[0]
    P = scene.feature_points(400, np.random.default_rng(3))
    obs = observe(scene, rig, P)
    X, Y, Z = P.T
    for (i, j), (cx, cy) in (((0, 1), (tx, ty)), ((2, 3), (-tx, -ty))):
        both = obs.visible[i] & obs.visible[j]
        assert both.sum() > 100
        theta = np.arctan2(Y - cy, X - cx)[both]
        rho = np.hypot(X - cx, Y - cy)[both]
        for k, cz in ((i, tz), (j, -tz)):
            d = rotate(rig.T_rig_cam[k], rig.models[k].unproject(obs.q[k, both]))
            err = np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - theta)))
            assert np.abs(err).max() < 1e-9
            # and the elevations are the paper's a, b (or c, d): tan = (Z -+ tz) / rho
            np.testing.assert_allclose(d[:, 2] / np.hypot(d[:, 0], d[:, 1]), (Z[both] - cz) / rho, atol=1e-9)


def test_with_tilt_rotates_only_the_named_camera(scene, rig):
    tilted = rig.with_tilt("b", 0.01, (0.0, 1.0, 0.0))
    np.testing.assert_allclose(tilted.R_rig_cam[1], rot_y(0.01), atol=1e-15)
    for i in (0, 2, 3):
        np.testing.assert_array_equal(tilted.T_rig_cam[i], rig.T_rig_cam[i])
    np.testing.assert_array_equal(tilted.centres, rig.centres)
    np.testing.assert_array_equal(rig.R_rig_cam[1], np.eye(3))  # the original is unchanged
    P = scene.feature_points(200, np.random.default_rng(4))
    q0, q1 = observe(scene, rig, P).q, observe(scene, tilted, P).q
    np.testing.assert_array_equal(q0[[0, 2, 3]], q1[[0, 2, 3]])
    both = np.isfinite(q0[1, :, 0]) & np.isfinite(q1[1, :, 0])
    assert np.median(np.linalg.norm(q0[1, both] - q1[1, both], axis=-1)) > 0.5
    # the same through the constructor's R argument
    R = SyntheticRig.vertical_square(model=rig.models[0], R={"b": rot_y(0.01)})
    np.testing.assert_allclose(R.T_rig_cam, tilted.T_rig_cam, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# texture and rendering
# ---------------------------------------------------------------------------------------------
def test_feature_points_sit_on_texture_corners(scene):
    rng = np.random.default_rng(6)

    feat_idx = rng.choice(scene.feature_uv.shape[0], 500, replace=False)
    s_f, uv_f = scene.feature_surface[feat_idx], scene.feature_uv[feat_idx]
    s_all = np.arange(scene.n_surfaces)
    area = np.prod(scene.surface_size(s_all), axis=-1)
    s_r = rng.choice(s_all, 500, p=area / area.sum())
    uv_r = rng.random((500, 2)) * scene.surface_size(s_r)
    ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = 0.015 * np.stack([np.cos(ang), np.sin(ang)], axis=-1)

    def spread(s, uv):
        cols = scene.albedo(np.repeat(s, len(ring)), (uv[:, None, :] + ring[None]).reshape(-1, 2))
        return cols.reshape(len(s), len(ring), 3).mean(axis=-1).std(axis=-1)

    assert np.median(spread(s_f, uv_f)) > 5 * np.median(spread(s_r, uv_r))
    # feature points lie on the surfaces they were drawn on, inside them
    P = scene.surface_point(s_f, uv_f)
    assert np.all(uv_f >= 0) and np.all(uv_f <= scene.surface_size(s_f))
    assert np.all((P >= scene.box_lo[0] - 1e-12) & (P <= scene.box_hi[0] + 1e-12))


def test_rendered_colours_match_the_shader(scene, rig):
    sub = SyntheticRig(rig.names[::2], rig.T_rig_cam[::2], rig.models[::2])  # a and c
    images = render_rig(scene, sub, rng=np.random.default_rng(0), effects=ImageEffects.ideal(), supersample=1)
    rng = np.random.default_rng(7)
    for i, name in enumerate(sub.names):
        img = images[name]
        assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.float32
        # at pixel centres the render is exactly the shade of the traced ray
        q0 = rng.integers(0, SIZE, (3000, 2)).astype(float)
        o, d = traced_rays(sub, i, q0)
        ok = np.isfinite(d[:, 0])
        assert ok.mean() > 0.5
        ref = scene.shade(o[ok], d[ok])
        qi = q0[ok].astype(int)
        np.testing.assert_allclose(img[qi[:, 1], qi[:, 0]], ref, atol=1e-6)

        # at ground-truth pixels, bilinear interpolation of the render gives the shade of the point's ray
        P = scene.sample_points(3000, rng)
        obs = observe(scene, sub, P)
        q = obs.q[i, obs.visible[i]]
        o, d = traced_rays(sub, i, q)
        ref = scene.shade(o, d)

        def sample(qq):
            m = qq.astype(np.float32)
            return cv2.remap(img, m[:, :1], m[:, 1:], cv2.INTER_LINEAR)[:, 0, :]

        err = np.abs(sample(q) - ref).max(axis=-1)
        patch = np.stack([img[np.clip(np.rint(q[:, 1]).astype(int) + dy, 0, SIZE - 1),
                              np.clip(np.rint(q[:, 0]).astype(int) + dx, 0, SIZE - 1)]
                          for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
        local_range = (patch.max(axis=0) - patch.min(axis=0)).max(axis=-1)
        assert np.median(err) < 0.02
        assert np.mean(err <= local_range + 0.01) > 0.95
        # a wrong mapping (here: the image mirrored top to bottom) is far off
        flipped = np.abs(sample(np.stack([q[:, 0], SIZE - 1 - q[:, 1]], -1)) - ref).max(axis=-1)
        assert np.median(flipped) > 5 * np.median(err) + 0.05


def test_sift_matches_agree_with_ground_truth(world):
    scene, rig = world.scene, world.rig
    sift = cv2.SIFT_create()
    feats = {n: sift.detectAndCompute(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), None) for n, im in world.images.items()}
    for A, B in (("a", "b"), ("a", "c")):
        (ka, da), (kb, db) = feats[A], feats[B]
        pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
        good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
        qa = np.array([ka[g.queryIdx].pt for g in good])
        qb = np.array([kb[g.trainIdx].pt for g in good])
        # ground truth: the scene point seen at A's keypoint, projected into B
        o, d = traced_rays(rig, rig.index(A), qa)
        ok = np.isfinite(d[:, 0])
        t, _, _ = scene.intersect(o[ok], d[ok])
        qb_true = observe(scene, rig, o[ok] + t[:, None] * d[ok]).pixels(B)
        err = np.linalg.norm(qb_true - qb[ok], axis=-1)
        agree = np.mean(err < 3.0)
        print(f"SIFT {A}-{B}: {len(ka)}/{len(kb)} keypoints, {len(good)} ratio-test matches, "
              f"{agree:.1%} within 3 px of ground truth")
        assert len(good) > 200
        assert agree > 0.7


def test_bad_arguments(scene, rig):
    with pytest.raises(ParameterError):
        make_scene(np.random.default_rng(0), room_lo=(0, 0, 0), room_hi=(1, -1, 1))
    with pytest.raises(ParameterError):
        scene.feature_points(scene.feature_uv.shape[0] + 1, np.random.default_rng(0))
    with pytest.raises(ParameterError):
        render_rig(scene, rig, rng=np.random.default_rng(0), channels=2)
    with pytest.raises(ParameterError, match="one entry per camera"):
        SyntheticRig(("a", "b"), rig.T_rig_cam, rig.models)
