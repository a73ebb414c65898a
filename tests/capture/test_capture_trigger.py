"""SerialTrigger against FakeTriggerController: real pyserial on a real pseudo-terminal."""

import os
import re
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("serial")
if not hasattr(os, "openpty"):
    pytest.skip("the fake trigger controller needs os.openpty (POSIX)", allow_module_level=True)

from panocal.capture.base import DeviceLost, TriggerController, TriggerError  # noqa: E402
from panocal.capture.fake_trigger import GARBAGE, FakeTriggerController  # noqa: E402
from panocal.capture.trigger import (  # noqa: E402
    COMMANDS, DEFAULT_BAUDRATE, ERROR_CODES, PROTOCOL_VERSION, SerialTrigger, TriggerIncompatible, TriggerLost,
    TriggerNotFound, TriggerRefused,
)
from panocal.errors import ParameterError  # noqa: E402

CAPTURE = Path(__file__).resolve().parents[2] / "capture"
TIMEOUT_S = 0.2
BACKOFF_S = 0.05
ATTEMPTS = 4
GARBAGE_LINE = GARBAGE.rstrip(b"\r\n")         # as the error message shows it
TOTAL_BACKOFF_S = sum(BACKOFF_S * 2 ** i for i in range(ATTEMPTS))   # 0.75 s


@pytest.fixture
def fake():
    with FakeTriggerController() as f:
        yield f


def make(fake, **kw):
    options = dict(timeout_s=TIMEOUT_S, open_timeout_s=0.5, backoff_s=BACKOFF_S, reconnect_attempts=ATTEMPTS)
    options.update(kw)
    return SerialTrigger(fake.port, **options)


@pytest.fixture
def trig(fake):
    with make(fake) as t:
        yield t


def check_message(exc, port):
    """A capture error message: one line, starting with the port."""
    msg = str(exc)
    assert "\n" not in msg, msg
    assert msg.startswith(port + ":"), msg
    return msg


