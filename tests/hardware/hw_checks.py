"""What the hardware tests check, written once for real devices and for the fakes.

Each check drives a device through the API capture itself uses (``Driver.open / configure /
grab / reconnect``, :class:`~panocal.capture.trigger.SerialTrigger`,
:class:`~panocal.capture.rig.RigCapture`), so a pass means ``panocal capture`` will work with
that device, and raises ``AssertionError`` with a one-line reason naming the device otherwise.
The unplug/replug checks take two callables, ``unplug()`` and ``replug()``: on hardware they
prompt the person at the terminal; against the fakes (``tests/hardware/test_hw_trigger.py``,
``tests/hardware/test_hw_fakes.py``) they pull the fake's cable.

Device discovery (:func:`find_oaks`, :func:`find_uvc_cameras`, :func:`attached_devices`) is here
too, so that ``conftest.py`` and the test that checks the skips look for the same devices.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from panocal.capture.base import (
    CameraSettings, CaptureTimeout, DeviceLost, Driver, Frame, TriggerController, TriggerStatus, monotonic_ns,
)

#: the skip reasons, as the crew reads them in ``pytest -rs``
NO_OAK = "no OAK device found (depthai lists none)"
NO_UVC = "no UVC camera at /dev/video*"
NO_RAW = "no RAW watch folder given (--raw-folder DIR)"
NO_TRIGGER = "no trigger controller (--trigger-port PORT)"
NO_TRIGGER_CAMERAS = "no OAK wired to the trigger controller (--trigger-oak ID, or --trigger-oak all)"
NO_TTY = "unplug/replug and shutter prompts need someone at the terminal: stdin is not a tty"

U32 = 2 ** 32


# ---- discovery -------------------------------------------------------------------------------------
def find_oaks() -> list[str]:
    """Device ids of the OAKs depthai lists (free or in use)."""
    from panocal.capture.oak import OAKDriver

    return [d.device_id for d in OAKDriver.list_devices()]


def find_uvc_cameras(dev_dir: str | os.PathLike = "/dev",
                     sysfs_dir: str | os.PathLike = "/sys/class/video4linux") -> list[str]:
    """``/dev/videoN`` capture nodes of UVC cameras (driver ``uvcvideo``; each camera's node 0,
    not its metadata node). Where sysfs does not say which driver a node has, every capture node."""
    from panocal.capture.uvc import list_devices

    out = []
    for d in list_devices(dev_dir, sysfs_dir):
        if d.node_index not in (0, None):
            continue
        driver = Path(sysfs_dir) / Path(d.path).name / "device" / "driver"
        if driver.exists() and driver.resolve().name != "uvcvideo":
            continue  # a codec, a capture card's other node, v4l2loopback...
        out.append(d.path)
    return out


def attached_devices() -> list[str]:
    """Every OAK and UVC camera found, for messages ("oak 1844...", "uvc /dev/video0")."""
    return [f"oak {i}" for i in find_oaks()] + [f"uvc {p}" for p in find_uvc_cameras()]


# ---- cameras ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StreamReport:
    """What :func:`check_stream` measured.

    Attributes
    ----------
    frames : frames grabbed.
    shape : (H, W) or (H, W, C) of every frame, px.
    rate_hz : frame rate from the first to the last timestamp, Hz.
    dropped : frames missing from the sequence numbers.
    last : the last frame.
    """

    frames: int
    shape: tuple[int, ...]
    rate_hz: float
    dropped: int
    last: Frame


def check_stream(driver: Driver, n: int = 30, timeout_s: float = 5.0, *, max_lag_s: float = 2.0) -> StreamReport:
    """Grab ``n`` frames from an open driver and check what capture relies on: one image size,
    uint8/uint16 images named after the camera, sequence numbers and timestamps that increase,
    timestamps on the host monotonic clock (no older than ``max_lag_s`` before the first grab)."""
    assert n >= 2
    t0 = monotonic_ns()
    frames = [driver.grab(timeout_s) for _ in range(n)]
    t1 = monotonic_ns()
    who = driver.name
    shapes = sorted({f.shape for f in frames})
    assert len(shapes) == 1, f"{who}: the frame size changed while streaming: {shapes}"
    for f in frames:
        assert f.camera == who, f"{who}: a frame says it is from {f.camera!r}"
        assert f.image.dtype in (np.uint8, np.uint16) and f.image.size > 0, f"{who}: frame {f.sequence}: " \
            f"{f.image.dtype} {f.shape} is not an image"
    seq = np.array([f.sequence for f in frames], dtype=np.int64)
    ts = np.array([f.timestamp_ns for f in frames], dtype=np.int64)
    assert np.all(np.diff(seq) > 0), f"{who}: sequence numbers do not increase: {seq.tolist()}"
    assert np.all(np.diff(ts) > 0), f"{who}: timestamps do not increase (ns): {np.diff(ts).tolist()}"
    lag_ns = int(max_lag_s * 1e9)
    assert t0 - lag_ns <= ts[0] and ts[-1] <= t1 + 5_000_000, (
        f"{who}: timestamps are not on the host monotonic clock: first {ts[0]} ns, last {ts[-1]} ns, "
        f"grabbed between {t0} and {t1} ns")
    rate = (n - 1) / ((ts[-1] - ts[0]) / 1e9)
    return StreamReport(frames=n, shape=shapes[0], rate_hz=float(rate), dropped=int((np.diff(seq) - 1).sum()),
                        last=frames[-1])


def close_enough(field: str, asked: float, got: float | None) -> bool:
    """Whether a setting read back matches what was asked, within what sensors round to:
    exposure 3 % or 50 µs, gain 5 % or 10, focus 2 lens steps."""
    if got is None or not np.isfinite(got):
        return False
    tol = {"exposure_us": max(0.03 * asked, 50), "gain": max(0.05 * asked, 10), "focus": 2}[field]
    return abs(got - asked) <= tol


def check_settings(driver: Driver, *values: CameraSettings, frames: int = 3,
                   metadata: tuple[str, ...] = ("exposure_us", "gain", "focus")) -> list[CameraSettings]:
    """Apply each of ``values`` in turn (give two different ones, so a camera that ignores its
    controls cannot pass by chance) and check that the device reads each field back, in what
    ``configure`` returns and, for the fields in ``metadata``, in the next frames' metadata
    (the frames say what the sensor used). Returns what ``configure`` returned for each."""
    out = []
    for wanted in values:
        got = driver.configure(wanted)
        for field in ("exposure_us", "gain", "focus"):
            asked = getattr(wanted, field)
            if asked is None:
                continue
            assert close_enough(field, asked, getattr(got, field)), \
                f"{driver.name}: {field} {asked} asked, configure() reports {getattr(got, field)}"
        last = check_stream(driver, max(frames, 2)).last
        for field in metadata:
            asked = getattr(wanted, field)
            if asked is None:
                continue
            seen = last.metadata.get(field)
            assert close_enough(field, asked, seen), \
                f"{driver.name}: {field} {asked} asked, frame {last.sequence} reports {seen}"
        out.append(got)
    return out


def wait_lost(driver: Driver, within_s: float) -> DeviceLost:
    """Grab until the driver reports the device lost; fails if it still delivers after ``within_s``."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            driver.grab(min(1.0, max(deadline - time.monotonic(), 0.01)))
        except DeviceLost as exc:
            return exc
        except CaptureTimeout:
            continue
    raise AssertionError(f"{driver.name}: still delivering frames {within_s:g} s after it was unplugged "
                         "(was it unplugged?)")


