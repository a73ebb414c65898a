"""A moving synthetic session's recorded truth (metadata.ground_truth.T_world_rig): it round-trips
exactly, and a damaged one (non-finite, not a rotation, a wrong size, a set number that is not one)
gives one line naming the manifest and the entry, in the library and through `panocal reprocess`."""

import copy
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from panocal.reprocess.runner import ground_truth_of
from panocal.reprocess.synthetic import synthetic_session
from panocal.session import SessionReader
from panocal.session.truth import GroundTruthError, moving_truth, true_rig_poses
from panocal.synth.motion import make_moving_world

PANOCAL = str(Path(sys.executable).parent / "panocal")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 3-set moving (corridor) session at 64 px, and its world."""
    root = tmp_path_factory.mktemp("motion-truth")
    world = make_moving_world("corridor", n_sets=3, size=(64, 64), seed=2, supersample=1)
    path = synthetic_session(root / "walk", sets=3, size=64, seed=2, motion="corridor", world=world)
    return {"root": root, "path": path, "world": world, "manifest": SessionReader(path).manifest}


def test_the_recorded_truth_round_trips_exactly(recorded):
    poses = true_rig_poses(recorded["manifest"])
    assert sorted(poses) == [0, 1, 2]
    for k, T in poses.items():
        np.testing.assert_array_equal(T, recorded["world"].T_world_rig[k])
    truth = moving_truth(recorded["manifest"])
    assert truth["motion"] == "corridor" and truth["synthetic_seed"] == 2
    assert truth["scene"] == recorded["world"].scene_spec and truth["scene"]["kind"] == "corridor"
    # the images are the world's, set by set (BGR as drivers hand them out, with the session's noise)
    r = SessionReader(recorded["path"])
    for k in range(3):
        img = r.read_set(k).frames["b"].image.astype(float)
        assert np.abs(img - recorded["world"].images(k)["b"][..., ::-1]).mean() < 3.0
    # a static session, or one without truth, has no poses
    assert true_rig_poses({"metadata": {"ground_truth": {"synthetic_seed": 0}}}) is None
    assert true_rig_poses({"metadata": {}}) is None


def _with(manifest, edit):
    m = copy.deepcopy(manifest)
    edit(m["metadata"]["ground_truth"])
    return m


def _set(key, sub=None, value=None):
    def edit(gt):
        if sub is None:
            gt[key] = value
        else:
            gt["T_world_rig"][key] = sub(gt["T_world_rig"][key])
    return edit


def _rows(T):
    return [list(map(float, r)) for r in T]


BAD = [
    ("nan", _set("1", lambda T: [[float("nan")] + r[1:] if i == 0 else r for i, r in enumerate(T)]), "non-finite"),
    ("inf", _set("1", lambda T: [r[:3] + [float("inf")] if i == 1 else r for i, r in enumerate(T)]), "non-finite"),
    ("not orthonormal", _set("1", lambda T: [[2 * x for x in r] if i < 3 else r for i, r in enumerate(T)]),
     "not a proper orthonormal rotation"),
    ("a reflection", _set("0", lambda T: [[-x for x in r[:3]] + r[3:] if i < 3 else r for i, r in enumerate(T)]),
     "not a proper orthonormal rotation"),
    ("last row", _set("2", lambda T: T[:3] + [[0, 0, 1, 1]]), "last row must be 0 0 0 1"),
    ("3x4", _set("2", lambda T: T[:3]), "must be a 4 x 4 list"),
    ("strings", _set("2", lambda T: [[str(x) for x in r] for r in T]), "numbers only"),
    ("bools", _set("2", lambda T: [[True] * 4] * 4), "numbers only"),
    ("far away", _set("1", lambda T: [r[:3] + [5e3] if i == 0 else r for i, r in enumerate(T)]), "beyond 1000 m"),
    ("no poses", _set("T_world_rig", value={}), "T_world_rig must be an object"),
    ("poses a list", _set("T_world_rig", value=[[1]]), "T_world_rig must be an object"),
    ("no seed", _set("synthetic_seed", value=None), "synthetic_seed must be a non-negative integer"),
    ("bad motion", _set("motion", value="teleport"), "motion must be one of loop, corridor"),
    ("bad scene", _set("scene", value={"kind": "../etc"}), "scene must be"),
    ("corridor length", _set("scene", value={"kind": "corridor", "length_m": 1e9}), "length_m must be"),
    ("rate", _set("rate_hz", value=-1), "rate_hz must be a positive number"),
]


@pytest.mark.parametrize("what, edit, message", BAD, ids=[b[0] for b in BAD])
def test_a_damaged_truth_is_one_line_naming_the_manifest_and_the_entry(recorded, what, edit, message):
    m = _with(recorded["manifest"], edit)
    with pytest.raises(GroundTruthError) as exc:
        true_rig_poses(m, "take/manifest.json")
    msg = str(exc.value)
    assert msg.startswith("take/manifest.json: metadata.ground_truth") and message in msg, msg
    assert "\n" not in msg and len(msg) < 300
    with pytest.raises(GroundTruthError):
        ground_truth_of(m, "take/manifest.json")


@pytest.mark.parametrize("name", ["../1", "01", "-1", "1.0", "x", "", "1" * 30])
def test_set_numbers_are_checked_as_names_are(recorded, name):
    def edit(gt):
        gt["T_world_rig"][name] = gt["T_world_rig"].pop("1")

    with pytest.raises(GroundTruthError) as exc:
        true_rig_poses(_with(recorded["manifest"], edit), "take/manifest.json")
    msg = str(exc.value)
    assert msg.startswith("take/manifest.json: ") and "set number" in msg and "\n" not in msg, msg


def test_too_many_poses_are_refused():
    eye = np.eye(4).tolist()
    m = {"metadata": {"ground_truth": {"synthetic_seed": 0, "motion": "loop", "scene": {"kind": "room"},
                                       "T_world_rig": {str(k): eye for k in range(100_001)}}}}
    with pytest.raises(GroundTruthError, match="more than 100000"):
        true_rig_poses(m)


def test_reprocess_of_a_session_with_a_damaged_truth_is_one_line(recorded, tmp_path):
    bad = tmp_path / "walk"
    shutil.copytree(recorded["path"], bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["metadata"]["ground_truth"]["T_world_rig"]["1"][0][0] = 0.5  # no longer a rotation
    (bad / "manifest.json").write_text(json.dumps(m, indent=2))
    p = subprocess.run([PANOCAL, "reprocess", str(bad), "-o", str(tmp_path / "out"), "--executor", "inline"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert p.returncode == 1, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("panocal: "), p.stderr
    assert "internal error" not in p.stderr and "Traceback" not in p.stderr
    assert f"{bad / 'manifest.json'}: metadata.ground_truth.T_world_rig['1']: the rotation" in lines[0]
    assert not (tmp_path / "out" / "walk" / "sets").exists()  # nothing computed


def test_the_truth_survives_a_lost_manifest(recorded, tmp_path):
    """The truth is in every segment's session description too: repair rebuilds it."""
    from panocal.session import repair_session

    lost = tmp_path / "walk"
    shutil.copytree(recorded["path"], lost)
    (lost / "manifest.json").unlink()
    repair_session(lost)
    poses = true_rig_poses(SessionReader(lost).manifest)
    assert sorted(poses) == [0, 1, 2]
    for k, T in poses.items():
        np.testing.assert_array_equal(T, recorded["world"].T_world_rig[k])