def wait_until(predicate, timeout_s=2.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


# ---- handshake ---------------------------------------------------------------------------------------
def test_handshake_reads_firmware_and_protocol(fake):
    t = make(fake)
    assert isinstance(t, TriggerController)
    assert not t.is_open and fake.received["VERSION"] == 0        # constructing does not touch the port
    with t:
        assert t.is_open and t.connected
        assert t.firmware_version() == fake.firmware == "panocal-fake-trigger/1.0"
        assert t.protocol == PROTOCOL_VERSION
        assert fake.received["VERSION"] == 1
        assert re.fullmatch(r"VERSION #\w+", fake.lines[0])      # the driver tags its commands
        assert t.ping() < TIMEOUT_S
    assert not t.is_open


def test_open_flushes_stale_input(fake):
    # a stale answer to the driver's first tag: taken for the handshake's reply if not flushed
    fake.send_raw(b"OK VERSION 7 stale #1\nhalf a li")
    time.sleep(0.1)
    with make(fake) as t:
        assert t.protocol == PROTOCOL_VERSION
        assert t.fire() == 1


def test_incompatible_firmware_is_refused_on_open(fake):
    fake.protocol = PROTOCOL_VERSION + 1
    t = make(fake)
    with pytest.raises(TriggerIncompatible) as info:
        t.open()
    msg = check_message(info.value, fake.port)
    assert f"protocol {PROTOCOL_VERSION + 1}" in msg and fake.firmware in msg
    assert not t.is_open
    fake.protocol = PROTOCOL_VERSION      # the port was released: it opens now
    with t:
        assert t.fire() == 1


def test_no_answer_to_handshake(fake):
    fake.inject("no_reply", "VERSION", count=None)
    t0 = time.monotonic()
    with pytest.raises(TriggerError) as info:
        make(fake).open()
    assert "no reply to VERSION within 0.5 s" in check_message(info.value, fake.port)
    assert time.monotonic() - t0 < 2.5
    assert fake.received["VERSION"] >= 2        # the handshake is retried while the board boots


def test_missing_port_and_exclusive_open(fake, tmp_path):
    missing = str(tmp_path / "ttyNOTHING")
    with pytest.raises(TriggerNotFound) as info:
        SerialTrigger(missing).open()
    check_message(info.value, missing)
    with make(fake):
        with pytest.raises(TriggerNotFound) as info:    # a second process/driver cannot grab it
            make(fake).open()
        check_message(info.value, fake.port)


# ---- commands ----------------------------------------------------------------------------------------
def test_fire_numbers_increase_and_hook_sees_them(fake, trig):
    seen = []
    fake.on_pulse(lambda number, t_ns: seen.append((number, t_ns)))
    numbers, fired_ns, device_us = [], [], []
    for _ in range(3):
        before = time.monotonic_ns()
        numbers.append(trig.fire())
        after = time.monotonic_ns()
        assert before <= trig.last_fire_ns <= after
        fired_ns.append(trig.last_fire_ns)
        device_us.append(trig.last_pulse.device_us)
    assert numbers == [1, 2, 3]
    assert [n for n, _ in seen] == numbers
    for (_, t_pulse), t_fire in zip(seen, fired_ns):
        assert t_fire <= t_pulse                            # host time taken before the write
    assert device_us == sorted(device_us) and len(set(device_us)) == 3
    assert trig.last_pulse.number == 3 and trig.last_pulse.host_ns == trig.last_fire_ns
    assert fake.received["FIRE"] == 3 and fake.pulses == 3


def test_arm_period_status_round_trip(fake, trig):
    seen = []
    fake.on_pulse(lambda number, t_ns: seen.append(number))
    s = trig.status()
    assert (s.armed, s.period_s, s.pulses, s.firmware) == (False, 0.0, 0, fake.firmware)
    trig.set_period(0.01)
    trig.set_pulse_width(0.002)
    s = trig.status()
    assert not s.armed and s.period_s == pytest.approx(0.01) and trig.pulse_width_s == pytest.approx(0.002)
    assert (fake.period_us, fake.width_us) == (10_000, 2_000)
    trig.arm()
    assert wait_until(lambda: fake.pulses >= 5)
    s = trig.status()
    assert s.armed and s.pulses >= 5
    trig.arm(False)
    stopped = trig.status()
    assert not stopped.armed
    time.sleep(0.05)
    assert trig.status().pulses == stopped.pulses == fake.pulses
    assert seen == list(range(1, stopped.pulses + 1))       # the hook saw every free-running pulse
    assert trig.fire() == stopped.pulses + 1


def test_controller_refusals(fake, trig):
    with pytest.raises(TriggerRefused) as info:
        trig.arm()                                          # no period yet
    assert info.value.code == 4
    assert "ARM refused: ERR 4" in check_message(info.value, fake.port)
    with pytest.raises(TriggerRefused) as info:
        trig.set_period(1e-5)                               # 10 us: below the controller's range
    assert info.value.code == 3 and "PERIOD 10 refused" in check_message(info.value, fake.port)
    with pytest.raises(ParameterError):
        trig.set_period(-1.0)
    with pytest.raises(ParameterError):
        trig.set_period(float("nan"))
    assert fake.received["PERIOD"] == 1                     # bad values never reach the controller
    assert trig.status().period_s == 0.0


# ---- faults ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fault, expected", [
    ("no_reply", f"no reply to FIRE within {TIMEOUT_S:g} s"),
    ("garbage", f"malformed reply to FIRE: {GARBAGE_LINE!r}"),
    ("error", "FIRE refused: ERR 4 injected fault"),
])
def test_fault_gives_documented_error(fake, trig, fault, expected):
    fake.inject(fault, "FIRE")
    with pytest.raises(TriggerError) as info:
        trig.fire()
    assert check_message(info.value, fake.port) == f"{fake.port}: {expected}"
    assert isinstance(info.value, TriggerRefused) == (fault == "error")
    assert trig.fire() == 1                # the faulted command was not executed; the link still works


def test_slow_reply_times_out_and_late_reply_is_skipped(fake, trig):
    fake.inject("slow", "FIRE", delay_s=2.5 * TIMEOUT_S)
    t0 = time.monotonic()
    with pytest.raises(TriggerError) as info:
        trig.fire()
    elapsed = time.monotonic() - t0
    assert check_message(info.value, fake.port) == f"{fake.port}: no reply to FIRE within {TIMEOUT_S:g} s"
    assert TIMEOUT_S <= elapsed < TIMEOUT_S + 0.5
    time.sleep(2.5 * TIMEOUT_S)            # the late "OK FIRE 1 ..." is now waiting in the input
    assert trig.fire() == 2                # it fired late; its reply is not taken for this one's
    assert trig.stale_replies == 1