def check_camera_replug(driver: Driver, unplug: Callable[[], None], replug: Callable[[], None], *,
                        lost_within_s: float = 10.0, attempts: int = 10, backoff_s: float = 0.5) -> StreamReport:
    """Unplug an open, streaming camera, see the driver report it lost, plug it back, and check that
    ``reconnect()`` (what capture calls on a loss) brings it back streaming with its settings."""
    settings = driver.settings
    check_stream(driver, 3)
    unplug()
    exc = wait_lost(driver, lost_within_s)
    assert str(exc).startswith(driver.name), f"{driver.name}: the loss message does not name the camera: {exc}"
    replug()
    driver.reconnect(attempts=attempts, backoff_s=backoff_s)
    assert driver.settings == settings, f"{driver.name}: settings after reconnecting {driver.settings}, " \
        f"before {settings}"
    report = check_stream(driver, 5)
    for field in ("exposure_us", "gain"):
        asked = getattr(settings, field)
        if asked is not None and field in report.last.metadata:
            assert close_enough(field, asked, report.last.metadata[field]), \
                f"{driver.name}: {field} {asked} was not re-applied after reconnecting: frames report " \
                f"{report.last.metadata[field]}"
    return report


# ---- trigger controller ----------------------------------------------------------------------------
def check_controller(trig) -> TriggerStatus:
    """An open :class:`SerialTrigger`: it speaks a protocol this panocal speaks, answers a PING
    within its timeout, and its STATUS is sane."""
    from panocal.capture.trigger import SUPPORTED_PROTOCOLS

    assert trig.firmware_version(), f"{trig.name}: empty firmware string"
    assert trig.protocol in SUPPORTED_PROTOCOLS, f"{trig.name}: protocol {trig.protocol}"
    rtt = trig.ping()
    assert rtt < trig.timeout_s, f"{trig.name}: PING took {rtt:.3f} s"
    st = trig.status()
    assert st.pulses >= 0 and st.period_s >= 0, f"{trig.name}: STATUS {st}"
    return st


def _count(before: int, after: int) -> int:
    return (after - before) % U32  # the pulse counter is 32 bits and wraps


