"""The rig check: tilts and offsets against the layout, derotation, refusal, and the CLI."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from panocal.calibration.boards import Checkerboard
from panocal.errors import RigCheckError, RigLayoutError
from panocal.geometry.poses import T_from_R_t, invert_T, rot_x, transform
from panocal.io import Calibration, load_calibration, save_calibration
from panocal.panorama import PanoramaSpec, Unwarper
from panocal.rigs.calibrate import calibrate_rig
from panocal.rigs.check import align_to_layout, check_rig, check_rig_files
from panocal.rigs.layout import load_layout
from panocal.synth.camera import default_camera
from panocal.synth.rigboards import random_rig_board_poses, render_rig_board_sets, rig_board_captures
from panocal.synth.scene import SyntheticRig

LAYOUT = load_layout("vertical-square")
AXIS = (1.0, -1.0, 0.0)  # a tilt about this axis moves b's axis out of the plane of the pair


def poses(rig):
    return dict(zip(rig.names, rig.T_rig_cam))


def test_true_rig_passes_and_alignment_recovers_a_moved_frame():
    rig = SyntheticRig.vertical_square()
    check = check_rig(LAYOUT, poses(rig))
    assert check.ok and all(c.status == "ok" for c in check.cameras)
    assert max(c.tilt_deg for c in check.cameras) < 1e-9 and max(c.offset_norm_mm for c in check.cameras) < 1e-9
    # the same rig in another frame (as a rig calibration gives it): aligned back exactly
    M = T_from_R_t(rot_x(0.4) @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]), [0.1, -2.0, 0.5])
    moved = {n: M @ T for n, T in poses(rig).items()}
    assert np.allclose(align_to_layout(LAYOUT, moved) @ M, np.eye(4), atol=1e-9)
    check = check_rig(LAYOUT, moved)
    assert check.ok and max(c.tilt_deg for c in check.cameras) < 1e-6


def test_one_degree_tilt_is_flagged_and_refused_by_reconstruction():
    rig = SyntheticRig.vertical_square().with_tilt("b", np.radians(1.0), AXIS)
    check = check_rig(LAYOUT, poses(rig))
    b = check.camera("b")
    assert not check.ok and b.status == "tilted" and abs(b.tilt_deg - 1.0) < 1e-6
    assert "axis tilted 1.00 degrees (tolerance 0.5)" in b.note
    # the bumped camera does not pull the frame for the others
    assert all(check.camera(n).status == "ok" and check.camera(n).tilt_deg < 1e-9 for n in "acd")
    with pytest.raises(RigCheckError, match="b tilted"):
        check.require()
    assert check.require(force=True) is check
    assert check_rig(LAYOUT, poses(rig), accept_derotation=True).ok
    assert "b" in check.table() and "tilted" in check.table()


def test_tilt_beyond_the_derotation_bound_is_refused_and_offsets_are_flagged():
    rig = SyntheticRig.vertical_square().with_tilt("c", np.radians(3.0))
    check = check_rig(LAYOUT, poses(rig), accept_derotation=True)
    c = check.camera("c")
    assert not check.ok and c.status == "refused" and c.R_rig_cam is None and "beyond the 2 degrees" in c.note
    T = poses(SyntheticRig.vertical_square())
    T["d"] = T["d"].copy()
    T["d"][:3, 3] += [0.006, 0.0, 0.004]  # 7.2 mm
    check = check_rig(LAYOUT, T)
    d = check.camera("d")
    assert d.status == "displaced" and abs(d.offset_norm_mm - 7.211) < 0.01 and "7.2 mm from its place" in d.note
    T.pop("a")
    check = check_rig(LAYOUT, T)
    assert check.camera("a").status == "missing" and not check.ok
    with pytest.raises(RigLayoutError, match="camera\\(s\\) z not in the layout"):
        check_rig(LAYOUT, T | {"z": np.eye(4)})


def _azimuth_px(rig, derot, X):
    """Panorama column of point X (rig frame) in cameras a and b, with the given derotations."""
    out = []
    for n in "ab":
        i = rig.index(n)
        q = rig.models[i].project(transform(invert_T(rig.T_rig_cam[i]), X))
        U = Unwarper(rig.models[i], PanoramaSpec(R_rig_cam=derot.get(n)), (1280, 1280))
        out.append(U.pano_from_pixel(q)[..., 0])
    return out[0] - out[1]


def test_small_tilt_passes_and_derotation_makes_the_vertical_pair_agree():
    rig = SyntheticRig.vertical_square().with_tilt("b", np.radians(0.2), AXIS)
    X = np.array([[-1.0, 2.5, -1.5], [1.5, -1.5, -1.0], [2.5, -0.2, -1.2]])  # below the rig: tilt moves azimuth
    check = check_rig(LAYOUT, poses(rig))
    assert check.ok and abs(check.camera("b").tilt_deg - 0.2) < 0.05
    raw = _azimuth_px(rig, {}, X)
    derot = _azimuth_px(rig, check.derotations(), X)
    print(f"vertical pair a/b: azimuth disagreement {np.abs(raw).max():.3f} px raw, {np.abs(derot).max():.4f} px "
          "derotated")
    assert np.abs(raw).max() > 0.5 and np.abs(derot).max() < 0.05
    # the same through a rig calibration from noisy board corners (0.2 px)
    board = Checkerboard(9, 6, 0.04)
    T, _ = random_rig_board_poses(rig, board, 40, rng=np.random.default_rng(0))
    caps = rig_board_captures(rig, board, T, noise_px=0.2, rng=np.random.default_rng(1))
    res = calibrate_rig(dict(zip(rig.names, rig.models)), caps, board, layout=LAYOUT)
    check = check_rig(LAYOUT, dict(zip(rig.names, res.T_rig_cam)))
    calibrated = _azimuth_px(rig, check.derotations(), X)
    print(f"  with the calibrated poses: {np.abs(calibrated).max():.4f} px")
    assert check.ok and np.abs(calibrated).max() < 0.25


def test_check_from_files_needs_a_name_and_a_pose(tmp_path):
    rig = SyntheticRig.vertical_square().with_tilt("b", np.radians(1.0), AXIS)
    paths = []
    for n, T, m in zip(rig.names, rig.T_rig_cam, rig.models):
        paths.append(save_calibration(tmp_path / f"{n}.json", Calibration(m, camera_name=n, T_rig_cam=T,
                                                                         rig={"sigma_rotation_deg": [0.01, 0.01, 0]})))
    check = check_rig_files(LAYOUT, paths)
    assert check.camera("b").status == "tilted" and abs(check.camera("b").sigma_tilt_deg - 0.01414) < 1e-4
    single = save_calibration(tmp_path / "single.json", Calibration(rig.models[0], camera_name="a"))
    with pytest.raises(RigCheckError, match="single.json: no T_rig_cam"):
        check_rig_files(LAYOUT, [single])
    bad = tmp_path / "bad.json"
    d = json.loads(paths[0].read_text())
    d["T_rig_cam"][0][0] = 2.0
    bad.write_text(json.dumps(d))
    with pytest.raises(Exception, match="bad.json: 'T_rig_cam' is not a rigid motion"):
        load_calibration(bad)


def test_cli_calibrates_a_rendered_rig_and_checks_it(tmp_path):
    size = 480
    cam = default_camera(size, size)
    rig = SyntheticRig.vertical_square(model=cam).with_tilt("b", np.radians(0.2), AXIS)
    board = Checkerboard(7, 5, 0.05)  # a symmetric board: its ids are known only up to a half turn
    T, _ = random_rig_board_poses(rig, board, 10, rng=np.random.default_rng(0))
    for s, imgs in enumerate(render_rig_board_sets(rig, board, T, rng=np.random.default_rng(1))):
        for n, img in imgs.items():
            (tmp_path / "images" / n).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(tmp_path / "images" / n / f"{s:03d}.png"), img)
    (tmp_path / "images" / "a" / "999.png").write_bytes(b"not an image")
    calibs = [str(save_calibration(tmp_path / f"cal_{n}.json", Calibration(m, camera_name=n, image_size=(size, size))))
              for n, m in zip(rig.names, rig.models)]
    out = tmp_path / "rig"
    res = subprocess.run([sys.executable, "-m", "panocal.cli", "rig", "calibrate", "--rig", "vertical-square",
                          "--board", "checkerboard:7x5:0.05", "--images", str(tmp_path / "images"), "--calib", *calibs,
                          "-o", str(out)], capture_output=True, text=True)
    print(res.stdout[-1500:], res.stderr[-800:])
    assert res.returncode == 0, res.stderr
    assert "999.png" in res.stderr and "rig check passed" in res.stdout
    for n in rig.names:
        cal = load_calibration(out / f"{n}.json")
        assert cal.camera_name == n and cal.rig["layout"] == "vertical-square"
        i = rig.index(n)
        assert 1e3 * np.linalg.norm(cal.T_rig_cam[:3, 3] - rig.centres[i]) < 2.0
    assert json.loads((out / "check" / "rig-check.json").read_text())["ok"] is True
    ok = subprocess.run([sys.executable, "-m", "panocal.cli", "rig", "check", "--rig", "vertical-square", "--calib",
                         *map(str, sorted(out.glob("*.json")))], capture_output=True, text=True)
    assert ok.returncode == 0 and "rig check passed" in ok.stdout, ok.stdout + ok.stderr
    # bump camera d by a degree: the check fails with a table naming it
    d = json.loads((out / "d.json").read_text())
    d["T_rig_cam"] = (np.array(d["T_rig_cam"]) @ T_from_R_t(rot_x(np.radians(1.0)), [0, 0, 0])).tolist()
    (out / "d.json").write_text(json.dumps(d))
    bad = subprocess.run([sys.executable, "-m", "panocal.cli", "rig", "check", "--rig", "vertical-square", "--calib",
                          *map(str, sorted(out.glob("*.json"))), "--json", str(tmp_path / "c.json")],
                         capture_output=True, text=True)
    assert bad.returncode == 1 and "d tilted" in bad.stdout and "tilted" in bad.stdout
    assert json.loads((tmp_path / "c.json").read_text())["ok"] is False


def test_reconstruction_gate_stops_a_bad_rig_unless_forced(tmp_path):
    from panocal.rigs.check import checked_rig

    rig = SyntheticRig.vertical_square().with_tilt("d", np.radians(1.0))
    paths = [save_calibration(tmp_path / f"{n}.json", Calibration(m, camera_name=n, T_rig_cam=T))
             for n, T, m in zip(rig.names, rig.T_rig_cam, rig.models)]
    with pytest.raises(RigCheckError, match="d tilted.*--force"):
        checked_rig("vertical-square", paths)
    warned = []
    check = checked_rig("vertical-square", paths, force=True, warn=warned.append)
    assert not check.ok and len(warned) == 1 and "going on (--force)" in warned[0]
    assert checked_rig("vertical-square", paths, accept_derotation=True).ok
    good = SyntheticRig.vertical_square()
    paths = [save_calibration(tmp_path / f"{n}.json", Calibration(m, camera_name=n, T_rig_cam=T))
             for n, T, m in zip(good.names, good.T_rig_cam, good.models)]
    assert checked_rig(LAYOUT, paths).ok


def test_unwarp_cli_derotates_by_the_rig_pose(tmp_path):
    cam = default_camera(320, 320)
    rig = SyntheticRig.vertical_square(model=cam).with_tilt("b", np.radians(0.3), AXIS)
    i = rig.index("b")
    img = (np.random.default_rng(0).random((320, 320)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "b.png"), img)
    save_calibration(tmp_path / "b.json", Calibration(cam, camera_name="b", image_size=(320, 320),
                                                      T_rig_cam=rig.T_rig_cam[i]))
    for flag, R in (([], rig.T_rig_cam[i][:3, :3]), (["--no-derotate"], None)):
        out = tmp_path / f"out{len(flag)}"
        res = subprocess.run([sys.executable, "-m", "panocal.cli", "unwarp", "--calib", str(tmp_path / "b.json"),
                              str(tmp_path / "b.png"), "-o", str(out), *flag], capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        assert ("derotating" in res.stderr) == (R is not None)
        got = cv2.imread(str(out / "b_equirect.png"), cv2.IMREAD_UNCHANGED)
        want = Unwarper(cam, PanoramaSpec(R_rig_cam=R), (320, 320))(img)
        assert np.array_equal(got, want)
    steep = SyntheticRig.vertical_square(model=cam).with_tilt("b", np.radians(3.0))
    save_calibration(tmp_path / "steep.json", Calibration(cam, camera_name="b", image_size=(320, 320),
                                                          T_rig_cam=steep.T_rig_cam[i]))
    res = subprocess.run([sys.executable, "-m", "panocal.cli", "unwarp", "--calib", str(tmp_path / "steep.json"),
                          str(tmp_path / "b.png"), "-o", str(tmp_path / "o3")], capture_output=True, text=True)
    assert res.returncode == 1 and "tilted 3.00 degrees" in res.stderr and "steep.json" in res.stderr


def test_check_report_has_the_plot_the_table_and_the_numbers(tmp_path):
    from panocal.rigs.report import write_check_report

    rig = SyntheticRig.vertical_square().with_tilt("d", np.radians(1.0))
    check = check_rig(LAYOUT, poses(rig))
    page = write_check_report(check, tmp_path / "rep")
    html = page.read_text()
    assert "rig.png" in html and "tilted" in html and "d tilted" in html
    img = cv2.imread(str(tmp_path / "rep" / "rig.png"))
    assert img is not None and img.shape[0] > 300 and img.std() > 5
    d = json.loads((tmp_path / "rep" / "rig-check.json").read_text())
    assert d["ok"] is False and [c["status"] for c in d["cameras"]] == ["ok", "ok", "ok", "tilted"]
