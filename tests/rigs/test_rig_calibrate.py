"""Rig calibration: known rigs come back from synchronised board views."""

import dataclasses

import numpy as np
import pytest

from panocal.calibration.boards import Checkerboard
from panocal.geometry.poses import invert_T
from panocal.rigs.calibrate import calibrate_rig
from panocal.rigs.layout import load_layout
from panocal.synth.rigboards import random_rig_board_poses, rig_board_captures
from panocal.synth.scene import SyntheticRig

BOARD = Checkerboard(9, 6, 0.04)


def _errors(rig, res):
    """Per camera: rotation error (deg) and centre error (mm) relative to the reference camera."""
    ref = rig.index(res.reference)
    T_true = invert_T(rig.T_rig_cam[ref]) @ rig.T_rig_cam
    out = []
    for i in range(len(rig)):
        dR = T_true[i][:3, :3].T @ res.T_rig_cam[i][:3, :3]
        ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        out.append((ang, 1e3 * np.linalg.norm(res.T_rig_cam[i][:3, 3] - T_true[i][:3, 3])))
    return np.array(out)


@pytest.fixture(scope="module")
def v4():
    rig = SyntheticRig.vertical_square().with_tilt("b", np.radians(0.3)).with_tilt("c", np.radians(0.2), (0, 1, 0))
    T, seen = random_rig_board_poses(rig, BOARD, 40, rng=np.random.default_rng(0))
    caps = rig_board_captures(rig, BOARD, T, noise_px=0.2, rng=np.random.default_rng(1))
    return rig, caps


def test_known_rig_recovered_within_1mm_and_0_05_degree(v4):
    rig, caps = v4
    res = calibrate_rig(dict(zip(rig.names, rig.models)), caps, BOARD)
    assert res.ok, res.message
    err = _errors(rig, res)
    print(res.message, "\nrotation error deg", err[:, 0].round(4), "centre error mm", err[:, 1].round(3))
    assert err[:, 0].max() < 0.05 and err[:, 1].max() < 1.0
    assert 0.25 < res.rms_px < 0.32  # 0.2 px per coordinate: 0.28 px per corner
    # the uncertainties are honest: errors within a few sigma of each camera's own
    for i, n in enumerate(rig.names):
        if n == res.reference:
            assert np.all(res.sigma_pos_mm[i] == 0)
            continue
        assert err[i, 1] < 5 * np.linalg.norm(res.sigma_pos_mm[i]) + 0.01
        assert err[i, 0] < 5 * np.linalg.norm(res.sigma_rot_deg[i]) + 1e-3


def test_box_rig_of_eight_cameras():
    rig = SyntheticRig.box(0.3, 0.25, 0.2)
    T, _ = random_rig_board_poses(rig, BOARD, 50, rng=np.random.default_rng(3))
    caps = rig_board_captures(rig, BOARD, T, noise_px=0.2, rng=np.random.default_rng(4))
    res = calibrate_rig(dict(zip(rig.names, rig.models)), caps, BOARD, layout=load_layout("box", dimensions={
        "tx": 0.3, "ty": 0.25, "tz": 0.2}))
    assert res.ok, res.message
    # in the layout's frame: the poses themselves, not only relative to the reference
    off_mm = 1e3 * np.linalg.norm(res.T_rig_cam[:, :3, 3] - rig.centres, axis=1)
    tilt = np.degrees(np.arccos(np.clip(res.T_rig_cam[:, 2, 2], -1, 1)))
    print("box: offsets mm", off_mm.round(3), "tilts deg", tilt.round(4))
    assert off_mm.max() < 1.0 and tilt.max() < 0.05


def test_turned_checkerboard_ids_are_made_consistent(v4):
    """A checkerboard's ids are known only up to a half turn; cameras that disagree are turned."""
    rig, caps = v4
    rng = np.random.default_rng(5)
    n_all = len(BOARD.object_points())
    turned = []
    for cap in caps:
        cap = dict(cap)
        for n in cap:
            if rng.random() < 0.4:
                cap[n] = dataclasses.replace(cap[n], ids=n_all - 1 - cap[n].ids)
        turned.append(cap)
    res = calibrate_rig(dict(zip(rig.names, rig.models)), turned, BOARD)
    assert res.ok, res.message
    err = _errors(rig, res)
    assert err[:, 0].max() < 0.05 and err[:, 1].max() < 1.0 and res.rms_px < 0.32


def test_camera_sharing_no_view_is_named(v4):
    rig, caps = v4
    alone = []
    for cap in caps:  # d sees boards only when nobody else does
        if "d" in cap and len(cap) > 1:
            cap = {n: d for n, d in cap.items() if n != "d"}
        alone.append(cap)
    alone.append({"d": caps[0].get("d") or next(c["d"] for c in caps if "d" in c)})
    res = calibrate_rig(dict(zip(rig.names, rig.models)), alone, BOARD, reference="a")
    assert not res.ok and res.unconnected == ["d"]
    assert "sharing no set with the others: d" in res.message
    assert np.isnan(res.pose("d")).all() and np.isfinite(res.pose("b")).all()


def test_intrinsics_refined_with_the_rig(v4):
    rig, caps = v4
    models = dict(zip(rig.names, rig.models))
    true_f = models["c"].f
    models["c"] = dataclasses.replace(models["c"], f=true_f * 1.004, cx=models["c"].cx + 1.5)
    fixed = calibrate_rig(models, caps, BOARD)
    refined = calibrate_rig(models, caps, BOARD, refine_intrinsics=True)
    assert refined.ok, refined.message
    print(f"f error: held {models['c'].f - true_f:.3f} px, refined {refined.models['c'].f - true_f:.3f} px "
          f"± {refined.sigma_intrinsics['c']['f']:.3f}; rms {fixed.rms_px:.3f} -> {refined.rms_px:.3f} px")
    # f and b/a are strongly correlated (docs/maths.md §2): f comes back within its own uncertainty
    assert abs(refined.models["c"].f - true_f) < 0.5 * abs(models["c"].f - true_f)
    assert abs(refined.models["c"].f - true_f) < 4 * refined.sigma_intrinsics["c"]["f"]
    assert abs(refined.models["c"].cx - rig.models[2].cx) < 0.3
    assert refined.rms_px < fixed.rms_px
    assert _errors(rig, refined)[:, 1].max() < 1.0
