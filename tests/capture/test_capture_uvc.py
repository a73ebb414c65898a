"""UVCDriver without hardware: real cv2.VideoCapture on a video file, and a fake cv2.VideoCapture
(monkeypatched into cv2) that mirrors what OpenCV's V4L2 backend does with a UVC camera."""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest

from panocal.capture.base import (
    CameraSettings, CaptureError, CaptureTimeout, DeviceLost, DeviceNotFound, SettingError, monotonic_ns,
)
from panocal.capture.uvc import V4L2_EXPOSURE_MANUAL, UVCDriver, list_devices

N_FRAMES = 8


def _level(i: int) -> int:
    return 20 + 25 * i


@pytest.fixture
def video(tmp_path):
    """An 8-frame 64x48 MJPG .avi written with cv2.VideoWriter; frame i is flat at 20 + 25 i."""
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert writer.isOpened(), "this OpenCV build cannot write MJPG .avi files"
    for i in range(N_FRAMES):
        writer.write(np.full((48, 64, 3), _level(i), np.uint8))
    writer.release()
    return path


# ---- (a) real OpenCV objects -----------------------------------------------------------------
def test_video_file_frames_sequence_and_end_of_stream(video):
    cam = UVCDriver(video)
    assert cam.name == "clip.avi" and cam.api == cv2.CAP_ANY  # a file never goes to V4L2
    with cam:
        frames = [cam.grab() for _ in range(N_FRAMES)]
        with pytest.raises(CaptureTimeout, match=r"^clip\.avi: end of stream"):
            cam.grab()
        assert cam.exhausted
        with pytest.raises(CaptureTimeout):  # and stays at the end
            cam.grab()
    assert [f.sequence for f in frames] == list(range(N_FRAMES))
    for i, f in enumerate(frames):
        assert f.camera == "clip.avi"
        assert f.image.shape == (48, 64, 3) and f.image.dtype == np.uint8
        assert abs(f.image.mean() - _level(i)) < 6  # MJPG is lossy; levels are 25 apart
        assert f.metadata["timestamp_source"] == "host"  # POS_MSEC is a stream position, not a time
        assert f.metadata["pos_msec"] == pytest.approx(100.0 * i, abs=1.0)
        assert f.metadata["channel_order"] == "BGR"
    ts = [f.timestamp_ns for f in frames]
    assert all(b > a for a, b in zip(ts, ts[1:]))
    assert ts[0] <= monotonic_ns()
    assert not cam.is_open
    with pytest.raises(CaptureError, match="not open"):
        cam.grab()


def test_video_file_refuses_settings(video):
    """The FFMPEG backend's set() returns False for camera properties: a SettingError naming them."""
    with UVCDriver(video) as cam:
        with pytest.raises(SettingError, match=r"^clip\.avi: resolution: the device refused CAP_PROP_FRAME_WIDTH = 32"):
            cam.configure(CameraSettings(resolution=(32, 24)))
        with pytest.raises(SettingError, match="gain"):
            cam.configure(CameraSettings(gain=3))
        assert cam.grab().image.shape == (48, 64, 3)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="V4L2 device paths are Linux only")
def test_missing_device_real_opencv(tmp_path):
    with pytest.raises(DeviceNotFound, match=r"^video99: cannot open device /dev/video99 with backend V4L2"):
        UVCDriver("/dev/video99").open()
    with pytest.raises(DeviceNotFound, match=r"^uvc63: cannot open camera index 63"):
        UVCDriver(63).open()


