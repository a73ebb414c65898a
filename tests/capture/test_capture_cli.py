"""``panocal capture``: a take from synthetic cameras into a session, and every way a take can end."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from panocal.cli import capture as capture_cli
from panocal.session import DiskFullError, SessionReader, SessionWriter
from panocal.capture.synthetic import Faults, synthetic_rig
from panocal.cli import main


@pytest.fixture(scope="module")
def world():
    return synthetic_rig("vertical-square", size=120, seed=3)[1]


def test_a_synthetic_take_is_recorded_and_reads_back(tmp_path, world, monkeypatch, capsys):
    monkeypatch.setattr(capture_cli, "make_drivers", lambda layout, args, console=None:
                        synthetic_rig(layout, world=world, fps=args.fps)[0])
    out = tmp_path / "take"
    assert main(["capture", "--rig", "vertical-square", "--driver", "synthetic", "--sets", "4", "--fps", "20",
                 "-o", str(out)]) == 0
    assert "complete; 4 sets (0 incomplete)" in capsys.readouterr().err
    r = SessionReader(out)
    assert len(r) == 4 and r.cameras == ("a", "b", "c", "d") and r.manifest["status"] == "complete"
    assert "vertical" in r.rig_layout
    s = r.read_set(2)
    assert s.complete
    np.testing.assert_array_equal(s.frames["c"].image, world.images["c"][..., ::-1])  # stored as BGR


def test_real_drivers_need_a_device_per_camera(tmp_path, capsys):
    assert main(["capture", "--rig", "vertical-square", "--driver", "uvc", "--device", "a=/dev/video0",
                 "-o", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err.strip()
    assert err == "panocal: --driver uvc: no --device for camera(s) b, c, d"
    assert main(["capture", "--rig", "vertical-square", "--driver", "uvc", "--device", "e=0",
                 "-o", str(tmp_path / "x")]) == 1
    assert "the rig has no camera 'e'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_a_camera_lost_for_good_ends_the_take_with_what_was_captured(tmp_path, world, monkeypatch, capsys):
    def drivers(layout, args, console=None):
        d = synthetic_rig(layout, world=world, fps=args.fps, faults={"b": Faults(unplug_at=8, comes_back_after=None)})[0]  # 3 for the preflight
        d["b"].reconnect = lambda attempts=5, backoff_s=0.5, _r=d["b"].reconnect, **kw: _r(2, 0.01)
        return d

    monkeypatch.setattr(capture_cli, "make_drivers", drivers)
    out = tmp_path / "take"
    assert main(["capture", "--rig", "vertical-square", "--driver", "synthetic", "--duration", "20", "--fps", "50",
                 "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "device-lost" in err and "b: did not come back after 2 reconnection attempts" in err
    r = SessionReader(out)
    assert r.manifest["status"] == "device-lost" and len(r) >= 3
    assert all(r.read_set(i).complete for i in range(3))


def test_a_full_disk_stops_the_take_cleanly(tmp_path, world, monkeypatch, capsys):
    monkeypatch.setattr(capture_cli, "make_drivers", lambda layout, args, console=None:
                        synthetic_rig(layout, world=world, fps=args.fps)[0])
    real = SessionWriter.write_set

    def write_set(self, s):
        if self.sets_written == 2:
            raise DiskFullError(f"{self.path}: disk full while writing set {s.index} (no space left on device)")
        real(self, s)

    monkeypatch.setattr(SessionWriter, "write_set", write_set)
    out = tmp_path / "take"
    assert main(["capture", "--rig", "vertical-square", "--driver", "synthetic", "--sets", "10", "--fps", "50",
                 "-o", str(out)]) == 1
    assert "disk-full" in capsys.readouterr().err
    r = SessionReader(out)
    assert r.manifest["status"] == "disk-full" and len(r) == 2


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_ctrl_c_closes_the_session_with_everything_captured(tmp_path):
    out = tmp_path / "take"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "panocal", "capture", "--rig", "vertical-square", "--driver",
                          "synthetic", "--size", "96", "--duration", "60", "--fps", "20", "-o", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # wait for a few sets on disk
            m = out / "manifest.json"
            if m.exists():
                try:
                    if len(json.loads(m.read_text())["sets"]) >= 3:
                        break
                except (ValueError, KeyError):
                    pass
            time.sleep(0.1)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        p.kill()
    assert p.returncode == 0, err.decode()
    assert "Traceback" not in err.decode()
    r = SessionReader(out)
    assert r.manifest["status"] == "interrupted" and len(r) >= 3
    assert all(r.read_set(i).complete for i in range(len(r)))


# ---- the field preflight and live warnings ---------------------------------------------------
def _calibs(tmp_path, world, shift=None):
    from panocal.io.calibfile import Calibration, save_calibration

    paths = []
    for i, name in enumerate(world.rig.names):
        T = np.array(world.rig.T_rig_cam[i])
        if shift and name in shift:
            T[:3, 3] += shift[name]
        paths.append(save_calibration(tmp_path / f"{name}.json",
                                      Calibration(world.rig.models[i], camera_name=name, T_rig_cam=T)))
    return [str(p) for p in paths]


def test_preflight_checks_cameras_rig_and_disk(tmp_path, world, monkeypatch, capsys):
    from panocal.capture import preflight as pf

    drivers = synthetic_rig("vertical-square", world=world, fps=50)[0]
    from panocal.rigs.layout import load_layout

    layout = load_layout("vertical-square")
    rep = pf.preflight(drivers, tmp_path / "take", layout=layout, calibrations=_calibs(tmp_path, world),
                       planned_sets=100, expected_fps=50)
    try:
        assert rep.ok, rep.checks
        items = {c.item: c for c in rep.checks}
        assert items["camera a"].message.startswith("120x120x3 at") and items["rig check"].level == "ok"
        assert rep.bytes_per_set == 4 * 120 * 120 * 3
        assert all(d.is_open for d in drivers.values())             # left open for the take
    finally:
        for d in drivers.values():
            d.close()
    # a displaced camera fails the rig check; too little disk fails the disk check
    monkeypatch.setattr(pf.shutil, "disk_usage", lambda p: type("U", (), {"free": 10_000})())
    rep = pf.preflight(drivers, tmp_path / "take", layout=layout,
                       calibrations=_calibs(tmp_path, world, shift={"c": [0.03, 0, 0]}), planned_sets=100)
    bad = {c.item: c.message for c in rep.failures()}
    assert "c: displaced" in bad["rig check"] and "100 sets need" in bad["disk"]


def test_a_failed_preflight_refuses_the_take_in_one_line(tmp_path, world, monkeypatch, capsys):
    def drivers(layout, args, console=None):
        d = synthetic_rig(layout, world=world, fps=args.fps)[0]
        d["b"].faults = Faults(comes_back_after=None)
        d["b"].faults._unplugged = True
        return d

    monkeypatch.setattr(capture_cli, "make_drivers", drivers)
    out = tmp_path / "take"
    assert main(["capture", "--rig", "vertical-square", "--driver", "synthetic", "--sets", "3", "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == ("panocal: preflight failed: camera b: b: synthetic device synthetic:b "
                                            "is unplugged (--force records anyway)")
    assert not out.exists()


def test_live_warnings_say_what_is_about_to_go_wrong():
    from panocal.capture.preflight import live_warnings
    from panocal.capture.rig import CameraStats, CaptureStats

    st = CaptureStats(sets=100, incomplete=20, started_ns=0,
                      cameras={"a": CameraStats(frames=100), "b": CameraStats(frames=100, dropped=3),
                               "c": CameraStats(lost=True), "d": CameraStats(gone=True, last_error="d: did not come back")})
    st.started_ns = __import__("time").monotonic_ns() - 10 * 10**9        # 10 sets/s
    w = live_warnings(st, free_bytes=200e6, bytes_per_set=1e6, expected_fps=10, max_skew_ns=5 * MS)
    assert any(x.startswith("disk: 0.20 GB left, full in 0.3 min") for x in w)
    assert "camera b: 3 frames dropped" in w and "camera c: lost, reconnecting" in w
    assert "camera d: gone (d: did not come back)" in w and "20 of 100 sets incomplete" in w
    assert not any(x.startswith("camera a") for x in w)
    assert not any(x.startswith("disk") for x in live_warnings(st, free_bytes=1e12, bytes_per_set=1e6,
                                                                 expected_fps=10, max_skew_ns=5 * MS))


MS = 1_000_000


def test_a_raw_take_from_tethered_watch_folders(tmp_path, capsys):
    """The RAW driver through the CLI: four watch folders, stills arriving after the take started,
    grouped into sets by when they arrived."""
    import shutil
    import threading

    from panocal.testing import FIXTURES

    dng = FIXTURES / "raw" / "flat_patches.dng"
    folders = {n: tmp_path / f"cam_{n}" for n in "abcd"}
    for f in folders.values():
        f.mkdir()
    out = tmp_path / "take"

    def shoot():
        time.sleep(1.0)
        for k in range(2):
            for n, f in folders.items():
                shutil.copy(dng, f / f"IMG_{k:04d}.dng")
            time.sleep(1.2)

    t = threading.Thread(target=shoot)
    t.start()
    try:
        rc = main(["capture", "--rig", "vertical-square", "--driver", "raw", "--sets", "2", "--fps", "1",
                   *sum((["--device", f"{n}={f}"] for n, f in folders.items()), []), "-o", str(out)])
    finally:
        t.join()
    assert rc == 0, capsys.readouterr().err
    r = SessionReader(out)
    assert len(r) == 2 and all(r.read_set(i).complete for i in range(2))
    assert r.read_set(1).frames["d"].image.dtype == np.uint16


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal")
def test_preflight_fires_the_trigger_and_every_camera_answers_it(world):
    from panocal.capture import preflight as pf
    from panocal.capture.fake_trigger import FakeTriggerController
    from panocal.capture.trigger import SerialTrigger

    drivers = synthetic_rig("vertical-square", world=world, fps=0.05)[0]  # no free-running frame for 20 s
    with FakeTriggerController() as fake:
        for d in drivers.values():
            fake.on_pulse(d.pulse)
        trigger = SerialTrigger(fake.port)
        try:
            rep = pf.preflight(drivers, "/tmp", trigger=trigger, timeout_s=1.0)
        finally:
            trigger.close()
            for d in drivers.values():
                d.close()
        assert rep.ok, rep.checks
        assert fake.received["FIRE"] == 1 and rep.bytes_per_set == 4 * 120 * 120 * 3
        assert {c.item: c.level for c in rep.checks}["trigger"] == "ok"
