"""The hardware tests skip, each with its reason, where there is no device (as on CI and here).

They run in a subprocess, as a crew runs them (``pytest --hardware tests/hardware -rs``): once
without ``--hardware`` and once with it. Every hardware test must be skipped (none may pass,
fail or error: a test that errors on a machine without devices would also hide a real failure
on one with devices), and the summary must give each device kind's reason.
"""

import os
import subprocess
import time
import sys
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import pytest

from tests.hardware import hw_checks

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
#: the hardware test files, and how many hardware tests each has at least (one per device with none found)
FILES = {"test_hw_oak.py": 4, "test_hw_uvc.py": 5, "test_hw_raw.py": 2, "test_hw_trigger.py": 5}
REASONS = {
    "test_hw_oak.py": hw_checks.NO_OAK,
    "test_hw_uvc.py": hw_checks.NO_UVC,
    "test_hw_raw.py": hw_checks.NO_RAW,
    "test_hw_trigger.py": hw_checks.NO_TRIGGER,
}


def run_hardware_tests(tmp_path, *options, paths=(HERE,)):
    """``pytest -m hardware tests/hardware -rs OPTIONS`` in a subprocess (stdin not a tty);
    returns (the run, {test id: (outcome, message)})."""
    xml = tmp_path / "junit.xml"
    cmd = [sys.executable, "-m", "pytest", "-m", "hardware", *map(str, paths), "-rs", "-p", "no:cacheprovider",
           f"--junitxml={xml}", *options]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL,
                         env=os.environ | {"COLUMNS": "1000"})
    assert xml.is_file(), res.stdout + res.stderr
    results = {}
    for case in ET.parse(xml).getroot().iter("testcase"):
        test_id = f"{case.get('file') or case.get('classname')}::{case.get('name')}"
        outcome, message = "passed", ""
        for child in case:
            if child.tag in ("skipped", "failure", "error"):
                outcome, message = child.tag, child.get("message", "")
        results[test_id] = (outcome, message)
    return res, results


def check_every_test_skipped(res, results, reasons):
    assert "internal error" not in res.stdout + res.stderr and "Traceback" not in res.stderr, res.stdout + res.stderr
    outcomes = Counter(outcome for outcome, _ in results.values())
    assert outcomes.keys() == {"skipped"}, (outcomes, res.stdout[-3000:])
    per_file = Counter(next(f for f in FILES if f.removesuffix(".py") in test_id) for test_id in results)
    for f, n in FILES.items():
        assert per_file[f] >= n, (f, per_file, sorted(results))
    for test_id, (_, message) in results.items():
        f = next(f for f in FILES if f.removesuffix(".py") in test_id)
        assert any(r in message for r in reasons(f)), (test_id, message)
    # the -rs summary names the reasons (what the crew reads)
    for f in FILES:
        assert any(r in res.stdout for r in reasons(f)), (f, res.stdout[-3000:])
    assert res.returncode == 0, res.stdout[-3000:]


def test_without_hardware_every_device_test_skips_and_says_how_to_run_it(tmp_path):
    res, results = run_hardware_tests(tmp_path)
    check_every_test_skipped(res, results, lambda f: ["needs real hardware (run with --hardware)"])