def check_fire_count(trig, n: int = 20) -> list[int]:
    """Fire ``n`` pulses: their numbers follow each other, the controller's clock advances, and its
    STATUS counter went up by exactly ``n``."""
    before = trig.status().pulses
    numbers, device_us, host_ns = [], [], []
    for _ in range(n):
        numbers.append(trig.fire())
        device_us.append(trig.last_pulse.device_us)
        host_ns.append(trig.last_fire_ns)
    after = trig.status().pulses
    expected = [(before + 1 + i) % U32 for i in range(n)]
    assert numbers == expected, f"{trig.name}: pulse numbers {numbers}, expected {expected}"
    assert np.all(np.diff(device_us) > 0), f"{trig.name}: the controller clock does not advance: {device_us}"
    assert np.all(np.diff(host_ns) > 0), f"{trig.name}: host fire times do not advance"
    assert _count(before, after) == n, f"{trig.name}: fired {n}, the counter went from {before} to {after}"
    return numbers


def check_free_running(trig, period_s: float = 0.02, duration_s: float = 1.0) -> int:
    """Arm at ``period_s`` for ``duration_s`` and count the pulses: within 2 (or 5 %) of
    duration / period. Leaves the controller disarmed with no period."""
    trig.disarm()
    trig.set_period(period_s)
    before = trig.status().pulses
    t0 = time.perf_counter()
    trig.arm()
    time.sleep(duration_s)
    trig.disarm()
    elapsed = time.perf_counter() - t0
    st = trig.status()
    n = _count(before, st.pulses)
    expected = elapsed / period_s
    assert not st.armed, f"{trig.name}: still armed after DISARM"
    assert abs(n - expected) <= max(2.0, 0.05 * expected), \
        f"{trig.name}: {n} pulses in {elapsed:.3f} s at a {period_s * 1e3:g} ms period, expected {expected:.1f}"
    trig.set_period(0)
    return n


def check_pulses_against_frames(drivers: Mapping[str, Driver], trig: TriggerController, n: int = 20,
                                rate_hz: float = 10.0, max_skew_ns: int = 20_000_000) -> list:
    """Hardware-triggered capture as ``panocal capture --trigger PORT`` does it (RigCapture): ``n``
    pulses give ``n`` complete sets, each camera's frame in set k came from pulse k (after its fire
    time, before the next), no frame is unmatched, and the controller counted ``n`` pulses."""
    from panocal.capture.rig import RigCapture

    with RigCapture(drivers, trigger=trig, max_skew_ns=max_skew_ns, grab_timeout_s=1.0, rate_hz=rate_hz) as rig:
        before = trig.status().pulses
        sets = list(rig.sets(n=n))
        after = trig.status().pulses
        stats = rig.stats
    assert len(sets) == n, f"{len(sets)} sets for {n} pulses (stopped: {rig.stop_reason})"
    assert _count(before, after) == n, f"the controller counted {_count(before, after)} pulses for {n} sets"
    missing = {c: [s.index for s in sets if c in s.missing] for c in drivers}
    missing = {c: v for c, v in missing.items() if v}
    assert not missing, "no frame for some pulses: " + "; ".join(f"{c}: sets {v}" for c, v in missing.items())
    triggers = [s.trigger for s in sets]
    assert triggers == [(before + 1 + i) % U32 for i in range(n)], f"pulse numbers of the sets: {triggers}"
    for c in drivers:
        seq = [s.frames[c].sequence for s in sets]
        assert all(b > a for a, b in zip(seq, seq[1:])), f"{c}: one frame served two pulses: sequences {seq}"
        for s, nxt in zip(sets, sets[1:] + [None]):
            t = s.frames[c].timestamp_ns
            assert t >= s.timestamp_ns - max_skew_ns, f"{c}: set {s.index}'s frame is from before its pulse"
            assert nxt is None or t < nxt.timestamp_ns, f"{c}: set {s.index}'s frame is from the next pulse"
        st = stats.cameras[c]
        assert st.unmatched == 0, f"{c}: {st.unmatched} frames matched no pulse"
        assert n <= st.frames <= n + 1, f"{c}: {st.frames} frames for {n} pulses"  # + one exposed before the switch
    return sets


def check_trigger_replug(trig, unplug: Callable[[], None], replug: Callable[[], None],
                         period_s: float = 0.05) -> None:
    """Unplug the controller: the next command fails with TriggerLost naming the port; plug it back:
    the next command reconnects, the period set before is restored, and pulses count again."""
    from panocal.capture.trigger import TriggerLost

    trig.disarm()
    trig.set_period(period_s)
    reconnects = trig.reconnects
    unplug()
    try:
        trig.fire()
    except TriggerLost as exc:
        assert str(exc).startswith(trig.name), f"the loss message does not name the controller: {exc}"
    else:
        raise AssertionError(f"{trig.name}: still answers after it was unplugged (was it unplugged?)")
    replug()
    check_fire_count(trig, 5)   # reconnects on the first command
    assert trig.reconnects == reconnects + 1, f"{trig.name}: {trig.reconnects - reconnects} reconnections"
    st = trig.status()
    assert abs(st.period_s - period_s) < 1e-6 and not st.armed, \
        f"{trig.name}: after reconnecting period {st.period_s} s armed {st.armed}, expected {period_s} s disarmed"
    trig.set_period(0)
