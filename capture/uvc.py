"""UVC (USB Video Class) cameras through OpenCV's ``cv2.VideoCapture``.

A :class:`UVCDriver` opens a camera by index (``0``), by device path (``"/dev/video2"``, or a stable
``/dev/v4l/by-id/...`` link, the better choice for a rig) or, for replays and tests, a video file.
The backend defaults to V4L2 on Linux and to ``CAP_ANY`` elsewhere (and for files).

Settings (:class:`~panocal.capture.base.CameraSettings`) go through ``VideoCapture.set`` and are
read back with ``VideoCapture.get``; a value the device refuses (``set`` returns false) or reports
differently raises :class:`~panocal.capture.base.SettingError` naming the property, what was
asked and what the device reports. In order:

* ``resolution``: ``CAP_PROP_FRAME_WIDTH`` / ``CAP_PROP_FRAME_HEIGHT``; V4L2 picks the nearest
  mode it has, so a size the camera does not offer fails the check;
* ``exposure_us``: manual exposure, ``CAP_PROP_AUTO_EXPOSURE`` set to the manual value first
  (V4L2 ``V4L2_CID_EXPOSURE_AUTO``: 1 = manual, 3 = aperture priority, i.e. auto), then
  ``CAP_PROP_EXPOSURE``, which V4L2 maps to ``V4L2_CID_EXPOSURE_ABSOLUTE`` in units of 100 µs
  (``exposure_us=5000`` is sent as 50). OpenCV passes raw V4L2 values unless the environment sets
  ``OPENCV_VIDEOIO_V4L_RANGE_NORMALIZED``, which this driver does not support. Other backends have
  their own exposure units (DirectShow and MSMF use log2 seconds, camera-dependent), so there
  ``exposure_us`` needs ``exposure_unit_us=`` or raises;
* ``gain``: ``CAP_PROP_GAIN`` in the driver's native unit (V4L2 ``V4L2_CID_GAIN``);
* ``focus``: ``CAP_PROP_AUTOFOCUS`` off, then ``CAP_PROP_FOCUS`` in the native unit
  (V4L2 ``V4L2_CID_FOCUS_ABSOLUTE``).

A field left ``None`` is not touched. Read-backs match when they are within half a native unit
(V4L2 controls are integers; OpenCV rounds what it sends).

Frames (:class:`~panocal.capture.base.Frame`) are BGR uint8 as OpenCV decodes them. The timestamp
is the V4L2 buffer time (``CAP_PROP_POS_MSEC``; uvcvideo stamps buffers on ``CLOCK_MONOTONIC``,
the clock of :func:`~panocal.capture.base.monotonic_ns`) when the backend is V4L2 and the value
is a plausible time of the last 30 s; otherwise (other backends, files, where ``POS_MSEC`` is a
position in the stream) the host monotonic time when ``read()`` returned. ``metadata`` says which
(``timestamp_source``: ``"device"`` or ``"host"``). ``sequence`` counts the frames this driver
has delivered (OpenCV exposes no device frame counter), across reconnections.

A ``read()`` that fails on an open device raises :class:`~panocal.capture.base.DeviceLost`
(``reconnect()`` reopens and re-applies the settings); on a video file it is the end of the
stream: :class:`~panocal.capture.base.CaptureTimeout`, with :attr:`UVCDriver.exhausted` set.
V4L2 reads block up to OpenCV's select timeout (``OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT``, 10 s),
which ``grab(timeout_s)`` cannot shorten.

:func:`list_devices` lists the V4L2 nodes on Linux.
"""

from __future__ import annotations

import math
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2

from panocal.capture.base import (
    CameraSettings, DeviceLost, DeviceNotFound, Driver, EndOfStream, Frame, SettingError, as_image, monotonic_ns,
)
from panocal.errors import ParameterError

__all__ = ["UVCDriver", "UVCDeviceInfo", "list_devices", "BACKENDS", "V4L2_EXPOSURE_UNIT_US",
           "V4L2_EXPOSURE_MANUAL", "V4L2_EXPOSURE_AUTO"]

