"""Features computed once per image (issue 17, item 4): the faster detection keeps the old path's
correctness on the synthetic world, every point carries a descriptor its observations (and another
noise draw of the same set) find, and cameras in parallel give the same result as one at a time."""

import numpy as np
import pytest

from panocal.reconstruct.evaluate import correct_tracks, surface_error
from panocal.reconstruct.matching import MatchOptions
from panocal.reconstruct.pipeline import reconstruct_set
from panocal.synth.scene import make_world, render_rig

SIZE = 384


@pytest.fixture(scope="module")
def world():
    return make_world(0, size=(SIZE, SIZE), n_points=50)


def _rig(world):
    rig = world.rig
    return dict(zip(rig.names, rig.models)), dict(zip(rig.names, rig.T_rig_cam))


@pytest.fixture(scope="module")
def clouds(world):
    models, poses = _rig(world)
    old = reconstruct_set(world.images, models, poses, options=MatchOptions(detect_scale=1.0), threads=1)
    new = reconstruct_set(world.images, models, poses, options=MatchOptions(detect_scale=0.7))
    return old, new


def _unit(a):
    a = np.asarray(a, np.float64)
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def test_the_faster_detection_keeps_the_old_paths_correctness(world, clouds):
    old, new = clouds
    ok_old, ok_new = correct_tracks(world.scene, old), correct_tracks(world.scene, new)
    e_old = np.median(surface_error(world.scene, old)[ok_old])
    e_new = np.median(surface_error(world.scene, new)[ok_new])
    print(f"old: {len(old)} points {ok_old.mean():.1%} correct, {1e3 * e_old:.1f} mm, {old.timings_s}\n"
          f"new: {len(new)} points {ok_new.mean():.1%} correct, {1e3 * e_new:.1f} mm, {new.timings_s}")
    assert new.tracks.stats["detect_scale"] == 0.7 and old.tracks.stats["detect_scale"] == 1
    assert ok_new.mean() >= ok_old.mean() - 0.02
    assert e_new <= 1.15 * e_old
    assert len(new) >= 0.7 * len(old) and len(new) >= 150
    # SIFT ran on a smaller image, yet keypoints are in full-panorama pixels with the rays there
    for f, U_w in zip(new.features, [new.pano_width] * len(new.features)):
        assert f.xy[:, 0].max() > 0.9 * U_w and np.all(f.xy >= -0.5)


def test_every_point_carries_the_descriptor_its_observations_find(clouds):
    _, pc = clouds
    P = len(pc)
    D = pc.descriptors
    assert D.shape == (P, 128) and D.dtype == np.float32
    assert np.allclose(np.linalg.norm(D, axis=1), 1, atol=1e-5)
    obs = pc.observations()
    n_obs = int((pc.tracks.kp >= 0).sum())
    assert obs.point.shape == obs.camera.shape == obs.keypoint.shape == (n_obs,)
    assert obs.ray.shape == (n_obs, 3) and obs.xy.shape == (n_obs, 2)
    for k in range(n_obs):
        if k % 97:
            continue
        c, i = obs.camera[k], obs.keypoint[k]
        assert pc.tracks.kp[obs.point[k], c] == i
        assert np.array_equal(obs.ray[k], pc.features[c].rays[i]) and np.array_equal(obs.xy[k], pc.features[c].xy[i])
    assert np.allclose(np.linalg.norm(obs.ray, axis=1), 1)
    # every observation's own point descriptor is its nearest among all the points' (or nearly all)
    d_obs = _unit(np.concatenate([pc.features[c].desc[i][None] for c, i in zip(obs.camera, obs.keypoint)]))
    nearest = np.argmax(d_obs @ D.T.astype(np.float64), axis=1)
    assert np.mean(nearest == obs.point) > 0.98
    # the mean is closer to the observations than the observations are to each other on average
    own = np.einsum("kc,kc->k", d_obs, D[obs.point].astype(np.float64))
    assert np.median(own) > 0.9


