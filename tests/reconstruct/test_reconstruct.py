"""Reconstruction of the synthetic rig scene: correct correspondences, a point cloud, the CLI."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pycolmap
import pytest

from panocal.errors import PanocalError
from panocal.geometry.poses import T_from_R_t, rot_x
from panocal.io import Calibration, save_calibration
from panocal.reconstruct.evaluate import correct_tracks, surface_error
from panocal.reconstruct.export import read_ply, write_ply
from panocal.reconstruct.pipeline import reconstruct_set
from panocal.synth.scene import make_world


@pytest.fixture(scope="module")
def world():
    return make_world(0, size=(640, 640), n_points=100)


def test_correspondences_are_correct_and_cover_the_scene(world):
    rig = world.rig
    pc = reconstruct_set(world.images, dict(zip(rig.names, rig.models)), dict(zip(rig.names, rig.T_rig_cam)))
    ok = correct_tracks(world.scene, pc)
    az = np.degrees(np.arctan2(pc.X[:, 1], pc.X[:, 0]))
    sectors = np.histogram(az, bins=12, range=(-180, 180))[0]
    print(f"{len(pc)} points, {ok.mean():.1%} correct, by views {pc.tracks.stats['by_views']}, "
          f"per 30-degree sector {sectors.tolist()}, timings {pc.timings_s}")
    assert len(pc) >= 500 and ok.mean() >= 0.90
    assert (sectors > 0).sum() >= 10  # all around the rig
    assert np.all(pc.n_views >= 3) and np.all(pc.sigma_m > 0) and np.median(pc.rms_px) < 0.5
    # points flagged near-critical lie close to the vertical square's critical plane (Π0, x = y)
    near = pc.tracks.near_critical
    off_plane = np.abs(pc.X[:, 0] - pc.X[:, 1]) / np.sqrt(2) / np.linalg.norm(pc.X, axis=1)
    print(f"near-critical points: {near.sum()}")
    assert near.sum() > 0 and np.median(off_plane[near]) < 0.5 * np.median(off_plane[~near])
    # the expected error is honest: correct points are within a few sigma of the surface
    err = surface_error(world.scene, pc)[ok]
    assert np.median(err / pc.sigma_m[ok]) < 3


def test_ply_round_trip_and_bad_files(tmp_path):
    X = np.random.default_rng(0).normal(size=(7, 3))
    p = write_ply(tmp_path / "p.ply", X, np.full((7, 3), 100), np.linspace(0.001, 0.007, 7), [3] * 7)
    r = read_ply(p)
    assert np.array_equal(np.stack([r["x"], r["y"], r["z"]], 1), X) and r["views"].tolist() == [3] * 7
    assert np.allclose(r["sigma"], np.linspace(0.001, 0.007, 7))
    (tmp_path / "cut.ply").write_bytes(p.read_bytes()[:-5])
    with pytest.raises(PanocalError, match="cut.ply: truncated"):
        read_ply(tmp_path / "cut.ply")
    (tmp_path / "no.ply").write_bytes(b"hello")
    with pytest.raises(PanocalError, match="no.ply: not a PLY file"):
        read_ply(tmp_path / "no.ply")


def test_cli_runs_the_rig_check_first_and_writes_the_cloud(world, tmp_path):
    rig = world.rig
    for n, img in world.images.items():
        cv2.imwrite(str(tmp_path / f"{n}.png"), img[..., ::-1] if img.ndim == 3 else img)
    calibs = []
    for n, T, m in zip(rig.names, rig.T_rig_cam, rig.models):
        calibs.append(str(save_calibration(tmp_path / f"cal_{n}.json", Calibration(m, camera_name=n, T_rig_cam=T,
                                                                                  image_size=(640, 640)))))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "panocal.cli", "reconstruct", "--rig", "vertical-square", "--calib", *calibs]
    res = subprocess.run(cmd + [*(str(tmp_path / f"{n}.png") for n in rig.names), "-o", str(out)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    cloud = read_ply(out / "points.ply")
    assert summary["rig_check_ok"] and len(cloud) == summary["points"] >= 500
    assert set(summary["timings_s"]) >= {"unwarp", "features", "match+triangulate", "total"}
    model = pycolmap.Reconstruction(str(out / "colmap"))
    assert model.num_points3D() == len(cloud) and model.num_images() == 4
    # a camera bumped by a degree: refused, unless forced
    bumped = json.loads(open(calibs[3]).read())
    bumped["T_rig_cam"] = (np.array(bumped["T_rig_cam"]) @ T_from_R_t(rot_x(np.radians(1.0)), [0, 0, 0])).tolist()
    (tmp_path / "cal_d.json").write_text(json.dumps(bumped))
    res = subprocess.run(cmd + [str(tmp_path), "-o", str(tmp_path / "out2")], capture_output=True, text=True)
    assert res.returncode == 1 and "d tilted" in res.stderr and "--force" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "out2").exists()
    res = subprocess.run(cmd + [str(tmp_path), "-o", str(tmp_path / "out3"), "--force"], capture_output=True, text=True)
    assert res.returncode == 0 and "going on (--force)" in res.stderr


def test_pycolmap_export_reprojects_like_panocal(world, tmp_path):
    from panocal.reconstruct.colmap import to_pycolmap

    rig = world.rig
    pc = reconstruct_set(world.images, dict(zip(rig.names, rig.models)), dict(zip(rig.names, rig.T_rig_cam)))
    rec = to_pycolmap(pc)
    rec.update_point_3d_errors()
    err = rec.compute_mean_reprojection_error()
    print(f"COLMAP mean reprojection error {err:.3f} px; panocal rms {np.mean(pc.rms_px):.3f} px")
    # COLMAP's own camera model agrees with panocal's panorama residuals (a wrong frame: tens of px)
    assert 0 < err < 1.2 * np.mean(pc.rms_px) and err < 1.0
    assert rec.num_points3D() == len(pc) and rec.compute_num_observations() == int((pc.tracks.kp >= 0).sum())
    for k, name in enumerate(pc.names):
        img = rec.image(k + 1)
        assert img.name == f"{name}.png"
        assert np.allclose(img.projection_center(), pc.centres[k])
    rec.write(str(tmp_path))
    assert pycolmap.Reconstruction(str(tmp_path)).num_points3D() == len(pc)


def _dense_epipolar_reference(Ci, Cj, ri, rj, tol_rad, min_depth):
    """Every pair tested: the definition the window search must reproduce."""
    b = Cj - Ci
    L = np.linalg.norm(b)
    bu = b / L
    ni, nj = np.cross(bu, ri), np.cross(bu, rj)
    si, sj = np.linalg.norm(ni, axis=1), np.linalg.norm(nj, axis=1)
    off = np.abs((ni / si[:, None]) @ rj.T)
    same = (ni @ nj.T) > 0
    ai = np.arccos(np.clip(ri @ bu, -1, 1))[:, None]
    aj = np.arccos(np.clip(rj @ bu, -1, 1))[None, :]
    g = aj - ai
    with np.errstate(invalid="ignore", divide="ignore"):
        di, dj = L * np.sin(np.pi - aj) / np.sin(g), L * np.sin(ai) / np.sin(g)
    ok = (off < np.sin(tol_rad)) & same & (g > 1e-6) & (di > min_depth) & (dj > min_depth)
    return ok & (si[:, None] > 1e-6) & (sj[None, :] > 1e-6)


@pytest.mark.parametrize("baseline", [[0, 0, 1.0], [1.0, 0, 0], [0.6, -0.8, 0.3]])
def test_epipolar_window_search_finds_exactly_the_dense_pairs(baseline):
    from panocal.reconstruct.matching import _epipolar_pairs

    rng = np.random.default_rng(7)
    Ci, Cj = np.zeros(3), np.array(baseline) * 0.7
    X = rng.uniform(-6, 6, (600, 3))
    X[:40] = Cj + np.array(baseline) * rng.uniform(1, 5, (40, 1)) + rng.normal(0, 0.05, (40, 3))  # near the baseline
    ri = (X - Ci) / np.linalg.norm(X - Ci, axis=1, keepdims=True)
    rj = X - Cj + rng.normal(0, 0.003, X.shape)                        # noisy partners
    rj = np.concatenate([rj, rng.normal(size=(900, 3))])               # and clutter
    rj /= np.linalg.norm(rj, axis=1, keepdims=True)
    tol = 3 / 637.0
    ref = _dense_epipolar_reference(Ci, Cj, ri, rj, tol, 0.2)
    ii, jj = _epipolar_pairs(Ci, Cj, ri, rj, tol, 0.2)
    assert ref.sum() > 300
    assert set(zip(ii.tolist(), jj.tolist())) == set(zip(*np.nonzero(ref)))
