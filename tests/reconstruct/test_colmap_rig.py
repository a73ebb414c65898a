"""The COLMAP export is one rig with one frame, sized like the panoramas written beside it, with real
point errors; an empty reconstruction is a failure with its reason (issue 14 items 4 and 7)."""

import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from panocal.io import Calibration, save_calibration
from panocal.synth.scene import make_world
from panocal.testing import assert_one_line, run_panocal


@pytest.fixture(scope="module")
def rig_files(tmp_path_factory):
    """The synthetic vertical-square scene as files: <camera>.png (BGR) and cal_<camera>.json."""
    d = tmp_path_factory.mktemp("rig")
    world = make_world(0, size=(640, 640), n_points=100)
    rig = world.rig
    for n, img in world.images.items():
        cv2.imwrite(str(d / f"{n}.png"), img[..., ::-1] if img.ndim == 3 else img)
    calibs = [str(save_calibration(d / f"cal_{n}.json", Calibration(m, camera_name=n, T_rig_cam=T,
                                                                    image_size=(640, 640))))
              for n, T, m in zip(rig.names, rig.T_rig_cam, rig.models)]
    return d, world, calibs


def _run(args, cwd):
    """The installed console script (panocal.testing.run_panocal), as a user runs it."""
    return run_panocal(cwd, *args, timeout=300)


def _equirect(X, C, W, H):
    """Independent of COLMAP: (P, 2) pixel of rig-frame points X (P, 3) m on the full-sphere panorama
    W x H of a camera centred on C (3,): x = W/2 - az W/(2 pi), y = H/2 - el H/pi (the documented
    convention; pixel centres at +0.5)."""
    d = X - C
    az = np.arctan2(d[:, 1], d[:, 0])
    el = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
    return np.stack([W / 2 - az * W / (2 * np.pi), H / 2 - el * H / np.pi], axis=1)


@pytest.fixture(scope="module")
def reconstructed(rig_files, tmp_path_factory):
    d, world, calibs = rig_files
    out = tmp_path_factory.mktemp("rec") / "out"
    res = _run(["reconstruct", "--rig", "vertical-square", "--calib", *calibs,
                *(str(d / f"{n}.png") for n in world.rig.names), "-o", str(out)], d)
    assert res.returncode == 0, res.stderr
    return out, world, calibs


def test_the_export_is_one_rig_of_four_sensors_with_one_frame(reconstructed):
    out, world, calibs = reconstructed
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    names = list(world.rig.names)
    assert rec.num_rigs() == 1 and rec.num_frames() == 1 and rec.num_images() == 4 and rec.num_cameras() == 4
    rig = next(iter(rec.rigs.values()))
    assert rig.num_sensors() == 4
    frame = next(iter(rec.frames.values()))
    assert frame.rig_id == rig.rig_id and sorted(d.id for d in frame.image_ids) == sorted(rec.images) and frame.has_pose()
    centres = {json.loads(Path(c).read_text())["camera_name"]: np.array(json.loads(Path(c).read_text())["T_rig_cam"])
               [:3, 3] for c in calibs}
    for img in rec.images.values():
        name = img.name.removesuffix(".png")
        assert name in names and img.frame_id == frame.frame_id
        # the sensor poses come from T_rig_cam: each image's centre is its camera's, in the rig frame
        assert np.allclose(img.projection_center(), centres[name], atol=1e-9)
        # ... through the rig: sensor_from_rig of a non-reference sensor is its offset from the reference
        if not rig.is_ref_sensor(img.camera.sensor_id):
            assert rig.sensor_from_rig(img.camera.sensor_id) is not None


def test_cameras_are_sized_like_the_panoramas_written_beside_the_model(reconstructed):
    out, world, _ = reconstructed
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    for img in rec.images.values():
        png = cv2.imread(str(out / "panoramas" / img.name), cv2.IMREAD_UNCHANGED)
        assert png is not None, f"no panorama {img.name}"
        assert (img.camera.width, img.camera.height) == (png.shape[1], png.shape[0])
        assert img.camera.model == pycolmap.CameraModelId.EQUIRECTANGULAR


