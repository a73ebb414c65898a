"""A synthetic camera driver over :mod:`panocal.synth`, for the demo, the wizard and the tests.

A :class:`SyntheticDriver` hands out frames made by a *source*: a callable ``source(sequence) ->
image``. :func:`synthetic_rig` builds one driver per camera of a rig layout, whose sources are the
cameras' ray-traced images of one synthetic scene (rendered once, then handed out frame after
frame), so a session captured from them can be calibrated, checked and reconstructed.

Like a real camera it runs free at ``fps`` (``grab`` waits for the next frame time), or per
``grab`` call ("software"), or on a trigger pulse ("external": call :meth:`SyntheticDriver.pulse`,
e.g. from :class:`panocal.capture.fake_trigger.FakeTriggerController`'s ``on_pulse``, or from a
:class:`SyntheticTrigger`, the simulated trigger of a synthetic rig). Exposure and gain scale the
image as a sensor would (relative to 10 ms at ISO 100).

A trigger is a logical event: in external mode every pulse gives exactly one frame, rendered on
demand and timestamped with the pulse's time, however long the rendering takes (a loaded machine,
a slow source); only a ``drop`` fault loses one. :meth:`SyntheticDriver.owes_frame` tells
:class:`panocal.capture.rig.RigCapture` that a pulse's frame is still coming, so a triggered
synthetic rig gives complete sets whatever the load (free-running cameras, like real ones, do miss
frames when the reader falls behind).

Faults are injected with :class:`Faults`: dropped frames (sequence gaps), an unplug at a given
frame (``grab`` raises :class:`DeviceLost`) with the device coming back after a number of
reconnection attempts or never, and timestamp jitter.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import numpy as np
from numpy.typing import NDArray

from panocal.capture.base import (CameraSettings, CaptureTimeout, DeviceLost, DeviceNotFound, Driver, EndOfStream,
                                  Frame, SettingError, TriggerController, TriggerStatus, as_image,
                                  monotonic_ns)
from panocal.io import Calibration, save_calibration
from panocal.rigs.layout import RigLayout, load_layout

__all__ = ["Faults", "SyntheticDriver", "SyntheticTrigger", "synthetic_rig", "exact_calibrations", "REFERENCE_EXPOSURE_US",
           "REFERENCE_ISO"]

#: the exposure and gain at which a source's image is handed out unchanged
REFERENCE_EXPOSURE_US = 10_000
REFERENCE_ISO = 100.0


@dataclass
class Faults:
    """Faults a synthetic camera shows.

    Attributes
    ----------
    drop : sequence numbers that are skipped (the frame is lost: a gap in the sequence).
    unplug_at : sequence number at which the device disappears (``grab`` raises DeviceLost);
        None for never.
    comes_back_after : reconnection attempts that fail before the device is back; None for never.
    jitter_ns : standard deviation of the timestamp noise, ns.
    latency_ns : delay from the trigger pulse (or frame time) to the timestamp, ns.
    """

    drop: frozenset[int] = frozenset()
    unplug_at: int | None = None
    comes_back_after: int | None = 0
    jitter_ns: float = 0.0
    latency_ns: int = 0
    _failed_reopens: int = field(default=0, repr=False)
    _unplugged: bool = field(default=False, repr=False)


class SyntheticDriver(Driver):
    """A camera whose frames come from ``source(sequence) -> (H, W[, C]) uint8/uint16 image``.

    Parameters
    ----------
    name : the camera's name.
    source : the frame maker; its images are handed out read-only (no copy).
    fps : frame rate in free-running mode, Hz.
    faults : faults to show (none by default).
    seed : seed of the timestamp jitter.
    device_id : what ``frame.metadata["device_id"]`` says.
    """

    trigger_modes = ("free", "software", "external")

    def __init__(self, name: str, source: Callable[[int], NDArray], *, fps: float = 10.0,
                 faults: Faults | None = None, seed: int = 0, device_id: str | None = None):
        super().__init__(name)
        self.source = source
        self.fps = float(fps)
        self.faults = faults or Faults()
        self.device_id = device_id or f"synthetic:{name}"
        self._rng = np.random.default_rng(seed)
        self._seq = 0
        self._next = 0
        self._pulses: queue.Queue[tuple[int, int]] = queue.Queue()
        self._received: set[int] = set()   # pulses taken in external mode whose frame is still owed
        self._owed_lock = threading.Lock()

    # ---- Driver -------------------------------------------------------------------------------
    def _open(self) -> None:
        f = self.faults
        if f._unplugged:
            if f.comes_back_after is None or f._failed_reopens < f.comes_back_after:
                f._failed_reopens += 1
                raise DeviceNotFound(f"{self.name}: synthetic device {self.device_id} is unplugged")
            f._unplugged = False
            f.unplug_at = None
        self._next = self._next_tick()

    def _close(self) -> None:
        pass

    def _apply(self, settings: CameraSettings) -> CameraSettings:
        if settings.exposure_us is not None and not 1 <= settings.exposure_us <= 1_000_000:
            raise SettingError(f"{self.name}: exposure {settings.exposure_us} us out of range 1-1000000")
        if settings.gain is not None and not 100 <= settings.gain <= 1600:
            raise SettingError(f"{self.name}: ISO {settings.gain} out of range 100-1600")
        if settings.focus is not None and not 0 <= settings.focus <= 255:
            raise SettingError(f"{self.name}: focus {settings.focus} out of range 0-255")
        if settings.resolution is not None:
            h, w = self.source(0).shape[:2]
            if tuple(settings.resolution) != (w, h):
                raise SettingError(f"{self.name}: resolution {settings.resolution[0]}x{settings.resolution[1]} "
                                   f"not supported; this camera has {w}x{h}")
        return settings

    def _set_trigger_mode(self, mode: str) -> None:
        self._pulses = queue.Queue()  # pulses from before the switch do not count
        with self._owed_lock:
            self._received = set()

    def pulse(self, number: int, t_ns: int | None = None) -> None:
        """A trigger pulse reached the camera (external mode); the frame's time is ``t_ns``."""
        if self.trigger_mode == "external" and self._is_open:
            with self._owed_lock:
                self._received.add(int(number))
                if len(self._received) > 4096:  # grabbed without a RigCapture (no frame_taken): stay bounded
                    self._received.discard(min(self._received))
            self._pulses.put((int(number), monotonic_ns() if t_ns is None else int(t_ns)))

    def owes_frame(self, number: int) -> bool:
        """Whether pulse ``number`` reached this camera and its frame has not been handed out yet
        (it is waiting or being rendered): it will come, however long that takes. False for a pulse
        that never arrived, one whose frame was dropped (a ``drop`` fault), and outside external mode."""
        with self._owed_lock:
            return self.trigger_mode == "external" and self._is_open and int(number) in self._received

    def frame_taken(self, frame: Frame) -> None:
        """The consumer holds ``frame``: its pulse is no longer owed (called by RigCapture's grabber
        once the frame is in its queue, so that no moment exists in which the frame is neither owed
        nor delivered)."""
        with self._owed_lock:
            self._received.discard(frame.metadata.get("pulse"))

    def _grab(self, timeout_s: float) -> Frame:
        f = self.faults
        while True:
            if f.unplug_at is not None and self._seq >= f.unplug_at:
                f._unplugged = True
                raise DeviceLost(f"{self.name}: synthetic device {self.device_id} was unplugged")
            t, pulse = self._wait(timeout_s)
            seq = self._seq
            self._seq += 1
            if seq not in f.drop:
                break
            with self._owed_lock:
                self._received.discard(pulse)  # a dropped frame: its pulse is answered with nothing
        img = self._expose(as_image(self.source(seq)))
        jitter = int(self._rng.normal(0.0, f.jitter_ns)) if f.jitter_ns else 0
        s = self.settings
        meta = {"device_id": self.device_id, "source": "synthetic",
                "exposure_us": s.exposure_us or REFERENCE_EXPOSURE_US, "gain": s.gain or REFERENCE_ISO}
        if pulse is not None:
            meta["pulse"] = pulse
        return Frame(img, self.name, t + f.latency_ns + jitter, seq, meta)

    # ---- internals ----------------------------------------------------------------------------
    def _wait(self, timeout_s: float) -> tuple[int, int | None]:
        """Block until the next frame is due; (its time in ns, its trigger pulse's number or None)."""
        if self.trigger_mode == "external":
            try:
                number, t = self._pulses.get(timeout=timeout_s)
            except queue.Empty:
                raise CaptureTimeout(f"{self.name}: no trigger pulse within {timeout_s:g} s") from None
            return t, number
        if self.trigger_mode == "software":
            return monotonic_ns(), None
        now = monotonic_ns()
        if self._next - now > timeout_s * 1e9:
            raise CaptureTimeout(f"{self.name}: no frame within {timeout_s:g} s")
        if self._next > now:
            time.sleep((self._next - now) / 1e9)
        t = self._next
        self._next += self._period_ns
        if self._next < monotonic_ns() - self._period_ns:  # the reader fell behind: frames were missed
            self._next = self._next_tick()
        return t, None

    @property
    def _period_ns(self) -> int:
        return int(1e9 / self.fps)

    def _next_tick(self) -> int:
        """The next free-running frame time: frames fall on a grid of the host clock, so synthetic
        cameras at one rate are in phase (as genlocked cameras would be), also after a reconnection."""
        period = self._period_ns
        return -(-monotonic_ns() // period) * period

    def _expose(self, img: NDArray) -> NDArray:
        s = self.settings
        k = (s.exposure_us or REFERENCE_EXPOSURE_US) / REFERENCE_EXPOSURE_US * (s.gain or REFERENCE_ISO) / REFERENCE_ISO
        if k == 1.0:
            if img.flags.writeable:
                img = img.view()
                img.flags.writeable = False
            return img
        top = np.iinfo(img.dtype).max
        return np.clip(np.rint(img * k), 0, top).astype(img.dtype)


class SyntheticTrigger(TriggerController):
    """The simulated trigger controller of a synthetic rig: :meth:`fire` sends one pulse to every
    driver at once (no serial line, no wall clock: a pulse is a logical event and each camera
    answers it with exactly one frame, see :meth:`SyntheticDriver.owes_frame`).

    Parameters
    ----------
    drivers : camera name -> driver (a mapping or an iterable of drivers); those with a ``pulse``
        method are wired to the trigger.
    name : what error messages call it.

    Attributes
    ----------
    pulses : pulses fired so far (the number of the last one).
    last_fire_ns : host monotonic time of the last pulse, ns (what every frame of it is stamped with).
    """

    def __init__(self, drivers, *, name: str = "trigger (synthetic)"):
        items = drivers.values() if isinstance(drivers, Mapping) else drivers
        self.drivers = [d for d in items if hasattr(d, "pulse")]
        self.name = name
        self.pulses = 0
        self.last_fire_ns: int | None = None
        self.period_s: float | None = None
        self.armed = False

    def close(self) -> None:
        self.armed = False

    def fire(self) -> int:
        """Fire one pulse at every driver now; returns its number (1, 2, ...)."""
        self.pulses += 1
        self.last_fire_ns = t = monotonic_ns()
        for d in self.drivers:
            d.pulse(self.pulses, t)
        return self.pulses

    def arm(self, armed: bool = True) -> None:
        """Free-running pulses are not simulated: RigCapture paces :meth:`fire` itself (``rate_hz``)."""
        if armed:
            raise SettingError(f"{self.name}: a synthetic trigger fires on request only (use RigCapture's rate_hz)")
        self.armed = False

    def set_period(self, period_s: float) -> None:
        if not (np.isfinite(period_s) and period_s > 0):
            raise SettingError(f"{self.name}: period {period_s} s must be a positive number")
        self.period_s = float(period_s)

    def status(self) -> TriggerStatus:
        return TriggerStatus(armed=self.armed, period_s=self.period_s or 0.0, pulses=self.pulses,
                             firmware=self.firmware_version())

    def firmware_version(self) -> str:
        return "panocal-synthetic-trigger"


def synthetic_rig(layout, *, size: int = 640, seed: int = 0, fps: float = 10.0,
                  faults: Mapping[str, Faults] | None = None, channels: int = 3,
                  world=None, noise: float = 0.0, motion=None) -> tuple[dict[str, SyntheticDriver], object]:
    """One synthetic driver per camera of ``layout``, all seeing one ray-traced scene.

    Parameters
    ----------
    layout : a :class:`panocal.rigs.layout.RigLayout` (or a layout name or path).
    size : image width and height, px.
    seed : seed of the scene and the images.
    fps : frame rate of every camera, Hz.
    faults : camera name -> faults for that camera.
    channels : 3 for colour (BGR), 1 for grey.
    world : a :class:`panocal.synth.scene.World` to use instead of rendering one.
    noise : standard deviation of the sensor noise added to every frame (its own draw per frame,
        seeded by the camera and the frame's sequence number), grey levels; 0 hands out the
        rendered image itself.
    motion : a :class:`panocal.synth.motion.MovingWorld` whose rig walks: frame ``seq`` of every
        camera is its image of set ``seq`` (rendered for all cameras at the set's pose on the first
        camera's request, cached for the others); past the last set the source ends
        (:class:`~panocal.capture.base.EndOfStream`). Its rig must have the layout's cameras;
        ``size``, ``seed``, ``channels`` and ``world`` are then the moving world's.

    Returns
    -------
    (drivers, world): camera name -> driver, in the layout's order; and the world (scene, rig,
    images and ground truth, or the moving world), so that results can be checked against it.
    """
    # the synthetic world on demand: a real capture never pays for the ray tracer (scipy, the renderer)
    from panocal.synth.camera import default_camera
    from panocal.synth.scene import SyntheticRig, make_world

    if not isinstance(layout, RigLayout):
        layout = load_layout(layout)
    if motion is not None:
        return _moving_rig(layout, motion, fps=fps, faults=faults, noise=noise, seed=seed), motion
    if world is None:
        world = make_world(seed=seed, rig=SyntheticRig.from_layout(layout, default_camera(size, size)), n_points=300,
                           size=(size, size), channels=channels)
    faults = dict(faults or {})
    drivers = {}
    for i, name in enumerate(layout.names):
        img = world.images[name]
        if img.ndim == 3:
            img = np.ascontiguousarray(img[..., ::-1])  # the renderer's RGB to the drivers' BGR
        img.flags.writeable = False
        source = (lambda seq, img=img: img) if not noise else _noisy(img, noise, (seed, i))
        drivers[name] = SyntheticDriver(name, source, fps=fps, faults=faults.get(name), seed=seed + i)
    return drivers, world


def _noisy(img: NDArray, sigma: float, key: tuple[int, int]) -> Callable[[int], NDArray]:
    """A source handing out ``img`` with Gaussian noise of ``sigma`` grey levels, drawn per frame."""
    top = np.iinfo(img.dtype).max

    def source(seq: int) -> NDArray:
        rng = np.random.default_rng((*key, seq))
        out = img + rng.normal(0.0, sigma, img.shape).astype(np.float32)
        return np.clip(np.rint(out), 0, top).astype(img.dtype)

    return source


def _moving_rig(layout: RigLayout, motion, *, fps: float, faults: Mapping[str, Faults] | None, noise: float,
                seed: int) -> dict[str, SyntheticDriver]:
    """The drivers of :func:`synthetic_rig` for a moving world: frame ``seq`` is set ``seq``."""
    if tuple(motion.rig.names) != tuple(layout.names):
        raise SettingError(f"synthetic rig: the moving world's cameras ({', '.join(motion.rig.names)}) are not "
                           f"the layout's ({', '.join(layout.names)})")
    faults = dict(faults or {})
    n_sets = len(motion)
    drivers = {}
    for i, name in enumerate(layout.names):

        def image(seq: int, name=name) -> NDArray:
            if seq >= n_sets:
                raise EndOfStream(f"{name}: the synthetic path has {n_sets} sets, all taken")
            img = motion.images(seq)[name]
            if img.ndim == 3:
                img = np.ascontiguousarray(img[..., ::-1])  # the renderer's RGB to the drivers' BGR
            img.flags.writeable = False
            return img

        source = image if not noise else _noisy_source(image, noise, (seed, i))
        drivers[name] = SyntheticDriver(name, source, fps=fps, faults=faults.get(name), seed=seed + i)
    return drivers


def _noisy_source(image: Callable[[int], NDArray], sigma: float, key: tuple[int, int]) -> Callable[[int], NDArray]:
    """A source handing out ``image(seq)`` with Gaussian noise of ``sigma`` grey levels, drawn per frame
    (as :func:`_noisy`, whose image does not change)."""

    def source(seq: int) -> NDArray:
        return _noisy(image(seq), sigma, key)(seq)

    return source


def exact_calibrations(rig, layout_name: str, size: int, folder, *,
                       source: str = "panocal synthetic session (exact)") -> dict[str, Path]:
    """Write each camera's exact calibration (its true model and ``T_rig_cam``) of a synthetic rig
    (:class:`panocal.synth.scene.SyntheticRig`) as ``folder/<camera>.json``; camera -> file (Path)."""
    return {name: save_calibration(Path(folder) / f"{name}.json", Calibration(
                model=model, camera_name=name, image_size=(size, size), T_rig_cam=T,
                rig={"layout": layout_name}, metadata={"source": source}))
            for name, model, T in zip(rig.names, rig.models, rig.T_rig_cam)}