# ---- (b) a fake cv2.VideoCapture with OpenCV/V4L2 semantics ---------------------------------------
class FakeCamera:
    """What a UVC camera and uvcvideo hold: controls with ranges, modes, and whether it is plugged in.

    Mirrors OpenCV's V4L2 backend: unsupported properties give set() -> False and get() -> -1;
    values are rounded (cvRound) and clamped to the control's range; exposure_absolute and
    focus_absolute are inactive (set() fails, EACCES) while auto exposure / autofocus are on;
    width and height take effect once both are set, as the nearest supported mode. ``ignored``
    properties are accepted (set() -> True) but keep their value, as some firmware does.
    """

    MODES = ((640, 480), (1280, 720), (320, 240))

    def __init__(self, *, ignored=(), unsupported=(), pos_msec="monotonic"):
        self.defaults = {cv2.CAP_PROP_AUTO_EXPOSURE: 3.0, cv2.CAP_PROP_EXPOSURE: 156.0, cv2.CAP_PROP_GAIN: 0.0,
                         cv2.CAP_PROP_AUTOFOCUS: 1.0, cv2.CAP_PROP_FOCUS: 0.0}
        self.ranges = {cv2.CAP_PROP_AUTO_EXPOSURE: (0, 3), cv2.CAP_PROP_EXPOSURE: (3, 2047),
                       cv2.CAP_PROP_GAIN: (0, 255), cv2.CAP_PROP_AUTOFOCUS: (0, 1), cv2.CAP_PROP_FOCUS: (0, 250)}
        self.ignored, self.unsupported = set(ignored), set(unsupported)
        self.pos_msec = pos_msec
        self.plugged = True
        self.fail_after: int | None = None   # reads after which the camera is unplugged
        self.opens = 0
        self.reset()

    def reset(self):
        """Power-on state (a replugged camera comes back with its defaults)."""
        self.controls = dict(self.defaults)
        self.mode = self.MODES[0]
        self.reads = 0


class FakeVideoCapture:
    """Stands in for cv2.VideoCapture: isOpened/read/set/get/release/getBackendName."""

    devices: dict = {}   # source (index or path) -> FakeCamera; set by the fixture
    calls: list = []

    def __init__(self, source, api=cv2.CAP_ANY):
        FakeVideoCapture.calls.append((source, api))
        cam = self.devices.get(source)
        self._cam = cam if cam is not None and cam.plugged else None
        if self._cam is not None:
            cam.opens += 1
            cam.reset()
        self._size_set = {}
        self._last_ts = 0.0

    def isOpened(self):
        return self._cam is not None

    def release(self):
        self._cam = None

    def getBackendName(self):
        return "V4L2"

    def read(self):
        cam = self._cam
        if cam is None or not cam.plugged:
            return False, None
        if cam.fail_after is not None and cam.reads >= cam.fail_after:
            cam.plugged = False
            return False, None
        cam.reads += 1
        w, h = cam.mode
        self._last_ts = (monotonic_ns() / 1e6 - 3.0) if cam.pos_msec == "monotonic" else float(cam.pos_msec)
        return True, np.full((h, w, 3), cam.reads % 256, np.uint8)

    def set(self, prop, value):
        cam = self._cam
        if cam is None:
            return False
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            self._size_set[prop] = round(value)
            if len(self._size_set) == 2:
                w, h = self._size_set[cv2.CAP_PROP_FRAME_WIDTH], self._size_set[cv2.CAP_PROP_FRAME_HEIGHT]
                cam.mode = min(cam.MODES, key=lambda m: abs(m[0] - w) + abs(m[1] - h))
                self._size_set = {}
            return True
        if prop not in cam.controls or prop in cam.unsupported:
            return False
        if prop == cv2.CAP_PROP_EXPOSURE and cam.controls[cv2.CAP_PROP_AUTO_EXPOSURE] != V4L2_EXPOSURE_MANUAL:
            return False
        if prop == cv2.CAP_PROP_FOCUS and cam.controls[cv2.CAP_PROP_AUTOFOCUS] != 0:
            return False
        if prop in cam.ignored:
            return True
        lo, hi = cam.ranges[prop]
        cam.controls[prop] = float(min(max(round(value), lo), hi))
        return True

    def get(self, prop):
        cam = self._cam
        if cam is None:
            return 0.0
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return float(cam.mode[0])
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return float(cam.mode[1])
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self._last_ts
        if prop in cam.unsupported or prop not in cam.controls:
            return -1.0
        return float(cam.controls[prop])