#: backend names accepted by ``UVCDriver(backend=...)``
BACKENDS = {
    "any": cv2.CAP_ANY, "v4l2": cv2.CAP_V4L2, "ffmpeg": cv2.CAP_FFMPEG, "gstreamer": cv2.CAP_GSTREAMER,
    "msmf": cv2.CAP_MSMF, "dshow": cv2.CAP_DSHOW, "avfoundation": cv2.CAP_AVFOUNDATION,
}
#: one unit of V4L2's ``exposure_absolute`` (``CAP_PROP_EXPOSURE`` on the V4L2 backend), µs
V4L2_EXPOSURE_UNIT_US = 100.0
#: ``V4L2_CID_EXPOSURE_AUTO`` menu values (``CAP_PROP_AUTO_EXPOSURE`` on the V4L2 backend)
V4L2_EXPOSURE_MANUAL = 1
V4L2_EXPOSURE_AUTO = 3  # V4L2_EXPOSURE_APERTURE_PRIORITY, what UVC cameras call auto

READBACK_TOLERANCE = 0.5      # native units: V4L2 controls are integers and OpenCV rounds
DEVICE_TIME_MAX_AGE_NS = 30_000_000_000   # a V4L2 timestamp older than this is not trusted
DEVICE_TIME_MAX_AHEAD_NS = 5_000_000      # ... nor one this far in the future

_PROP_NAMES = {
    cv2.CAP_PROP_FRAME_WIDTH: "CAP_PROP_FRAME_WIDTH", cv2.CAP_PROP_FRAME_HEIGHT: "CAP_PROP_FRAME_HEIGHT",
    cv2.CAP_PROP_AUTO_EXPOSURE: "CAP_PROP_AUTO_EXPOSURE", cv2.CAP_PROP_EXPOSURE: "CAP_PROP_EXPOSURE",
    cv2.CAP_PROP_GAIN: "CAP_PROP_GAIN", cv2.CAP_PROP_AUTOFOCUS: "CAP_PROP_AUTOFOCUS",
    cv2.CAP_PROP_FOCUS: "CAP_PROP_FOCUS",
}


@dataclass(frozen=True)
class UVCDeviceInfo:
    """One V4L2 device node.

    Attributes
    ----------
    path : the node, e.g. ``/dev/video0``.
    index : N of ``/dev/videoN`` (what ``cv2.VideoCapture(N)`` opens).
    name : the driver's name for the camera (sysfs ``name``), "" if unknown.
    node_index : sysfs ``index``: which node of its camera this is; uvcvideo gives each camera a
        capture node (0) and a metadata node (1) that delivers no images. None if unknown.
    """

    path: str
    index: int
    name: str = ""
    node_index: int | None = None


def list_devices(dev_dir: str | os.PathLike = "/dev",
                 sysfs_dir: str | os.PathLike = "/sys/class/video4linux") -> list[UVCDeviceInfo]:
    """The ``/dev/video*`` nodes, sorted by number, with their sysfs names; [] off Linux.

    ``dev_dir`` and ``sysfs_dir`` are where to look (tests point them elsewhere).
    """
    if not sys.platform.startswith("linux"):
        return []
    out = []
    for p in Path(dev_dir).glob("video*"):
        m = re.fullmatch(r"video(\d+)", p.name)
        if not m:
            continue
        sysfs = Path(sysfs_dir) / p.name
        name = _read_text(sysfs / "name") or ""
        node = _read_text(sysfs / "index")
        out.append(UVCDeviceInfo(path=str(p), index=int(m.group(1)), name=name,
                                 node_index=int(node) if node and node.isdigit() else None))
    return sorted(out, key=lambda d: d.index)


def _read_text(path: Path) -> str | None:
    try:
        return path.read_text().strip()
    except OSError:
        return None