def test_unsolicited_and_split_lines_are_handled(fake, trig):
    fake.inject("chatter", "FIRE")
    assert trig.fire() == 1
    assert list(trig.notices) == ["* NOTE injected chatter"]
    fake.inject("split", "STATUS", delay_s=0.05)
    assert trig.status().pulses == 1
    fake.send_raw(b"* READY 1 somebody-reset-me\n")
    assert trig.fire() == 2
    assert trig.notices[-1] == "* READY 1 somebody-reset-me"


# ---- unplugging --------------------------------------------------------------------------------------
def test_unplug_then_replug_reconnects_and_restores_state(fake, trig):
    trig.set_period(0.05)
    trig.set_pulse_width(0.0005)
    assert trig.fire() == 1
    old_device = fake.device
    fake.unplug()
    threading.Timer(0.2, fake.replug).start()               # power-cycled: counter and period lost
    t0 = time.monotonic()
    number = trig.fire()
    elapsed = time.monotonic() - t0
    assert number == 1                                      # the new power-up's first pulse
    assert 0.15 < elapsed < TOTAL_BACKOFF_S + 1.0
    assert trig.reconnects == 1 and trig.connected
    assert fake.device is not None and trig.connected
    assert (fake.period_us, fake.width_us) == (50_000, 500) # restored by the driver
    assert fake.received["PERIOD"] == 2 and fake.received["VERSION"] >= 2
    trig.arm()
    fake.unplug()
    threading.Timer(0.1, fake.replug).start()
    s = trig.status()                                       # any command reconnects
    assert s.armed and fake.armed and s.period_s == pytest.approx(0.05)
    assert trig.reconnects == 2


def test_unplug_without_replug_gives_up_after_the_attempts(fake, trig):
    assert trig.fire() == 1
    fake.unplug()
    t0 = time.monotonic()
    with pytest.raises(TriggerLost) as info:
        trig.fire()
    elapsed = time.monotonic() - t0
    assert isinstance(info.value, TriggerError) and isinstance(info.value, DeviceLost)
    msg = check_message(info.value, fake.port)
    assert f"did not come back after {ATTEMPTS} reconnection attempts" in msg
    assert TOTAL_BACKOFF_S <= elapsed < TOTAL_BACKOFF_S + 2.0
    assert trig.is_open and not trig.connected
    fake.replug()                                           # it can still come back later
    assert trig.fire() == 1


def test_close_is_idempotent(fake):
    t = make(fake)
    t.close()                                               # before open
    with t:
        t.fire()
    t.close()
    t.close()
    with pytest.raises(TriggerError) as info:
        t.fire()
    assert "not open" in check_message(info.value, fake.port)
    t.open()                                                # reopenable
    fake.unplug()
    t.close()                                               # after the port vanished
    t.close()
    assert not t.is_open and not t.connected


def test_named_trigger_messages_name_the_port_too(fake):
    fake.inject("no_reply", "FIRE")
    with make(fake, name="rig-trigger") as t:
        with pytest.raises(TriggerError) as info:
            t.fire()
    assert str(info.value) == f"rig-trigger ({fake.port}): no reply to FIRE within {TIMEOUT_S:g} s"


# ---- the protocol has one description ---------------------------------------------------------------
def test_document_and_firmware_agree_with_the_driver():
    doc = (CAPTURE / "TRIGGER_PROTOCOL.md").read_text()
    ino = (CAPTURE / "firmware" / "panocal_trigger" / "panocal_trigger.ino").read_text()
    assert f"Protocol version: {PROTOCOL_VERSION}" in doc
    assert re.search(rf"#define\s+PROTOCOL_VERSION\s+{PROTOCOL_VERSION}\b", ino)
    assert str(DEFAULT_BAUDRATE) in doc and str(DEFAULT_BAUDRATE) in ino
    for cmd, word in COMMANDS.items():
        assert f"`{cmd}" in doc, cmd
        assert f'"{cmd}"' in ino, cmd
        assert f"OK {word}" in doc and f"OK {word}" in ino, word
    for code in ERROR_CODES:
        assert re.search(rf"^\| {code} \|", doc, re.M), code
        assert re.search(rf"ERR_\w+\s*=\s*{code}\b", ino), code
