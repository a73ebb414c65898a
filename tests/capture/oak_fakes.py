"""A fake OAK for the OAKDriver tests (test_capture_oak.py, test_capture_oak_loss.py).

No OAK is needed: each fake device is a ``dai.node.ThreadedHostNode`` in a device-less
``dai.Pipeline(False)`` that sends real ``dai.ImgFrame`` messages (sequence numbers, timestamps,
exposure metadata) and takes the real ``dai.CameraControl`` messages the driver sends, applying
them to the frames it makes next, a couple of frames late, as a sensor does. Device discovery is
faked at the depthai boundary (``dai.Device.getAllConnectedDevices``, returning real
``dai.DeviceInfo``). An unplug stops the pipeline from inside (what depthai 3 does when the only
device of a pipeline with ``setStopOnDeviceLoss(True)`` is lost), which closes the real host queues.
The test modules import it after ``pytest.importorskip("depthai")``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from datetime import timedelta

import numpy as np
import pytest

dai = pytest.importorskip("depthai")

from panocal.capture.base import DeviceLost, monotonic_ns  # noqa: E402
from panocal.capture.oak import OAKDriver, OakSource, SourceHandle, ns_from_timedelta  # noqa: E402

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