@pytest.fixture
def fake_cv2(monkeypatch):
    devices = {}
    monkeypatch.setattr(FakeVideoCapture, "devices", devices)
    monkeypatch.setattr(FakeVideoCapture, "calls", [])
    monkeypatch.setattr(cv2, "VideoCapture", FakeVideoCapture)
    return devices


def test_settings_take_and_are_read_back(fake_cv2):
    cam_state = fake_cv2[0] = FakeCamera()
    with UVCDriver(0) as cam:
        if sys.platform.startswith("linux"):
            assert FakeVideoCapture.calls[-1] == (0, cv2.CAP_V4L2)
        got = cam.configure(CameraSettings(resolution=(1280, 720), exposure_us=5000, gain=12.3, focus=40))
        assert got == CameraSettings(resolution=(1280, 720), exposure_us=5000, gain=12.0, focus=40)
        assert cam_state.controls[cv2.CAP_PROP_AUTO_EXPOSURE] == V4L2_EXPOSURE_MANUAL
        assert cam_state.controls[cv2.CAP_PROP_EXPOSURE] == 50  # 100 µs units
        assert cam_state.controls[cv2.CAP_PROP_AUTOFOCUS] == 0
        assert cam_state.controls[cv2.CAP_PROP_FOCUS] == 40
        frame = cam.grab()
        assert frame.image.shape == (720, 1280, 3)
        assert frame.metadata["exposure_us"] == 5000 and frame.metadata["gain"] == 12.0
        # a later configure touches only what it sets
        got = cam.configure(CameraSettings(exposure_us=1234))
        assert got.exposure_us == 1200 and got.gain == 12.0 and cam_state.controls[cv2.CAP_PROP_EXPOSURE] == 12


def test_exposure_out_of_range_is_reported(fake_cv2):
    fake_cv2[0] = FakeCamera()
    with UVCDriver(0) as cam:
        with pytest.raises(SettingError) as err:
            cam.configure(CameraSettings(exposure_us=1_000_000))  # 10000 units; the camera clamps to 2047
    msg = str(err.value)
    assert msg.startswith("uvc0: exposure_us did not take: asked 1000000 µs")
    assert "the device reports 204700 µs" in msg and "\n" not in msg


def test_ignored_setting_raises(fake_cv2):
    """set() says True but the value does not change: the read-back catches it."""
    fake_cv2["/dev/video2"] = FakeCamera(ignored={cv2.CAP_PROP_GAIN})
    with UVCDriver("/dev/video2") as cam:
        with pytest.raises(SettingError, match=r"^video2: gain did not take: asked CAP_PROP_GAIN = 30, "
                                               r"the device reports 0$"):
            cam.configure(CameraSettings(gain=30))
        assert cam.settings.gain is None  # a failed configure keeps the last good settings


def test_refused_setting_and_unknown_mode(fake_cv2):
    fake_cv2[0] = FakeCamera(unsupported={cv2.CAP_PROP_FOCUS})
    with UVCDriver(0) as cam:
        with pytest.raises(SettingError, match=r"^uvc0: focus: the device refused CAP_PROP_FOCUS = 10"):
            cam.configure(CameraSettings(focus=10))
        with pytest.raises(SettingError, match=r"^uvc0: resolution did not take: asked 1920x1080, "
                                               r"the device reports 1280x720$"):
            cam.configure(CameraSettings(resolution=(1920, 1080)))


def test_open_failure_is_device_not_found(fake_cv2):
    with pytest.raises(DeviceNotFound, match=r"^uvc3: cannot open camera index 3"):
        UVCDriver(3).open()
    fake_cv2[1] = FakeCamera()
    fake_cv2[1].plugged = False
    with pytest.raises(DeviceNotFound, match=r"^left: cannot open"):
        UVCDriver(1, name="left").open()


