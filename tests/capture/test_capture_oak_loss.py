"""OAKDriver against depthai's own host-side pipeline (the fake OAK of oak_fakes.py):
the external trigger, device loss and reconnection, and the real camera builder."""

from __future__ import annotations

import threading
import time

import pytest

dai = pytest.importorskip("depthai")

from tests.capture.oak_fakes import ID_A, ID_B, Command, controls_with, grab_until_lost, settle  # noqa: E402
from panocal.capture.base import CameraSettings, CaptureError, CaptureTimeout, DeviceLost, DeviceNotFound, SettingError  # noqa: E402
from panocal.capture.oak import DeviceSource, OAKDriver, SourceRequest, ns_from_timedelta  # noqa: E402


# ---- trigger --------------------------------------------------------------------------------------
def test_external_trigger_mode_is_sent_and_frames_follow_pulses(bus, make):
    dev = bus.devices[ID_A]
    with make() as cam:
        cam.grab()
        cam.set_trigger_mode("external")
        (ext,) = controls_with(dev, Command.EXTERNAL_TRIGGER)
        assert (ext.lowPowerNumFramesBurst, ext.lowPowerNumFramesDiscard) == (1, 0)
        settle(cam, dev, Command.EXTERNAL_TRIGGER)
        with pytest.raises(CaptureTimeout, match="external trigger mode: was a trigger pulse sent"):
            cam.grab(timeout_s=0.2)
        dev.pulse(2)
        a, b = cam.grab(), cam.grab()
        assert b.sequence == a.sequence + 1 and a.metadata["fsync"] == "INPUT"
        cam.set_trigger_mode("free")
        off = controls_with(dev, Command.FRAME_SYNC)[-1]
        assert off.frameSyncMode == dai.CameraControl.FrameSyncMode.OFF
        cam.grab(), cam.grab()
    with pytest.raises(SettingError, match="trigger mode 'software' not supported"):
        cam.set_trigger_mode("software")


def test_continuous_fsync_and_trigger_set_before_open(bus, make):
    dev = bus.devices[ID_A]
    cam = make(fsync="continuous")
    cam.set_trigger_mode("external")  # not open yet: goes in the Camera node's initialControl
    with cam:
        (init,) = dev.initial
        assert init.getCommand(Command.FRAME_SYNC) and init.frameSyncMode == dai.CameraControl.FrameSyncMode.INPUT
        assert cam.grab().metadata["fsync"] == "INPUT"  # continuous: frames keep coming, locked to FSIN


def test_settings_in_external_mode_are_checked_on_triggered_frames(bus, make):
    dev = bus.devices[ID_A]
    with make(settle_frames=3) as cam:
        cam.set_trigger_mode("external")
        settle(cam, dev, Command.EXTERNAL_TRIGGER)
        t = time.monotonic()
        got = cam.configure(CameraSettings(exposure_us=6_000, gain=300))
        assert time.monotonic() - t < 0.5  # no waiting for frames that only a pulse makes
        assert got.exposure_us == 6_000
        controls_with(dev, Command.AE_MANUAL)  # the camera has it: the next pulses show it
        dev.pulse(4)
        metas = [cam.grab().metadata for _ in range(4)]
        assert metas[-1]["exposure_us"] == 6_000 and cam._pending is None
        cam.configure(CameraSettings(exposure_us=90_000))  # more than the sensor does
        controls_with(dev, Command.AE_MANUAL, n=2)
        dev.pulse(3)
        with pytest.raises(SettingError, match="exposure_us 90000 asked, the camera reports 33000 after 3 frames"):
            for _ in range(3):
                cam.grab()


