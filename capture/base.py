"""The driver and trigger-controller interfaces every capture backend implements.

A :class:`Driver` is one camera. It is opened as a context manager, configured with
:class:`CameraSettings`, and hands out :class:`Frame` objects: the image, the camera's name, the
capture timestamp in nanoseconds (on the host's monotonic clock, so frames of different cameras
compare), the device's sequence number (gaps are dropped frames) and metadata (exposure, gain, ...).

A :class:`TriggerController` fires the cameras of a rig together (hardware sync). Drivers that take
an external trigger are put in that mode with ``driver.set_trigger_mode("external")``.

Errors are :class:`CaptureError` subclasses, so the CLI prints one line naming the device:

- :class:`DeviceNotFound`: no such device when opening;
- :class:`DeviceLost`: the device went away (unplugged); ``reconnect()`` may bring it back;
- :class:`CaptureTimeout`: no frame within the timeout (:class:`EndOfStream`: a finite source is done);
- :class:`SettingError`: a setting was refused or did not take;
- :class:`TriggerError`: the trigger controller failed or answered wrongly.
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from panocal.errors import PanocalError
# the frames and sets a driver hands out are the session format's records (a driver's interface)
from panocal.session.frames import CaptureSet, Frame, monotonic_ns

__all__ = [
    "CaptureError", "DeviceNotFound", "DeviceLost", "CaptureTimeout", "EndOfStream", "SettingError", "TriggerError",
    "CameraSettings", "Frame", "CaptureSet", "Driver", "TriggerStatus", "TriggerController", "monotonic_ns", "as_image",
]

TriggerMode = Literal["free", "external", "software"]


class CaptureError(PanocalError):
    """A capture device failed. The message starts with the device's name."""


class DeviceNotFound(CaptureError):
    """The device to open is not connected (or its id is unknown)."""


class DeviceLost(CaptureError):
    """The device disappeared while open (unplugged, crashed); ``reconnect()`` may bring it back."""

    #: how a session written when this error ended the capture is closed (``SessionWriter``'s status)
    session_status = "device-lost"


class CaptureTimeout(CaptureError):
    """No frame came within the timeout."""


class EndOfStream(CaptureTimeout):
    """A finite source (a video file, a list of RAW files) has no more frames."""


class SettingError(CaptureError):
    """A camera setting was refused, or read back different from what was asked."""


class TriggerError(CaptureError):
    """The trigger controller did not answer, answered wrongly, or went away."""


@dataclass(frozen=True)
class CameraSettings:
    """What a driver can be told to set. ``None`` leaves a setting to the camera (auto).

    Attributes
    ----------
    exposure_us : exposure time, microseconds (manual exposure when set).
    gain : sensor gain as ISO (OAK: 100-1600) or as the driver's native gain unit (UVC).
    focus : lens position in the driver's native unit (OAK: 0-255); manual focus when set.
    resolution : (width, height) of the frames, px.
    """

    exposure_us: int | None = None
    gain: float | None = None
    focus: int | None = None
    resolution: tuple[int, int] | None = None

    def merged(self, other: "CameraSettings") -> "CameraSettings":
        """These settings with every field that ``other`` sets replaced."""
        return replace(self, **{k: v for k, v in other.__dict__.items() if v is not None})


