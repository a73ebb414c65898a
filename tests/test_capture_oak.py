"""OAKDriver against depthai's own host-side pipeline.

No OAK is needed: each fake device is a ``dai.node.ThreadedHostNode`` in a device-less
``dai.Pipeline(False)`` that sends real ``dai.ImgFrame`` messages (sequence numbers, timestamps,
exposure metadata) and takes the real ``dai.CameraControl`` messages the driver sends, applying
them to the frames it makes next, a couple of frames late, as a sensor does. Device discovery is
faked at the depthai boundary (``dai.Device.getAllConnectedDevices``, returning real
``dai.DeviceInfo``). An unplug stops the pipeline from inside (what depthai 3 does when the only
device of a pipeline with ``setStopOnDeviceLoss(True)`` is lost), which closes the real host queues.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from datetime import timedelta

import numpy as np
import pytest

dai = pytest.importorskip("depthai")

from panocal.capture.base import (  # noqa: E402
    CameraSettings,
    CaptureError,
    CaptureTimeout,
    DeviceLost,
    DeviceNotFound,
    SettingError,
    monotonic_ns,
)
from panocal.capture.oak import (  # noqa: E402
    DeviceSource,
    OAKDriver,
    OakSource,
    SourceHandle,
    SourceRequest,
    ns_from_timedelta,
)

Command = dai.CameraControl.Command
ID_A, ID_B = "18443010A1B2C3D400", "19443010E5F6A7B800"


# ---- the fake OAK ---------------------------------------------------------------------------------
@dataclass
class FakeDevice:
    """One fake OAK: its sensor's state, and what it received."""

    device_id: str
    name: str
    full_resolution: tuple[int, int] = (64, 48)
    mono: bool = False
    has_autofocus: bool = True  # what the device reports (CameraFeatures.hasAutofocus)
    lens_works: bool = True  # whether the lens really moves
    frame_type: str = "BGR888i"
    fps: float = 100.0
    max_exposure_us: int = 33_000  # exposure is clamped to the frame time, as on a sensor
    control_latency: int = 2  # frames before an exposure / focus command shows in the frames
    boot_offset_us: int = 7_000_000  # device clock = host steady clock - this
    present: bool = True
    drop: set = field(default_factory=set)  # sequence numbers the sensor skips
    # sensor state (the power-up defaults: auto exposure somewhere, lens at its rest position)
    exposure_us: int = 8_000
    iso: int = 200
    lens: int = 100
    trigger: str = "free"  # "free", "snapshot", "continuous"
    size: tuple[int, int] = (64, 48)
    # what came in
    received: list = field(default_factory=list)  # CameraControl messages from the control queue
    initial: list = field(default_factory=list)  # the initialControl of each build
    requests: list = field(default_factory=list)
    connects: int = 0
    closes: int = 0
    errors: list = field(default_factory=list)
    nodes: list = field(default_factory=list)
    ends_us: dict = field(default_factory=dict)  # sequence -> end of exposure, host clock, µs

    def __post_init__(self):
        self.lock = threading.Lock()
        self.pulses = threading.Semaphore(0)
        self.paused = threading.Event()
        self.unplugged = threading.Event()
        if not self.has_autofocus:
            self.lens = -1

    # the test's hands
    def pulse(self, n: int = 1) -> None:
        """Fire the FSIN input."""
        for _ in range(n):
            self.pulses.release()

    def unplug(self) -> None:
        self.present = False
        self.unplugged.set()

    def replug(self) -> None:
        """Back on the bus, rebooted: the sensor is at its defaults again."""
        self.exposure_us, self.iso, self.lens, self.trigger = 8_000, 200, (100 if self.has_autofocus else -1), "free"
        self.unplugged.clear()
        self.present = True

    def close(self) -> None:  # the driver closes the "device" it got from connect()
        self.closes += 1

    def info(self):
        return dai.DeviceInfo(self.name, self.device_id, dai.XLinkDeviceState.X_LINK_UNBOOTED,
                              dai.XLinkProtocol.X_LINK_USB_VSC, dai.XLinkPlatform.X_LINK_MYRIAD_X,
                              dai.XLinkError_t.X_LINK_SUCCESS)

    def apply(self, ctrl, *, timing: bool) -> None:
        """Apply a CameraControl: the trigger commands at once (``timing``), the rest later."""
        with self.lock:
            if timing:
                if ctrl.getCommand(Command.EXTERNAL_TRIGGER):
                    self.trigger = "snapshot"
                if ctrl.getCommand(Command.FRAME_SYNC):
                    mode = ctrl.frameSyncMode
                    if mode == dai.CameraControl.FrameSyncMode.INPUT:
                        self.trigger = "continuous"
                    elif mode == dai.CameraControl.FrameSyncMode.OFF:
                        self.trigger = "free"
                return
            if ctrl.getCommand(Command.AE_MANUAL):
                self.exposure_us = min(ns_from_timedelta(ctrl.getExposureTime()) // 1000, self.max_exposure_us)
                self.iso = min(max(ctrl.getSensitivity(), 100), 1600)
            if ctrl.getCommand(Command.MOVE_LENS) and self.has_autofocus and self.lens_works:
                self.lens = ctrl.getLensPosition()

    def make_frame(self, seq: int):
        w, h = self.size
        img = np.empty((h, w, 3), np.uint8)
        img[..., 0] = seq % 256
        img[..., 1] = (np.arange(w) * 3 % 256)[None, :]
        img[..., 2] = (np.arange(h) * 5 % 256)[:, None]
        frame = dai.ImgFrame()
        if self.mono and self.frame_type != "NV12":
            frame.setCvFrame(np.ascontiguousarray(img[..., 1]), dai.ImgFrame.Type.GRAY8)
        elif self.mono:  # a mono sensor on an NV12 output: grey luma, neutral chroma
            frame.setCvFrame(np.repeat(img[..., 1:2], 3, axis=2), dai.ImgFrame.Type.NV12)
        else:
            frame.setCvFrame(img, dai.ImgFrame.Type.__members__[self.frame_type])
        frame.setSequenceNum(seq)
        end_us = monotonic_ns() // 1000  # end of exposure, on the host steady clock
        self.ends_us[seq] = end_us
        frame.setTimestamp(timedelta(microseconds=end_us))
        frame.setTimestampDevice(timedelta(microseconds=end_us - self.boot_offset_us))
        cam = dai.ImgFrame.CameraSettings()
        with self.lock:
            cam.exposureTimeUs = self.exposure_us
            cam.sensitivityIso = self.iso
            cam.lensPosition = self.lens
            cam.fsync = dai.ImgFrame.Fsync.NONE if self.trigger == "free" else dai.ImgFrame.Fsync.INPUT
        frame.cam = cam
        return frame


class FakeCameraNode(dai.node.ThreadedHostNode):
    """The sensor: sends ImgFrames, takes CameraControls. Never lets an exception out of run()
    (depthai would abort the process); they go to ``dev.errors``."""

    def __init__(self, dev: FakeDevice):
        super().__init__()
        self.dev = dev
        self.out = self.createOutput()
        self.control = self.createInput(name="control", blocking=False, queueSize=16)

    def run(self):
        try:
            self._loop()
        except dai.MessageQueue.QueueException:
            pass  # the pipeline stopped while the node was sending or reading: a normal end
        except BaseException as exc:  # noqa: BLE001
            self.dev.errors.append(exc)

    def _loop(self):
        dev, seq, pending = self.dev, 0, []
        while self.isRunning():
            if dev.unplugged.is_set():
                self.stopPipeline()  # the device is gone: the pipeline stops and closes its queues
                return
            while (ctrl := self.control.tryGet()) is not None:
                dev.received.append(ctrl)
                dev.apply(ctrl, timing=True)
                pending.append([dev.control_latency, ctrl])
            if dev.paused.is_set():
                time.sleep(0.005)
                continue
            if dev.trigger == "snapshot" and not dev.pulses.acquire(timeout=0.005):
                continue
            for item in pending:
                item[0] -= 1
                if item[0] < 0:
                    dev.apply(item[1], timing=False)
            pending = [item for item in pending if item[0] >= 0]
            if seq not in dev.drop:
                self.out.send(dev.make_frame(seq))
            seq += 1
            if dev.trigger != "snapshot":
                time.sleep(1.0 / dev.fps)


class FakeSource(OakSource):
    """connect(): a device-less pipeline; build(): a FakeCameraNode in it."""

    def __init__(self, bus: "FakeBus"):
        self.bus = bus

    def connect(self, info):
        dev = self.bus.devices[info.getDeviceId()]
        if not dev.present:
            raise RuntimeError("Failed to find device after booting, error message: X_LINK_DEVICE_NOT_FOUND")
        dev.connects += 1
        return dai.Pipeline(False), dev

    def build(self, pipeline, device, request):
        dev = device
        dev.requests.append(request)
        dev.size = tuple(request.resolution) if request.resolution else dev.full_resolution
        ctrl = dai.CameraControl()
        request.initial(ctrl)  # what the Camera node's initialControl would get
        dev.initial.append(ctrl)
        dev.apply(ctrl, timing=True)
        dev.apply(ctrl, timing=False)
        node = pipeline.create(FakeCameraNode, dev)
        dev.nodes.append(node)
        return SourceHandle(frames=node.out, control=node.control, mono=dev.mono,
                            has_autofocus=dev.has_autofocus, sensor="FAKE9782")


class FakeBus:
    def __init__(self, devices):
        self.devices = {d.device_id: d for d in devices}

    def list(self):
        return [d.info() for d in self.devices.values() if d.present]


@pytest.fixture
def bus(monkeypatch):
    b = FakeBus([FakeDevice(ID_A, "1.1"), FakeDevice(ID_B, "1.2")])
    monkeypatch.setattr(dai.Device, "getAllConnectedDevices", staticmethod(b.list))
    yield b
    for dev in b.devices.values():
        assert not dev.errors, dev.errors


@pytest.fixture
def make(bus):
    drivers = []

    def _make(device_id=ID_A, **kw):
        kw.setdefault("settle_timeout_s", 1.0)
        d = OAKDriver(device_id, source=FakeSource(bus), **kw)
        drivers.append(d)
        return d

    yield _make
    for d in drivers:
        d.close()


def settle(cam: OAKDriver, dev: FakeDevice, command) -> None:
    """Wait until the fake has taken ``command``, then drop the frames it made before."""
    controls_with(dev, command)
    time.sleep(0.03)
    while cam._frames.tryGet() is not None:
        pass


def grab_until_lost(cam: OAKDriver) -> DeviceLost:
    """Grab until the loss shows (frames queued before it may still come first)."""
    for _ in range(50):
        try:
            cam.grab(timeout_s=1.0)
        except DeviceLost as exc:
            return exc
    raise AssertionError("the device loss never showed")


def controls_with(dev: FakeDevice, command, n: int = 1, timeout_s: float = 2.0) -> list:
    """The CameraControls with ``command`` the fake has taken off its input, once there are ``n``."""
    deadline = time.monotonic() + timeout_s
    while True:
        found = [c for c in dev.received if c.getCommand(command)]
        if len(found) >= n or time.monotonic() > deadline:
            return found
        time.sleep(0.002)


# ---- discovery ------------------------------------------------------------------------------------
def test_list_devices_reports_id_name_state(bus):
    devices = OAKDriver.list_devices()
    assert [(d.device_id, d.name, d.state) for d in devices] == [(ID_A, "1.1", "X_LINK_UNBOOTED"),
                                                                   (ID_B, "1.2", "X_LINK_UNBOOTED")]
    assert devices[0].protocol == "X_LINK_USB_VSC" and devices[0].platform == "X_LINK_MYRIAD_X"
    bus.devices[ID_A].present = False
    assert [d.device_id for d in OAKDriver.list_devices()] == [ID_B]


def test_open_by_id_by_name_and_first(bus, make):
    with make(ID_B, name="cam1") as cam:
        f = cam.grab()
        assert f.metadata["device_id"] == ID_B and cam.device_info.device_id == ID_B
    assert bus.devices[ID_A].connects == 0 and bus.devices[ID_B].connects == 1
    with make("1.1") as cam:  # the USB name works as well
        assert cam.grab().metadata["device_id"] == ID_A
    with make(None) as cam:  # the first connected device
        assert cam.name == "oak" and cam.grab().metadata["device_id"] == ID_A


def test_open_unknown_id_raises_device_not_found_naming_it(bus, make):
    cam = make("DEADBEEF", name="left")
    with pytest.raises(DeviceNotFound, match=r"^left: OAK device DEADBEEF not found; connected: 18443010A1B2C3D400"):
        cam.open()
    assert not cam.is_open
    bus.devices[ID_A].present = bus.devices[ID_B].present = False
    with pytest.raises(DeviceNotFound, match="no OAK device connected"):
        make(None).open()


# ---- frames ---------------------------------------------------------------------------------------
def test_frames_carry_image_camera_timestamp_sequence_metadata(bus, make):
    dev = bus.devices[ID_A]
    with make(ID_A, name="front") as cam:
        t0 = monotonic_ns()
        frames = [cam.grab() for _ in range(5)]
        t1 = monotonic_ns()
    for f in frames:
        assert f.camera == "front"
        assert f.image.dtype == np.uint8 and f.image.shape == (48, 64, 3)  # BGR (H, W, 3)
        assert np.all(f.image[..., 0] == f.sequence % 256)  # this frame's own pixels, channels in order
        assert np.array_equal(f.image[0, :, 1], np.arange(64) * 3 % 256)
        assert np.array_equal(f.image[:, 0, 2], np.arange(48) * 5 % 256)
        m = f.metadata
        assert m["exposure_us"] == 8_000 and m["iso"] == 200 and m["lens_position"] == 100
        assert m["device_id"] == ID_A and m["socket"] == "CAM_A" and m["fsync"] == "NONE"
        # timestamps: host monotonic clock, at the start of the exposure (end - exposure time)
        assert f.timestamp_ns == (dev.ends_us[f.sequence] - 8_000) * 1000
        assert t0 - 1e9 < f.timestamp_ns < t1
        assert m["device_timestamp_ns"] == f.timestamp_ns - dev.boot_offset_us * 1000
    seqs = [f.sequence for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == 5
    assert all(b.timestamp_ns > a.timestamp_ns for a, b in zip(frames, frames[1:]))
    # the full sensor resolution was asked for
    assert dev.requests[0].resolution is None and dev.requests[0].socket == dai.CameraBoardSocket.CAM_A


def test_timestamp_at_end_and_middle_of_exposure(bus, make):
    dev = bus.devices[ID_A]
    with make(timestamp_at="end") as cam:
        f = cam.grab()
    assert f.timestamp_ns == dev.ends_us[f.sequence] * 1000
    assert f.metadata["device_timestamp_ns"] == f.timestamp_ns - dev.boot_offset_us * 1000
    with make(timestamp_at="middle") as cam:
        g = cam.grab()
    assert g.timestamp_ns == (dev.ends_us[g.sequence] - 4_000) * 1000


@pytest.mark.parametrize("frame_type", ["GRAY8", "NV12"])
def test_mono_socket_gives_grey_images(bus, make, frame_type):
    bus.devices[ID_A].mono = True
    bus.devices[ID_A].frame_type = frame_type
    with make(socket="CAM_B") as cam:
        f = cam.grab()
    assert f.image.shape == (48, 64) and f.image.dtype == np.uint8
    assert np.abs(f.image[5].astype(int) - np.arange(64) * 3 % 256).max() <= (0 if frame_type == "GRAY8" else 3)
    assert f.metadata["socket"] == "CAM_B" and f.metadata["frame_type"] == frame_type
    assert bus.devices[ID_A].requests[0].socket == dai.CameraBoardSocket.CAM_B


def test_nv12_frames_come_out_as_bgr(bus, make):
    bus.devices[ID_A].frame_type = "NV12"
    with make() as cam:
        f = cam.grab()
    assert f.image.shape == (48, 64, 3) and f.metadata["frame_type"] == "NV12"
    # NV12 is lossy (4:2:0 chroma); the mean colour survives
    assert abs(float(f.image[..., 1].mean()) - float((np.arange(64) * 3 % 256).mean())) < 20


def test_timeout_raises_capture_timeout(bus, make):
    with make() as cam:
        cam.grab()
        bus.devices[ID_A].paused.set()
        time.sleep(0.05)
        while cam._frames.tryGet() is not None:  # drain what is queued
            pass
        t = time.monotonic()
        with pytest.raises(CaptureTimeout, match=rf"^oak-{ID_A}: OAK {ID_A}: no frame within 0.2 s"):
            cam.grab(timeout_s=0.2)
        assert 0.15 < time.monotonic() - t < 1.0
        bus.devices[ID_A].paused.clear()
        cam.grab()


def test_dropped_frames_show_as_sequence_gaps(bus, make):
    bus.devices[ID_A].drop = {4, 5}  # the sensor skips two frames
    with make(queue_size=32) as cam:  # a queue long enough that the host drops none
        seqs = [cam.grab().sequence]
        while seqs[-1] < 8:
            seqs.append(cam.grab().sequence)
    assert seqs == [s for s in range(seqs[0], 9) if s not in (4, 5)]
    gaps = [b - a for a, b in zip(seqs, seqs[1:])]
    assert gaps.count(3) == 1 and gaps.count(1) == len(gaps) - 1


def test_host_queue_overflow_shows_as_sequence_gap(bus, make):
    with make(queue_size=2) as cam:
        a = cam.grab()
        time.sleep(0.3)  # ~30 frames made, the queue keeps the 2 newest
        b = cam.grab()
    assert b.sequence - a.sequence > 3


# ---- settings -------------------------------------------------------------------------------------
def test_configure_sends_camera_control_and_reads_back(bus, make):
    dev = bus.devices[ID_A]
    with make() as cam:
        cam.grab()
        got = cam.configure(CameraSettings(exposure_us=5_000, gain=400, focus=120))
        assert got == CameraSettings(exposure_us=5_000, gain=400.0, focus=120) == cam.settings
        (ae,) = controls_with(dev, Command.AE_MANUAL)
        assert ns_from_timedelta(ae.getExposureTime()) == 5_000_000 and ae.getSensitivity() == 400
        (lens,) = controls_with(dev, Command.MOVE_LENS)
        assert lens.getLensPosition() == 120
        m = cam.grab().metadata
        assert (m["exposure_us"], m["iso"], m["lens_position"]) == (5_000, 400, 120)
        # exposure alone keeps the ISO the camera has
        got = cam.configure(CameraSettings(exposure_us=2_500))
        assert got.exposure_us == 2_500 and got.gain == 400.0
        assert controls_with(dev, Command.AE_MANUAL)[-1].getSensitivity() == 400


def test_configure_exposure_alone_freezes_the_current_iso(bus, make):
    dev = bus.devices[ID_A]
    with make() as cam:
        got = cam.configure(CameraSettings(exposure_us=3_000))
        assert got == CameraSettings(exposure_us=3_000, gain=200.0)
        assert controls_with(dev, Command.AE_MANUAL)[-1].getSensitivity() == 200
        assert not controls_with(dev, Command.MOVE_LENS, timeout_s=0.05)


def test_refused_settings_raise_setting_error(bus, make):
    dev = bus.devices[ID_A]
    with make(name="cam0") as cam:
        cam.configure(CameraSettings(exposure_us=4_000, gain=100))
        # the sensor clamps the exposure to its frame time: it did not take
        with pytest.raises(SettingError, match=r"^cam0: OAK .*exposure_us 50000 asked, the camera reports 33000"):
            cam.configure(CameraSettings(exposure_us=50_000))
        assert cam.settings.exposure_us == 4_000  # unchanged after a refusal
        # out of range: refused before anything is sent
        n = len(dev.received)
        with pytest.raises(SettingError, match=r"^cam0: gain must be an ISO in \[100, 1600\], got 3200"):
            cam.configure(CameraSettings(gain=3200))
        with pytest.raises(SettingError, match="focus must be a lens position"):
            cam.configure(CameraSettings(focus=300))
        assert len(dev.received) == n


def test_focus_on_a_fixed_focus_camera_is_refused(bus, make):
    bus.devices[ID_B] = dev = FakeDevice(ID_B, "1.2", has_autofocus=False)
    with make(ID_B, name="wide") as cam:
        with pytest.raises(SettingError, match="^wide: the camera on CAM_A has a fixed-focus lens"):
            cam.configure(CameraSettings(focus=90))
    assert not controls_with(dev, Command.MOVE_LENS, timeout_s=0.05)


def test_focus_that_does_not_move_raises(bus, make):
    bus.devices[ID_A].lens_works = False  # the motor is stuck
    with make(settle_frames=4) as cam:
        with pytest.raises(SettingError, match="lens position 90 asked, the camera reports 100 after 4 frames"):
            cam.configure(CameraSettings(focus=90))


def test_resolution_rebuilds_the_pipeline(bus, make):
    dev = bus.devices[ID_A]
    with make() as cam:
        got = cam.configure(CameraSettings(resolution=(32, 24)))
        assert got.resolution == (32, 24) and cam.grab().shape == (24, 32, 3)
    assert [r.resolution for r in dev.requests] == [None, (32, 24)] and dev.connects == 2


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
    with make(settle_frames=3) as cam:
        cam.set_trigger_mode("external")
        settle(cam, dev, Command.EXTERNAL_TRIGGER)
        dev.pulse(2)  # two triggered frames wait in the host queue, with the old exposure
        deadline = time.monotonic() + 2
        while cam._frames.getSize() < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        cam.configure(CameraSettings(exposure_us=6_000, gain=300))
        controls_with(dev, Command.AE_MANUAL)
        dev.pulse(3)  # the third new frame shows the new exposure
        metas = [cam.grab().metadata for _ in range(5)]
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
