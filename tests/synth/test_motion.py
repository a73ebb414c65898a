"""A rig walking through the synthetic scenes (panocal.synth.motion): the path's speed, tilts and
closure; that it stays in the scene and clear of its objects (checked with the scene's own ray
tracer); and that a set's images are the scene seen from the set's pose (texture corners project
where the renderer draws corners)."""

import cv2
import numpy as np
import pytest

from panocal.errors import ParameterError
from panocal.geometry.poses import invert_T
from panocal.synth.camera import default_camera
from panocal.synth.motion import (MovingWorld, clearance_m, corridor_length_m, make_corridor_scene, plan_path,
                                  rig_path, tilt_rad)
from panocal.synth.render import ImageEffects
from panocal.synth.scene import Scene, SyntheticRig


@pytest.fixture(scope="module")
def room():
    return Scene.default(0)


@pytest.fixture(scope="module")
def corridor():
    """Corridors for walks of 30 and 200 sets."""
    return {n: make_corridor_scene(np.random.default_rng(0), length_m=corridor_length_m(n)) for n in (30, 200)}


RIG = SyntheticRig.vertical_square()


def _paths(room, corridor):
    for n in (30, 200):
        yield plan_path("loop", n, scene=room), room
        yield plan_path("corridor", n, scene=corridor[n]), corridor[n]


def test_a_walk_is_at_walking_speed_and_comes_back_to_its_start(room, corridor):
    for p, _ in _paths(room, corridor):
        T = p.T_world_rig
        step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
        speed = step * p.rate_hz
        assert 1.0 <= speed.min() and speed.max() <= 1.5, (p.kind, speed.min(), speed.max())
        assert 0.3 <= p.step_m <= 0.8
        assert p.closed and p.laps >= 1
        # the last set is back at the first: within a walker's bob, heading the same way
        assert np.linalg.norm(T[-1, :3, 3] - T[0, :3, 3]) < 0.05
        assert T[-1, :3, 0] @ T[0, :3, 0] > np.cos(np.radians(5))
        # and the whole walk is as long as the laps say (the curve's length)
        assert np.sum(step) == pytest.approx(p.length_m, rel=0.02)


def test_a_short_walk_keeps_walking_speed_and_stays_open(room):
    p = plan_path("loop", 5, scene=room)
    assert not p.closed
    assert p.rate_hz == pytest.approx(2.0) and p.step_m == pytest.approx(0.6)
    step = np.linalg.norm(np.diff(p.T_world_rig[:, :3, 3], axis=0), axis=1)
    assert np.allclose(step, 0.6, atol=0.05)


def test_the_rig_tilts_a_little_smoothly_and_faces_where_it_walks(room, corridor):
    for p, _ in _paths(room, corridor):
        T = p.T_world_rig
        R = T[:, :3, :3]
        assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12) and np.allclose(np.linalg.det(R), 1)
        tilt = np.degrees(tilt_rad(T))
        assert tilt.max() <= 3.0 and tilt.max() > 0.5  # tilted, within the bound
        # smooth: the tilt changes by a fraction of a degree from set to set
        assert np.max(np.abs(np.diff(tilt))) < 1.5
        # the rig's x axis points along the direction of travel (yaw follows the path)
        d = np.diff(T[:, :3, 3], axis=0)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        assert np.median(np.sum(d * T[:-1, :3, 0], axis=1)) > 0.95
        assert np.all(np.abs(T[:, 2, 3]) <= 0.02 + 1e-12)  # the rig's height bobs by at most 2 cm
    with pytest.raises(ParameterError, match="tilt_deg"):
        plan_path("loop", 30, scene=room, tilt_deg=float("nan"))
    with pytest.raises(ParameterError, match="n_sets"):
        rig_path("loop", 1, scene=room)
    with pytest.raises(ParameterError, match="kind"):
        rig_path("spiral", 30, scene=room)


def _free_distance(scene, points):
    """(P,) the distance from each point to the nearest surface of the scene, by its own ray tracer
    (the nearest hit of rays in 26 axis and diagonal directions and 300 spread over the sphere: an
    upper bound, a few cm above the true distance)."""
    g = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)],
                 float)
    k = np.arange(300) + 0.5
    z, phi = 1 - 2 * k / 300, np.pi * (1 + 5 ** 0.5) * k
    g = np.concatenate([g, np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], 1)])
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    o = np.repeat(points, len(g), axis=0)
    d = np.tile(g, (len(points), 1))
    t, s, _ = scene.intersect(o, d)
    assert np.all(s >= 0)  # every ray hits something: the point is inside the room
    return t.reshape(len(points), len(g)).min(axis=1)


def test_the_walk_stays_inside_the_scene_and_clear_of_its_objects(room, corridor):
    for p, scene in _paths(room, corridor):
        T = p.T_world_rig
        centres = (np.einsum("sij,cj->sci", T[:, :3, :3], RIG.centres) + T[:, None, :3, 3]).reshape(-1, 3)
        # inside the room, and no camera centre inside an object
        assert np.all((centres > scene.box_lo[0]) & (centres < scene.box_hi[0]))
        for b in range(1, scene.n_boxes):
            assert not np.any(np.all((centres > scene.box_lo[b]) & (centres < scene.box_hi[b]), axis=1))
        # every camera at least 0.35 m from every surface (0.3 m margin + the mirror), by ray tracing
        free = _free_distance(scene, centres)
        clear = clearance_m(scene, RIG, T)  # the exact distance, from the boxes' geometry
        assert clear.min() > 0.35, (p.kind, clear.min())
        assert clear.min() <= free.min() + 1e-9 and clear.min() == pytest.approx(free.min(), abs=0.05)


