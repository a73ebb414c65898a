"""The calibration wizard: coverage, steadiness and near duplicates; the synthetic person; the HTTP
API end to end (auto-capture until coverage suffices, calibrate, save); the rig step; the CLI."""

import math
import os
import signal
import subprocess
import sys
import urllib.error
import urllib.parse
import urllib.request

import cv2
import numpy as np
import pytest

from panocal.calibration.boards import Checkerboard
from panocal.calibration.detect import estimate_mirror_circle, rough_model
from panocal.io import Calibration, load_calibration
from panocal.rigs.layout import layout_from_toml
from panocal.synth.boards import board_points_px, random_board_poses
from panocal.synth.camera import default_camera
from panocal.synth.scene import SyntheticRig
from panocal.wizard import draw
from panocal.wizard.coverage import (AutoCaptureRules, CaptureCoverage, Criteria, PolarGrid, SteadyTracker,
                                     ViewCoverage, board_tilt, corner_distance, tilt_bin)
from panocal.wizard.server import WizardServer
from panocal.wizard.session import KeptView, WizardError, synthetic_session
from panocal.wizard.synthetic_board import SyntheticBoards, Walk, single_camera_rig
from panocal.testing import PAIR_LAYOUT as PAIR  # two cameras 0.5 m apart
from tests.wizard.wizard_client import serving, get as _get, post as _post, state as _state, wait as _wait

SIZE = 480
BOARD = Checkerboard(7, 5, 0.05)
FAST = Walk(hold=8, settle=2, move=0)  # the synthetic person, hurried


# =============================================================================================
# coverage, tilt, steadiness, near duplicates
# =============================================================================================
def _grid():
    return PolarGrid((239.5, 239.5), 30.0, 230.0, (SIZE, SIZE))


def _at(r, az_deg):
    a = np.radians(az_deg)
    return np.array([[239.5 + r * math.cos(a), 239.5 + r * math.sin(a)]])


def test_polar_cells_follow_radius_and_azimuth():
    g = _grid()
    q = np.concatenate([_at(60, 10)] * 2 + [_at(200, 100)] * 2 + [_at(120, 300)])  # the last: one corner only
    cells = g.cells(q)
    assert cells.shape == (3, 8) and cells.sum() == 2
    assert cells[0, 0] and cells[2, 2] and not cells[1, 6]
    assert g.reachable.all()
    assert "outer ring at the lower left of the image (azimuth 90-135 deg" in g.describe_cell(2, 2)


def test_coverage_adds_refuses_full_cells_and_says_what_is_missing():
    g = _grid()
    cov = CaptureCoverage(g, Criteria(min_views=4, min_sectors=4, min_ring_sectors=2, min_fraction=0.3,
                                      min_tilt_directions=2), AutoCaptureRules(cell_target=2))
    cells = np.zeros((3, 8), bool)
    cells[0, 0] = True
    v = ViewCoverage(cells, 5.0, 0.0, 0)
    assert "1 empty" in cov.adds(v)
    cov.views += [v, v]
    assert cov.adds(v) is None  # the cell has its two views and the tilt bin has one
    tilted = ViewCoverage(cells, 20.0, 90.0, tilt_bin(20.0, 90.0))
    assert "new tilt" in cov.adds(tilted) and "right edge away" in cov.adds(tilted)
    missing = " | ".join(cov.missing())
    for text in ("2 more view(s)", "azimuth sector", "outer ring", "cover 30 %", "tilted 15 deg"):
        assert text in missing, missing
    # the next place: an empty cell of the outer ring, nearest in azimuth to the last view
    assert cov.target_cell(last_azimuth_deg=100.0) == (2, 2)
    assert "outer ring" in cov.hint(100.0)
    # fill it: outer and inner rings all round, tilted two ways
    for j in range(8):
        c = np.zeros((3, 8), bool)
        c[:, j] = True
        cov.views.append(ViewCoverage(c, 25.0, 90.0 * (j % 2), tilt_bin(25.0, 90.0 * (j % 2))))
    assert cov.missing() == [] and cov.sufficient
    assert cov.hint().startswith("coverage suffices")


def test_corner_distance_allows_a_checkerboards_half_turn_only():
    q = np.random.default_rng(0).uniform(0, 400, (35, 2))
    ids = np.arange(35)
    assert corner_distance(q, ids, q + [3.0, 4.0], ids) == pytest.approx(5.0)
    assert corner_distance(q[::-1], ids, q, ids, n_corners=35) == pytest.approx(0.0)
    assert corner_distance(q[::-1], ids, q, ids) > 50  # ChArUco ids are unique: no turn
    assert corner_distance(q[:3], ids[:3], q[:3], ids[:3]) == math.inf  # too few shared corners


