"""A fake trigger controller on a pseudo-terminal, for tests and demos (``panocal.capture.fake_trigger``).

:class:`FakeTriggerController` serves the panocal trigger protocol (``capture/TRIGGER_PROTOCOL.md``)
on the master side of a pty from a background thread, so :class:`~panocal.capture.trigger.SerialTrigger`
talks to it through real pyserial and a real tty. Its :attr:`~FakeTriggerController.port` is a
symlink in a temporary directory pointing at the pty's slave (``/dev/pts/N``):
:meth:`~FakeTriggerController.unplug` closes the pty (the client gets real I/O errors) and removes
the link, :meth:`~FakeTriggerController.replug` makes a new pty and points the link at it, like a
USB-serial adapter coming back under the same name.

It counts what it received (:attr:`~FakeTriggerController.received`, :attr:`~FakeTriggerController.lines`),
fires pulses on FIRE and, when armed, every period, calling the hooks registered with
:meth:`~FakeTriggerController.on_pulse` (so synthetic cameras can be triggered by it), and can inject
faults (:meth:`~FakeTriggerController.inject`): ``no_reply``, ``garbage``, ``slow``, ``error``,
``chatter``, ``split``; a wrong firmware version is set with ``protocol=``.

POSIX only (it needs ``os.openpty``).

>>> from panocal.capture.trigger import SerialTrigger
>>> seen = []
>>> with FakeTriggerController() as fake:
...     _ = fake.on_pulse(lambda number, t_ns: seen.append(number))
...     with SerialTrigger(fake.port) as trig:
...         _ = trig.fire()
>>> seen, fake.received["FIRE"]
([1], 1)
"""

from __future__ import annotations

import os
import select
import shutil
import string
import tempfile
import threading
import time
import tty
from collections import Counter
from dataclasses import dataclass
from typing import Callable

from panocal.capture.trigger import MAX_LINE, PROTOCOL_VERSION
from panocal.errors import ParameterError

__all__ = ["FakeTriggerController", "FAULTS", "PulseHook"]

#: faults :meth:`FakeTriggerController.inject` knows
FAULTS = {
    "no_reply": "swallow the command: not executed, no reply",
    "garbage": "answer a line of binary garbage instead of the reply; the command is not executed",
    "slow": "execute the command but reply only after delay_s, processing nothing else meanwhile",
    "error": "answer ERR <code> injected fault without executing the command",
    "chatter": "send an unsolicited '* NOTE' line before the (normal) reply",
    "split": "send the (normal) reply in two writes delay_s apart",
}
GARBAGE = b"\x00\xffOK\x07FI\x1bRE ?? \xfe\xfd\r\n"

#: ``callback(pulse_number, t_ns)``: ``t_ns`` is the pulse's time on the host monotonic clock, ns
PulseHook = Callable[[int, int], None]

_TAG_CHARS = frozenset(string.ascii_letters + string.digits)
MIN_PERIOD_US, MAX_PERIOD_US = 1000, 60_000_000
MIN_WIDTH_US, MAX_WIDTH_US, DEFAULT_WIDTH_US = 10, 100_000, 1000
U32 = 2 ** 32


@dataclass
class _Fault:
    kind: str
    command: str | None
    remaining: int | None       # None: until cleared
    delay_s: float
    code: int


class _Link:
    """One plugged-in pty: its fds, the serving thread and what is queued to send."""

    def __init__(self):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)                 # no echo, no line editing before the client configures it
        os.set_blocking(self.master, False)
        self.device = os.ttyname(self.slave)
        self.wake_r, self.wake_w = os.pipe()
        self.stop = threading.Event()
        self.rx = bytearray()
        self.outbox: list[tuple[float, bytes]] = []   # (due monotonic s, data), sent in due order
        self.busy_until = 0.0
        self.thread: threading.Thread | None = None

    def wake(self) -> None:
        try:
            os.write(self.wake_w, b"x")
        except OSError:
            pass

    def close(self) -> None:
        for fd in (self.master, self.slave, self.wake_r, self.wake_w):
            try:
                os.close(fd)
            except OSError:
                pass


