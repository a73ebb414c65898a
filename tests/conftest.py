import os

import numpy as np
import pytest

from panocal.testing import FIXTURES, SHARED  # noqa: F401  (the test data)


# Plain progress lines (printed when stderr is not a terminal) come every $PANOCAL_PROGRESS_S
# seconds: here once an hour, so that a command slowed down by a loaded machine does not add
# progress lines to the output a test reads (one-line errors). Tests of the progress lines set
# their own interval.
os.environ.setdefault("PANOCAL_PROGRESS_S", "3600")
# A terminal's width ($COLUMNS, which pytest-xdist's workers and many shells export) would make the
# commands the tests run wrap their piped output at that width; the tests read it as a user's pipe
# or log file gets it (no width asked for). Tests of a width set their own.
os.environ.pop("COLUMNS", None)
os.environ.pop("LINES", None)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def pytest_addoption(parser):
    parser.addoption("--hardware", action="store_true", help="run tests that need real devices")
    parser.addoption("--run-slow", action="store_true", help="run slow tests even when CI is set")
    # which devices the hardware tests (tests/hardware) open; without them they look for attached ones
    hw = parser.getgroup("hardware", "device checks (tests/hardware, with --hardware)")
    hw.addoption("--oak-id", action="append", default=[], metavar="ID",
                 help="OAK device id or USB/IP name to check (repeatable; default: every OAK depthai lists)")
    hw.addoption("--uvc-index", action="append", default=[], metavar="N|PATH",
                 help="UVC camera index or /dev/video path to check (repeatable; default: every uvcvideo camera)")
    hw.addoption("--raw-folder", metavar="DIR", help="folder a tethered RAW camera writes into")
    hw.addoption("--raw-pattern", default="*", metavar="GLOB", help="RAW file names in --raw-folder (default: *)")
    hw.addoption("--trigger-port", metavar="PORT", help="serial port of the trigger controller")
    hw.addoption("--trigger-oak", action="append", default=[], metavar="ID",
                 help="OAK wired to the trigger controller ('all': every OAK found); for the pulse count")
    hw.addoption("--prompt-timeout", type=float, default=60.0, metavar="S",
                 help="how long an unplug/replug or shutter prompt waits, s (default: 60)")


def pytest_collection_modifyitems(config, items):
    skip_hw = pytest.mark.skip(reason="needs real hardware (run with --hardware)")
    skip_slow = pytest.mark.skip(reason="slow; skipped in CI (a faster test covers the same code; --run-slow runs it)")
    in_ci = bool(os.environ.get("CI")) and not config.getoption("--run-slow")
    for item in items:
        # the marker, not the keyword: every test in tests/hardware has the folder's name as a keyword
        if item.get_closest_marker("hardware") is not None and not config.getoption("--hardware"):
            item.add_marker(skip_hw)
        if "slow" in item.keywords and in_ci:
            item.add_marker(skip_slow)


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (the default, pyproject's addopts) runs the tests in one worker process per core
    (pytest-xdist), except a run of the hardware tests (``--hardware`` or ``-m hardware``): their
    prompts ask the person at the rig on this terminal, which a worker process does not have."""
    if config.getoption("--hardware") or "hardware" in (config.getoption("markexpr") or ""):
        return 0
    return None


# ---- the fake OAK's fixtures, for tests/capture/test_capture_oak*.py (the fake: tests/capture/oak_fakes.py).
# Here, not in a tests/capture/conftest.py: two conftest.py files clash under --doctest-modules.
@pytest.fixture
def bus(monkeypatch):
    """The fake USB bus with two OAKs, ID_A and ID_B, seen by depthai's device discovery."""
    dai = pytest.importorskip("depthai")
    from tests.capture.oak_fakes import ID_A, ID_B, FakeBus, FakeDevice  # beside its users

    b = FakeBus([FakeDevice(ID_A, "1.1"), FakeDevice(ID_B, "1.2")])
    monkeypatch.setattr(dai.Device, "getAllConnectedDevices", staticmethod(b.list))
    yield b
    for dev in b.devices.values():
        assert not dev.errors, dev.errors


@pytest.fixture
def make(bus):
    """``make(device_id=ID_A, **options)``: an OAKDriver on the fake bus, closed after the test."""
    from tests.capture.oak_fakes import ID_A, FakeSource

    from panocal.capture.oak import OAKDriver

    drivers = []

    def _make(device_id=ID_A, **kw):
        kw.setdefault("settle_timeout_s", 1.0)
        d = OAKDriver(device_id, source=FakeSource(bus), **kw)
        drivers.append(d)
        return d

    yield _make
    for d in drivers:
        d.close()