def test_timestamps_device_or_host(fake_cv2):
    fake_cv2[0] = FakeCamera()                   # V4L2 buffer times on CLOCK_MONOTONIC (3 ms old)
    fake_cv2[1] = FakeCamera(pos_msec=0.0)       # no time from the backend
    fake_cv2[2] = FakeCamera(pos_msec=1.7e12)    # a wall-clock time (uvcvideo clock=realtime)
    for index, source in ((0, "device"), (1, "host"), (2, "host")):
        with UVCDriver(index) as cam:
            t0 = monotonic_ns()
            f = cam.grab()
            t1 = monotonic_ns()
        assert f.metadata["timestamp_source"] == source
        if source == "device":
            assert f.timestamp_ns == round(f.metadata["pos_msec"] * 1e6) == f.metadata["device_timestamp_ns"]
            assert t0 - 4_000_000 <= f.timestamp_ns <= t1 - 2_000_000  # the buffer time, 3 ms before read()
        else:
            assert t0 <= f.timestamp_ns <= t1


def test_read_failure_is_device_lost_and_reconnect_reapplies(fake_cv2):
    state = fake_cv2[0] = FakeCamera()
    state.fail_after = 3
    settings = CameraSettings(resolution=(320, 240), exposure_us=2000, gain=7, focus=100)
    with UVCDriver(0) as cam:
        cam.configure(settings)
        seqs = [cam.grab().sequence for _ in range(3)]
        with pytest.raises(DeviceLost, match=r"^uvc0: read failed on camera index 0"):
            cam.grab()
        # still unplugged: reconnect gives up naming the attempts
        with pytest.raises(DeviceNotFound, match=r"^uvc0: did not come back after 2 reconnection attempts"):
            cam.reconnect(attempts=2, backoff_s=0.001)
        state.plugged = True
        state.fail_after = None
        cam.reconnect(attempts=2, backoff_s=0.001)
        # a replugged camera powers up with its defaults: the driver put the settings back
        assert state.opens == 2
        assert state.controls[cv2.CAP_PROP_EXPOSURE] == 20 and state.controls[cv2.CAP_PROP_GAIN] == 7
        assert state.controls[cv2.CAP_PROP_AUTO_EXPOSURE] == V4L2_EXPOSURE_MANUAL
        assert state.controls[cv2.CAP_PROP_FOCUS] == 100 and state.mode == (320, 240)
        f = cam.grab()
        assert f.image.shape == (240, 320, 3)
        assert f.sequence == 3 and seqs == [0, 1, 2]  # the count goes on across the reconnection


def test_exposure_needs_a_unit_off_v4l2(fake_cv2, monkeypatch):
    fake_cv2[0] = FakeCamera()
    monkeypatch.setattr(FakeVideoCapture, "getBackendName", lambda self: "MSMF")
    with UVCDriver(0, backend="any") as cam:
        with pytest.raises(SettingError, match="MSMF backend has no known exposure unit"):
            cam.configure(CameraSettings(exposure_us=1000))
    with UVCDriver(0, backend="any", exposure_unit_us=100) as cam:
        assert cam.configure(CameraSettings(exposure_us=1000)).exposure_us == 1000


def test_list_devices(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "platform", "linux")
    dev, sysfs = tmp_path / "dev", tmp_path / "sys"
    dev.mkdir()
    for n, name, idx in ((10, "Cam B", "0"), (2, "Cam A", "0"), (3, "Cam A", "1")):
        (dev / f"video{n}").touch()
        (sysfs / f"video{n}").mkdir(parents=True)
        (sysfs / f"video{n}" / "name").write_text(name + "\n")
        (sysfs / f"video{n}" / "index").write_text(idx + "\n")
    (dev / "video").touch()            # not a numbered node
    (dev / "video-extra").touch()
    found = list_devices(dev, sysfs)
    assert [(d.index, d.name, d.node_index) for d in found] == [(2, "Cam A", 0), (3, "Cam A", 1), (10, "Cam B", 0)]
    assert found[0].path == str(dev / "video2")
    monkeypatch.setattr(sys, "platform", "darwin")
    assert list_devices(dev, sysfs) == []