class FakeTriggerController:
    """A trigger controller served on a pty; plugged in on construction.

    Parameters
    ----------
    firmware : firmware string reported by VERSION.
    protocol : protocol version reported by VERSION (set another one to test the refusal).
    directory : where to put the :attr:`port` symlink (default: a new temporary directory,
        removed by :meth:`close`).
    link_name : the symlink's file name.

    Attributes
    ----------
    port : the stable path to open (a symlink to the current pty slave).
    device : the current pty slave (``/dev/pts/N``), or None while unplugged.
    received : command word -> how many such commands arrived (including faulted ones).
    lines : every command line received, without its line ending.
    pulses, armed, period_us, width_us : the controller's state (reset by a power-cycling replug).
    hook_errors : exceptions raised by pulse hooks (they do not stop the fake).
    """

    def __init__(self, *, firmware: str = "panocal-fake-trigger/1.0", protocol: int = PROTOCOL_VERSION,
                 directory: str | os.PathLike | None = None, link_name: str = "ttyTRIGGER0"):
        self.firmware = str(firmware)
        self.protocol = int(protocol)
        self._own_dir = directory is None
        self._dir = tempfile.mkdtemp(prefix="panocal-trigger-") if directory is None else os.fspath(directory)
        self.port = os.path.join(self._dir, link_name)
        self.received: Counter[str] = Counter()
        self.lines: list[str] = []
        self.hook_errors: list[BaseException] = []
        self._hooks: list[PulseHook] = []
        self._faults: list[_Fault] = []
        self._lock = threading.RLock()
        self._link: _Link | None = None
        self._closed = False
        self._power_on()
        self._plug()

    # ---- lifecycle -----------------------------------------------------------------------------
    def __enter__(self) -> "FakeTriggerController":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"FakeTriggerController(port={self.port!r}, device={self.device!r}, pulses={self.pulses})"

    @property
    def plugged(self) -> bool:
        return self._link is not None

    @property
    def device(self) -> str | None:
        link = self._link
        return link.device if link is not None else None

    def unplug(self) -> None:
        """Pull the cable: stop serving, close the pty and remove the :attr:`port` link. Idempotent."""
        with self._lock:
            link, self._link = self._link, None
        if link is None:
            return
        link.stop.set()
        link.wake()
        if link.thread is not None and link.thread is not threading.current_thread():
            link.thread.join(timeout=5.0)
        link.close()
        try:
            os.unlink(self.port)
        except FileNotFoundError:
            pass

    def replug(self, *, power_cycle: bool = True) -> None:
        """Plug back in on a new pty under the same :attr:`port`.

        ``power_cycle`` (the default, like a USB-powered board) resets the pulse counter, the
        period, the width and the armed state, and sends ``* READY`` as the firmware does at boot.
        """
        if self._closed:
            raise ParameterError(f"{self.port}: the fake trigger controller is closed")
        self.unplug()
        if power_cycle:
            self._power_on()
        self._plug()
        self.send_raw(f"* READY {self.protocol} {self.firmware}\n".encode("ascii"))

    def close(self) -> None:
        """Unplug for good and remove the temporary directory. Idempotent."""
        self._closed = True
        self.unplug()
        if self._own_dir:
            shutil.rmtree(self._dir, ignore_errors=True)

    # ---- test hooks ----------------------------------------------------------------------------
    def on_pulse(self, callback: PulseHook) -> PulseHook:
        """Call ``callback(pulse_number, t_ns)`` on every pulse (from the fake's thread); returns it,
        so it also works as a decorator."""
        with self._lock:
            self._hooks.append(callback)
        return callback

    def remove_pulse_hook(self, callback: PulseHook) -> None:
        with self._lock:
            if callback in self._hooks:
                self._hooks.remove(callback)

    def inject(self, fault: str, command: str | None = None, *, count: int | None = 1,
               delay_s: float = 1.0, code: int = 4) -> None:
        """Make the next ``count`` commands (None: all, until :meth:`clear_faults`) matching ``command``
        (None: any) misbehave as ``fault`` (see :data:`FAULTS`). ``delay_s`` is for ``slow`` and
        ``split``, ``code`` for ``error``."""
        if fault not in FAULTS:
            raise ParameterError(f"fake trigger: fault must be one of {', '.join(FAULTS)}, got {fault!r}")
        with self._lock:
            self._faults.append(_Fault(fault, command, count, float(delay_s), int(code)))

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()

    def send_raw(self, data: bytes) -> None:
        """Write bytes to the client as the controller would (stale input, unsolicited lines...)."""
        link = self._link
        if link is not None:
            self._queue(link, time.monotonic(), data)

    def device_time_us(self, t_ns: int | None = None) -> int:
        """The controller's clock (µs since power-up) at host monotonic time ``t_ns`` (default: now)."""
        t_ns = time.monotonic_ns() if t_ns is None else t_ns
        return (t_ns - self._boot_ns) // 1000

    # ---- internals -----------------------------------------------------------------------------
    def _power_on(self) -> None:
        with self._lock:
            self._boot_ns = time.monotonic_ns()
            self.pulses = 0
            self.armed = False
            self.period_us = 0
            self.width_us = DEFAULT_WIDTH_US
            self.last_us = 0
            self._next_pulse = 0.0

    def _plug(self) -> None:
        link = _Link()
        tmp = f"{self.port}.{os.getpid()}.tmp"
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        os.symlink(link.device, tmp)
        os.replace(tmp, self.port)           # atomic re-point
        link.thread = threading.Thread(target=self._serve, args=(link,), daemon=True,
                                       name=f"fake-trigger {self.port}")
        with self._lock:
            self._link = link
        link.thread.start()

    def _queue(self, link: _Link, due: float, data: bytes) -> None:
        with self._lock:
            link.outbox.append((due, data))
            link.outbox.sort(key=lambda d: d[0])
        link.wake()

    def _pulse(self) -> tuple[int, int]:
        t_ns = time.monotonic_ns()
        with self._lock:
            self.pulses = (self.pulses + 1) % U32
            self.last_us = (t_ns - self._boot_ns) // 1000
            number, hooks = self.pulses, list(self._hooks)
        for hook in hooks:
            try:
                hook(number, t_ns)
            except Exception as exc:  # a broken hook must not kill the controller
                self.hook_errors.append(exc)
        return number, self.last_us

    def _serve(self, link: _Link) -> None:
        while not link.stop.is_set():
            now = time.monotonic()
            # what is due: queued output, then armed pulses
            with self._lock:
                due = [d for d in link.outbox if d[0] <= now]
                link.outbox = [d for d in link.outbox if d[0] > now]
            for _, data in due:
                try:
                    os.write(link.master, data)
                except OSError:              # client not reading (buffer full) or gone: the bytes are lost
                    pass
            if self.armed and self.period_us and now >= self._next_pulse:
                self._pulse()
                self._next_pulse += self.period_us * 1e-6
                if self._next_pulse <= now:  # fell behind (stalled): skip ahead
                    self._next_pulse = now + self.period_us * 1e-6
            if now >= link.busy_until:
                self._process_lines(link, now)
            # sleep until input, a wake-up, queued output or the next pulse
            deadlines = [d[0] for d in link.outbox]
            if self.armed and self.period_us:
                deadlines.append(self._next_pulse)
            if link.busy_until > now:
                deadlines.append(link.busy_until)
            timeout = max(0.0, min(deadlines) - time.monotonic()) if deadlines else None
            try:
                ready, _, _ = select.select([link.master, link.wake_r], [], [], timeout)
            except (OSError, ValueError):
                return
            if link.wake_r in ready:
                try:
                    os.read(link.wake_r, 4096)
                except OSError:
                    pass
            if link.master in ready:
                try:
                    data = os.read(link.master, 4096)
                except BlockingIOError:
                    continue
                except OSError:              # EIO: no slave open (client closed); keep serving
                    time.sleep(0.005)
                    continue
                link.rx += data

    def _process_lines(self, link: _Link, now: float) -> None:
        while not link.stop.is_set() and time.monotonic() >= link.busy_until:
            i = link.rx.find(b"\n")
            if i < 0:
                if len(link.rx) > MAX_LINE:  # keep only the fact that the line is too long
                    link.rx[:] = b"!" * (MAX_LINE + 1)
                return
            raw = bytes(link.rx[:i]).rstrip(b"\r")
            del link.rx[: i + 1]
            self._handle(link, raw)

    def _take_fault(self, command: str) -> _Fault | None:
        with self._lock:
            for f in self._faults:
                if f.command is None or f.command == command:
                    if f.remaining is not None:
                        f.remaining -= 1
                        if f.remaining <= 0:
                            self._faults.remove(f)
                    return f
        return None

    def _handle(self, link: _Link, raw: bytes) -> None:
        now = time.monotonic()
        text = raw.decode("ascii", "replace")
        self.lines.append(text)
        if len(raw) > MAX_LINE:
            self._queue(link, now, b"ERR 5 line too long\n")
            return
        words = text.split()
        tag = None
        if words and words[-1].startswith("#"):
            tag = words.pop()
            if not (2 <= len(tag) <= 9 and set(tag[1:]) <= _TAG_CHARS):
                self._queue(link, now, b"ERR 2 bad tag\n")
                return
        if not words:
            if tag is not None:
                self._queue(link, now, f"ERR 1 unknown command {tag}\n".encode("ascii"))
            return                           # blank lines are ignored
        cmd, args = words[0], words[1:]
        self.received[cmd] += 1
        suffix = f" {tag}\n" if tag else "\n"
        fault = self._take_fault(cmd)
        kind = fault.kind if fault else None
        if kind == "no_reply":
            return
        if kind == "garbage":
            self._queue(link, now, GARBAGE)
            return
        if kind == "error":
            self._queue(link, now, f"ERR {fault.code} injected fault{suffix}".encode("ascii"))
            return
        reply = (self._execute(cmd, args) + suffix).encode("ascii")
        if kind == "chatter":
            self._queue(link, now, b"* NOTE injected chatter\n")
        if kind == "slow":
            link.busy_until = now + fault.delay_s
            self._queue(link, link.busy_until, reply)
        elif kind == "split":
            half = len(reply) // 2
            self._queue(link, now, reply[:half])
            self._queue(link, now + fault.delay_s, reply[half:])
        else:
            self._queue(link, now, reply)

    def _execute(self, cmd: str, args: list[str]) -> str:
        """The reply line (without tag and newline) to one command, as the reference firmware gives it."""
        nargs = {"PERIOD": 1, "WIDTH": 1}.get(cmd, 0)
        if cmd not in ("VERSION", "PING", "FIRE", "ARM", "DISARM", "PERIOD", "WIDTH", "STATUS"):
            return "ERR 1 unknown command"
        if len(args) != nargs:
            return "ERR 2 bad argument"
        value = None
        if nargs:
            if not args[0].isdigit() or not args[0].isascii():
                return "ERR 2 bad argument"
            value = int(args[0])
            if value >= U32:
                return "ERR 3 out of range"
        if cmd == "FIRE":                    # outside the lock: the hooks run here
            number, t_us = self._pulse()
            return f"OK FIRE {number} {t_us}"
        with self._lock:
            if cmd == "VERSION":
                return f"OK VERSION {self.protocol} {self.firmware}"
            if cmd == "PING":
                return "OK PING"
            if cmd == "ARM":
                if not self.period_us:
                    return "ERR 4 no period set"
                if not self.armed:
                    self.armed = True
                    self._next_pulse = time.monotonic() + self.period_us * 1e-6
                return "OK ARM 1"
            if cmd == "DISARM":
                self.armed = False
                return "OK ARM 0"
            if cmd == "PERIOD":
                if value == 0:
                    if self.armed:
                        return "ERR 4 disarm before clearing the period"
                elif not MIN_PERIOD_US <= value <= MAX_PERIOD_US:
                    return f"ERR 3 period out of range {MIN_PERIOD_US}..{MAX_PERIOD_US} us"
                elif value <= self.width_us:
                    return "ERR 3 period must exceed the pulse width"
                self.period_us = value
                if self.armed:
                    self._next_pulse = time.monotonic() + value * 1e-6
                return f"OK PERIOD {value}"
            if cmd == "WIDTH":
                if not MIN_WIDTH_US <= value <= MAX_WIDTH_US:
                    return f"ERR 3 width out of range {MIN_WIDTH_US}..{MAX_WIDTH_US} us"
                if self.period_us and value >= self.period_us:
                    return "ERR 3 width must be below the period"
                self.width_us = value
                return f"OK WIDTH {value}"
            # STATUS
            return (f"OK STATUS armed={int(self.armed)} period_us={self.period_us} width_us={self.width_us} "
                    f"pulses={self.pulses} last_us={self.last_us} now_us={self.device_time_us()}")