def test_the_corridor_is_long_enough_and_its_objects_stand_against_the_walls(corridor):
    corridor = corridor[200]
    lo, hi = corridor.box_lo, corridor.box_hi
    assert hi[0, 0] - lo[0, 0] >= 119.4 / 2  # 200 sets at 0.6 m, out and back
    assert corridor.n_boxes > 20  # objects all along it
    depth = np.minimum(hi[1:, 1] - lo[0, 1], hi[0, 1] - lo[1:, 1])  # each object's reach from its wall
    assert np.all(depth <= 0.45 + 1e-9)
    assert len(corridor.feature_uv) > 10_000  # textured like the room
    with pytest.raises(ParameterError, match="width"):
        make_corridor_scene(np.random.default_rng(0), length_m=10, width_m=1.0)


@pytest.fixture(scope="module")
def moving(room):
    """A 6-set loop at 256 px, ideal images (no noise, no blur), supersampled once."""
    from panocal.synth.motion import _default_spec

    rig = SyntheticRig.vertical_square(model=default_camera(256, 256))
    path = plan_path("loop", 6, scene=room, rig=rig)
    return MovingWorld(kind="loop", seed=0, scene=room, scene_spec=_default_spec("loop", 6, 1.2, 2.0, rig), rig=rig,
                       path=path, size=(256, 256), supersample=1, effects=ImageEffects.ideal("uint8"))


def _sample(img, q):
    """(N, 3) bilinear samples of an RGB image at pixels q (N, 2), grey levels."""
    m = q.astype(np.float32)
    return cv2.remap(img.astype(np.float32), m[:, None, 0].copy(), m[:, None, 1].copy(), cv2.INTER_LINEAR)[:, 0]


def test_a_sets_images_show_the_scene_from_the_sets_pose(moving, room):
    s = 3
    images = moving.images(s)
    assert moving.images(s) is images  # rendered once, cached for every camera's driver
    X = room.sample_points(20000, np.random.default_rng(1))  # points on the true surfaces, world frame
    obs = moving.observe(s, X)
    wrong = moving.observe(0, X)  # the same points projected from another set's pose
    for c, name in enumerate(moving.rig.names):
        F = moving.rig_at(s).T_rig_cam[c, :3, 3]  # the camera centre at set s, world frame
        for o, expect_small in ((obs, True), (wrong, False)):
            seen = o.visible[c] & obs.visible[c]
            q = o.q[c, seen]
            inner = np.all((q > 8) & (q < 248), axis=1)
            d = X[seen][inner] - F
            truth = 255 * room.shade(F, d / np.linalg.norm(d, axis=1, keepdims=True))  # the radiance seen
            err = np.median(np.abs(_sample(images[name], q[inner]) - truth))
            if expect_small:  # the renderer drew each point's colour where the set's pose projects it
                assert len(q[inner]) > 200 and err < 6.0, (name, err)  # ~3.5: texture within a pixel
            else:
                assert err > 15.0, (name, err)  # ~32
    # observe's rays are world rays from the moved camera centres
    T_wc = moving.T_world_rig[s] @ moving.rig.T_rig_cam[0]
    v = obs.v_rig[0][obs.visible[0]]
    Xc = (X[obs.visible[0]] - T_wc[:3, 3])
    np.testing.assert_allclose(v, Xc / np.linalg.norm(Xc, axis=1, keepdims=True), atol=1e-12)
    # the set's ground-truth points are seen by two or more of its cameras, and lie on the surfaces
    P = moving.truth_points(s, 100)
    assert len(P) == 100 and np.all(moving.observe(s, P).n_views >= 2)
    planes = np.concatenate([room.box_lo, room.box_hi])  # every face lies in one of these planes
    assert np.all(np.min(np.abs(P[:, None, :] - planes[None]), axis=(1, 2)) < 1e-9)
    # to_rig inverts the pose
    np.testing.assert_allclose(moving.to_rig(s, X[:5]),
                               (invert_T(moving.T_world_rig[s]) @ np.c_[X[:5], np.ones(5)].T).T[:, :3])


def test_a_moving_worlds_ground_truth_is_json_and_names_its_scene(moving):
    import json

    gt = json.loads(json.dumps(moving.ground_truth(), allow_nan=False))
    assert gt["motion"] == "loop" and gt["scene"] == {"kind": "room"} and gt["synthetic_seed"] == 0
    assert sorted(gt["T_world_rig"], key=int) == [str(k) for k in range(6)]
    np.testing.assert_array_equal(np.array(gt["T_world_rig"]["4"]), moving.T_world_rig[4])  # exact
    with pytest.raises(ParameterError, match="out of range"):
        moving.images(6)