def test_the_same_point_in_another_noise_draw_matches_by_its_descriptor(world, clouds):
    _, a = clouds
    models, poses = _rig(world)
    images = render_rig(world.scene, world.rig, rng=np.random.default_rng(99), width=SIZE, height=SIZE)
    assert not np.array_equal(images[world.rig.names[0]], world.images[world.rig.names[0]])
    b = reconstruct_set(images, models, poses)
    S = a.descriptors.astype(np.float64) @ b.descriptors.T.astype(np.float64)  # (Pa, Pb) cosines
    ab, ba = np.argmax(S, axis=1), np.argmax(S, axis=0)
    ia = np.flatnonzero(ba[ab] == np.arange(len(a)))
    ib = ab[ia]
    # Lowe's ratio on the distances (unit vectors: d^2 = 2 - 2 cos)
    d = np.sqrt(np.maximum(2 - 2 * S, 0))
    second = np.sort(d[ia], axis=1)[:, 1]
    keep = d[ia, ib] < 0.8 * second
    ia, ib = ia[keep], ib[keep]
    dist = np.linalg.norm(a.X[ia] - b.X[ib], axis=1)
    tol = np.maximum(0.05, 3 * np.hypot(a.sigma_m[ia], b.sigma_m[ib]))
    print(f"{len(a)} and {len(b)} points, {len(ia)} matched, {np.mean(dist < tol):.1%} at the same place, "
          f"median {1e3 * np.median(dist):.1f} mm")
    assert len(ia) >= 0.4 * min(len(a), len(b))
    assert np.mean(dist < tol) >= 0.95


def test_cameras_in_parallel_give_the_same_cloud_as_one_at_a_time(world, clouds):
    _, one = clouds
    models, poses = _rig(world)
    seen = []
    opts = MatchOptions(detect_scale=0.7)
    two = reconstruct_set(world.images, models, poses, options=opts, threads=2, progress=lambda *a: seen.append(a))
    ref = reconstruct_set(world.images, models, poses, options=opts, threads=1)
    assert [s[1] for s in seen if s[0] == "features"] == [1, 2, 3, 4]
    for pc in (two, one):
        assert np.array_equal(pc.tracks.kp, ref.tracks.kp) and np.array_equal(pc.X, ref.X)
        assert np.array_equal(pc.descriptors, ref.descriptors)
        for f, g in zip(pc.features, ref.features):
            assert np.array_equal(f.xy, g.xy) and np.array_equal(f.desc, g.desc)


def test_the_default_detection_scale_follows_the_panoramas_width(world, clouds):
    """SIFT sees about 1,350 px of width by default: all of a small panorama, 0.7 of a 1936 px one, 0.6
    (the floor) of a 3864 px one; an explicit scale is kept. At this test's 384 px images the panorama
    is narrower than that, so the default is the full path, point for point."""
    from panocal.reconstruct.matching import DETECT_WIDTH_PX, detect_scale_for

    assert detect_scale_for(776) == 1.0 and detect_scale_for(DETECT_WIDTH_PX) == 1.0
    assert abs(detect_scale_for(1936) - 0.697) < 0.001 and detect_scale_for(3864) == 0.6
    assert detect_scale_for(3864, 0.8) == 0.8 and MatchOptions().detect_scale is None
    old, _ = clouds
    models, poses = _rig(world)
    default = reconstruct_set(world.images, models, poses)
    assert default.tracks.stats["detect_scale"] == 1.0
    assert np.array_equal(default.X, old.X)


def test_tracks_from_features_made_outside_the_pipeline_take_the_default_options(clouds):
    """build_tracks on features a caller made (bench/reconstruct.py's raw-image and pycolmap variants)
    with MatchOptions(): the detection scale is the caller's, recorded as unknown (it crashed before)."""
    from panocal.reconstruct.matching import build_tracks

    _, new = clouds
    tracks = build_tracks(new.features, new.centres, new.pano_width / (2 * np.pi), MatchOptions())
    assert tracks.stats["detect_scale"] is None and np.array_equal(tracks.kp, new.tracks.kp)