def test_frames_queued_before_external_settings_do_not_count(bus, make):
    dev = bus.devices[ID_A]
    # the host queue holds all five frames: with the default 4 the oldest was dropped whenever the
    # fake made all five before the first grab (CI on 2 loaded cores), and the fifth grab timed out
    with make(settle_frames=3, queue_size=8) as cam:
        cam.set_trigger_mode("external")
        settle(cam, dev, Command.EXTERNAL_TRIGGER)
        dev.pulse(2)  # two triggered frames wait in the host queue, with the old exposure
        deadline = time.monotonic() + 10  # generous: on 2 loaded cores the fake's frames can take seconds
        while cam._frames.getSize() < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        cam.configure(CameraSettings(exposure_us=6_000, gain=300))
        controls_with(dev, Command.AE_MANUAL)
        dev.pulse(3)  # the third new frame shows the new exposure
        metas = [cam.grab(timeout_s=10).metadata for _ in range(5)]
    assert [m["exposure_us"] for m in metas] == [8_000, 8_000, 8_000, 8_000, 6_000]


def test_switching_to_external_drops_the_free_running_frames_queued(bus, make):
    dev = bus.devices[ID_A]
    with make() as cam:
        cam.grab()
        time.sleep(0.06)
        dev.paused.set()  # the queue holds free-running frames, no new ones come
        time.sleep(0.02)
        assert cam._frames.getSize() > 0
        cam.set_trigger_mode("external")
        controls_with(dev, Command.EXTERNAL_TRIGGER)
        dev.paused.clear()
        with pytest.raises(CaptureTimeout):
            cam.grab(timeout_s=0.2)
        dev.pulse()
        assert cam.grab().metadata["fsync"] == "INPUT"


# ---- loss and reconnection ------------------------------------------------------------------------
def test_device_loss_raises_device_lost_and_reconnect_brings_it_back(bus, make):
    dev = bus.devices[ID_A]
    with make(name="rear") as cam:
        cam.configure(CameraSettings(exposure_us=5_000, gain=400, focus=60))
        cam.set_trigger_mode("external")
        controls_with(dev, Command.EXTERNAL_TRIGGER)
        dev.unplug()
        lost = grab_until_lost(cam)
        assert str(lost) == "rear: OAK 18443010A1B2C3D400 lost: MessageQueue was closed"
        with pytest.raises(DeviceLost):  # and it stays lost
            cam.grab(timeout_s=0.1)
        threading.Timer(0.25, dev.replug).start()
        cam.reconnect(attempts=10, backoff_s=0.05, max_backoff_s=0.1)
        assert cam.is_open and dev.connects == 2 and dev.closes >= 1
        # the rebooted camera got the settings and the trigger mode again
        assert dev.initial[-1].getCommand(Command.EXTERNAL_TRIGGER)
        assert len(controls_with(dev, Command.EXTERNAL_TRIGGER, n=2)) == 2
        assert controls_with(dev, Command.AE_MANUAL, n=2)[-1].getSensitivity() == 400
        dev.pulse(4)
        frames = [cam.grab() for _ in range(4)]
        m = frames[-1].metadata
        assert (m["exposure_us"], m["iso"], m["lens_position"], m["fsync"]) == (5_000, 400, 60, "INPUT")
        assert frames[0].sequence == 0  # a new pipeline counts from 0
        assert cam.settings == CameraSettings(exposure_us=5_000, gain=400.0, focus=60)


def test_reconnect_gives_up_when_the_device_stays_away(bus, make):
    with make(name="rear") as cam:
        bus.devices[ID_A].unplug()
        grab_until_lost(cam)
        with pytest.raises(DeviceNotFound, match="^rear: did not come back after 3 reconnection attempts"):
            cam.reconnect(attempts=3, backoff_s=0.01)
        assert not cam.is_open


def test_opening_the_first_device_sticks_to_it_on_reconnect(bus, make):
    with make(None) as cam:
        assert cam.grab().metadata["device_id"] == ID_A
        bus.devices[ID_A].unplug()
        grab_until_lost(cam)
        with pytest.raises(DeviceNotFound):  # ID_B is connected, but it is another camera
            cam.reconnect(attempts=2, backoff_s=0.01)
        assert bus.devices[ID_B].connects == 0


def test_xlink_error_on_the_queue_is_device_lost(bus, make):
    class BrokenQueue:  # what depthai 2.x-era XLink reads raised on an unplug
        def get(self, timeout):
            raise RuntimeError("Communication exception - possible device error/misconfiguration. "
                               "Original message 'Couldn't read data from stream: 'frames' (X_LINK_ERROR)'")

    with make() as cam:
        cam._frames = BrokenQueue()
        with pytest.raises(DeviceLost, match="X_LINK_ERROR"):
            cam.grab()


