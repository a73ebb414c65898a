"""Mapping a moving rig's sets into one model (panocal.reconstruct.mapping): against the ground truth
of a synthetic rig carried around a loop in the textured room."""

import dataclasses

import numpy as np
import pytest

from panocal.geometry.poses import invert_T, rot_z, transform
from panocal.reconstruct.evaluate import ray_surface_error
from panocal.reconstruct.map_output import read_tum, trajectory_error, write_map
from panocal.reconstruct.mapping import (
    MapOptions, MappingError, _chain, build_map, load_set_points, match_descriptors, rigid_fit, save_set_points,
    set_points,
)
from panocal.reconstruct.pipeline import reconstruct_set
from panocal.synth.scene import make_world, render_rig

S, SIZE, RADIUS = 8, 320, 0.8


def _loop_poses(n: int, radius: float) -> np.ndarray:
    """(n, 4, 4) T_world_rig: a closed circle through the rig's start, yaw along it, a little heave."""
    T = np.tile(np.eye(4), (n, 1, 1))
    for s in range(n):
        a = 2 * np.pi * s / n
        T[s, :3, :3] = rot_z(a + np.pi / 2)
        T[s, :3, 3] = [radius * np.cos(a) - radius, radius * np.sin(a), 0.02 * np.sin(3 * a)]
    return T


@pytest.fixture(scope="module")
def loop():
    world = make_world(0, size=(SIZE, SIZE), n_points=50)
    rig = world.rig
    T_true = _loop_poses(S, RADIUS)
    models, poses = dict(zip(rig.names, rig.models)), dict(zip(rig.names, rig.T_rig_cam))
    sets = []
    for s in range(S):
        moved = dataclasses.replace(rig, T_rig_cam=T_true[s] @ rig.T_rig_cam)
        images = render_rig(world.scene, moved, rng=np.random.default_rng(s), width=SIZE, height=SIZE, supersample=1)
        sets.append(set_points(reconstruct_set(images, models, poses), s))
    return world, T_true, sets, build_map(sets)


def test_a_loop_maps_to_its_true_path_and_surfaces(loop):
    world, T_true, sets, m = loop
    assert m.registered.all() and len(m.loops) >= 1
    err = trajectory_error(m.T_world_rig, T_true)
    assert err["ate_rel"] < 0.002          # the bound: 0.2 % of the path
    assert err["scale_error"] < 0.005      # metric from the rig: no scale drift
    assert err["rot_rms_deg"] < 0.3
    # the map's points lie on the true surfaces (the map's world is the first set's rig frame), closer
    # than each set's own points: a point seen by several sets is averaged over them
    X_true_frame = transform(T_true[0], m.X)
    centres = np.concatenate([transform(T_true[s], sets[s].centres) for s in range(S)])
    e = ray_surface_error(world.scene, X_true_frame, centres)
    e_sets = np.concatenate([ray_surface_error(world.scene, transform(T_true[s], sets[s].X),
                                               transform(T_true[s], sets[s].centres)) for s in range(S)])
    assert len(m) > 500 and np.median(e) < np.median(e_sets) < 0.06
    assert np.median(e[m.n_sets >= 2]) < 0.7 * np.median(e_sets)
    # the sets agree with each other: the bundle adjustment's residuals are of the order of the pixel noise
    assert m.stats["median_residual_px"] < 0.5 and np.median(m.rms_px[m.n_sets >= 2]) < 0.8


def test_loop_closure_and_the_bundle_adjustment_remove_the_chains_drift(loop):
    _, T_true, sets, m = loop
    T_chain, _ = _chain(sets, MapOptions(), None)
    e_chain = trajectory_error(T_chain, T_true)["ate_rms_m"]
    e_map = trajectory_error(m.T_world_rig, T_true)["ate_rms_m"]
    assert e_map < 0.5 * e_chain, (e_map, e_chain)
    # without the adjustment the map is the chain (the landmarks merged, the poses as chained)
    plain = build_map(sets, MapOptions(bundle=False, max_loops_per_set=0))
    assert np.allclose(plain.T_world_rig, T_chain, equal_nan=True) and plain.reconstruction is None


