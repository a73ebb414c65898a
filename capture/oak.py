"""OAK (Luxonis) cameras through depthai 3.x.

:class:`OAKDriver` opens one camera socket of one OAK device and streams full-resolution frames. The
depthai 3 pipeline is ``Camera`` node -> ``requestFullResolutionOutput()`` -> an output queue on the
host, with a ``CameraControl`` input queue on ``Camera.inputControl`` for runtime settings. (There are
no XLinkIn/XLinkOut nodes in depthai 3: the XLink bridges are created by the pipeline.)

- Devices: :meth:`OAKDriver.list_devices` lists the connected devices (id, name, state);
  ``OAKDriver("14442C10814B0AD100")`` opens that device (its id, or its USB/IP name),
  ``OAKDriver()`` the first one. An id that is not connected raises :class:`DeviceNotFound`.
- Settings: manual exposure (µs) and ISO (``CameraControl.setManualExposure``) and manual focus
  (``setManualFocus``, lens position 0-255) are sent on the control queue and read back from the
  frames' metadata (``ImgFrame.getExposureTime / getSensitivity / getLensPosition``). A value that
  does not show up within ``settle_frames`` frames raises :class:`SettingError`; the frames read
  while waiting are not handed out (expect a sequence gap after ``configure``). In external-trigger
  mode, where frames come only with pulses, ``configure`` does not wait: the settings are checked
  on the next triggered frames, and ``grab`` raises :class:`SettingError` if they do not show.
  Exposure and ISO are set together: setting one keeps the other at the camera's current value.
  A new ``resolution`` rebuilds the pipeline with ``Camera.requestOutput(size)``.
- Frames: BGR uint8 (H, W, 3) from ``ImgFrame.getCvFrame()``, or (H, W) grey for a mono sensor.
  The timestamp is ``ImgFrame.getTimestamp()``, which depthai keeps on the host's steady clock
  (``dai::Clock`` = ``std::chrono::steady_clock`` = ``CLOCK_MONOTONIC`` = :func:`monotonic_ns`), taken
  at the start of the exposure by default (``timestamp_at``). The metadata carry ``exposure_us``,
  ``iso`` (and ``gain``, the same value), ``lens_position`` (and ``focus``), ``device_id``,
  ``device_timestamp_ns`` (``getTimestampDevice()``, the device's own clock), ``socket``,
  ``frame_type`` and ``fsync``. ``sequence`` is ``ImgFrame.getSequenceNum()``: a gap means frames
  were dropped, on the device or because the host queue (``queue_size`` frames) overflowed.
- External trigger: ``set_trigger_mode("external")`` puts the sensor on its FSIN input. With
  ``fsync="snapshot"`` (the default) every trigger pulse takes one frame
  (``CameraControl.setExternalTrigger(1, 0)``); with ``fsync="continuous"`` the sensor free-runs
  locked to a pulse train at its frame rate (``setFrameSyncMode(FrameSyncMode.INPUT)``). The command
  goes on the control queue at once and in ``Camera.initialControl`` at every (re)open; frames
  queued before the switch are dropped. ``set_trigger_mode("free")`` sends ``FrameSyncMode.OFF``.
- Device loss: the pipeline is told to stop when its device is lost (``setStopOnDeviceLoss(True)``,
  with depthai's own reconnection turned off), so an unplugged camera closes the host queues
  (``MessageQueue.QueueException``: "MessageQueue was closed"); XLink errors come as
  ``RuntimeError``. Both become :class:`DeviceLost`, and ``reconnect()`` reopens the same device
  and re-applies the settings and the trigger mode.

The depthai side sits behind an :class:`OakSource` (``connect`` gives a pipeline, ``build`` the
frame output and the control input): :class:`DeviceSource` is the real camera; tests put a depthai
host node in its place, so that real ``ImgFrame``, ``CameraControl`` and queue objects flow through
the driver.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, Callable, Literal

import cv2
import depthai as dai

from panocal.capture.base import (
    CameraSettings,
    CaptureError,
    CaptureTimeout,
    DeviceLost,
    DeviceNotFound,
    Driver,
    Frame,
    SettingError,
    as_image,
)

__all__ = ["OAKDriver", "OakDeviceInfo", "OakSource", "DeviceSource", "SourceRequest", "SourceHandle",
           "ns_from_timedelta", "ISO_RANGE", "LENS_RANGE"]

#: ISO range of ``CameraControl.setManualExposure`` ("usual range 100..1600").
ISO_RANGE = (100, 1600)
#: lens position range of ``CameraControl.setManualFocus``.
LENS_RANGE = (0, 255)

_OFFSETS = {"start": dai.CameraExposureOffset.START, "middle": dai.CameraExposureOffset.MIDDLE,
            "end": dai.CameraExposureOffset.END}
# what depthai raises when a device or its queues go away
_LOST_ERRORS = (dai.MessageQueue.QueueException, RuntimeError)


def ns_from_timedelta(td: timedelta) -> int:
    """A depthai timestamp or duration (a ``timedelta``, µs resolution) in integer ns.

    >>> ns_from_timedelta(timedelta(seconds=2, microseconds=5))
    2000005000
    """
    return ((td.days * 86_400 + td.seconds) * 1_000_000 + td.microseconds) * 1_000


def _us(td: timedelta) -> int:
    return ns_from_timedelta(td) // 1_000


@dataclass(frozen=True)
class OakDeviceInfo:
    """One connected OAK device, as :meth:`OAKDriver.list_devices` reports it.

    Attributes
    ----------
    device_id : the device id (MxId on RVC2), e.g. ``"14442C10814B0AD100"``.
    name : USB port path (``"1.3"``) or IP address.
    state : XLink state, e.g. ``"X_LINK_UNBOOTED"`` (free) or ``"X_LINK_BOOTED"`` (in use).
    protocol : e.g. ``"X_LINK_USB_VSC"``, ``"X_LINK_TCP_IP"``.
    platform : e.g. ``"X_LINK_MYRIAD_X"`` (RVC2), ``"X_LINK_RVC4"``.
    """

    device_id: str
    name: str
    state: str
    protocol: str = ""
    platform: str = ""

    @classmethod
    def from_dai(cls, info: "dai.DeviceInfo") -> "OakDeviceInfo":
        return cls(device_id=info.getDeviceId(), name=info.name, state=info.state.name,
                   protocol=info.protocol.name, platform=info.platform.name)


@dataclass(frozen=True)
class SourceRequest:
    """What the driver asks an :class:`OakSource` to build.

    Attributes
    ----------
    socket : the camera socket, e.g. ``dai.CameraBoardSocket.CAM_A``.
    resolution : (width, height) of the frames, px, or None for the sensor's full resolution.
    fps : sensor frame rate, Hz, or None for depthai's choice.
    frame_type : ``dai.ImgFrame.Type`` of the output, or None for depthai's choice.
    initial : applies the driver's start-up commands (trigger mode, manual settings) to a
        ``dai.CameraControl`` (the Camera node's ``initialControl``).
    label : the camera's name and device, for error messages.
    """

    socket: Any
    resolution: tuple[int, int] | None
    fps: float | None
    frame_type: Any
    initial: Callable[[Any], None]
    label: str = "oak"


@dataclass
class SourceHandle:
    """What an :class:`OakSource` built in the pipeline.

    Attributes
    ----------
    frames : the ``dai.Node.Output`` that sends the ``ImgFrame`` messages.
    control : the ``dai.Node.Input`` that takes ``CameraControl`` messages.
    mono : the sensor is monochrome (frames are handed out as (H, W) grey).
    has_autofocus : the lens has a focus motor (manual focus is refused otherwise).
    sensor : sensor name, for the metadata.
    """

    frames: Any
    control: Any
    mono: bool = False
    has_autofocus: bool = True
    sensor: str = ""


class OakSource:
    """Where the driver's pipeline and camera node come from. Subclasses implement both methods."""

    def connect(self, info: "dai.DeviceInfo") -> tuple["dai.Pipeline", Any]:
        """Connect to the device; return ``(pipeline, device)`` (device may be None)."""
        raise NotImplementedError

    def build(self, pipeline: "dai.Pipeline", device: Any, request: SourceRequest) -> SourceHandle:
        """Create the camera in ``pipeline``; return its frame output and control input."""
        raise NotImplementedError


class DeviceSource(OakSource):
    """A real OAK: ``dai.Device`` + ``dai.Pipeline(device)`` + a ``dai.node.Camera``."""

    def connect(self, info):
        device = dai.Device(info)
        # reconnection is the driver's job (Driver.reconnect); with depthai's own off, a lost device
        # stops the pipeline at once instead of leaving its streams idle while it retries
        if hasattr(device, "setMaxReconnectionAttempts"):
            device.setMaxReconnectionAttempts(0)
        return dai.Pipeline(device), device

    def build(self, pipeline, device, request):
        features = {f.socket: f for f in device.getConnectedCameraFeatures()} if device is not None else {}
        feature = features.get(request.socket)
        if features and feature is None:
            raise DeviceNotFound(f"{request.label}: no camera on socket {request.socket.name}; the device has "
                                 f"{', '.join(s.name for s in features) or 'none'}")
        cam = pipeline.create(dai.node.Camera).build(request.socket, sensorFps=request.fps)
        request.initial(cam.initialControl)
        if request.resolution is None:
            frames = cam.requestFullResolutionOutput(type=request.frame_type, fps=request.fps)
        else:
            frames = cam.requestOutput(tuple(int(v) for v in request.resolution), type=request.frame_type,
                                       fps=request.fps)
        mono = False
        has_af = True
        sensor = ""
        if feature is not None:
            types = list(feature.supportedTypes)
            mono = dai.CameraSensorType.MONO in types and dai.CameraSensorType.COLOR not in types
            has_af = bool(feature.hasAutofocus)
            sensor = str(feature.sensorName)
        return SourceHandle(frames=frames, control=cam.inputControl, mono=mono, has_autofocus=has_af,
                            sensor=sensor)


@dataclass
class _Pending:
    """Settings sent in external-trigger mode, checked on the frames as they come."""

    wanted: CameraSettings
    frames_left: int
    skip: int = 0  # frames already in the host queue when the settings were sent


class OAKDriver(Driver):
    """One camera socket of one OAK device (depthai 3).

    Parameters
    ----------
    device_id : device id (MxId) or USB/IP name; None opens the first connected device (and
        sticks to it on reconnection).
    name : the camera's name (frames carry it); default ``"oak-<device_id>"`` or ``"oak"``.
    socket : camera socket, ``"CAM_A"`` (the default), ``"CAM_B"``, ... or a ``dai.CameraBoardSocket``.
    fps : sensor frame rate, Hz; None lets depthai choose.
    frame_type : ``dai.ImgFrame.Type`` name of the output (e.g. ``"NV12"``); None lets depthai choose.
    fsync : how ``"external"`` trigger mode uses FSIN: ``"snapshot"`` (a frame per pulse) or
        ``"continuous"`` (free-running, locked to a pulse train at the frame rate).
    timestamp_at : which instant of the exposure the timestamps give: ``"start"``, ``"middle"``, ``"end"``.
    queue_size : host queue length, frames; older frames are dropped when it is full.
    settle_frames : frames to wait for a setting to show in the metadata before :class:`SettingError`.
    settle_timeout_s : longest wait for those frames, s.
    source : where the pipeline and the camera come from; default :class:`DeviceSource`.
    """

    trigger_modes = ("free", "external")

    def __init__(self, device_id: str | None = None, name: str | None = None, *, socket: Any = "CAM_A",
                 fps: float | None = None, frame_type: str | None = None,
                 fsync: Literal["snapshot", "continuous"] = "snapshot",
                 timestamp_at: Literal["start", "middle", "end"] = "start", queue_size: int = 4,
                 settle_frames: int = 10, settle_timeout_s: float = 3.0, source: OakSource | None = None):
        super().__init__(name if name is not None else (f"oak-{device_id}" if device_id else "oak"))
        self.device_id = None if device_id is None else str(device_id)
        if isinstance(socket, str):
            try:
                socket = dai.CameraBoardSocket.__members__[socket.upper()]
            except KeyError:
                raise SettingError(f"{self.name}: unknown camera socket {socket!r}; expected one of "
                                   f"{', '.join(dai.CameraBoardSocket.__members__)}") from None
        self.socket = socket
        self.fps = None if fps is None else float(fps)
        if frame_type is not None and frame_type not in dai.ImgFrame.Type.__members__:
            raise SettingError(f"{self.name}: unknown frame type {frame_type!r}")
        self.frame_type = None if frame_type is None else dai.ImgFrame.Type.__members__[frame_type]
        if fsync not in ("snapshot", "continuous"):
            raise SettingError(f"{self.name}: fsync must be 'snapshot' or 'continuous', got {fsync!r}")
        self.fsync = fsync
        if timestamp_at not in _OFFSETS:
            raise SettingError(f"{self.name}: timestamp_at must be one of {', '.join(_OFFSETS)}, got {timestamp_at!r}")
        self.timestamp_at = timestamp_at
        self.queue_size = int(queue_size)
        self.settle_frames = int(settle_frames)
        self.settle_timeout_s = float(settle_timeout_s)
        self.source = source if source is not None else DeviceSource()
        self.device_info: OakDeviceInfo | None = None  # the device opened (kept for reconnection)
        self._pipeline = None
        self._device = None
        self._frames = None  # host output queue (ImgFrame)
        self._control = None  # host input queue (CameraControl)
        self._handle: SourceHandle | None = None
        self._built_resolution: tuple[int, int] | None = None
        self._device_trigger = "free"
        self._last: dict[str, Any] | None = None  # metadata of the newest frame seen
        self._pending: _Pending | None = None

    # ---- discovery ----------------------------------------------------------------------------
    @staticmethod
    def list_devices() -> list[OakDeviceInfo]:
        """The OAK devices connected to this host (free or in use), from
        ``dai.Device.getAllConnectedDevices()``."""
        return [OakDeviceInfo.from_dai(i) for i in dai.Device.getAllConnectedDevices()]

    def _find(self) -> "dai.DeviceInfo":
        wanted = self.device_info.device_id if self.device_info is not None else self.device_id
        infos = list(dai.Device.getAllConnectedDevices())
        if wanted is None:
            if not infos:
                raise DeviceNotFound(f"{self.name}: no OAK device connected")
            return infos[0]
        for info in infos:
            if wanted in (info.getDeviceId(), info.name):
                return info
        have = ", ".join(f"{i.getDeviceId()} ({i.name})" for i in infos) or "none"
        raise DeviceNotFound(f"{self.name}: OAK device {wanted} not found; connected: {have}")

    # ---- lifecycle ----------------------------------------------------------------------------
    @property
    def _label(self) -> str:
        dev = self.device_info.device_id if self.device_info else (self.device_id or "(first device)")
        return f"{self.name}: OAK {dev}"

    def _open(self) -> None:
        info = self._find()
        try:
            pipeline, device = self.source.connect(info)
        except CaptureError:
            raise
        except Exception as exc:
            raise DeviceNotFound(f"{self.name}: could not connect to OAK {info.getDeviceId()}: {exc}") from exc
        self._pipeline, self._device = pipeline, device
        self.device_info = OakDeviceInfo.from_dai(info)
        resolution = self.settings.resolution
        trigger = self.trigger_mode
        try:
            if hasattr(pipeline, "setStopOnDeviceLoss"):  # depthai >= 3.12
                pipeline.setStopOnDeviceLoss(True)
            request = SourceRequest(socket=self.socket, resolution=resolution, fps=self.fps,
                                    frame_type=self.frame_type, label=self._label,
                                    initial=lambda ctrl: self._initial_commands(ctrl, trigger))
            self._handle = self.source.build(pipeline, device, request)
            self._frames = self._handle.frames.createOutputQueue(maxSize=self.queue_size, blocking=False)
            self._control = self._handle.control.createInputQueue(maxSize=8, blocking=False)
            pipeline.start()
        except CaptureError:
            self._teardown()
            raise
        except Exception as exc:
            self._teardown()
            raise CaptureError(f"{self._label}: the pipeline did not start: {exc}") from exc
        self._built_resolution = resolution
        self._device_trigger = trigger
        self._last = None
        self._pending = None

    def _initial_commands(self, ctrl, trigger: str) -> None:
        """The start-up commands: the trigger mode and the manual settings already chosen."""
        if trigger == "external":
            self._trigger_commands(ctrl, "external")
        s = self.settings
        if s.exposure_us is not None and s.gain is not None:
            ctrl.setManualExposure(int(s.exposure_us), int(round(s.gain)))
        if s.focus is not None:
            ctrl.setManualFocus(int(s.focus))

    def _close(self) -> None:
        self._teardown()

    def _teardown(self) -> None:
        pipeline, device = self._pipeline, self._device
        self._pipeline = self._device = self._frames = self._control = self._handle = None
        self._pending = None
        if pipeline is not None:
            try:
                pipeline.stop()
                pipeline.wait()
            except Exception:  # already stopped by a device loss, or the device is gone
                pass
        if device is not None:
            try:
                device.close()
            except Exception:
                pass

    # ---- frames -------------------------------------------------------------------------------
    def _next(self, timeout_s: float):
        """The next ImgFrame from the host queue, or None on timeout; raises DeviceLost."""
        if self._frames is None:
            raise DeviceLost(f"{self._label} is not streaming (lost or closed)")
        try:
            msg = self._frames.get(timedelta(seconds=max(float(timeout_s), 0.0)))
        except _LOST_ERRORS as exc:
            raise DeviceLost(f"{self._label} lost: {exc}") from exc
        if msg is None and self._pipeline is not None and not self._pipeline.isRunning():
            raise DeviceLost(f"{self._label} lost: its pipeline stopped")
        return msg

    def _grab(self, timeout_s: float) -> Frame:
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self._next(deadline - time.monotonic())
            if msg is None:
                external = self._device_trigger == "external"
                hint = " (external trigger mode: was a trigger pulse sent?)" if external else ""
                raise CaptureTimeout(f"{self._label}: no frame within {timeout_s:g} s{hint}")
            if isinstance(msg, dai.ImgFrame):
                break
        frame = self._frame(msg)
        if self._pending is not None:
            self._check_pending()
        return frame

    def _frame(self, msg) -> Frame:
        offset = _OFFSETS[self.timestamp_at]
        image = msg.getCvFrame()
        if self._handle is not None and self._handle.mono and image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        meta = self._metadata(msg)
        meta["device_timestamp_ns"] = ns_from_timedelta(msg.getTimestampDevice(offset))
        meta["frame_type"] = msg.getType().name
        meta["fsync"] = msg.getFsync().name
        meta["socket"] = self.socket.name
        meta["source"] = "oak"
        if self._handle is not None and self._handle.sensor:
            meta["sensor"] = self._handle.sensor
        return Frame(image=as_image(image), camera=self.name, timestamp_ns=ns_from_timedelta(msg.getTimestamp(offset)),
                     sequence=int(msg.getSequenceNum()), metadata=meta)

    def _metadata(self, msg) -> dict[str, Any]:
        """The camera settings a frame reports (and remembers them as the newest)."""
        lens = int(msg.getLensPosition())
        iso = int(msg.getSensitivity())
        meta = {"exposure_us": _us(msg.getExposureTime()), "iso": iso, "gain": float(iso),
                "lens_position": lens if lens >= 0 else None, "focus": lens if lens >= 0 else None,
                "width": int(msg.getWidth()), "height": int(msg.getHeight()),
                "device_id": self.device_info.device_id if self.device_info else None}
        self._last = meta
        return meta

    # ---- settings -----------------------------------------------------------------------------
    def _check_ranges(self, s: CameraSettings) -> None:
        if s.exposure_us is not None and (int(s.exposure_us) != s.exposure_us or s.exposure_us < 1):
            raise SettingError(f"{self.name}: exposure_us must be an integer >= 1 µs, got {s.exposure_us!r}")
        if s.gain is not None and not ISO_RANGE[0] <= s.gain <= ISO_RANGE[1]:
            raise SettingError(f"{self.name}: gain must be an ISO in [{ISO_RANGE[0]}, {ISO_RANGE[1]}], got {s.gain!r}")
        if s.focus is not None:
            if int(s.focus) != s.focus or not LENS_RANGE[0] <= s.focus <= LENS_RANGE[1]:
                raise SettingError(f"{self.name}: focus must be a lens position in [{LENS_RANGE[0]}, {LENS_RANGE[1]}], "
                                   f"got {s.focus!r}")
            if self._handle is not None and not self._handle.has_autofocus:
                raise SettingError(f"{self.name}: the camera on {self.socket.name} has a fixed-focus lens; "
                                   f"focus {s.focus} refused")
        if s.resolution is not None:
            if len(s.resolution) != 2 or any(int(v) != v or v < 2 for v in s.resolution):
                raise SettingError(f"{self.name}: resolution must be (width, height) in px, got {s.resolution!r}")

    def _apply(self, settings: CameraSettings) -> CameraSettings:
        self._check_ranges(settings)
        if settings.resolution != self._built_resolution:
            # a new output size needs a new pipeline; _open builds it from self.settings
            previous = self.settings
            self.settings = settings
            try:
                self._teardown()
                self._open()
            finally:
                self.settings = previous
        ctrl = dai.CameraControl()
        sent = False
        wanted = settings
        if settings.exposure_us is not None or settings.gain is not None:
            exposure_us, iso = settings.exposure_us, settings.gain
            if exposure_us is None or iso is None:
                # depthai sets exposure and ISO together: keep the other one where the camera has it
                current = self._current()
                exposure_us = current["exposure_us"] if exposure_us is None else exposure_us
                iso = current["iso"] if iso is None else iso
                iso = min(max(iso, ISO_RANGE[0]), ISO_RANGE[1])
                wanted = CameraSettings(exposure_us=int(exposure_us), gain=float(iso), focus=settings.focus,
                                        resolution=settings.resolution)
            ctrl.setManualExposure(int(exposure_us), int(round(iso)))
            sent = True
        if settings.focus is not None:
            ctrl.setManualFocus(int(settings.focus))
            sent = True
        if sent:
            self._send(ctrl)
        if self._device_trigger == "external":
            # frames come only on trigger pulses: check the settings on the frames as they come
            queued = self._frames.getSize() if self._frames is not None else 0
            self._pending = _Pending(wanted, self.settle_frames, queued) if sent or wanted.resolution else None
            return wanted
        return self._read_back(wanted)

    def _current(self) -> dict[str, Any]:
        """The camera's current exposure and ISO (newest frame, or the next one)."""
        if self._last is not None:
            return self._last
        if self._device_trigger != "external":
            msg = self._next(self.settle_timeout_s)
            if isinstance(msg, dai.ImgFrame):
                return self._metadata(msg)
        return {"exposure_us": 10_000, "iso": ISO_RANGE[0]}

    def _send(self, ctrl) -> None:
        if self._control is None:
            raise DeviceLost(f"{self._label} is not streaming (lost or closed)")
        try:
            self._control.send(ctrl)
        except _LOST_ERRORS as exc:
            raise DeviceLost(f"{self._label} lost while sending a camera control: {exc}") from exc

    def _read_back(self, wanted: CameraSettings) -> CameraSettings:
        deadline = time.monotonic() + self.settle_timeout_s
        seen = 0
        got: dict[str, Any] | None = None
        while seen < self.settle_frames:
            msg = self._next(deadline - time.monotonic())
            if msg is None:
                break
            if not isinstance(msg, dai.ImgFrame):
                continue
            seen += 1
            got = self._metadata(msg)
            if not self._mismatches(wanted, got):
                return self._as_read(wanted, got)
        if got is None:
            raise SettingError(f"{self._label}: no frame within {self.settle_timeout_s:g} s to read the settings back")
        raise SettingError(f"{self._label}: " + "; ".join(self._mismatches(wanted, got))
                           + f" after {seen} frames")

    def _check_pending(self) -> None:
        pending, got = self._pending, self._last
        if pending.skip > 0:  # made before the settings were sent
            pending.skip -= 1
            return
        if not self._mismatches(pending.wanted, got):
            self._pending = None
            self.settings = self._as_read(pending.wanted, got)
            return
        pending.frames_left -= 1
        if pending.frames_left <= 0:
            self._pending = None
            raise SettingError(f"{self._label}: " + "; ".join(self._mismatches(pending.wanted, got))
                               + f" after {self.settle_frames} frames")

    @staticmethod
    def _mismatches(wanted: CameraSettings, got: dict[str, Any]) -> list[str]:
        """What the frame's metadata show different from ``wanted`` (sensor rounding allowed)."""
        out = []
        if wanted.exposure_us is not None and abs(got["exposure_us"] - wanted.exposure_us) > max(
                0.03 * wanted.exposure_us, 50):
            out.append(f"exposure_us {wanted.exposure_us} asked, the camera reports {got['exposure_us']}")
        if wanted.gain is not None and abs(got["iso"] - wanted.gain) > max(0.05 * wanted.gain, 10):
            out.append(f"ISO {wanted.gain:g} asked, the camera reports {got['iso']}")
        if wanted.focus is not None and (got["lens_position"] is None or abs(got["lens_position"] - wanted.focus) > 2):
            out.append(f"lens position {wanted.focus} asked, the camera reports {got['lens_position']}")
        if wanted.resolution is not None and (got["width"], got["height"]) != tuple(wanted.resolution):
            out.append(f"resolution {tuple(wanted.resolution)} asked, the frames are {(got['width'], got['height'])}")
        return out

    @staticmethod
    def _as_read(wanted: CameraSettings, got: dict[str, Any]) -> CameraSettings:
        return CameraSettings(
            exposure_us=None if wanted.exposure_us is None else int(got["exposure_us"]),
            gain=None if wanted.gain is None else float(got["iso"]),
            focus=None if wanted.focus is None else int(got["lens_position"]),
            resolution=None if wanted.resolution is None else (int(got["width"]), int(got["height"])))

    # ---- trigger ------------------------------------------------------------------------------
    def _trigger_commands(self, ctrl, mode: str) -> None:
        if mode == "external":
            if self.fsync == "snapshot":
                ctrl.setExternalTrigger(1, 0)  # one frame per FSIN pulse, none discarded
            else:
                ctrl.setFrameSyncMode(dai.CameraControl.FrameSyncMode.INPUT)
        else:
            ctrl.setFrameSyncMode(dai.CameraControl.FrameSyncMode.OFF)

    def _set_trigger_mode(self, mode: str) -> None:
        if mode not in self.trigger_modes:
            raise SettingError(f"{self.name}: trigger mode {mode!r} not supported")
        ctrl = dai.CameraControl()
        self._trigger_commands(ctrl, mode)
        self._send(ctrl)
        self._device_trigger = mode
        self._last = None
        # the frames queued so far belong to the old mode
        try:
            while self._frames.tryGet() is not None:
                pass
        except _LOST_ERRORS as exc:
            raise DeviceLost(f"{self._label} lost: {exc}") from exc
