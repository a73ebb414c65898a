"""Synchronised rig capture over synthetic cameras: grouping, drops, losses, hardware triggering."""

from __future__ import annotations

import os

import numpy as np
import pytest

from panocal.capture.base import CameraSettings, CaptureError, DeviceLost, DeviceNotFound, SettingError
from panocal.capture.rig import RigCapture
from panocal.capture.synthetic import Faults, SyntheticDriver, SyntheticTrigger

MS = 1_000_000


def cams(names="abcd", fps=100.0, faults=None, shape=(8, 8)):
    faults = faults or {}
    out = {}
    for i, n in enumerate(names):
        img = np.full(shape, 10 * (i + 1), np.uint8)
        out[n] = SyntheticDriver(n, lambda s, img=img: img, fps=fps, faults=faults.get(n), seed=i)
    return out


def test_synthetic_driver_frames_settings_and_faults():
    d = SyntheticDriver("a", lambda s: np.full((4, 6), 100, np.uint8), fps=500,
                        faults=Faults(drop=frozenset({2}), unplug_at=5, comes_back_after=1))
    with pytest.raises(CaptureError, match="^a: the device is not open"):
        d.grab()
    with d:
        f0, f1, f3 = d.grab(), d.grab(), d.grab()
        assert (f0.sequence, f1.sequence, f3.sequence) == (0, 1, 3)  # frame 2 dropped: a gap
        assert f0.camera == "a" and f0.shape == (4, 6) and f1.timestamp_ns - f0.timestamp_ns >= 1.9e6 - 0.5e6
        assert not f0.image.flags.writeable
        d.configure(CameraSettings(exposure_us=20_000))            # twice the light
        assert int(d.grab().image[0, 0]) == 200 and d.settings.exposure_us == 20_000
        with pytest.raises(SettingError, match="^a: exposure"):
            d.configure(CameraSettings(exposure_us=0))
        with pytest.raises(SettingError, match="^a: resolution 10x10 not supported; this camera has 6x4"):
            d.configure(CameraSettings(resolution=(10, 10)))
        with pytest.raises(DeviceLost, match="^a: synthetic device"):
            d.grab()
        d.reconnect(attempts=3, backoff_s=0.001)                   # back on the second attempt
        f = d.grab()
        assert int(f.image[0, 0]) == 200                          # settings re-applied
        assert f.metadata["exposure_us"] == 20_000


def test_software_grouped_sets_are_complete_and_tight():
    with RigCapture(cams(fps=100), max_skew_ns=4 * MS) as rig:
        sets = list(rig.sets(n=8))
    assert [s.index for s in sets] == list(range(8))
    assert all(s.complete and s.skew_ns <= 4 * MS for s in sets)
    assert all(s.frames["c"].image[0, 0] == 30 for s in sets)
    ts = [s.timestamp_ns for s in sets]
    assert all(b > a for a, b in zip(ts, ts[1:]))
    assert rig.stop_reason == "complete" and rig.stats.sets == 8


def test_a_late_camera_is_grouped_within_the_threshold_or_not_at_all():
    late = {"b": Faults(latency_ns=2 * MS)}
    with RigCapture(cams("ab", fps=50, faults=late), max_skew_ns=5 * MS) as rig:
        s = next(rig.sets(n=1))
    assert s.complete and 1.5 * MS <= s.skew_ns <= 5 * MS
    # 15 ms late at 50 fps (20 ms frames): never within 5 ms of a's frames -> incomplete sets
    late = {"b": Faults(latency_ns=10 * MS)}
    with RigCapture(cams("ab", fps=50, faults=late), max_skew_ns=3 * MS, grab_timeout_s=0.3) as rig:
        sets = list(rig.sets(n=2))
    assert all(not s.complete for s in sets)
    assert rig.stats.cameras["a"].unmatched + rig.stats.cameras["b"].unmatched > 0


def test_dropped_frames_are_found_from_sequence_gaps():
    with RigCapture(cams("ab", fps=100, faults={"b": Faults(drop=frozenset({3, 4}))}), max_skew_ns=4 * MS) as rig:
        sets = list(rig.sets(n=8))
    assert sum(s.dropped.get("b", 0) for s in sets) == 2
    assert not any(s.dropped.get("a") for s in sets)
    assert rig.stats.cameras["b"].dropped == 2


