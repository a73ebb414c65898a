"""The serial trigger controller, through SerialTrigger and RigCapture as ``panocal capture --trigger PORT`` uses them.

On hardware: ``pytest --hardware tests/hardware/test_hw_trigger.py -rs --trigger-port /dev/ttyACM0
[--trigger-oak all]`` (the pulse count against frames needs the OAKs wired to the controller).

The same checks (:mod:`hw_checks`) also run here without hardware, against the pseudo-terminal
fake of the controller (``panocal.capture.fake_trigger``: real pyserial on a real tty) and
synthetic cameras it triggers, so the test code itself is exercised; and ``test_hw_skips.py`` runs
this file's hardware tests against the fake in a subprocess, as a crew would with ``--trigger-port``.
"""

import os

import numpy as np
import pytest

from tests.hardware import hw_checks
from panocal.capture.base import CameraSettings
from panocal.capture.trigger import SerialTrigger

hardware = pytest.mark.hardware
MS = 1_000_000


# ---- on hardware ---------------------------------------------------------------------------------------
@pytest.fixture
def trig(trigger_port):
    with SerialTrigger(trigger_port, name=f"trigger {trigger_port}") as t:  # as capture opens it
        yield t


@hardware
def test_trigger_handshake_version_and_status(trig):
    hw_checks.check_controller(trig)


@hardware
def test_trigger_fired_pulses_are_counted(trig):
    hw_checks.check_fire_count(trig, n=50)


@hardware
def test_trigger_free_running_period(trig):
    # 10 Hz, capture's default rate; capture itself fires each set (FIRE), this checks ARM/PERIOD
    hw_checks.check_free_running(trig, period_s=0.1, duration_s=3.0)


@hardware
def test_trigger_pulses_against_oak_frames(trigger_port, trigger_oaks):
    from panocal.capture.oak import OAKDriver

    drivers = {f"oak-{i}": OAKDriver(i, name=f"oak-{i}") for i in trigger_oaks}
    trig = SerialTrigger(trigger_port, name=f"trigger {trigger_port}")
    hw_checks.check_pulses_against_frames(drivers, trig, n=30, rate_hz=10.0, max_skew_ns=5 * MS)


@hardware
def test_trigger_unplug_and_replug(trig, trigger_port, prompt):
    hw_checks.check_trigger_replug(trig, lambda: prompt.ask(f"Unplug the trigger controller at {trigger_port}"),
                                   lambda: prompt.ask("Plug the trigger controller back in"))


# ---- the same checks against the fake controller -----------------------------------------------------
needs_pty = pytest.mark.skipif(not hasattr(os, "openpty"), reason="the fake trigger controller needs a pty (POSIX)")


@pytest.fixture
def fake():
    from panocal.capture.fake_trigger import FakeTriggerController

    with FakeTriggerController() as f:
        yield f


def fake_serial(fake, **kw):
    options = dict(timeout_s=0.3, open_timeout_s=1.0, backoff_s=0.05, reconnect_attempts=3, name="trigger (fake)")
    return SerialTrigger(fake.port, **(options | kw))


def synthetic_cameras(fake, faults=None):
    """Two synthetic cameras whose trigger inputs are wired to the fake controller."""
    from panocal.capture.synthetic import SyntheticDriver

    faults = faults or {}
    cams = {n: SyntheticDriver(n, lambda s: np.full((8, 8), s % 256, np.uint8), fps=100, faults=faults.get(n))
            for n in ("a", "b")}
    for cam in cams.values():
        fake.on_pulse(cam.pulse)
    return cams


@needs_pty
def test_controller_checks_pass_against_the_fake(fake):
    with fake_serial(fake) as trig:
        st = hw_checks.check_controller(trig)
        assert st.pulses == 0
        assert hw_checks.check_fire_count(trig, n=10) == list(range(1, 11))
        n = hw_checks.check_free_running(trig, period_s=0.05, duration_s=0.5)
    assert 8 <= n <= 12 and fake.pulses == 10 + n
    assert fake.received["ARM"] == 1 and not fake.armed and fake.period_us == 0


@needs_pty
def test_fire_count_check_fails_when_a_pulse_is_counted_twice(fake):
    def glitch(number, t_ns):     # the controller counts pulse 2 twice (noise on its trigger line)
        if number == 2:
            fake.pulses += 1

    fake.on_pulse(glitch)
    with fake_serial(fake) as trig:
        with pytest.raises(AssertionError, match=r"pulse numbers \[1, 2, 4\], expected \[1, 2, 3\]"):
            hw_checks.check_fire_count(trig, n=3)


@needs_pty
def test_pulses_against_frames_check_passes_with_cameras_on_the_fake(fake):
    cams = synthetic_cameras(fake)
    sets = hw_checks.check_pulses_against_frames(cams, fake_serial(fake), n=12, rate_hz=50.0, max_skew_ns=5 * MS)
    assert [s.trigger for s in sets] == list(range(1, 13))
    assert fake.received["FIRE"] == 12 and all(s.complete for s in sets)


@needs_pty
def test_pulses_against_frames_check_finds_a_camera_that_misses_a_pulse(fake):
    from panocal.capture.synthetic import Faults

    cams = synthetic_cameras(fake, {"b": Faults(drop=frozenset({4}))})   # b loses the frame of pulse 5
    with pytest.raises(AssertionError, match=r"no frame for some pulses: b: sets \[4\]"):
        hw_checks.check_pulses_against_frames(cams, fake_serial(fake), n=8, rate_hz=50.0, max_skew_ns=5 * MS)


@needs_pty
def test_replug_check_passes_when_the_fake_is_unplugged_and_replugged(fake):
    with fake_serial(fake) as trig:
        hw_checks.check_trigger_replug(trig, fake.unplug, fake.replug, period_s=0.05)
        assert trig.reconnects == 1
    assert fake.received["PERIOD"] >= 2          # set, restored after reconnecting, cleared


@needs_pty
def test_replug_check_fails_when_the_controller_was_not_unplugged(fake):
    with fake_serial(fake) as trig:
        with pytest.raises(AssertionError, match="still answers after it was unplugged"):
            hw_checks.check_trigger_replug(trig, lambda: None, lambda: None)


@needs_pty
def test_settings_survive_in_a_triggered_take(fake):
    """The cameras' settings are kept through the switch to external trigger mode (what capture does)."""
    cams = synthetic_cameras(fake)
    for cam in cams.values():
        cam.open()
        cam.configure(CameraSettings(exposure_us=5000, gain=400))
    sets = hw_checks.check_pulses_against_frames(cams, fake_serial(fake), n=4, rate_hz=50.0, max_skew_ns=5 * MS)
    assert all(f.metadata["exposure_us"] == 5000 and f.metadata["gain"] == 400 for s in sets for f in s.frames.values())
