"""``panocal map SESSION -o OUT`` as users meet it: a subprocess on a recorded synthetic walk, its
outputs checked against the walk's recorded truth, and bad input as one line."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from panocal.reconstruct.map_output import read_tum
from panocal.reprocess.jobs import MAP_POINTS, set_dir
from panocal.reprocess.synthetic import synthetic_session
from panocal.session.truth import true_rig_poses

PANOCAL = str(Path(sys.executable).parent / "panocal")


def _panocal(*args, cwd):
    return subprocess.run([PANOCAL, *map(str, args)], cwd=cwd, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    """A 6-set walk through the room (256 px), mapped by the installed command from a fresh folder."""
    root = tmp_path_factory.mktemp("map-cli")
    session = synthetic_session(root / "walk", motion="loop", sets=6, size=256, supersample=1)
    p = _panocal("map", session, "-o", root / "out", "--executor", "inline", cwd=root)
    return root, session, p


def test_map_writes_the_path_and_points_of_the_walk_within_its_truth(mapped):
    root, session, p = mapped
    assert p.returncode == 0, p.stderr
    folder = root / "out" / "walk" / "map"
    assert f"map: {folder}" in p.stdout and "against the truth" in p.stdout
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["registered"] == summary["sets"] == 6
    assert summary["truth"]["ate_rel"] < 0.002 and summary["truth"]["scale_error"] < 0.005
    times, T = read_tum(folder / "trajectory.tum")
    assert len(T) == 6 and np.all(np.diff(times) > 0)
    # the trajectory file is the truth, up to the map's frame (the first set's rig frame)
    manifest = json.loads((Path(session) / "manifest.json").read_text())
    truth = true_rig_poses(manifest)
    T_true = np.array([truth[k] for k in sorted(truth)])
    rel = np.linalg.inv(T_true[0]) @ T_true
    assert np.max(np.linalg.norm(T[:, :3, 3] - rel[:, :3, 3], axis=1)) < 0.02
    for name in ("map.ply", "report.html", "trajectory.png", "colmap/images.bin"):
        assert (folder / name).is_file(), name


def test_a_damaged_set_file_is_one_line_and_a_rerun_keeps_the_sets(mapped):
    root, session, p = mapped
    assert p.returncode == 0, p.stderr
    target = set_dir(root / "out" / "walk", 2) / MAP_POINTS
    target.write_bytes(target.read_bytes()[:100])
    q = _panocal("map", session, "-o", root / "out", "--executor", "inline", "--no-verify", cwd=root)
    # the set's checksum no longer matches its done.json: that set alone is recomputed, the map made again
    assert q.returncode == 0, q.stderr
    assert "1 processed, 5 already done" in q.stdout and "map of 6 of 6 sets" in q.stdout


def test_a_session_of_one_set_cannot_be_mapped(tmp_path):
    session = synthetic_session(tmp_path / "one", sets=1, size=256)
    p = _panocal("map", session, "-o", tmp_path / "out", "--executor", "inline", cwd=tmp_path)
    assert p.returncode == 1
    lines = [ln for ln in p.stderr.splitlines() if ln.strip() and not ln.startswith(("sets", "load"))]
    assert any("a map needs two or more" in ln for ln in lines + p.stdout.splitlines()), (p.stdout, p.stderr)
    assert "Traceback" not in p.stderr and "internal error" not in p.stderr


def test_bad_mapping_options_are_one_line(tmp_path):
    p = _panocal("map", tmp_path, "-o", tmp_path / "out", "--loop-radius", "-1", cwd=tmp_path)
    assert p.returncode == 1 and p.stderr.strip().startswith("panocal: --loop-radius")
    assert len(p.stderr.strip().splitlines()) == 1


def test_refine_rig_holds_the_rig_to_its_calibrations_sigmas(mapped, tmp_path):
    """``--refine-rig`` with calibrations that carry the rig calibration's 1-sigmas: the rig's cameras
    stay within 3 sigma of their (here exact) calibration and the path within its truth; without
    1-sigmas it is one line naming the missing 1-sigmas."""
    root, session, p = mapped
    assert p.returncode == 0, p.stderr
    calibs = []
    for f in sorted((Path(session) / "calib").glob("*.json")):
        d = json.loads(f.read_text())
        d["rig"].update(sigma_rotation_deg=[0.02, 0.02, 0.02], sigma_position_mm=[1.0, 1.0, 1.0])
        calibs.append(tmp_path / f.name)
        calibs[-1].write_text(json.dumps(d))
    q = _panocal("map", "--calib", *calibs, session, "-o", tmp_path / "out", "--executor", "inline", "--refine-rig",
                 cwd=tmp_path)
    assert q.returncode == 0, q.stderr
    summary = json.loads((tmp_path / "out" / "walk" / "map" / "summary.json").read_text())
    rig = summary["stats"]["rig"]
    assert rig["refined"] and rig["reference"] == "a" and set(rig["cameras"]) == {"b", "c", "d"}
    assert all(c["largest_in_sigmas"] < 3 for c in rig["cameras"].values()), rig
    assert summary["options"]["refine_rig"] is True
    assert summary["truth"]["ate_rel"] < 0.002 and summary["truth"]["scale_error"] < 0.005
    r = _panocal("map", session, "-o", root / "out", "--executor", "inline", "--refine-rig", cwd=root)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "refining the rig" in ln]
    assert len(lines) == 1 and "nothing holds the map's scale" in lines[0], r.stderr


@pytest.mark.parametrize("flag, value", [("--detect-scale", "1.5"), ("--links", "0")])
def test_bad_feature_and_link_options_are_one_line_before_any_work(tmp_path, flag, value):
    p = _panocal("map", tmp_path, "-o", tmp_path / "out", flag, value, cwd=tmp_path)
    assert p.returncode == 1 and p.stderr.strip().startswith(f"panocal: {flag}")
    assert len(p.stderr.strip().splitlines()) == 1 and not (tmp_path / "out").exists()