def test_steady_needs_consecutive_still_frames():
    t = SteadyTracker(3, 1.5, n_corners=35)
    q, ids = np.random.default_rng(1).uniform(0, 400, (35, 2)), np.arange(35)
    assert [t.update(q + 0.2 * k, ids) for k in range(4)] == [False, False, True, True]
    assert t.motion_px == pytest.approx(0.2 * math.sqrt(2))
    assert t.update(q + 9.0, ids) is False and t.count == 1  # moved: start again
    assert t.update(None, None) is False and t.count == 0  # lost


def test_board_tilt_matches_the_pose_and_survives_a_rough_model():
    cam = default_camera(SIZE, SIZE)
    T = random_board_poses(cam, BOARD, 12, rng=np.random.default_rng(3), distance=(0.3, 0.8), image_size=(SIZE, SIZE))
    q = board_points_px(cam, BOARD.object_points(), T, SIZE, SIZE)
    R, t = T[:, :3, :3], T[:, :3, 3]
    c = np.einsum("nij,j->ni", R, BOARD.centre()) + t
    true = np.degrees(np.arccos(np.abs(np.sum(R[:, :, 2] * c, axis=1)) / np.linalg.norm(c, axis=1)))
    ids = np.arange(q.shape[1])
    got = np.array([board_tilt(cam, BOARD, qi, ids)[0] for qi in q])
    np.testing.assert_allclose(got, true, atol=0.05)
    # the wizard measures tilt through a rough model (from the mirror circle) before calibrating
    from panocal.synth.boards import render_board_view

    img = render_board_view(cam, BOARD, T[0], SIZE, SIZE, rng=np.random.default_rng(4), supersample=1).image
    rough = rough_model(estimate_mirror_circle(img), (SIZE, SIZE))
    got_rough = np.array([board_tilt(rough, BOARD, qi, ids)[0] for qi in q])
    assert np.max(np.abs(got_rough - true)) < 8.0


# =============================================================================================
# the synthetic person and the pictures
# =============================================================================================
def test_synthetic_person_holds_moves_settles_and_revisits():
    walk = Walk(hold=4, settle=2, move=1, revisit_every=3)
    boards = SyntheticBoards(single_camera_rig(default_camera(SIZE, SIZE)), BOARD, size=(SIZE, SIZE), n_poses=9,
                             walk=walk, seed=2)
    kinds = [boards.state(k)[0] for k in range(7)]
    assert kinds == ["move", "settle", "settle", "hold", "hold", "hold", "hold"]
    assert boards.state(1)[2] != (0, 0) and boards.state(3)[2] == (0, 0)
    order = boards.order["cam"]
    assert len(order) == 9 + 3 and len(set(order)) == 9  # every third place, an earlier one again
    a, b = boards.frame("cam", 3).astype(int), boards.frame("cam", 4).astype(int)
    assert 0 < np.abs(a - b).mean() < 3  # a hold: the same image, fresh noise
    assert boards.frame("cam", 0).shape == (SIZE, SIZE) and boards.frame("cam", 0).dtype == np.uint8


def test_synthetic_rig_shows_one_board_to_every_camera():
    layout = layout_from_toml(PAIR)
    rig = SyntheticRig.from_layout(layout, default_camera(SIZE, SIZE))
    boards = SyntheticBoards(rig, BOARD, size=(SIZE, SIZE), n_poses=4, n_shared=6, seed=1)
    shared = [p for p in boards.order["a"] if p >= 8]
    assert shared and all(p in boards.order["b"] for p in shared if p in boards.order["a"])
    p = shared[0]
    for n in ("a", "b"):  # the same rig-frame pose, seen from each camera's mirror frame
        T = boards.T_mirror_board(n, p)
        np.testing.assert_allclose(rig.T_rig_cam[rig.index(n)] @ T, boards.poses[p])


def test_live_view_and_coverage_plot_use_the_overlay_colours():
    img = np.full((SIZE, SIZE), 90, np.uint8)
    q = np.stack([np.linspace(100, 300, 35), np.full(35, 200.0)], -1)
    g = _grid()
    live = draw.live_view(img, corners_px=q, steady=True, grid=g, target=(2, 3), label="cam: steady")
    assert live.shape == (SIZE, SIZE, 3)
    assert (np.all(live == draw.STEADY, axis=-1)).sum() > 200
    assert (np.all(live == draw.TARGET, axis=-1)).sum() > 50
    moving = draw.live_view(img, corners_px=q, steady=False)
    assert (np.all(moving == draw.MOVING, axis=-1)).sum() > 200 and not np.all(moving == draw.STEADY, -1).any()
    cov = CaptureCoverage(g)
    cells = np.zeros((3, 8), bool)
    cells[0, :4] = True
    cov.views += [ViewCoverage(cells), ViewCoverage(cells), ViewCoverage(~cells)]
    plot = draw.coverage_plot(cov, target=(2, 0))
    assert (np.all(plot == draw.FULL, axis=-1)).sum() > 1000 and (np.all(plot == draw.FILLED, -1)).sum() > 1000
    assert cv2.imdecode(np.frombuffer(draw.encode(plot), np.uint8), cv2.IMREAD_COLOR).shape == plot.shape


