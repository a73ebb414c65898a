"""Device discovery and the terminal prompt for the hardware tests.

Run them before a trip, with the devices attached (the options are in ``tests/conftest.py``)::

    pytest --hardware tests/hardware -rs
    pytest --hardware tests/hardware -rs --raw-folder ~/tether --trigger-port /dev/ttyACM0 --trigger-oak all

Without ``--hardware`` every hardware test is skipped. With it, each test is run once per device
found (``oak_id``: every OAK depthai lists, or the ``--oak-id`` ones; ``uvc_device``: every
uvcvideo camera, or the ``--uvc-index`` ones) and skipped with its reason when there is none.
``prompt`` asks the person at the terminal to unplug, replug or press the shutter; it skips the
test when stdin is not a terminal, and when nobody answers within ``--prompt-timeout`` seconds.
"""

from __future__ import annotations

import os
import select
import sys
from contextlib import contextmanager
from pathlib import Path

import pytest

from tests.hardware import hw_checks


def _found(config, key: str, find) -> list[str]:
    """Devices found once per run (depthai's search takes a moment)."""
    cache = config.__dict__.setdefault("_panocal_hw_found", {})
    if key not in cache:
        cache[key] = list(find())
    return cache[key]


def pytest_generate_tests(metafunc):
    """One test per device: ``oak_id`` over the OAKs, ``uvc_device`` over the UVC cameras (a single
    ``None`` when there is none, or without ``--hardware``, which the fixtures turn into a skip)."""
    config = metafunc.config
    hardware = config.getoption("--hardware")
    if "oak_id" in metafunc.fixturenames:
        ids = config.getoption("--oak-id") or (_found(config, "oak", hw_checks.find_oaks) if hardware else [])
        metafunc.parametrize("oak_id", ids or [None], indirect=True, ids=[str(i) for i in ids] or ["none"])
    if "uvc_device" in metafunc.fixturenames:
        devs = config.getoption("--uvc-index") or (_found(config, "uvc", hw_checks.find_uvc_cameras)
                                                   if hardware else [])
        metafunc.parametrize("uvc_device", devs or [None], indirect=True, ids=[str(d) for d in devs] or ["none"])


@pytest.fixture
def oak_id(request) -> str:
    """An OAK's device id (or the name given with --oak-id)."""
    if request.param is None:
        pytest.skip(hw_checks.NO_OAK)
    return request.param


@pytest.fixture
def uvc_device(request) -> int | str:
    """A UVC camera: its index (--uvc-index N) or its /dev/video path."""
    if request.param is None:
        pytest.skip(hw_checks.NO_UVC)
    value = request.param
    return int(value) if str(value).isdigit() else value


@pytest.fixture
def raw_folder(request) -> Path:
    """The folder a tethered RAW camera writes into (--raw-folder)."""
    folder = request.config.getoption("--raw-folder")
    if not folder:
        pytest.skip(hw_checks.NO_RAW)
    path = Path(folder).expanduser()
    if not path.is_dir():
        pytest.fail(f"--raw-folder {folder}: not a folder", pytrace=False)
    return path


@pytest.fixture
def raw_pattern(request) -> str:
    return request.config.getoption("--raw-pattern")


@pytest.fixture
def trigger_port(request) -> str:
    """The trigger controller's serial port (--trigger-port)."""
    port = request.config.getoption("--trigger-port")
    if not port:
        pytest.skip(hw_checks.NO_TRIGGER)
    return port


@pytest.fixture
def trigger_oaks(request) -> list[str]:
    """The OAKs wired to the trigger controller (--trigger-oak ID..., or 'all')."""
    wanted = request.config.getoption("--trigger-oak")
    if wanted == ["all"]:
        wanted = _found(request.config, "oak", hw_checks.find_oaks)
        if not wanted:
            pytest.skip(hw_checks.NO_OAK)
    if not wanted:
        pytest.skip(hw_checks.NO_TRIGGER_CAMERAS)
    return wanted


class Prompt:
    """Asks the person at the terminal, with pytest's output capture suspended meanwhile.

    Attributes
    ----------
    timeout_s : how long :meth:`ask` waits for Enter, s.
    """

    def __init__(self, config, timeout_s: float):
        self._capman = config.pluginmanager.getplugin("capturemanager")
        self.timeout_s = float(timeout_s)

    @contextmanager
    def terminal(self):
        """The real stdin and stdout, with pytest's capture (also of stdin) suspended."""
        if self._capman is not None:
            self._capman.suspend(in_=True)
        try:
            yield
        finally:
            if self._capman is not None:
                self._capman.resume()

    def is_tty(self) -> bool:
        with self.terminal():
            try:
                return sys.stdin is not None and sys.stdin.isatty()
            except (ValueError, OSError):
                return False

    def say(self, message: str) -> None:
        """Show a line on the terminal, without waiting."""
        with self.terminal():
            sys.stdout.write(f"\n>>> {message}\n")
            sys.stdout.flush()

    def ask(self, message: str) -> None:
        """Show ``message`` and wait for Enter; skips the test if nobody answers within the timeout."""
        with self.terminal():
            sys.stdout.write(f"\n>>> {message}, then press Enter (waiting {self.timeout_s:g} s) ")
            sys.stdout.flush()
            ready, _, _ = select.select([sys.stdin], [], [], self.timeout_s)
            if not ready:
                sys.stdout.write("\n")
                pytest.skip(f"nobody answered the prompt within {self.timeout_s:g} s (--prompt-timeout)")
            sys.stdin.readline()


@pytest.fixture
def prompt(request) -> Prompt:
    """The terminal prompt; skips the test when nobody can answer it (stdin not a tty, or not POSIX)."""
    p = Prompt(request.config, request.config.getoption("--prompt-timeout"))
    if os.name != "posix" or not p.is_tty():
        pytest.skip(hw_checks.NO_TTY)
    return p