class Driver(abc.ABC):
    """One camera. Subclasses implement ``_open``, ``_close``, ``_grab`` and ``_apply``.

    Use as a context manager::

        with UVCDriver(0, name="a") as cam:
            cam.configure(CameraSettings(exposure_us=5000))
            frame = cam.grab()

    Attributes
    ----------
    name : the camera's name; frames carry it.
    settings : the settings last applied (as read back from the device where it reports them).
    trigger_mode : "free" (free-running), "external" (waits for a hardware trigger pulse) or
        "software" (a frame per :meth:`grab` call).
    """

    #: trigger modes this driver supports
    trigger_modes: tuple[str, ...] = ("free",)

    def __init__(self, name: str):
        self.name = str(name)
        self.settings = CameraSettings()
        self.trigger_mode: str = self.trigger_modes[0]
        self._is_open = False

    # ---- lifecycle ---------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._is_open

    def open(self) -> "Driver":
        """Connect to the device and start streaming; raises :class:`DeviceNotFound`."""
        if not self._is_open:
            self._open()
            self._is_open = True
        return self

    def close(self) -> None:
        """Stop streaming and release the device; safe to call twice or after a loss."""
        if self._is_open:
            self._is_open = False
            self._close()

    def __enter__(self) -> "Driver":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def reconnect(self, attempts: int = 5, backoff_s: float = 0.5, max_backoff_s: float = 5.0) -> None:
        """Close and reopen the device, retrying with exponential backoff; re-applies the settings.

        Raises :class:`DeviceNotFound` (naming the device and the number of attempts) if it does
        not come back.
        """
        delay = backoff_s
        last: Exception | None = None
        for attempt in range(attempts):
            try:
                self._is_open = False
                try:
                    self._close()
                except Exception:  # the device is gone; closing what is left may fail
                    pass
                self._open()
                self._is_open = True
                if self.settings != CameraSettings():
                    self._apply(self.settings)
                if self.trigger_mode != self.trigger_modes[0]:
                    self._set_trigger_mode(self.trigger_mode)
                return
            except CaptureError as exc:
                last = exc
                if attempt + 1 < attempts:
                    time.sleep(delay)
                    delay = min(delay * 2, max_backoff_s)
        raise DeviceNotFound(f"{self.name}: did not come back after {attempts} reconnection attempts ({last})")

    # ---- use ----------------------------------------------------------------------------------
    def configure(self, settings: CameraSettings) -> CameraSettings:
        """Apply ``settings`` (fields left None are not touched) and return what the device now has.

        Raises :class:`SettingError` when the device refuses a value or reads back another one.
        """
        self._require_open()
        wanted = self.settings.merged(settings)
        self.settings = self._apply(wanted)
        return self.settings

    def set_trigger_mode(self, mode: str) -> None:
        """Switch between the modes in :attr:`trigger_modes`."""
        if mode not in self.trigger_modes:
            raise SettingError(f"{self.name}: trigger mode {mode!r} not supported; "
                               f"this driver has {', '.join(self.trigger_modes)}")
        if self._is_open:
            self._set_trigger_mode(mode)
        self.trigger_mode = mode

    def grab(self, timeout_s: float = 2.0) -> Frame:
        """The next frame; raises :class:`CaptureTimeout` or :class:`DeviceLost`."""
        self._require_open()
        return self._grab(timeout_s)

    def _require_open(self) -> None:
        if not self._is_open:
            raise CaptureError(f"{self.name}: the device is not open")

    # ---- for subclasses -----------------------------------------------------------------------
    @abc.abstractmethod
    def _open(self) -> None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...

    @abc.abstractmethod
    def _grab(self, timeout_s: float) -> Frame: ...

    def _apply(self, settings: CameraSettings) -> CameraSettings:
        """Apply the settings to the device; return them as read back. Default: refuse any."""
        if settings != CameraSettings():
            raise SettingError(f"{self.name}: this driver has no settings")
        return settings

    def _set_trigger_mode(self, mode: str) -> None:
        if mode != "free":
            raise SettingError(f"{self.name}: trigger mode {mode!r} not supported")


@dataclass(frozen=True)
class TriggerStatus:
    """What a trigger controller reports.

    Attributes
    ----------
    armed : whether it fires on its own at ``period_s``.
    period_s : the free-running period, s (0 when none is set).
    pulses : pulses fired since power-up.
    firmware : firmware version string.
    """

    armed: bool
    period_s: float
    pulses: int
    firmware: str = ""


class TriggerController(abc.ABC):
    """A device that fires the trigger input of every camera of a rig at once."""

    name: str = "trigger"

    def __enter__(self) -> "TriggerController":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> "TriggerController":
        return self

    @abc.abstractmethod
    def close(self) -> None: ...

    @abc.abstractmethod
    def fire(self) -> int:
        """Fire one pulse now; returns the pulse's number (the controller's counter)."""

    @abc.abstractmethod
    def arm(self, armed: bool = True) -> None:
        """Start (or stop) firing every ``period_s``."""

    @abc.abstractmethod
    def set_period(self, period_s: float) -> None:
        """Set the free-running period, s."""

    @abc.abstractmethod
    def status(self) -> TriggerStatus: ...

    @abc.abstractmethod
    def firmware_version(self) -> str: ...


def as_image(image: NDArray) -> NDArray:
    """A C-contiguous uint8/uint16 image; raises ``CaptureError`` for anything else."""
    img = np.ascontiguousarray(image)
    if img.dtype not in (np.uint8, np.uint16) or img.ndim not in (2, 3):
        raise CaptureError(f"frame must be a (H, W) or (H, W, C) uint8/uint16 image, got {img.dtype} {img.shape}")
    return img
