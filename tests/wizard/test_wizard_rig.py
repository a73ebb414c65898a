"""The wizard's rig mode (issue 14, item 11), step by step through the session and the HTTP API:
auto-capture goes on for the next camera after a save, the text under the live view is the live
view's camera and frame, any kept view can be deleted, exposure / gain / focus can be set, the rig's
calibration files (with their rig pose) are what the wizard lists at exit and what ``rig check``
passes, and the rig has a plot. The page itself (800 px wide, the view list, plot sizes, the whole
rig flow in Chromium) is tested in ``tests/test_pages.py``."""

import io
import subprocess
import sys
import time
import types
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from panocal.io import Calibration, load_calibration
from panocal.rigs.layout import layout_from_toml
from panocal.terminal import Console
from panocal.wizard.coverage import ViewCoverage
from panocal.wizard.server import WizardServer
from panocal.wizard.session import KeptView, WizardError, synthetic_session
from panocal.wizard.synthetic_board import Walk
from panocal.testing import PAIR_LAYOUT as PAIR  # two cameras 0.5 m apart
from tests.wizard.wizard_client import serving, get as _get, post as _post, state as _state, wait as _wait

SIZE = 480
FAST = Walk(hold=8, settle=2, move=0)












def _fake_set(boards, pose, k):
    """A capture set of every camera's image of board pose ``pose`` (sequence ``k``)."""
    frames = {n: types.SimpleNamespace(image=boards.image(n, pose), sequence=k) for n in boards.names}
    return types.SimpleNamespace(frames=frames, index=k)


class _FakeResult:
    """A successful calibration result standing in for a real fit (the camera's true model)."""

    ok = True
    message = "calibrated (stand-in)"
    rms_px = 0.1
    used_views = views = ()
    scale = "absolute"
    model = None

    def __init__(self, model, size):
        self._model, self._size = model, size

    def to_calibration(self, camera_name, metadata=None):
        return Calibration(self._model, camera_name=camera_name, image_size=self._size)


# =============================================================================================
# auto-capture after a save
# =============================================================================================
def test_auto_capture_goes_on_for_the_next_camera_after_a_save(tmp_path, monkeypatch):
    """--auto, camera a calibrated (which pauses auto-capture) and saved: camera b is active with
    auto-capture on (it stayed off, and b kept 0 views)."""
    session = synthetic_session(tmp_path / "w", layout=layout_from_toml(PAIR), size=SIZE, walk=FAST)
    boards = session.synthetic
    session.set_auto(True)
    st = session.cameras["a"]
    st.coverage = types.SimpleNamespace(sufficient=True, missing=lambda: [])

    def fake_job(cam, images, progress):
        cam.result = _FakeResult(boards.truth(cam.name), (SIZE, SIZE))
        return "ok"

    monkeypatch.setattr(session, "_calibrate_job", fake_job)
    session.calibrate()
    assert not session.auto                        # calibrating pauses it ...
    for _ in range(100):
        if session.job is None:
            break
        time.sleep(0.02)
    msg = session.save()
    assert session.active == "b" and session.auto, msg   # ... and the next camera resumes it
    assert "auto-capture on" in msg
    # stopped by the operator: stays off for the next camera
    session.set_auto(False)
    assert not session.auto


# =============================================================================================
# the text under the live view is about the live view
# =============================================================================================
def test_detection_text_is_the_active_cameras_latest_frame(tmp_path):
    """After switching to camera b, the state never reports camera a's "board found ... steady"
    under b's live view: the detection shown is b's own, of the frame b's live view shows."""
    session = synthetic_session(tmp_path / "w", layout=layout_from_toml(PAIR), size=SIZE, walk=FAST, seed=3)
    boards = session.synthetic
    pose = [p for p in boards.order["a"] if p in boards.order["b"]][0]
    for k in range(4):   # a sees the board, steady
        session._process(_fake_set(boards, pose, k))
    d = session.status()["detection"]
    assert d["camera"] == "a" and d["found"] and d["steady"]
    session.select_camera("b")
    d = session.status()["detection"]
    assert d["camera"] == "b" and not d["found"] and d["sequence"] is None, d   # nothing of b's yet
    assert session.live_jpeg("b") is None
    session._process(_fake_set(boards, pose, 10))
    d = session.status()["detection"]
    assert d["camera"] == "b" and d["sequence"] == 10 and d["found"] and not d["steady"]
    assert session.live_jpeg("b") is not None


