"""A recorded session is an input of reconstruct, calibrate and unwarp, as is an exported session
(issue 14 item 3): no "found none", no "image is corrupt" for a segment file."""

import json

import cv2
import numpy as np
import pytest

from panocal.testing import assert_one_line, run_panocal

SIZE = 256
BOARD = "checkerboard:9x6:0.06"


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    """A 2-set synthetic session of the vertical-square rig (rig.toml and calib/*.json in it) and its export."""
    from panocal.session import export_session
    from panocal.reprocess.synthetic import synthetic_session

    root = tmp_path_factory.mktemp("take")
    session = synthetic_session(root / "take", sets=2, size=SIZE, seed=0)
    export_session(session, root / "exported")
    return root, session, root / "exported"


def _summary(out):
    return json.loads((out / "summary.json").read_text())


def test_reconstruct_reads_one_set_of_a_session_and_of_its_export_alike(take):
    root, session, exported = take
    res = run_panocal(root, "reconstruct", "--session", session, "--set", "1", "-o", root / "from_session",
                      timeout=300)
    assert res.returncode == 0, res.stderr
    s = _summary(root / "from_session")
    assert s["points"] > 0 and s["cameras"] == ["a", "b", "c", "d"] and s["input"].startswith("set 1 of ")
    # the export's <camera>/<set>.png layout with --set N: the same images, the same cloud
    calibs = sorted(str(p) for p in (session / "calib").glob("*.json"))
    res = run_panocal(root, "reconstruct", "--rig", session / "rig.toml", "--calib", *calibs, exported, "--set", "1",
                      "-o", root / "from_export", timeout=300)
    assert res.returncode == 0, res.stderr
    e = _summary(root / "from_export")
    assert e["points"] == s["points"] and e["by_views"] == s["by_views"]
    assert (root / "from_export" / "panoramas" / "a.png").is_file()


def test_reconstruct_of_a_session_of_several_sets_asks_for_one(take, tmp_path):
    root, session, exported = take
    assert_one_line(run_panocal(tmp_path, "reconstruct", session, "-o", tmp_path / "o"),
                    "holds 2 sets (0-1); choose one with --set N")
    assert_one_line(run_panocal(tmp_path, "reconstruct", "--session", session, "--set", "7", "-o", tmp_path / "o"),
                    "--set 7:", "has no set 7 (it holds 0-1)")
    calibs = sorted(str(p) for p in (session / "calib").glob("*.json"))
    assert_one_line(run_panocal(tmp_path, "reconstruct", "--rig", "vertical-square", "--calib", *calibs, exported,
                                "-o", tmp_path / "o"), "an exported session of 2 sets (0-1); choose one with --set N")
    seg = session / "segments" / "000000.mcap"
    assert_one_line(run_panocal(tmp_path, "reconstruct", "--rig", "vertical-square", "--calib", *calibs, seg,
                                "-o", tmp_path / "o"), f"{seg}: is a session segment", f"the session folder {session}")
    assert not (tmp_path / "o").exists()


def test_unwarp_reads_every_set_of_a_session_camera_like_its_exported_files(take, tmp_path):
    root, session, exported = take
    calib = session / "calib" / "b.json"
    res = run_panocal(tmp_path, "unwarp", "--calib", calib, session, "-o", tmp_path / "s")
    assert res.returncode == 0, res.stderr
    res = run_panocal(tmp_path, "unwarp", "--calib", calib, exported / "b", "-o", tmp_path / "e")
    assert res.returncode == 0, res.stderr
    for k in (0, 1):  # the calibration's camera (b), every set, pixel for pixel as from the exported PNGs
        a = cv2.imread(str(tmp_path / "s" / "b" / f"{k:06d}_equirect.png"), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(tmp_path / "e" / f"{k:06d}_equirect.png"), cv2.IMREAD_UNCHANGED)
        assert a is not None and b is not None and np.array_equal(a, b)
    seg = session / "segments" / "000000.mcap"
    assert_one_line(run_panocal(tmp_path, "unwarp", "--calib", calib, seg, "-o", tmp_path / "x"),
                    "is a session segment, not an image", f"the session folder {session}")


@pytest.fixture(scope="module")
def board_take(tmp_path_factory):
    """A session of two cameras: a sees a board in 10 sets, b sees nothing."""
    from panocal.calibration.boards import Checkerboard
    from panocal.session import CaptureSet, Frame, SessionWriter
    from panocal.synth.boards import render_board_set
    from panocal.synth.camera import default_camera

    size = 640
    cam = default_camera(size, size)
    views = render_board_set(cam, Checkerboard(9, 6, 0.06), 10, rng=np.random.default_rng(21), width=size,
                             height=size, distance=(0.3, 0.8), supersample=2)
    root = tmp_path_factory.mktemp("boards")
    with SessionWriter(root / "boards", cameras=["a", "b"]) as w:
        for i, v in enumerate(views):
            t = 1_000_000 * (i + 1)
            w.write_set(CaptureSet(index=i, cameras=("a", "b"), timestamp_ns=t, frames={
                "a": Frame(image=np.ascontiguousarray(v.image), camera="a", timestamp_ns=t, sequence=i),
                "b": Frame(image=np.zeros_like(v.image), camera="b", timestamp_ns=t, sequence=i)}))
    return root, root / "boards", cam


def test_calibrate_reads_every_set_of_the_chosen_camera(board_take, tmp_path):
    root, session, cam = board_take
    res = run_panocal(tmp_path, "calibrate", "--board", BOARD, session, "--camera", "a", "-o", tmp_path / "a.json",
                      timeout=300)
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "a.json").read_text())
    assert doc["camera_name"] == "a"  # the session's camera names the calibration
    files = [v["file"] for v in doc["views"]]
    assert files == [f"boards/set {i}/a" for i in range(10)], files
    from panocal.io import load_calibration

    model = load_calibration(tmp_path / "a.json").model
    assert abs(model.f / cam.f - 1) < 0.02


def test_calibrate_of_a_session_names_what_is_missing(board_take, tmp_path):
    root, session, _ = board_take
    assert_one_line(run_panocal(tmp_path, "calibrate", "--board", BOARD, session, "-o", tmp_path / "c.json"),
                    "a session of cameras a, b; choose one with --camera NAME")
    assert_one_line(run_panocal(tmp_path, "calibrate", "--board", BOARD, session, "--camera", "z", "-o",
                                tmp_path / "c.json"), "--camera z: not a camera of", "(it has a, b)")
    seg = session / "segments" / "000000.mcap"
    assert_one_line(run_panocal(tmp_path, "calibrate", "--board", BOARD, seg, "-o", tmp_path / "c.json"),
                    f"{seg}: is a session segment, not an image: pass the session folder {session} with --camera NAME")
    assert not (tmp_path / "c.json").exists()
