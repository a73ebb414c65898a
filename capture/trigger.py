"""Serial trigger controller: one microcontroller fires the trigger input of every camera of a rig.

:class:`SerialTrigger` drives a controller that speaks the panocal trigger protocol (version
:data:`PROTOCOL_VERSION`, described in ``capture/TRIGGER_PROTOCOL.md``; the reference firmware is
``capture/firmware/panocal_trigger/panocal_trigger.ino``) over a serial port, through pyserial.
The protocol is ASCII lines at 115200 baud: the host sends one command per line, the controller
answers every command with exactly one line, ``OK <COMMAND> ...`` or ``ERR <code> <message>``,
ending with the ``#tag`` the command carried. Lines starting with ``*`` are unsolicited notices
(e.g. ``* READY`` at boot) and are skipped.

Robustness:

* opening flushes stale input and checks the controller's protocol version (refused if this
  driver does not speak it: :data:`SUPPORTED_PROTOCOLS`); the handshake is retried for
  ``open_timeout_s`` since boards that reset when the port opens need a moment to boot;
* every command has a timeout (``TriggerError: /dev/ttyACM0: no reply to FIRE within 0.5 s``);
  replies carry the command's tag, so a late reply to an earlier, timed-out command is skipped
  instead of being taken for the answer to the current one;
* a malformed reply raises :class:`TriggerError`, an ``ERR`` reply :class:`TriggerRefused`;
* when the port vanishes (USB unplugged: pyserial raises ``SerialException``/``OSError``) the
  command reopens it up to ``reconnect_attempts`` times with exponential backoff, restores the
  period, pulse width and armed state set through this driver (the board may have been reset),
  and is sent again; otherwise :class:`TriggerLost` names the port.

``fire()`` records the host monotonic time just before the command is written
(:attr:`SerialTrigger.last_fire_ns`, ns on :func:`panocal.capture.base.monotonic_ns`'s clock);
capture sets use it as their time.

Example, against the fake controller on a pseudo-terminal:

>>> from panocal.capture.fake_trigger import FakeTriggerController
>>> with FakeTriggerController() as fake, SerialTrigger(fake.port) as trig:
...     trig.fire(), trig.fire(), trig.status().pulses
(1, 2, 2)
"""

from __future__ import annotations

import math
import string
import threading
import time
from collections import deque
from dataclasses import dataclass

import serial

from panocal.capture.base import (
    DeviceLost, DeviceNotFound, TriggerController, TriggerError, TriggerStatus, monotonic_ns,
)
from panocal.errors import ParameterError

__all__ = [
    "SerialTrigger", "TriggerPulse", "TriggerRefused", "TriggerLost", "TriggerNotFound", "TriggerIncompatible",
    "PROTOCOL_VERSION", "SUPPORTED_PROTOCOLS", "DEFAULT_BAUDRATE", "COMMANDS", "ERROR_CODES", "MAX_LINE",
]

#: version of the line protocol this module speaks (TRIGGER_PROTOCOL.md); bump on incompatible changes
PROTOCOL_VERSION = 1
#: controller protocol versions :class:`SerialTrigger` accepts on open
SUPPORTED_PROTOCOLS = (1,)
DEFAULT_BAUDRATE = 115200
#: longest command line a controller must accept, characters without the newline
MAX_LINE = 64
#: longest reply line the driver accepts, characters without the newline
MAX_REPLY = 160
#: the commands of the protocol, and the word their ``OK`` reply starts with
COMMANDS = {"VERSION": "VERSION", "PING": "PING", "FIRE": "FIRE", "ARM": "ARM", "DISARM": "ARM",
            "PERIOD": "PERIOD", "WIDTH": "WIDTH", "STATUS": "STATUS"}
#: ``ERR <code>`` codes
ERROR_CODES = {1: "unknown command", 2: "bad argument", 3: "out of range", 4: "not in this state",
               5: "line too long"}