def test_links_to_earlier_sets_make_landmarks_run_through_several_sets(loop):
    """Each set is matched to its five predecessors, not only its chain link: more landmarks of three
    and more sets, and a better path (loop closures off: on this small loop they link every set anyway)."""
    _, T_true, sets, _ = loop
    linked = build_map(sets, MapOptions(max_loops_per_set=0))
    chain_only = build_map(sets, MapOptions(links=1, max_loops_per_set=0))
    assert linked.stats["links"] > 0 and chain_only.stats["links"] == 0
    many, few = (linked.n_sets >= 3).sum(), (chain_only.n_sets >= 3).sum()
    e_linked, e_chain = (trajectory_error(r.T_world_rig, T_true)["ate_rms_m"] for r in (linked, chain_only))
    assert many > 1.25 * few and e_linked < 0.9 * e_chain, (many, few, e_linked, e_chain)   # measured 234 vs 166, 1.25 vs 1.67 mm
    with pytest.raises(Exception, match="links must be a positive integer"):
        MapOptions(links=0)


def test_outputs_round_trip_and_name_the_truths_error(loop, tmp_path):
    _, T_true, _, m = loop
    summary = write_map(tmp_path / "map", m, T_true=T_true, title="loop")
    times, T = read_tum(tmp_path / "map" / "trajectory.tum")
    assert np.allclose(T, m.T_world_rig, atol=1e-8) and np.array_equal(times, np.arange(S))
    assert summary["registered"] == S and summary["truth"]["ate_rel"] < 0.002
    for name in ("map.ply", "report.html", "trajectory.png", "colmap/frames.bin", "colmap/rigs.bin"):
        assert (tmp_path / "map" / name).is_file(), name
    page = (tmp_path / "map" / "report.html").read_text()
    assert "trajectory error" in page and "loop closure" in page
    bad = tmp_path / "bad.tum"
    bad.write_text("# x\n0 1 2 3 0 0 0 1\n1 1 2 nan 0 0 0 1\n")
    with pytest.raises(Exception, match=r"bad.tum:3: a TUM pose needs 8 finite numbers"):
        read_tum(bad)


def test_set_points_files_round_trip_and_refuse_damage(loop, tmp_path):
    sp = loop[2][3]
    save_set_points(tmp_path / "p.npz", sp)
    back = load_set_points(tmp_path / "p.npz")
    for f in dataclasses.fields(sp):
        a, b = getattr(sp, f.name), getattr(back, f.name)
        assert np.array_equal(a, b) or (f.name == "time_s" and np.isnan(a) and np.isnan(b)), f.name
    data = (tmp_path / "p.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(MappingError, match="cut.npz: unreadable map points"):
        load_set_points(tmp_path / "cut.npz")
    bad = dataclasses.replace(sp, obs_point=sp.obs_point + len(sp))
    save_set_points(tmp_path / "bad.npz", bad)
    with pytest.raises(MappingError, match="bad.npz: .*observations name points"):
        load_set_points(tmp_path / "bad.npz")
    nan = dataclasses.replace(sp, X=np.where(np.arange(len(sp))[:, None] == 0, np.nan, sp.X))
    save_set_points(tmp_path / "nan.npz", nan)
    with pytest.raises(MappingError, match="non-finite"):
        load_set_points(tmp_path / "nan.npz")


def test_rigid_fit_and_descriptor_matching(rng):
    X = rng.normal(0, 2, (50, 3))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot_z(0.4), [0.3, -1.0, 0.2]
    assert np.allclose(rigid_fit(X, transform(T, X)), T, atol=1e-12)
    d = rng.normal(size=(40, 128)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    perm = rng.permutation(40)
    noisy = d[perm] + rng.normal(0, 0.02, d.shape).astype(np.float32)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    ia, ib = match_descriptors(d, noisy)
    assert len(ia) == 40 and np.array_equal(perm[ib], ia)
    # against the definition, one descriptor at a time: mutual nearest neighbours passing the ratio
    # test both ways, on descriptors where about half the pairs are ambiguous
    a = rng.normal(size=(60, 16)).astype(np.float32)
    b = np.concatenate([a[:30] + rng.normal(0, 0.3, (30, 16)), rng.normal(size=(45, 16))]).astype(np.float32)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    D = np.linalg.norm(a[:, None, :].astype(float) - b[None, :, :], axis=2)
    want = []
    for i in range(len(a)):
        j = int(np.argmin(D[i]))
        two_i, two_j = np.sort(D[i])[:2], np.sort(D[:, j])[:2]
        if int(np.argmin(D[:, j])) == i and two_i[0] < 0.8 * two_i[1] and two_j[0] < 0.8 * two_j[1]:
            want.append((i, j))
    ia, ib = match_descriptors(a, b)
    assert 10 < len(want) < 60 and list(zip(ia.tolist(), ib.tolist())) == want


def test_too_few_sets_and_bad_options_are_one_line():
    with pytest.raises(MappingError, match="a map needs two or more"):
        build_map([])
    with pytest.raises(Exception, match="ratio must be in"):
        MapOptions(ratio=1.5)
    assert invert_T(np.eye(4)).shape == (4, 4)