def test_a_stopped_pipeline_is_device_lost(bus, make):
    class IdleQueue:  # a queue left open by a pipeline that stopped (no data, no error)
        def get(self, timeout):
            return None

    with make() as cam:
        cam.grab()
        cam._frames = IdleQueue()
        cam._pipeline.stop()
        with pytest.raises(DeviceLost, match="its pipeline stopped"):
            cam.grab(timeout_s=0.1)


def test_sending_to_a_lost_device_is_device_lost(bus, make):
    with make() as cam:
        cam.grab()
        bus.devices[ID_A].unplug()
        time.sleep(0.1)
        with pytest.raises(DeviceLost, match="MessageQueue was closed"):
            cam.configure(CameraSettings(focus=10))


def test_close_is_idempotent(bus, make):
    dev = bus.devices[ID_A]
    cam = make()
    cam.close()  # never opened
    cam.open()
    cam.grab()
    node = dev.nodes[-1]
    cam.close()
    cam.close()
    assert not cam.is_open and dev.closes == 1 and not node.isRunning()
    with pytest.raises(CaptureError, match="not open"):
        cam.grab()
    cam.open()  # and it opens again
    cam.grab()
    dev.unplug()
    grab_until_lost(cam)
    cam.close()
    cam.close()  # after a loss too
    assert not cam.is_open


# ---- the real camera builder ----------------------------------------------------------------------
def test_device_source_builds_camera_with_full_resolution_output():
    """DeviceSource.build against a recording stand-in for the pipeline (a Camera node needs a
    device); its initialControl is a real CameraControl."""

    class Cam:
        def __init__(self):
            self.initialControl = dai.CameraControl()
            self.inputControl = object()
            self.calls = []

        def build(self, socket, sensorFps=None):
            self.calls.append(("build", socket, sensorFps))
            return self

        def requestFullResolutionOutput(self, type=None, fps=None):
            self.calls.append(("full", type, fps))
            return "full-output"

        def requestOutput(self, size, type=None, fps=None):
            self.calls.append(("sized", size, type, fps))
            return "sized-output"

    class Pipe:
        def __init__(self):
            self.cam = Cam()

        def create(self, cls):
            assert cls is dai.node.Camera
            return self.cam

    driver = OAKDriver("X", fsync="snapshot")
    driver.trigger_mode = "external"
    driver.settings = CameraSettings(exposure_us=7_000, gain=250, focus=30)
    p = Pipe()
    req = SourceRequest(socket=dai.CameraBoardSocket.CAM_C, resolution=None, fps=15.0, frame_type=None,
                        initial=lambda c: driver._initial_commands(c, "external"))
    h = DeviceSource().build(p, None, req)
    assert h.frames == "full-output" and h.control is p.cam.inputControl
    assert p.cam.calls == [("build", dai.CameraBoardSocket.CAM_C, 15.0), ("full", None, 15.0)]
    init = p.cam.initialControl
    assert init.getCommand(Command.EXTERNAL_TRIGGER) and init.getCommand(Command.AE_MANUAL)
    assert ns_from_timedelta(init.getExposureTime()) == 7_000_000 and init.getLensPosition() == 30
    p = Pipe()
    h = DeviceSource().build(p, None, SourceRequest(socket=dai.CameraBoardSocket.CAM_A, resolution=(640, 400),
                                                    fps=None, frame_type=dai.ImgFrame.Type.NV12,
                                                    initial=lambda c: None))
    assert h.frames == "sized-output" and p.cam.calls[-1] == ("sized", (640, 400), dai.ImgFrame.Type.NV12, None)


def test_bad_options_are_refused():
    with pytest.raises(SettingError, match="unknown camera socket 'CAM_Z'"):
        OAKDriver("X", socket="CAM_Z")
    with pytest.raises(SettingError, match="fsync must be"):
        OAKDriver("X", fsync="pulse")
    with pytest.raises(SettingError, match="timestamp_at must be"):
        OAKDriver("X", timestamp_at="later")
