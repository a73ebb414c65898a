"""Synchronised capture across the cameras of a rig.

:class:`RigCapture` turns the frame streams of a rig's drivers into :class:`CaptureSet` objects:

- **hardware-triggered** when a :class:`~panocal.capture.base.TriggerController` is given: the
  cameras are put in external-trigger mode, every set is one pulse (``fire()``), and each camera's
  frame for it is the first one timestamped after the pulse (within ``max_skew_ns``); a camera
  whose driver says it still owes the pulse's frame (``owes_frame(pulse)``, the synthetic driver
  rendering on demand) is waited for past ``grab_timeout_s``, so a simulated trigger gives complete
  sets however loaded the machine is;
- **software-grouped** otherwise: every camera runs free, and a set is formed whenever every live
  camera has a frame within ``max_skew_ns`` of the others (frames no other camera matches are
  discarded and counted as unmatched).

One grabber thread per camera reads its driver. Dropped frames are found from sequence gaps and
reported per set (``CaptureSet.dropped``). A camera that is lost (``DeviceLost``) is reconnected
in its thread with backoff; meanwhile sets are formed without it and carry it in ``missing``. If it
does not come back, :meth:`RigCapture.sets` ends and :attr:`RigCapture.stop_reason` says
``device-lost``; every set delivered so far is intact. A finite source (a video file, a list of
RAW files) that runs out ends the take with ``end-of-stream``.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator, Mapping

from panocal.capture.base import (CaptureError, CaptureSet, CaptureTimeout, Driver, EndOfStream, Frame,
                                  TriggerController, monotonic_ns)

__all__ = ["RigCapture", "CameraStats", "CaptureStats", "OWED_WAIT_S"]

#: how long a triggered set waits, at most, for a frame its camera says is still coming
#: (``owes_frame``: synthetic cameras rendering on demand), s; only a hung source reaches it
OWED_WAIT_S = 600.0


@dataclass
class CameraStats:
    """Running figures of one camera."""

    frames: int = 0
    dropped: int = 0
    unmatched: int = 0
    reconnects: int = 0
    lost: bool = False
    gone: bool = False
    last_error: str = ""
    last_offset_ns: int = 0
    max_offset_ns: int = 0
    ended: bool = False

    def rate_hz(self, since_ns: int) -> float:
        dt = (monotonic_ns() - since_ns) / 1e9
        return self.frames / dt if dt > 0 else 0.0


@dataclass
class CaptureStats:
    """Running figures of a rig capture."""

    sets: int = 0
    incomplete: int = 0
    max_skew_ns: int = 0
    started_ns: int = field(default_factory=monotonic_ns)
    cameras: dict[str, CameraStats] = field(default_factory=dict)

    @property
    def rate_hz(self) -> float:
        dt = (monotonic_ns() - self.started_ns) / 1e9
        return self.sets / dt if dt > 0 else 0.0

    @property
    def dropped(self) -> int:
        return sum(c.dropped for c in self.cameras.values())


class _Grabber(threading.Thread):
    """Reads one driver into a queue; reconnects it when it is lost."""

    def __init__(self, driver: Driver, stats: CameraStats, stop: threading.Event, timeout_s: float,
                 attempts: int, backoff_s: float, on_event: Callable[[str], None]):
        super().__init__(name=f"grab-{driver.name}", daemon=True)
        self.driver, self.stats, self.stop_event = driver, stats, stop
        self.timeout_s, self.attempts, self.backoff_s, self.on_event = timeout_s, attempts, backoff_s, on_event
        self.frames: collections.deque[Frame] = collections.deque()
        self.cond = threading.Condition()
        self.last_seq: int | None = None
        self.pending_drops = 0

    def run(self) -> None:
        while not self.stop_event.is_set():
            try:
                frame = self.driver.grab(self.timeout_s)
            except EndOfStream as exc:  # a finite source is done: so is the take, after its last set
                self.stats.ended = True
                self.stats.last_error = str(exc)
                return
            except CaptureTimeout:
                continue
            except CaptureError as exc:  # DeviceLost, or any other device failure: treat as a loss
                self._lost(exc)
                continue
            taken = getattr(self.driver, "frame_taken", None)
            with self.cond:
                if self.last_seq is not None and frame.sequence > self.last_seq + 1:
                    gap = frame.sequence - self.last_seq - 1
                    self.stats.dropped += gap
                    self.pending_drops += gap
                self.last_seq = frame.sequence
                self.stats.frames += 1
                self.frames.append(frame)
                if taken is not None:  # the driver no longer owes it: it is in the queue
                    taken(frame)
                while len(self.frames) > 64:  # nobody is consuming: keep the newest
                    self.frames.popleft()
                    self.stats.unmatched += 1
                self.cond.notify_all()

    def _lost(self, exc: Exception) -> None:
        self.stats.lost = True
        self.stats.last_error = str(exc)
        self.on_event(f"{self.driver.name}: lost ({exc}); reconnecting")
        try:
            self.driver.reconnect(attempts=self.attempts, backoff_s=self.backoff_s)
        except CaptureError as exc2:
            self.stats.gone = True
            self.stats.last_error = str(exc2)
            self.on_event(str(exc2))
            self.stop_event.set()
            return
        self.stats.reconnects += 1
        self.stats.lost = False
        self.last_seq = None
        self.on_event(f"{self.driver.name}: back after reconnecting")

    def take_drops(self) -> int:
        n, self.pending_drops = self.pending_drops, 0
        return n


class RigCapture:
    """Capture sets from every camera of a rig.

    Parameters
    ----------
    drivers : camera name -> driver, in the rig's order (opened here if not open).
    trigger : a trigger controller for hardware-triggered sets; None to group by timestamp.
    max_skew_ns : the largest spread of timestamps within one set, ns.
    grab_timeout_s : how long a set waits for a camera before it is formed without it, s.
    reconnect_attempts, reconnect_backoff_s : how a lost camera is brought back.
    on_event : called with a one-line message on losses, reconnections and give-ups.
    rate_hz : hardware-triggered sets: pulses per second (None: as fast as the cameras answer).

    Examples
    --------
    >>> from panocal.capture.synthetic import SyntheticDriver
    >>> import numpy as np
    >>> cams = {n: SyntheticDriver(n, lambda s: np.zeros((4, 4), np.uint8), fps=200) for n in "ab"}
    >>> with RigCapture(cams, max_skew_ns=20_000_000) as rig:
    ...     sets = list(rig.sets(n=3))
    >>> [s.complete for s in sets]
    [True, True, True]
    """

    def __init__(self, drivers: Mapping[str, Driver], *, trigger: TriggerController | None = None,
                 max_skew_ns: int = 5_000_000, grab_timeout_s: float = 1.0, reconnect_attempts: int = 5,
                 reconnect_backoff_s: float = 0.5, on_event: Callable[[str], None] | None = None,
                 rate_hz: float | None = None):
        if not drivers:
            raise CaptureError("rig capture: no cameras")
        self.drivers = dict(drivers)
        self.cameras = tuple(self.drivers)
        self.trigger = trigger
        self.max_skew_ns = int(max_skew_ns)
        self.grab_timeout_s = float(grab_timeout_s)
        self.on_event = on_event or (lambda msg: None)
        self.stats = CaptureStats(cameras={n: CameraStats() for n in self.cameras})
        self.stop_reason = ""
        self._stop = threading.Event()
        self._grabbers = {n: _Grabber(d, self.stats.cameras[n], self._stop, min(0.25, grab_timeout_s),
                                      reconnect_attempts, reconnect_backoff_s, self.on_event)
                          for n, d in self.drivers.items()}
        self._index = 0
        self._started = False
        self._period_s = None if not rate_hz else 1.0 / float(rate_hz)
        self._next_fire = 0.0

    # ---- lifecycle ---------------------------------------------------------------------------
    def __enter__(self) -> "RigCapture":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        """Open the drivers (and the trigger), set their trigger modes, start the grabbers."""
        if self._started:
            return
        opened = []
        try:
            for d in self.drivers.values():
                if not d.is_open:
                    d.open()
                    opened.append(d)
                if self.trigger is not None:
                    d.set_trigger_mode("external")
            if self.trigger is not None:
                self.trigger.open()
        except BaseException:
            for d in opened:
                d.close()
            raise
        self.stats.started_ns = monotonic_ns()
        for g in self._grabbers.values():
            g.start()
        self._started = True

    def close(self) -> None:
        """Stop the grabbers and close every driver (and the trigger)."""
        self._stop.set()
        for g in self._grabbers.values():
            if g.is_alive():
                g.join(timeout=5)
        for d in self.drivers.values():
            try:
                d.close()
            except CaptureError:
                pass
        if self.trigger is not None:
            self.trigger.close()

    def stop(self, reason: str = "stopped") -> None:
        """Make :meth:`sets` end after the set in progress."""
        self.stop_reason = self.stop_reason or reason
        self._stop.set()

    @property
    def live(self) -> tuple[str, ...]:
        """Cameras currently delivering (not lost)."""
        st = self.stats.cameras
        return tuple(n for n in self.cameras if not (st[n].lost or st[n].gone or st[n].ended))

    # ---- sets ---------------------------------------------------------------------------------
    def sets(self, n: int | None = None, duration_s: float | None = None) -> Iterator[CaptureSet]:
        """Capture sets until ``n`` sets, ``duration_s`` seconds, :meth:`stop`, or a camera that
        does not come back (then :attr:`stop_reason` is ``device-lost``)."""
        if not self._started:
            self.start()
        t_end = None if duration_s is None else time.monotonic() + duration_s
        count = 0
        while (n is None or count < n) and (t_end is None or time.monotonic() < t_end):
            if self._stop.is_set():
                break
            if any(st.ended and not self._grabbers[c].frames for c, st in self.stats.cameras.items()):
                self.stop_reason = self.stop_reason or "end-of-stream"
                break
            s = self.capture_set()
            if s is None:
                continue
            count += 1
            yield s
        gone = [c for c, st in self.stats.cameras.items() if st.gone]
        if gone and not self.stop_reason:
            self.stop_reason = "device-lost"
        if not self.stop_reason:
            self.stop_reason = "complete"

    def capture_set(self) -> CaptureSet | None:
        """The next set (None when nothing could be formed this time, e.g. every camera lost)."""
        s = self._triggered_set() if self.trigger is not None else self._grouped_set()
        if s is not None:
            self._index += 1
            self.stats.sets += 1
            self.stats.incomplete += not s.complete
            self.stats.max_skew_ns = max(self.stats.max_skew_ns, s.skew_ns)
            for c, f in s.frames.items():  # each camera's offset from the set's time
                st = self.stats.cameras[c]
                st.last_offset_ns = abs(f.timestamp_ns - s.timestamp_ns)
                st.max_offset_ns = max(st.max_offset_ns, st.last_offset_ns)
        return s

    def _make(self, frames: dict[str, Frame], **kw) -> CaptureSet:
        dropped = {c: k for c in frames if (k := self._grabbers[c].take_drops())}
        return CaptureSet.from_frames(self._index, frames, self.cameras, dropped=dropped, **kw)

    def _triggered_set(self) -> CaptureSet | None:
        # frames left from earlier pulses are stale
        for g in self._grabbers.values():
            with g.cond:
                g.frames.clear()
        if self._period_s is not None:  # pace the pulses
            wait = self._next_fire - time.monotonic()
            if wait > 0:
                self._stop.wait(wait)
            self._next_fire = max(self._next_fire + self._period_s, time.monotonic())
        pulse = self.trigger.fire()
        t_fire = getattr(self.trigger, "last_fire_ns", None) or monotonic_ns()
        deadline = time.monotonic() + self.grab_timeout_s
        frames: dict[str, Frame] = {}
        for name in self.cameras:
            g = self._grabbers[name]
            with g.cond:
                while True:
                    while g.frames and g.frames[0].timestamp_ns < t_fire - self.max_skew_ns:
                        g.frames.popleft()
                        self.stats.cameras[name].unmatched += 1
                    if g.frames:
                        frames[name] = g.frames.popleft()
                        break
                    left = deadline - time.monotonic()
                    if self.stats.cameras[name].lost or self._stop.is_set():
                        break
                    if left <= 0 and not (left > -OWED_WAIT_S and self._owes(name, pulse)):
                        break
                    g.cond.wait(min(left, 0.05))
        if not frames and self._stop.is_set():
            return None
        return self._make(frames, trigger=pulse, timestamp_ns=t_fire)

    def _owes(self, name: str, pulse: int) -> bool:
        """Whether camera ``name`` said that pulse ``pulse``'s frame is still coming (a synthetic
        camera rendering on demand: its frame is waited for past ``grab_timeout_s``)."""
        owes = getattr(self.drivers[name], "owes_frame", None)
        try:
            return bool(owes is not None and owes(pulse))
        except Exception:  # a driver that cannot tell owes nothing
            return False

    def _grouped_set(self) -> CaptureSet | None:
        deadline = time.monotonic() + self.grab_timeout_s
        while not self._stop.is_set():
            live = self.live
            heads = {}
            for name in self.cameras:  # a lost camera's frames from before the loss still count
                g = self._grabbers[name]
                with g.cond:
                    if g.frames:
                        heads[name] = g.frames[0]
            waiting = [c for c in live if c not in heads]
            if heads and not waiting:
                t_ref = max(f.timestamp_ns for f in heads.values())
                stale = [c for c, f in heads.items() if f.timestamp_ns < t_ref - self.max_skew_ns]
                if not stale:
                    return self._make({c: self._pop(c) for c in heads})
                for c in stale:  # no partner in time: discard and look again
                    self._pop(c)
                    self.stats.cameras[c].unmatched += 1
                continue
            if time.monotonic() >= deadline:
                if not heads:
                    return None
                # form the set from the cameras that delivered; the others are missing
                t_ref = max(f.timestamp_ns for f in heads.values())
                ok = {c: self._pop(c) for c, f in heads.items() if f.timestamp_ns >= t_ref - self.max_skew_ns}
                return self._make(ok)
            g = self._grabbers[waiting[0]] if waiting else next(iter(self._grabbers.values()))
            with g.cond:
                if not g.frames:
                    g.cond.wait(0.02)
        return None

    def _pop(self, name: str) -> Frame:
        g = self._grabbers[name]
        with g.cond:
            return g.frames.popleft()