def test_point_errors_are_real_reprojection_errors_on_those_panoramas(reconstructed):
    out, world, _ = reconstructed
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    ids = list(rec.points3D)
    err = np.array([rec.points3D[i].error for i in ids])
    assert len(err) >= 500 and np.all(np.isfinite(err)) and np.all(err >= 0) and np.median(err) > 0
    # recomputed independently of COLMAP: the mean distance from each point's projection to its observations
    imgs = {}
    for iid, img in rec.images.items():
        xy = np.array([q.xy for q in img.points2D])
        pano = cv2.imread(str(out / "panoramas" / img.name))[..., ::-1]  # RGB, as the points' colours
        imgs[iid] = (xy, img.camera.width, img.camera.height, img.projection_center(), pano)
    ours = np.zeros(len(ids))
    colour_diff = []
    for j, pid in enumerate(ids):
        p = rec.points3D[pid]
        d = []
        for el in p.track.elements:
            xy, W, H, C, pano = imgs[el.image_id]
            obs = xy[el.point2D_idx]
            d.append(np.linalg.norm(_equirect(p.xyz[None], C, W, H)[0] - obs))
            x, y = np.floor(obs).astype(int)  # the observation sits on the point's colour in the written panorama
            colour_diff.append(np.abs(pano[y, x].astype(int) - p.color.astype(int)).mean())
        ours[j] = np.mean(d)
    print(f"median error {np.median(err):.3f} px, max {err.max():.3f} px; "
          f"median colour difference {np.median(colour_diff):.1f}")
    assert np.allclose(err, ours, atol=1e-6)
    assert np.median(err) < 0.5 and np.quantile(err, 0.99) < 2.0
    assert np.median(colour_diff) < 25  # a wrong row offset or scale lands on other texture


def test_two_images_fail_with_the_reason_and_write_nothing(rig_files, tmp_path):
    d, world, calibs = rig_files
    out = tmp_path / "out"
    res = _run(["reconstruct", "--rig", "vertical-square", "--calib", *calibs, str(d / "a.png"), str(d / "b.png"),
                "-o", str(out)], tmp_path)
    assert_one_line(res, "2 cameras given (a, b)", "tracks need 3 (--min-views 3)")
    assert not out.exists()


def test_no_points_with_enough_cameras_fails_with_the_stage_that_ran_out(rig_files, tmp_path):
    d, world, calibs = rig_files
    blank = tmp_path / "img"
    blank.mkdir()
    for n in ("a", "b"):  # two blank images, two real ones: no features on a and b, 2 cameras left of 3
        cv2.imwrite(str(blank / f"{n}.png"), np.zeros((640, 640, 3), np.uint8))
    for n in ("c", "d"):
        (blank / f"{n}.png").write_bytes((d / f"{n}.png").read_bytes())
    out = tmp_path / "out"
    res = _run(["reconstruct", "--rig", "vertical-square", "--calib", *calibs, str(blank), "-o", str(out)], tmp_path)
    assert res.returncode == 1, res.stderr
    line = res.stderr.strip().splitlines()[-1]
    assert line.startswith("panocal: no points: no features on the panorama(s) of a, b"), res.stderr
    assert "internal error" not in res.stderr and "Traceback" not in res.stderr
    assert not (out / "points.ply").exists()


def test_reprocess_counts_a_set_that_cannot_give_points_as_failed_with_its_reason(tmp_path):
    """A set with images of two cameras (tracks need 3): a failed set that says why, not an empty cloud."""
    from panocal.reprocess.jobs import DONE, POINTS, set_dir
    from panocal.reprocess.synthetic import synthetic_session

    session = synthetic_session(tmp_path / "gaps", sets=2, size=256, seed=0, drop={1: ("c", "d")})
    res = run_panocal(tmp_path, "reprocess", session, "-o", tmp_path / "o", "--executor", "inline", timeout=300)
    assert res.returncode == 1, res.stderr
    failed = [ln for ln in res.stderr.splitlines() if ln.startswith("failed:")]
    assert failed == ["failed: gaps: set 1: 2 cameras given (a, b); tracks need 3 (--min-views 3): give images of 3 "
                      "or more cameras, or pass --min-views 2"], res.stderr
    assert not (set_dir(tmp_path / "o" / "gaps", 1) / POINTS).exists()
    assert not (set_dir(tmp_path / "o" / "gaps", 1) / DONE).exists()
    assert (set_dir(tmp_path / "o" / "gaps", 0) / DONE).exists()
