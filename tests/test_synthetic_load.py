"""A triggered synthetic rig gives complete sets whatever the machine's load, and a failing demo says why.

A trigger pulse is a logical event: each synthetic camera answers it with exactly one frame, rendered
on demand, and :class:`~panocal.capture.rig.RigCapture` waits for a frame its camera still owes
(``owes_frame``) past ``grab_timeout_s``. Here the renderer is slowed far beyond the grab timeout,
and the machine is loaded with busy processes, and every set must still be complete.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from panocal.capture.rig import RigCapture
from panocal.capture.synthetic import Faults, SyntheticDriver, SyntheticTrigger, synthetic_rig
from panocal.testing import assert_one_line, run_panocal

MS = 1_000_000


def slow_cams(delay_s: float, names: str = "abcd", every: int = 1) -> dict[str, SyntheticDriver]:
    """Synthetic cameras whose renderer sleeps ``delay_s`` on every ``every``-th frame (camera
    ``a`` even longer), each frame's value its sequence number."""
    def source(name):
        def render(seq: int):
            if seq % every == 0:
                time.sleep(delay_s * (2 if name == "a" else 1))
            return np.full((8, 8), seq % 256, np.uint8)
        return render
    return {n: SyntheticDriver(n, source(n), fps=1000) for n in names}


@pytest.fixture
def busy():
    """Two busy processes competing for the CPU (the machine has two cores), stopped afterwards."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    yield procs
    for p in procs:
        p.kill()
        p.wait()


def test_slow_renderer_gives_complete_triggered_sets():
    drivers = slow_cams(0.3)  # every frame takes 0.3 s (a: 0.6 s), the grab timeout is 0.05 s
    with RigCapture(drivers, trigger=SyntheticTrigger(drivers), max_skew_ns=5 * MS, grab_timeout_s=0.05) as rig:
        sets = list(rig.sets(n=4))
    assert [s.complete for s in sets] == [True] * 4, [s.missing for s in sets]
    assert [s.trigger for s in sets] == [1, 2, 3, 4]
    for s in sets:  # each frame belongs to its set's pulse: one frame per pulse, stamped with its time
        assert {f.sequence for f in s.frames.values()} == {s.trigger - 1}
        assert s.skew_ns == 0 and all(f.timestamp_ns == s.timestamp_ns for f in s.frames.values())
    assert rig.stats.incomplete == 0 and rig.stats.dropped == 0


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal")
def test_slow_renderer_behind_the_fake_serial_trigger_gives_complete_sets():
    """The same through the serial trigger (``panocal capture --driver synthetic --trigger fake``)."""
    from panocal.capture.fake_trigger import FakeTriggerController
    from panocal.capture.trigger import SerialTrigger

    drivers = slow_cams(0.4, "ab", every=2)  # frames 0, 2, ... take longer than the 0.1 s grab timeout
    with FakeTriggerController() as fake:
        for d in drivers.values():
            fake.on_pulse(d.pulse)
        with RigCapture(drivers, trigger=SerialTrigger(fake.port), max_skew_ns=5 * MS, grab_timeout_s=0.1) as rig:
            sets = list(rig.sets(n=4))
    assert all(s.complete for s in sets), [s.missing for s in sets]
    assert [s.frames["a"].sequence for s in sets] == [s.frames["b"].sequence for s in sets] == [0, 1, 2, 3]


def test_dropped_frame_is_still_a_gap_not_a_hang():
    drivers = slow_cams(0.0, "ab")
    drivers["b"].faults = Faults(drop=frozenset({1}))
    t0 = time.monotonic()
    with RigCapture(drivers, trigger=SyntheticTrigger(drivers), max_skew_ns=5 * MS, grab_timeout_s=0.2) as rig:
        sets = list(rig.sets(n=3))
    assert time.monotonic() - t0 < 10  # the dropped pulse's frame is not waited for
    assert [s.missing for s in sets] == [(), ("b",), ()]
    assert sets[2].frames["b"].sequence == 2 and sets[2].dropped == {"b": 1}


def test_triggered_synthetic_rig_under_cpu_load_gives_complete_sets(busy):
    """The demo's cameras (ray-traced room, per-frame noise) on a machine kept busy by two processes."""
    drivers, _ = synthetic_rig("vertical-square", size=128, seed=1, noise=1.5)
    with RigCapture(drivers, trigger=SyntheticTrigger(drivers), max_skew_ns=5 * MS, grab_timeout_s=0.01) as rig:
        sets = list(rig.sets(n=8))
    assert len(sets) == 8 and all(s.complete for s in sets), [s.missing for s in sets]
    assert [s.trigger for s in sets] == list(range(1, 9))


def test_demo_capture_stage_is_complete_with_a_slow_renderer(tmp_path, monkeypatch):
    """The demo's capture step (``capture_session``) with every frame's noise 1.2 s slower than the
    rig's grab timeout of 1 s: every recorded set has all four cameras."""
    import panocal.capture.synthetic as synth
    from panocal.session import SessionReader
    from panocal.demo import capture_session
    from panocal.rigs.layout import load_layout

    real = synth._noisy

    def slow_noisy(img, sigma, key):
        make = real(img, sigma, key)

        def source(seq):
            time.sleep(1.2 if key[1] == 2 else 0.0)  # camera c is slow
            return make(seq)
        return source

    monkeypatch.setattr(synth, "_noisy", slow_noisy)
    layout = load_layout("vertical-square")
    _, stats = capture_session(layout, [], tmp_path / "session", size=96, seed=0, sets=2)
    reader = SessionReader(tmp_path / "session")
    assert len(reader) == 2 and stats.incomplete == 0
    for k in range(len(reader)):
        assert set(reader[k].frames) == set(layout.names)


def test_failing_demo_step_prints_its_reason(tmp_path):
    """One board view per camera cannot calibrate: the demo exits 1 with one line saying so."""
    res = run_panocal(tmp_path, "demo", "--views", "1", "--out", "d", timeout=300)
    assert_one_line(res, "demo: calibration failed for camera", "at least 3 are needed")


def test_failure_reason_names_failed_sets_and_the_rig_check():
    from types import SimpleNamespace as NS

    from panocal.demo import failure_reason

    ok = NS(ok=True, summary=lambda: "rig check passed")
    results = [NS(index=0, status="done", message=""), NS(index=1, status="failed", message="needs two cameras")]
    assert failure_reason(results[:1], ok) is None
    line = failure_reason(results, NS(ok=False, summary=lambda: "rig check FAILED for x: c tilted"))
    assert "1 of 2 sets failed" in line and "set 1: needs two cameras" in line and "c tilted" in line
    assert "\n" not in line


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-v"]))