# =============================================================================================
# the HTTP API end to end
# =============================================================================================










@pytest.fixture
def wizard(tmp_path):
    session = synthetic_session(tmp_path / "out", size=SIZE, fps=20, walk=FAST, seed=0)
    with serving(session) as server:
        yield session, server, server.page_url


def test_api_auto_capture_calibrate_save(wizard, tmp_path):
    session, server, url = wizard
    assert server.server_address[0] == "127.0.0.1" and url.startswith("http://127.0.0.1:")
    status, ctype, page = _get(url, "/")
    assert status == 200 and ctype.startswith("text/html") and b'id="live"' in page
    assert _get(url, "/static/wizard.js")[0] == 200
    # refused actions answer 409 with one line
    code, j = _post(url, "/api/calibrate")
    assert code == 409 and not j["ok"] and "coverage does not suffice" in j["error"] and "\n" not in j["error"]
    assert _post(url, "/api/save")[0] == 409
    assert _post(url, "/api/nothing")[0] == 404
    assert _post(url, "/api/auto", raw=b"{not json")[0] == 400
    with pytest.raises(urllib.error.HTTPError) as e:
        _get(url, "/report/cam/../../etc/passwd")
    assert e.value.code == 404

    code, j = _post(url, "/api/auto", {"on": True})
    assert code == 200 and j["ok"] and _state(url)["auto"]
    s = _wait(url, lambda s: s["cameras"][0]["n_views"] >= 2, 30, "two kept views")
    status, ctype, jpg = _get(url, "/api/live.jpg")
    assert status == 200 and ctype == "image/jpeg" and jpg[:2] == b"\xff\xd8"
    assert cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR).shape == (SIZE, SIZE, 3)
    status, ctype, png = _get(url, "/api/coverage.png")
    assert status == 200 and ctype == "image/png" and png[:4] == b"\x89PNG"
    # delete last, then auto-capture goes on
    assert _post(url, "/api/auto", {"on": False})[0] == 200
    n = _state(url)["cameras"][0]["n_views"]
    code, j = _post(url, "/api/delete")
    assert code == 200 and "deleted view" in j["message"] and _state(url)["cameras"][0]["n_views"] == n - 1
    assert _post(url, "/api/auto", {"on": True})[0] == 200
    out = tmp_path / "out"
    _wait(url, lambda s: s["can_calibrate"], 60, "enough coverage")
    assert _post(url, "/api/auto", {"on": False})[0] == 200
    cam = _state(url)["cameras"][0]
    assert cam["coverage"]["sufficient"] and cam["coverage"]["missing"] == [] and cam["n_views"] >= 12
    assert len(list((out / "views" / "cam").glob("*.png"))) == cam["n_views"]
    # no two kept views are near duplicates
    views = session.cameras["cam"].views
    dup = session.rules.duplicate_threshold_px((SIZE, SIZE))
    for i, a in enumerate(views):
        for b in views[:i]:
            assert corner_distance(a.corners_px, a.ids, b.corners_px, b.ids, n_corners=35) > dup

    code, j = _post(url, "/api/calibrate")
    assert code == 200, j
    s = _wait(url, lambda s: s["job"] is None, 60, "the calibration")
    assert s["error"] == "" and not s["auto"]
    res = s["cameras"][0]["result"]
    assert res["ok"] and res["rms_px"] < 0.3, res["message"]
    truth = session.synthetic.truth("cam")
    xi, _ = truth.to_unified()
    want = {"f": truth.f, "cx": truth.cx, "cy": truth.cy, "b_over_a": truth.b / truth.a, "xi": xi, "a": truth.a}
    params = {p["name"]: p for p in res["params"]}
    for name, value in want.items():
        p = params[name]
        assert p["sigma"] is not None and p["sigma"] > 0, p
        assert abs(p["value"] - value) < 4 * p["sigma"] + 1e-9 * abs(value), (name, p, value)
    assert len(res["plots"]) == 3
    for plot in res["plots"]:
        assert _get(url, plot)[1] == "image/png"
    assert _get(url, res["report"])[0] == 200

    code, j = _post(url, "/api/save")
    assert code == 200 and j["ok"]
    path = out / "cam.json"
    cal = load_calibration(path)
    assert cal.camera_name == "cam" and cal.image_size == (SIZE, SIZE)
    assert abs(cal.model.f - truth.f) < 4 * cal.sigma["f"] and cal.model.b == pytest.approx(truth.b)
    assert _state(url)["cameras"][0]["saved"] == str(path)