def test_a_camera_unplugged_and_back_leaves_marked_incomplete_sets():
    events = []
    f = {"c": Faults(unplug_at=4, comes_back_after=2)}
    drivers = cams(fps=100, faults=f)
    for d in drivers.values():
        d.reconnect = lambda attempts=5, backoff_s=0.5, _r=d.reconnect, **kw: _r(attempts, 0.05)
    # triggered, so that a loaded machine cannot make another camera miss a frame (free-running
    # cameras do not wait for a late reader): c's loss is the only reason for an incomplete set
    with RigCapture(drivers, trigger=SyntheticTrigger(drivers), rate_hz=100, max_skew_ns=4 * MS,
                    grab_timeout_s=0.2, on_event=events.append) as rig:
        sets = list(rig.sets(n=60))                                # 0.6 s; c is back after 0.15 s
    missing = [s.index for s in sets if "c" in s.missing]
    assert missing, "the sets while c was away must be marked"
    assert missing[0] == 4 and sets[3].complete                    # c's frames before the loss are used
    assert all(s.missing == ("c",) for s in sets if not s.complete)
    assert sets[-1].complete                                       # c came back
    assert rig.stats.cameras["c"].reconnects == 1 and rig.stop_reason == "complete"
    assert any("c: lost" in e for e in events) and any("c: back" in e for e in events)


def test_a_camera_that_never_comes_back_ends_the_capture_cleanly():
    f = {"b": Faults(unplug_at=3, comes_back_after=None)}
    drivers = cams("ab", fps=100, faults=f)
    drivers["b"].reconnect = lambda attempts=5, backoff_s=0.5, _r=drivers["b"].reconnect, **kw: _r(2, 0.01)
    with RigCapture(drivers, max_skew_ns=4 * MS, grab_timeout_s=0.2) as rig:
        sets = list(rig.sets(n=1000))
    assert rig.stop_reason == "device-lost"
    assert rig.stats.cameras["b"].gone and "did not come back after 2" in rig.stats.cameras["b"].last_error
    assert 3 <= len(sets) < 1000
    assert all(s.frames["a"].image[0, 0] == 10 for s in sets)     # what was captured is intact
    assert sum(s.complete for s in sets) >= 3


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal")
def test_hardware_triggered_sets_through_the_serial_controller():
    from panocal.capture.fake_trigger import FakeTriggerController
    from panocal.capture.trigger import SerialTrigger

    drivers = cams(fps=1000, faults={"b": Faults(latency_ns=MS // 2)})
    with FakeTriggerController() as fake:
        for d in drivers.values():  # the cameras' trigger inputs are wired to the controller
            fake.on_pulse(d.pulse)
        with RigCapture(drivers, trigger=SerialTrigger(fake.port), max_skew_ns=5 * MS) as rig:
            assert all(d.trigger_mode == "external" for d in drivers.values())
            sets = list(rig.sets(n=6))
        assert fake.received["FIRE"] == 6
    assert [s.trigger for s in sets] == [1, 2, 3, 4, 5, 6]
    assert all(s.complete for s in sets)
    assert all(MS // 2 - 1000 <= s.skew_ns <= MS for s in sets)    # b's latency is the spread
    # every camera's frame belongs to its pulse: one frame per pulse, sequences in step
    assert [s.frames["a"].sequence for s in sets] == [s.frames["d"].sequence for s in sets] == list(range(6))


def test_opening_fails_cleanly_when_a_camera_is_missing():
    drivers = cams("ab")
    drivers["b"].faults = Faults(comes_back_after=None)
    drivers["b"].faults._unplugged = True
    with pytest.raises(DeviceNotFound, match="^b: "):
        RigCapture(drivers).start()
    assert not drivers["a"].is_open


def test_finite_sources_end_the_take_after_their_last_frames():
    from panocal.capture.raw import RawDriver
    from panocal.testing import FIXTURES

    dng = FIXTURES / "raw" / "flat_patches.dng"
    drivers = {n: RawDriver([dng] * 3, name=n) for n in "ab"}       # three stills per camera
    with RigCapture(drivers, max_skew_ns=10**12) as rig:             # stills: grouped in file order
        sets = list(rig.sets(n=100))
    assert len(sets) == 3 and all(s.complete for s in sets)
    assert rig.stop_reason == "end-of-stream"
    assert sets[0].frames["a"].image.dtype == np.uint16