def test_with_hardware_but_no_device_every_test_skips_with_its_reason(tmp_path):
    found = hw_checks.attached_devices()
    if found:
        pytest.skip(f"devices are attached ({', '.join(found)}): this check needs a machine without them")
    res, results = run_hardware_tests(tmp_path, "--hardware")
    check_every_test_skipped(res, results, lambda f: [REASONS[f], hw_checks.NO_TRIGGER_CAMERAS]
                             if f == "test_hw_trigger.py" else [REASONS[f]])
    # each reason exactly as the crew will read it
    for reason in (hw_checks.NO_OAK, hw_checks.NO_UVC, hw_checks.NO_RAW, hw_checks.NO_TRIGGER):
        assert reason in res.stdout, (reason, res.stdout[-3000:])


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="the fake trigger controller needs a pty (POSIX)")
def test_with_a_trigger_port_and_a_raw_folder_the_tests_run_and_the_prompts_skip(tmp_path):
    """The hardware trigger tests, as a crew runs them, against the fake controller (served on a pty
    from this process); the prompted tests skip since stdin is not a tty, the RAW decode test says
    there is no picture yet."""
    from panocal.capture.fake_trigger import FakeTriggerController

    tether = tmp_path / "tether"
    tether.mkdir()
    with FakeTriggerController() as fake:
        res, results = run_hardware_tests(tmp_path, "--hardware", "--trigger-port", fake.port,
                                          "--raw-folder", str(tether), "--prompt-timeout", "5",
                                          paths=(HERE / "test_hw_trigger.py", HERE / "test_hw_raw.py"))
        fired = fake.received["FIRE"]
    outcomes = {test_id.rsplit("::", 1)[1].split("[")[0]: r for test_id, r in results.items()}
    assert len(outcomes) == len(results) == FILES["test_hw_trigger.py"] + FILES["test_hw_raw.py"], sorted(results)
    passed = {"test_trigger_handshake_version_and_status", "test_trigger_fired_pulses_are_counted",
              "test_trigger_free_running_period"}
    assert {k for k, (o, _) in outcomes.items() if o == "passed"} == passed, (outcomes, res.stdout[-3000:])
    assert outcomes["test_trigger_pulses_against_oak_frames"] == ("skipped", hw_checks.NO_TRIGGER_CAMERAS)
    assert outcomes["test_trigger_unplug_and_replug"] == ("skipped", hw_checks.NO_TTY)
    assert outcomes["test_raw_watch_takes_a_new_shot"] == ("skipped", hw_checks.NO_TTY)
    assert outcomes["test_raw_files_in_the_folder_decode"][1].startswith("no RAW file matching * in ")
    assert fired == 50                             # the fire-count test's pulses reached the controller
    assert res.returncode == 0, res.stdout[-3000:]


def _read_until(fd, text: bytes, seen: bytearray, timeout_s: float = 30.0) -> None:
    """Read the child's terminal output into ``seen`` until it contains ``text``."""
    import select

    deadline = time.monotonic() + timeout_s
    while text not in seen:
        left = deadline - time.monotonic()
        assert left > 0, (text, bytes(seen[-3000:]))
        ready, _, _ = select.select([fd], [], [], left)
        if ready:
            try:
                chunk = os.read(fd, 4096)
            except OSError:          # the child closed its terminal
                chunk = b""
            assert chunk, (text, bytes(seen[-3000:]))
            seen += chunk


def _read_to_end(fd, seen: bytearray, timeout_s: float = 60.0) -> None:
    """Read the child's terminal output into ``seen`` until it closes its terminal (exits)."""
    import select

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], max(deadline - time.monotonic(), 0))
        if not ready:
            continue
        try:
            chunk = os.read(fd, 4096)
        except OSError:              # EIO: no process has the terminal open any more
            return
        if not chunk:
            return
        seen += chunk
    raise AssertionError(("the child did not exit", bytes(seen[-3000:])))


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="the fake trigger controller needs a pty (POSIX)")
def test_at_a_terminal_the_replug_test_prompts_and_passes_against_the_fake(tmp_path):
    """The prompted unplug/replug test with its stdin and stdout on a terminal (a pty): the person
    (here: this test) reads each prompt, pulls or plugs the fake's cable and presses Enter."""
    from panocal.capture.fake_trigger import FakeTriggerController

    xml = tmp_path / "junit.xml"
    master, slave = os.openpty()
    seen = bytearray()
    with FakeTriggerController() as fake:
        proc = subprocess.Popen(
            [sys.executable, "-m", "pytest", "-m", "hardware", "--hardware", "-p", "no:cacheprovider",
             f"{HERE / 'test_hw_trigger.py'}::test_trigger_unplug_and_replug", "--trigger-port", fake.port,
             "--prompt-timeout", "30", f"--junitxml={xml}"],
            cwd=ROOT, stdin=slave, stdout=slave, stderr=slave, env=os.environ | {"COLUMNS": "200"})
        os.close(slave)
        try:
            _read_until(master, b"Unplug the trigger controller at " + fake.port.encode(), seen)
            fake.unplug()
            os.write(master, b"\n")
            _read_until(master, b"Plug the trigger controller back in", seen)
            fake.replug()
            os.write(master, b"\n")
            _read_to_end(master, seen)
            assert proc.wait(timeout=60) == 0, bytes(seen[-3000:])
            assert b"1 passed" in seen, bytes(seen[-3000:])
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            os.close(master)
        assert fake.received["VERSION"] >= 2            # the handshake, and again after the replug
    case = next(ET.parse(xml).getroot().iter("testcase"))
    assert not list(case), bytes(seen[-3000:])          # passed: no skipped/failure/error element