def test_rig_step_through_the_api(tmp_path):
    """The rig calibration and check from kept moments of a two-camera rig (views put in directly,
    the cameras' calibrations being their true models)."""
    layout = layout_from_toml(PAIR)
    session = synthetic_session(tmp_path / "rig", layout=layout, size=SIZE, fps=10, walk=FAST, seed=3)
    boards = session.synthetic
    assert _post_free(session) is None
    shared = [p for p in boards.order["a"] if p in boards.order["b"]][:10]
    assert len(shared) >= 6
    for k, p in enumerate(shared):
        images = {n: boards.image(n, p) for n in ("a", "b")}
        session.cameras["a"].views.append(KeptView(k, images["a"], np.zeros((0, 2)), np.zeros(0, int),
                                                   ViewCoverage(np.zeros((3, 8), bool)), images))
    for n in ("a", "b"):
        session.cameras[n].calibration = Calibration(boards.truth(n), camera_name=n, image_size=(SIZE, SIZE))
    server = WizardServer(session, "127.0.0.1", 0).start()
    try:
        url = server.page_url
        assert _state(url)["can_calibrate_rig"]
        code, j = _post(url, "/api/rig")
        assert code == 200, j
        s = _wait(url, lambda s: s["job"] is None, 60, "the rig calibration")
        assert s["error"] == "", s["error"]
        rig = s["rig"]
        assert rig["ok"] and rig["shared_sets"] >= 6 and {c["camera"] for c in rig["cameras"]} == {"a", "b"}
        assert rig["check"]["ok"] and [r["status"] for r in rig["check"]["rows"]] == ["ok", "ok"]
        for n in ("a", "b"):
            cal = load_calibration(tmp_path / "rig" / "rig" / f"{n}.json")
            i = layout.index(n)
            assert 1e3 * np.linalg.norm(cal.T_rig_cam[:3, 3] - layout.centres[i]) < 2.0
        assert (tmp_path / "rig" / "rig" / "check").is_dir()
        code, j = _post(url, "/api/camera", {"name": "zz"})
        assert code == 409 and "no camera 'zz'" in j["error"]
        code, j = _post(url, "/api/camera", {"name": "b"})
        assert code == 200 and _state(url)["active"] == "b"
    finally:
        server.stop()
        session.close()


def _post_free(session):
    """Actions that need a started session fail with a WizardError, not a crash."""
    with pytest.raises(WizardError, match="no board in view"):
        session.capture_now()
    with pytest.raises(WizardError, match="no view to delete"):
        session.delete_last()
    return None


def test_cli_serves_the_synthetic_wizard_out_of_the_box(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "panocal.cli", "wizard", "--port", "0", "-o", str(tmp_path / "w")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            env={**os.environ, "COLUMNS": "200"})
    try:
        line = proc.stdout.readline()
        assert "panocal wizard: open http://127.0.0.1:" in line, line + proc.stderr.read()
        url = line.split("open ")[1].split()[0]
        s = _wait(url, lambda s: s["detection"]["sequence"] is not None, 30, "the first frame")
        assert s["mode"] == "single" and s["synthetic"] and s["cameras"][0]["name"] == "cam"
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "stopped" in out


@pytest.mark.slow
def test_full_rig_flow_through_the_api(tmp_path):
    """Both cameras of a pair calibrated in turn through the API, then the rig steps run by themselves."""
    session = synthetic_session(tmp_path / "rig", layout=layout_from_toml(PAIR), size=SIZE, fps=20, walk=FAST, seed=0,
                                criteria=Criteria(min_views=10))
    server = WizardServer(session, "127.0.0.1", 0)
    session.start()
    server.start()
    url = server.page_url
    try:
        for n in ("a", "b"):
            assert _state(url)["active"] == n
            assert _post(url, "/api/auto", {"on": True})[0] == 200
            _wait(url, lambda s: s["can_calibrate"], 120, f"coverage of {n}")
            assert _post(url, "/api/calibrate")[0] == 200
            s = _wait(url, lambda s: s["can_save"], 60, f"the calibration of {n}")
            assert _post(url, "/api/save")[0] == 200
        s = _wait(url, lambda s: s["rig"] is not None and s["job"] is None, 120, "the rig steps")
        assert s["rig"]["ok"] and s["rig"]["check"]["ok"], s["rig"]
    finally:
        server.stop()
        session.close()