class UVCDriver(Driver):
    """A UVC camera (or a video file) through ``cv2.VideoCapture``.

    Parameters
    ----------
    device : camera index (``0``), device path (``"/dev/video0"``, ``"/dev/v4l/by-id/..."``) or the
        path of a video file.
    name : the camera's name in frames and messages; default ``uvc<N>`` / the path's file name.
    backend : an OpenCV ``cv2.CAP_*`` constant or a name from :data:`BACKENDS`; default V4L2 for
        cameras on Linux, ``CAP_ANY`` otherwise and for files.
    exposure_unit_us : duration of one ``CAP_PROP_EXPOSURE`` unit, µs; default 100 on V4L2. Other
        backends have no linear unit known to work, so ``exposure_us`` raises there unless it is given.
    manual_exposure_value : the ``CAP_PROP_AUTO_EXPOSURE`` value meaning manual (V4L2: 1).

    Examples
    --------
    >>> cam = UVCDriver("/dev/video0")
    >>> cam.name
    'video0'
    """

    trigger_modes = ("free",)

    def __init__(self, device: int | str | os.PathLike = 0, *, name: str | None = None,
                 backend: int | str | None = None, exposure_unit_us: float | None = None,
                 manual_exposure_value: float = V4L2_EXPOSURE_MANUAL):
        if isinstance(device, str) and device.isdigit():
            device = int(device)
        if isinstance(device, int):
            if device < 0:
                raise ParameterError(f"uvc: device index must be >= 0, got {device}")
            default_name, self._is_file = f"uvc{device}", False
        else:
            device = os.fspath(device)
            default_name, self._is_file = Path(device).name, os.path.isfile(device)
        super().__init__(name if name is not None else default_name)
        self.device = device
        self.api = self._backend(backend)
        if exposure_unit_us is not None and not (math.isfinite(exposure_unit_us) and exposure_unit_us > 0):
            raise ParameterError(f"{self.name}: exposure_unit_us must be > 0 µs, got {exposure_unit_us!r}")
        self._exposure_unit_us = exposure_unit_us
        self.manual_exposure_value = float(manual_exposure_value)
        self._cap = None
        self.backend_name = ""
        self._sequence = 0
        self.exhausted = False  #: True once a video file has no more frames

    def _backend(self, backend: int | str | None) -> int:
        if backend is None:
            linux = sys.platform.startswith("linux")
            return cv2.CAP_V4L2 if linux and not self._is_file else cv2.CAP_ANY
        if isinstance(backend, str):
            if backend.lower() not in BACKENDS:
                raise ParameterError(f"{self.name}: backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
            return BACKENDS[backend.lower()]
        return int(backend)

    @property
    def _desc(self) -> str:
        return f"video file {self.device}" if self._is_file else (
            f"camera index {self.device}" if isinstance(self.device, int) else f"device {self.device}")

    # ---- lifecycle ---------------------------------------------------------------------------
    def _open(self) -> None:
        try:
            cap = cv2.VideoCapture(self.device, self.api)
            opened = cap.isOpened()
        except cv2.error as exc:  # some backends throw instead of returning a closed capture
            raise DeviceNotFound(f"{self.name}: cannot open {self._desc} ({_first_line(exc)})") from None
        if not opened:
            cap.release()
            raise DeviceNotFound(f"{self.name}: cannot open {self._desc} with backend {self._api_label()} "
                                 "(not connected, busy, or not a capture device)")
        self._cap = cap
        try:
            self.backend_name = str(cap.getBackendName())
        except cv2.error:
            self.backend_name = self._api_label()
        self.exhausted = False

    def _close(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()

    def _api_label(self) -> str:
        for k, v in BACKENDS.items():
            if v == self.api:
                return k.upper()
        return str(self.api)

    # ---- frames ------------------------------------------------------------------------------
    def _grab(self, timeout_s: float) -> Frame:
        cap = self._cap
        if self.exhausted:
            raise EndOfStream(f"{self.name}: end of stream ({self._desc} has no more frames)")
        try:
            ok, image = cap.read()
        except cv2.error:
            ok, image = False, None
        t_host = monotonic_ns()
        if not ok or image is None:
            if self._is_file:
                self.exhausted = True
                raise EndOfStream(f"{self.name}: end of stream ({self._desc}: {self._sequence} frames read)")
            raise DeviceLost(f"{self.name}: read failed on {self._desc} (unplugged, or it stopped streaming)")
        pos_msec = float(cap.get(cv2.CAP_PROP_POS_MSEC))
        timestamp_ns, source = self._capture_time(pos_msec, t_host)
        meta = {"device_id": str(self.device), "backend": self.backend_name, "timestamp_source": source,
                "pos_msec": pos_msec, "channel_order": "BGR" if image.ndim == 3 else "grey",
                "source": str(self.device) if self._is_file else "camera"}
        if source == "device":
            meta["device_timestamp_ns"] = timestamp_ns
        for key in ("exposure_us", "gain", "focus"):
            value = getattr(self.settings, key)
            if value is not None:
                meta[key] = value
        frame = Frame(image=as_image(image), camera=self.name, timestamp_ns=timestamp_ns,
                      sequence=self._sequence, metadata=meta)
        self._sequence += 1
        return frame

    def _capture_time(self, pos_msec: float, t_host: int) -> tuple[int, str]:
        """The frame's time on the host monotonic clock, ns, and "device" or "host"."""
        if self._is_file or self.backend_name.upper() != "V4L2" or not (pos_msec > 0 and math.isfinite(pos_msec)):
            return t_host, "host"
        t_dev = int(round(pos_msec * 1e6))
        if t_host - DEVICE_TIME_MAX_AGE_NS <= t_dev <= t_host + DEVICE_TIME_MAX_AHEAD_NS:
            return t_dev, "device"
        return t_host, "host"  # not on CLOCK_MONOTONIC (e.g. uvcvideo clock=realtime)

    # ---- settings ----------------------------------------------------------------------------
    @property
    def exposure_unit_us(self) -> float | None:
        """Duration of one ``CAP_PROP_EXPOSURE`` unit, µs (100 on V4L2), or None if unknown."""
        if self._exposure_unit_us is not None:
            return self._exposure_unit_us
        if self.backend_name.upper() == "V4L2" or (not self.backend_name and self.api == cv2.CAP_V4L2):
            return V4L2_EXPOSURE_UNIT_US
        return None

    def _apply(self, settings: CameraSettings) -> CameraSettings:
        got = {}
        if settings.resolution is not None:
            w, h = (int(v) for v in settings.resolution)
            self._set(cv2.CAP_PROP_FRAME_WIDTH, w, "resolution")
            self._set(cv2.CAP_PROP_FRAME_HEIGHT, h, "resolution")
            rw, rh = self._get(cv2.CAP_PROP_FRAME_WIDTH), self._get(cv2.CAP_PROP_FRAME_HEIGHT)
            if (round(rw), round(rh)) != (w, h):
                raise SettingError(f"{self.name}: resolution did not take: asked {w}x{h}, "
                                   f"the device reports {_num(rw)}x{_num(rh)}")
            got["resolution"] = (w, h)
        if settings.exposure_us is not None:
            unit = self.exposure_unit_us
            if unit is None:
                raise SettingError(f"{self.name}: exposure_us: the {self.backend_name or self._api_label()} backend "
                                   "has no known exposure unit; pass exposure_unit_us= (V4L2 uses 100 µs)")
            if settings.exposure_us <= 0:
                raise SettingError(f"{self.name}: exposure_us must be > 0 µs, got {settings.exposure_us}")
            self._set_checked(cv2.CAP_PROP_AUTO_EXPOSURE, self.manual_exposure_value, "manual exposure")
            counts = max(1, round(settings.exposure_us / unit))
            self._set(cv2.CAP_PROP_EXPOSURE, counts, "exposure_us")
            reported = self._get(cv2.CAP_PROP_EXPOSURE)
            if abs(reported - counts) > READBACK_TOLERANCE:
                raise SettingError(f"{self.name}: exposure_us did not take: asked {settings.exposure_us} µs "
                                   f"({counts} x {_num(unit)} µs), the device reports {_num(reported * unit)} µs "
                                   f"(CAP_PROP_EXPOSURE = {_num(reported)})")
            got["exposure_us"] = int(round(reported * unit))
        if settings.gain is not None:
            got["gain"] = self._set_checked(cv2.CAP_PROP_GAIN, float(settings.gain), "gain")
        if settings.focus is not None:
            self._set_checked(cv2.CAP_PROP_AUTOFOCUS, 0, "autofocus off")
            got["focus"] = int(round(self._set_checked(cv2.CAP_PROP_FOCUS, int(settings.focus), "focus")))
        return CameraSettings(**{**settings.__dict__, **got})

    def _set(self, prop: int, value: float, what: str) -> None:
        try:
            ok = self._cap.set(prop, value)
        except cv2.error:
            ok = False
        if not ok:
            raise SettingError(f"{self.name}: {what}: the device refused {_PROP_NAMES.get(prop, prop)} = {_num(value)} "
                               f"({self.backend_name or self._api_label()} backend: not supported or out of range)")

    def _get(self, prop: int) -> float:
        try:
            return float(self._cap.get(prop))
        except cv2.error:
            return float("nan")

    def _set_checked(self, prop: int, value: float, what: str) -> float:
        """Set, read back, and raise unless the device reports ``value``; returns the read-back."""
        self._set(prop, value, what)
        reported = self._get(prop)
        if not abs(reported - value) <= READBACK_TOLERANCE:
            raise SettingError(f"{self.name}: {what} did not take: asked {_PROP_NAMES.get(prop, prop)} = "
                               f"{_num(value)}, the device reports {_num(reported)}")
        return reported


def _num(x: float) -> str:
    """A number for a message: 50 rather than 50.0."""
    x = float(x)
    return str(int(x)) if x.is_integer() else f"{x:g}"


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[-1] if lines else type(exc).__name__