_TAG_CHARS = frozenset(string.ascii_letters + string.digits)
_PRINTABLE = frozenset(range(0x20, 0x7F)) | {0x09}
_POLL_S = 0.02  # pyserial read timeout while waiting for a reply line, s
try:  # pyserial lets termios.error through from tcflush on a hung-up tty
    import termios
    _IO_ERRORS: tuple = (serial.SerialException, OSError, termios.error)
except ImportError:  # Windows
    _IO_ERRORS = (serial.SerialException, OSError)


class TriggerRefused(TriggerError):
    """The controller answered ``ERR <code> <message>``; :attr:`code` is the code."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


class TriggerIncompatible(TriggerError):
    """The controller speaks a protocol version this driver does not (see :data:`SUPPORTED_PROTOCOLS`)."""


class TriggerLost(TriggerError, DeviceLost):
    """The controller's port went away and did not come back within the reconnection attempts."""


class TriggerNotFound(TriggerError, DeviceNotFound):
    """The controller's port cannot be opened."""


class _PortGone(Exception):
    """Internal: the port raised an I/O error (unplugged)."""


class _NoReply(Exception):
    """Internal: no matching reply before the deadline; ``junk`` is the last unusable line."""

    def __init__(self, junk: bytes | None = None):
        super().__init__("no reply")
        self.junk = junk


@dataclass(frozen=True)
class TriggerPulse:
    """One pulse fired by :meth:`SerialTrigger.fire`.

    Attributes
    ----------
    number : the controller's pulse counter after this pulse (1 for the first pulse after power-up).
    host_ns : host monotonic time just before the FIRE command was written, ns.
    device_us : the controller's clock at the pulse's rising edge, µs since its power-up.
    """

    number: int
    host_ns: int
    device_us: int


def _one_line(text: object, limit: int = 200) -> str:
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _show(raw: bytes, limit: int = 60) -> str:
    """A reply line for an error message: its repr, cut to ``limit`` bytes."""
    return repr(raw[:limit]) + ("..." if len(raw) > limit else "")