# =============================================================================================
# the HTTP API of a running single-camera wizard: delete a chosen view, camera controls
# =============================================================================================
@pytest.fixture
def wizard(tmp_path):
    session = synthetic_session(tmp_path / "out", size=SIZE, fps=20, walk=FAST, seed=0)
    with serving(session) as server:
        yield session, server.page_url


def test_delete_a_chosen_view_and_set_the_camera_controls(wizard, tmp_path):
    session, url = wizard
    out = tmp_path / "out"
    # keep three views, delete the middle one by its number
    assert _post(url, "/api/auto", {"on": True})[0] == 200
    _wait(url, lambda s: s["cameras"][0]["n_views"] >= 3, 60, "three kept views")
    assert _post(url, "/api/auto", {"on": False})[0] == 200
    time.sleep(0.3)
    cam = _state(url)["cameras"][0]
    numbers = [v["number"] for v in cam["views"]]
    assert len(numbers) == cam["n_views"] >= 3
    gone = numbers[1]
    assert (out / "views" / "cam" / f"{gone:03d}.png").is_file()
    code, j = _post(url, "/api/delete", {"number": gone})
    assert code == 200 and f"deleted view {gone}" in j["message"], j
    cam = _state(url)["cameras"][0]
    assert [v["number"] for v in cam["views"]] == [n for n in numbers if n != gone]
    assert cam["n_views"] == len(numbers) - 1
    assert not (out / "views" / "cam" / f"{gone:03d}.png").exists()
    assert (out / "views" / "cam" / f"{numbers[0]:03d}.png").is_file()
    st = session.cameras["cam"]
    assert len(st.coverage.views) == len(st.views)
    assert [v.coverage for v in st.views] == st.coverage.views      # the coverage went with its view
    code, j = _post(url, "/api/delete", {"number": gone})
    assert code == 409 and f"no view {gone}" in j["error"]
    assert _post(url, "/api/delete", {"number": "x"})[0] == 400
    code, j = _post(url, "/api/delete")                    # no number: the last one, as before
    assert code == 200 and f"deleted view {numbers[-1]}" in j["message"]

    # controls: set, read back in the state, refused out of range with one line, typed
    code, j = _post(url, "/api/controls", {"exposure_us": 8000, "gain": 200, "focus": 120})
    assert code == 200 and j["ok"], j
    assert _state(url)["cameras"][0]["controls"] == {"exposure_us": 8000, "gain": 200.0, "focus": 120}
    drv = session.drivers["cam"]
    assert drv.settings.exposure_us == 8000 and drv.settings.gain == 200 and drv.settings.focus == 120
    code, j = _post(url, "/api/controls", {"focus": 999})
    assert code == 409 and "focus 999" in j["error"] and "\n" not in j["error"]
    assert drv.settings.focus == 120                         # the refused value changed nothing
    assert _post(url, "/api/controls", {"gain": True})[0] == 400
    assert _post(url, "/api/controls", {"gain": "1e999"})[0] == 400
    code, j = _post(url, "/api/controls", {"camera": "zz", "gain": 100})
    assert code == 409 and "no camera 'zz'" in j["error"]
    code, j = _post(url, "/api/controls", {"exposure_us": 5000, "gain": 100})
    assert code == 200


