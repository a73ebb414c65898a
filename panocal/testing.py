"""Where the tests and benchmarks find their data.

:data:`SHARED`: the shared third-party data (never copied into the repo): ``$PANOCAL_SHARED`` if
set, else the ``shared`` folder beside the checkout. :data:`FIXTURES`: the repository's own small
test files (``fixtures/``).
"""

import os
import subprocess
import sys
from pathlib import Path

SHARED = Path(os.environ.get("PANOCAL_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"

#: the installed ``panocal`` console script, beside the running interpreter (tests run it as a
#: user does: a subprocess, from a fresh working directory)
PANOCAL = str(Path(sys.executable).parent / "panocal")


def run_panocal(cwd, *args, timeout: float = 120, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``panocal ARGS...`` in ``cwd`` and capture its output (text), with a wide terminal so
    that printed paths are not wrapped; ``env`` adds to the environment."""
    return subprocess.run([PANOCAL, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=timeout,
                          env=os.environ | {"COLUMNS": "1000", "NO_COLOR": "1"} | (env or {}))


def assert_one_line(res: subprocess.CompletedProcess, *expected: str) -> str:
    """The command failed (exit 1) with one line on stderr that starts ``panocal:``, is no internal
    error and no traceback, and contains each of ``expected``; returns the line."""
    assert res.returncode == 1, (res.returncode, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    line = lines[0]
    assert line.startswith("panocal: ") and "internal error" not in line and "Traceback" not in res.stderr, line
    for e in expected:
        assert e in line, line
    return line


#: a rig layout of two cameras side by side, 0.5 m apart (the wizard's and the pages' tests)
PAIR_LAYOUT = """format = "panocal.rig-layout"
version = 1
name = "pair"
description = "two cameras side by side, 0.5 m apart"
[dimensions]
tx = 0.25
[tolerances]
tilt_deg = 0.5
offset_mm = 5.0
max_derotation_deg = 2.0
[[cameras]]
name = "a"
position = ["tx", 0.0, 0.0]
[[cameras]]
name = "b"
position = ["-tx", 0.0, 0.0]
"""