class SerialTrigger(TriggerController):
    """A trigger controller on a serial port, speaking the panocal trigger protocol.

    Open it with :meth:`open` or a ``with`` block; constructing it does not touch the port.

    Parameters
    ----------
    port : serial port (``/dev/ttyACM0``, ``COM3``) or any pyserial URL (``socket://host:port``).
    baudrate : line speed, baud.
    timeout_s : how long each command waits for its reply, s.
    name : name used in error messages (default: the port).
    open_timeout_s : how long the version handshake on (re)open may take, s (boards that reset
        when the port opens take ~1.5 s to boot).
    reconnect_attempts : how many times a command reopens a vanished port before giving up.
    backoff_s, max_backoff_s : wait before the first reopening attempt, doubled after each
        failed attempt up to ``max_backoff_s``, s.

    Attributes
    ----------
    last_fire_ns : host monotonic time just before the last successful FIRE was written, ns
        (None before the first pulse).
    last_pulse : the last :class:`TriggerPulse` fired through this driver.
    firmware, protocol : what the controller reported on open.
    pulse_width_s : the pulse width last set or read back by :meth:`status`, s (None if unknown).
    reconnects : how many times the port was reopened after vanishing.
    stale_replies : replies skipped because they answered an earlier (timed-out) command.
    notices : the last unsolicited ``*`` lines the controller sent.
    """

    def __init__(self, port: str, baudrate: int = DEFAULT_BAUDRATE, *, timeout_s: float = 0.5,
                 name: str | None = None, open_timeout_s: float = 3.0, reconnect_attempts: int = 5,
                 backoff_s: float = 0.1, max_backoff_s: float = 2.0):
        self.port = str(port)
        self.name = str(name) if name else self.port
        self.baudrate = int(baudrate)
        for label, v in (("timeout_s", timeout_s), ("open_timeout_s", open_timeout_s),
                         ("backoff_s", backoff_s), ("max_backoff_s", max_backoff_s)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ParameterError(f"{self._who}: {label} must be a finite number >= 0 s, got {v!r}")
        if timeout_s <= 0:
            raise ParameterError(f"{self._who}: timeout_s must be > 0 s, got {timeout_s!r}")
        if int(reconnect_attempts) != reconnect_attempts or reconnect_attempts < 0:
            raise ParameterError(f"{self._who}: reconnect_attempts must be an integer >= 0, "
                                 f"got {reconnect_attempts!r}")
        self.timeout_s = float(timeout_s)
        self.open_timeout_s = float(open_timeout_s)
        self.reconnect_attempts = int(reconnect_attempts)
        self.backoff_s = float(backoff_s)
        self.max_backoff_s = float(max_backoff_s)

        self.firmware: str = ""
        self.protocol: int | None = None
        self.last_fire_ns: int | None = None
        self.last_pulse: TriggerPulse | None = None
        self.pulse_width_s: float | None = None
        self.reconnects = 0
        self.stale_replies = 0
        self.notices: deque[str] = deque(maxlen=20)

        self._ser = None            # the pyserial object while connected
        self._open = False          # between open() and close(), even while the port is gone
        self._rx = bytearray()
        self._tag = 0
        self._lock = threading.RLock()
        # state set through this driver, restored after a reconnection
        self._want_period_us: int | None = None
        self._want_width_us: int | None = None
        self._want_armed: bool | None = None

    # ---- lifecycle ---------------------------------------------------------------------------
    @property
    def _who(self) -> str:
        return self.port if self.name == self.port else f"{self.name} ({self.port})"

    @property
    def is_open(self) -> bool:
        return self._open

    @property
    def connected(self) -> bool:
        """Whether the port is open right now (False after it vanished, until a command reconnects)."""
        return self._ser is not None

    def open(self) -> "SerialTrigger":
        """Open the port, flush stale input and check the controller's protocol version.

        Raises :class:`TriggerNotFound` when the port cannot be opened, :class:`TriggerError`
        when the controller does not answer the handshake or speaks another protocol version.
        """
        with self._lock:
            if self._open:
                return self
            try:
                self._connect()
            except _PortGone as exc:
                raise TriggerNotFound(f"{self._who}: cannot open the port ({_one_line(exc)})") from None
            self._open = True
            return self

    def close(self) -> None:
        """Close the port; safe to call twice, before :meth:`open` or after the port vanished.

        The controller keeps its state (a free-running controller keeps firing).
        """
        with self._lock:
            self._open = False
            self._drop_port()

    def __repr__(self) -> str:
        state = "connected" if self.connected else ("open, disconnected" if self._open else "closed")
        return f"SerialTrigger({self.port!r}, name={self.name!r}, {state})"

    # ---- commands ----------------------------------------------------------------------------
    def fire(self) -> int:
        """Fire one pulse now; returns the controller's pulse number.

        Sets :attr:`last_fire_ns` (host time just before the command was written, ns) and
        :attr:`last_pulse`. If the port vanished the command is sent again after reconnecting,
        so a pulse whose reply was lost may have fired as well.
        """
        t_ns, fields = self._command("FIRE")
        number, device_us = self._ints("FIRE", fields, 2)
        self.last_fire_ns = t_ns
        self.last_pulse = TriggerPulse(number=number, host_ns=t_ns, device_us=device_us)
        return number

    def arm(self, armed: bool = True) -> None:
        """Start (``armed=True``) or stop firing every period; arming needs a period set first."""
        cmd = "ARM" if armed else "DISARM"
        _, fields = self._command(cmd)
        (state,) = self._ints(cmd, fields, 1)
        if state != int(bool(armed)):
            raise TriggerError(f"{self._who}: asked to {cmd.lower()}, the controller reports ARM {state}")
        self._want_armed = bool(armed)

    def disarm(self) -> None:
        """Stop firing every period (same as ``arm(False)``)."""
        self.arm(False)

    def set_period(self, period_s: float) -> None:
        """Set the free-running period, s (0 clears it); the controller refuses periods out of its
        range (reference firmware: 1 ms to 60 s) with :class:`TriggerRefused`."""
        self._want_period_us = self._set_us("PERIOD", "period", period_s)

    def set_pulse_width(self, width_s: float) -> None:
        """Set the width of every pulse, s (reference firmware: 10 µs to 100 ms, below the period)."""
        self._want_width_us = us = self._set_us("WIDTH", "pulse width", width_s)
        self.pulse_width_s = us * 1e-6

    def _set_us(self, command: str, what: str, seconds: float) -> int:
        """Send ``command`` with ``seconds`` in µs; the µs the controller reports back, which must be those."""
        us = self._to_us(what, seconds)
        _, fields = self._command(command, us)
        (got,) = self._ints(command, fields, 1)
        if got != us:
            raise TriggerError(f"{self._who}: set the {what} to {us} us, the controller reports {got} us")
        return us

    def status(self) -> TriggerStatus:
        """Armed state, period, pulse count and firmware, as the controller reports them now."""
        _, fields = self._command("STATUS")
        values: dict[str, int] = {}
        for f in fields:
            key, sep, value = f.partition("=")
            if not sep or not key:
                raise TriggerError(f"{self._who}: malformed reply to STATUS: field {f!r} is not key=value")
            try:
                values[key] = int(value)
            except ValueError:
                raise TriggerError(f"{self._who}: malformed reply to STATUS: {key}={value!r} is not an integer")
        missing = [k for k in ("armed", "period_us", "pulses") if k not in values]
        if missing:
            raise TriggerError(f"{self._who}: malformed reply to STATUS: no {', '.join(missing)}")
        if "width_us" in values:
            self.pulse_width_s = values["width_us"] * 1e-6
        return TriggerStatus(armed=bool(values["armed"]), period_s=values["period_us"] * 1e-6,
                             pulses=values["pulses"], firmware=self.firmware)

    def firmware_version(self) -> str:
        """The firmware string the controller reported on open (e.g. ``panocal-trigger/1.0.0``)."""
        self._require_open()
        return self.firmware

    def ping(self) -> float:
        """Round-trip time of a ``PING`` command, s."""
        t0 = time.perf_counter()
        self._command("PING")
        return time.perf_counter() - t0

    # ---- helpers -------------------------------------------------------------------------------
    def _to_us(self, what: str, value_s: float) -> int:
        if isinstance(value_s, bool) or not isinstance(value_s, (int, float)) or not math.isfinite(value_s) \
                or value_s < 0:
            raise ParameterError(f"{self._who}: {what} must be a finite number >= 0 s, got {value_s!r}")
        return int(round(value_s * 1e6))

    def _ints(self, cmd: str, fields: list[str], n: int) -> list[int]:
        if len(fields) != n or not all(f.isdigit() for f in fields):
            raise TriggerError(f"{self._who}: malformed reply to {cmd}: expected {n} unsigned integer(s), "
                               f"got {' '.join(fields)!r}")
        return [int(f) for f in fields]

    def _require_open(self) -> None:
        if not self._open:
            raise TriggerError(f"{self._who}: not open (call open() or use a with block)")

    def _command(self, cmd: str, *args) -> tuple[int, list[str]]:
        """Send a command, reconnecting once if the port vanished; returns (host write time ns, fields)."""
        with self._lock:
            self._require_open()
            reconnected = False
            while True:
                try:
                    if self._ser is None:
                        raise _PortGone("the port was lost earlier")
                    return self._exchange(cmd, args, self.timeout_s)
                except _NoReply as exc:
                    extra = f" (last line {_show(exc.junk)})" if exc.junk else ""
                    raise TriggerError(f"{self._who}: no reply to {cmd} within {self.timeout_s:g} s{extra}") from None
                except _PortGone as exc:
                    self._drop_port()
                    if reconnected:
                        raise TriggerLost(f"{self._who}: port went away again during {cmd} right after "
                                          f"reconnecting ({_one_line(exc)})") from None
                    self._reconnect(cmd, exc)
                    reconnected = True

    def _exchange(self, cmd: str, args: tuple, timeout_s: float, *, tolerant: bool = False) -> tuple[int, list[str]]:
        """Write one tagged command line and read lines until its reply.

        Raises _NoReply on timeout, _PortGone on I/O errors, TriggerRefused on ERR and
        TriggerError on a malformed reply (``tolerant``: skip malformed lines instead).
        """
        self._tag = self._tag % 99_999_999 + 1
        tag = str(self._tag)
        data = (" ".join([cmd, *map(str, args), "#" + tag]) + "\n").encode("ascii")
        ser = self._ser
        try:
            t_ns = monotonic_ns()
            ser.write(data)
        except serial.SerialTimeoutException:
            raise TriggerError(f"{self._who}: writing {cmd} timed out after {ser.write_timeout:g} s") from None
        except _IO_ERRORS as exc:
            raise _PortGone(f"write failed: {exc}") from None
        deadline = time.monotonic() + timeout_s
        want = COMMANDS[cmd]
        junk = None
        while True:
            raw = self._read_line(deadline)
            if raw is None:
                raise _NoReply(junk)
            reply = self._parse(raw)
            if reply is None:                                 # blank line
                continue
            kind, words, rtag = reply
            if kind == "*":
                self.notices.append(raw.decode("ascii"))
                continue
            if kind == "?" or (rtag is None and (kind == "OK" or tolerant)):
                if tolerant:
                    junk = raw
                    continue
                raise TriggerError(f"{self._who}: malformed reply to {cmd}: {_show(raw)}")
            if rtag is not None and rtag != tag:             # answer to an earlier command
                self.stale_replies += 1
                continue
            if kind == "ERR":
                code = int(words[0])
                msg = " ".join(words[1:]) or ERROR_CODES.get(code, "error")
                shown = " ".join([cmd, *map(str, args)])
                raise TriggerRefused(f"{self._who}: {shown} refused: ERR {code} {msg}", code)
            if not words or words[0] != want:
                if tolerant:
                    junk = raw
                    continue
                raise TriggerError(f"{self._who}: malformed reply to {cmd}: {_show(raw)}")
            return t_ns, words[1:]

    @staticmethod
    def _parse(raw: bytes):
        """(kind, words, tag) of a reply line; kind is OK, ERR, * or ? (malformed); None for a blank line."""
        if any(b not in _PRINTABLE for b in raw):
            return "?", [], None
        words = raw.decode("ascii").split()
        if not words:
            return None
        if words[0].startswith("*"):
            return "*", words, None
        tag = None
        if words[-1].startswith("#"):
            tag = words.pop()[1:]
            if not (1 <= len(tag) <= 8 and set(tag) <= _TAG_CHARS):
                return "?", [], None
        kind = words.pop(0) if words else ""
        if kind == "ERR" and words and words[0].isdigit():
            return "ERR", words, tag
        if kind == "OK":
            return "OK", words, tag
        return "?", [], None

    def _read_line(self, deadline: float) -> bytes | None:
        """The next complete line (without its line ending), or None at the deadline."""
        while True:
            i = self._rx.find(b"\n")
            if i >= 0:
                line = bytes(self._rx[:i]).rstrip(b"\r")
                del self._rx[: i + 1]
                return line
            if len(self._rx) > MAX_REPLY:
                raw = bytes(self._rx)
                self._rx.clear()
                return raw                       # runaway line: the parser calls it malformed
            if time.monotonic() >= deadline:
                return None
            try:
                chunk = self._ser.read(max(1, self._ser.in_waiting))
            except _IO_ERRORS as exc:
                raise _PortGone(f"read failed: {exc}") from None
            self._rx += chunk

    # ---- connection ------------------------------------------------------------------------------
    def _connect(self) -> None:
        """Open the port and handshake. Raises _PortGone if it cannot be opened."""
        try:
            ser = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=_POLL_S,
                                        write_timeout=max(self.timeout_s, 0.1), exclusive=True,
                                        do_not_open=True)
            ser.open()
        except ValueError as exc:  # bad baud rate etc.
            raise ParameterError(f"{self._who}: {_one_line(exc)}") from None
        except _IO_ERRORS as exc:
            raise _PortGone(str(exc)) from None
        self._ser = ser
        try:
            ser.reset_input_buffer()
            self._rx.clear()
            self._handshake()
        except _IO_ERRORS as exc:
            self._drop_port()
            raise _PortGone(str(exc)) from None
        except BaseException:
            self._drop_port()
            raise

    def _handshake(self) -> None:
        """VERSION, retried until ``open_timeout_s``; checks the protocol version."""
        start = time.monotonic()
        junk = None
        while True:
            left = self.open_timeout_s - (time.monotonic() - start)
            try:
                _, fields = self._exchange("VERSION", (), max(min(self.timeout_s, left), 0.0), tolerant=True)
                break
            except TriggerRefused as exc:
                raise TriggerIncompatible(f"{self._who}: the controller refused VERSION (ERR {exc.code}); "
                                          "is it a panocal trigger controller?") from None
            except _NoReply as exc:
                junk = exc.junk or junk
                if time.monotonic() - start >= self.open_timeout_s:
                    extra = f" (last line {_show(junk)})" if junk else ""
                    raise TriggerError(f"{self._who}: no reply to VERSION within {self.open_timeout_s:g} s{extra}; "
                                       "is a panocal trigger controller connected?") from None
        if len(fields) < 2 or not fields[0].isdigit():
            raise TriggerError(f"{self._who}: malformed reply to VERSION: {' '.join(fields)!r}, "
                               "expected '<protocol> <firmware>'")
        protocol, firmware = int(fields[0]), " ".join(fields[1:])
        if protocol not in SUPPORTED_PROTOCOLS:
            raise TriggerIncompatible(f"{self._who}: firmware {firmware!r} speaks trigger protocol {protocol}, "
                                      f"this panocal speaks {', '.join(map(str, SUPPORTED_PROTOCOLS))}; "
                                      "flash capture/firmware/panocal_trigger or update panocal")
        self.protocol, self.firmware = protocol, firmware

    def _restore_state(self) -> None:
        """After reconnecting: set again what was set through this driver (the board may have reset)."""
        for cmd, value in (("WIDTH", self._want_width_us), ("PERIOD", self._want_period_us)):
            if value is not None:
                self._exchange(cmd, (value,), self.timeout_s)
        if self._want_armed is not None:
            self._exchange("ARM" if self._want_armed else "DISARM", (), self.timeout_s)

    def _reconnect(self, cmd: str, cause: Exception) -> None:
        """Reopen the port with exponential backoff, or raise TriggerLost."""
        delay = self.backoff_s
        last: object = cause
        for _ in range(self.reconnect_attempts):
            time.sleep(delay)
            delay = min(delay * 2, self.max_backoff_s)
            try:
                self._connect()
                self._restore_state()
            except (_PortGone, _NoReply) as exc:
                last = exc if isinstance(exc, _PortGone) else "no reply to the handshake"
                self._drop_port()
                continue
            except TriggerRefused as exc:
                self._drop_port()
                raise TriggerError(f"{self._who}: reconnected, but restoring the settings failed: {exc}") from None
            except TriggerIncompatible:        # another device on the port now: do not retry
                self._drop_port()
                raise
            except TriggerError as exc:          # e.g. no reply to the handshake yet (booting)
                self._drop_port()
                last = exc
                continue
            self.reconnects += 1
            return
        raise TriggerLost(f"{self._who}: port went away during {cmd} and did not come back after "
                          f"{self.reconnect_attempts} reconnection attempts ({_one_line(last)})")

    def _drop_port(self) -> None:
        ser, self._ser = self._ser, None
        self._rx.clear()
        if ser is not None:
            try:
                ser.close()
            except Exception:  # the device is gone; closing what is left may fail
                pass