# =============================================================================================
# the rig's files: listed at exit, accepted by rig check, plotted
# =============================================================================================
def _rig_session(tmp_path):
    """A pair with kept moments put in directly and true calibrations, its rig step run."""
    layout = layout_from_toml(PAIR)
    session = synthetic_session(tmp_path / "rig", layout=layout, size=SIZE, fps=10, walk=FAST, seed=3)
    boards = session.synthetic
    shared = [p for p in boards.order["a"] if p in boards.order["b"]][:8]
    for k, p in enumerate(shared):
        images = {n: boards.image(n, p) for n in ("a", "b")}
        session.cameras["a"].views.append(KeptView(k, images["a"], np.zeros((0, 2)), np.zeros(0, int),
                                                   ViewCoverage(np.zeros((3, 8), bool)), images))
    for n in ("a", "b"):
        cal = Calibration(boards.truth(n), camera_name=n, image_size=(SIZE, SIZE))
        session.cameras[n].calibration = cal
        session.cameras[n].saved = tmp_path / "rig" / f"{n}.json"
    return session


def test_exit_lists_the_rig_files_that_rig_check_accepts_and_the_rig_has_a_plot(tmp_path):
    session = _rig_session(tmp_path)
    server = WizardServer(session, "127.0.0.1", 0).start()
    try:
        url = server.page_url
        assert _post(url, "/api/rig")[0] == 200
        s = _wait(url, lambda s: s["job"] is None, 60, "the rig calibration")
        assert s["error"] == "" and s["rig"]["ok"], s
        rig_dir = tmp_path / "rig" / "rig"
        want = [str(rig_dir / "a.json"), str(rig_dir / "b.json")]
        assert s["rig"]["files"] == want
        # the plot of the rig, served to the page
        status, ctype, png = _get(url, s["rig"]["plot"])
        assert status == 200 and ctype == "image/png" and png[:4] == b"\x89PNG"
        assert _get(url, s["rig"]["report"])[1].startswith("text/html")
        with pytest.raises(urllib.error.HTTPError) as e:
            _get(url, "/rig/../a.json")
        assert e.value.code == 404
    finally:
        server.stop()
        session.close()
    # what the wizard prints at exit: the rig's files, not a.json / b.json
    from panocal.cli.wizard import print_outputs

    buf = io.StringIO()
    print_outputs(Console(file=buf, width=400), session, str(tmp_path / "pair.toml"))
    text = buf.getvalue()
    assert "rig calibration (pair): " + ", ".join(want) in text, text
    assert f"{tmp_path / 'rig' / 'a.json'}," not in text
    for f in want:
        assert load_calibration(f).T_rig_cam is not None
    # and rig check, run as the user would, passes on them
    (tmp_path / "pair.toml").write_text(PAIR)
    exe = str(Path(sys.executable).parent / "panocal")
    r = subprocess.run([exe, "rig", "check", "--rig", str(tmp_path / "pair.toml"), "--calib", *want],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "rig calibrate" not in r.stdout + r.stderr and "Traceback" not in r.stderr


def test_rig_controls_name_the_camera(tmp_path):
    """Controls for a rig's other camera go to that camera's driver only."""
    session = synthetic_session(tmp_path / "w", layout=layout_from_toml(PAIR), size=SIZE, walk=FAST)
    with session:
        session.set_controls("b", exposure_us=4000)
        assert session.drivers["b"].settings.exposure_us == 4000
        assert session.drivers["a"].settings.exposure_us is None
        cams = {c["name"]: c for c in session.status()["cameras"]}
        assert cams["b"]["controls"]["exposure_us"] == 4000 and cams["a"]["controls"]["exposure_us"] is None
        with pytest.raises(WizardError, match="no control given"):
            session.set_controls("a")


def test_no_frames_error_goes_when_frames_come_again(tmp_path):
    """A slow start (or a loaded machine) shows "no frames ... for 5 s"; once frames come, the line
    goes (it stayed on the page for good, over a working live view)."""
    session = synthetic_session(tmp_path / "w", size=SIZE, fps=20, walk=FAST)
    with session:
        with session._lock:
            session.error = "no frames from the camera(s) for 6 s"
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and session.status()["error"]:
            time.sleep(0.1)
        assert session.status()["error"] == ""
        # any other error stays until an action succeeds
        with session._lock:
            session.error = "cam: something else"
        time.sleep(1.0)
        assert session.status()["error"] == "cam: something else"
