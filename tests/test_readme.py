"""The README's commands run as written: the installed ``panocal`` console script, from a fresh working
directory, with the README's own arguments and defaults.

The commands are read from README.md itself (its command table and its ``bash`` blocks), so a command
added there without a way to run it here fails :func:`test_every_readme_command_is_run_here`. The
README's placeholders (``LAYOUT``, ``CALIB...``, ``SESSION``...) are filled with *relative* paths to
what ``panocal demo`` wrote with its default (relative) output folder, ``panocal-demo``: the demo runs
once for the module (about a minute) and every other command reuses its calibrations, boards and
session.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from panocal.testing import PANOCAL, run_panocal

README = Path(__file__).resolve().parents[1] / "README.md"
DEMO = "panocal-demo"             # the demo's default output folder, relative to the working directory
CAMS = "abcd"
BOARD = "checkerboard:9x6:0.05"   # the board the demo renders


def readme_commands() -> list[str]:
    """Every ``panocal ...`` command README.md shows: its command table's first column, and each
    command of its ``bash`` blocks (``.venv/bin/panocal`` written as ``panocal``)."""
    text = README.read_text(encoding="utf-8")
    cmds = [m.group(1).replace("\\|", "|") for m in re.finditer(r"^\| `(panocal [^`]*)` \|", text, re.M)]
    for block in re.findall(r"^```bash\n(.*?)^```", text, re.M | re.S):
        for part in re.split(r"&&|\n", block):
            words = part.strip().split(maxsplit=1)
            if words and (words[0] == "panocal" or words[0].endswith("/bin/panocal")):
                cmds.append("panocal " + (words[1] if len(words) > 1 else ""))
    return cmds


def _subcommand(cmd: str) -> tuple[list[str], list[str]]:
    """``(subcommand words, the rest)`` of a README command; ``a|b`` alternatives stay one word."""
    words = cmd.split()[1:]
    sub = []
    while words and re.fullmatch(r"[a-z][a-z-]*(\|[a-z][a-z-]*)*", words[0]):
        sub.append(words.pop(0))
    return sub, words


def expand(cmd: str) -> list[tuple[str, str]]:
    """``(key, argument text)`` per concrete command of a README command: ``session info|verify``
    gives ``session info`` and ``session verify``."""
    sub, rest = _subcommand(cmd)
    keys = [""]
    for w in sub:
        keys = [f"{k} {alt}".strip() for k in keys for alt in w.split("|")]
    return [(k, " ".join(rest)) for k in keys]


def concrete_args(key: str, text: str, values: dict[str, list[str]], keep: tuple[str, ...] = ()) -> list[str]:
    """The argv of one README command: optional ``[...]`` parts dropped (except those starting with
    a flag in ``keep``, of which the first alternative is used), ``a|b`` choices as ``a``, and every
    placeholder (an upper-case word, ``NAME...``, or ``...``) replaced by ``values``."""
    while (m := re.search(r"\[([^\[\]]*)\]", text)):
        inner = m.group(1).split("|")[0].strip()
        text = text[:m.start()] + (inner if inner.split()[:1] and inner.split()[0] in keep else "") + text[m.end():]
    argv = key.split()
    for tok in shlex.split(text):
        if re.fullmatch(r"(\.\.\.|[A-Z][A-Z0-9_.]*(\.json)?(\.\.\.)?)", tok):
            if tok not in values:
                raise AssertionError(f"README command `panocal {key} {text}`: no value for {tok} in this test")
            argv += values[tok]
        else:
            argv.append(tok.split("|")[0])
    return argv


def _ok(res: subprocess.CompletedProcess, what: str) -> None:
    assert res.returncode == 0, f"{what}: exit {res.returncode}\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    assert "internal error" not in res.stderr and "Traceback" not in res.stderr, res.stderr


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """A fresh working directory in which ``panocal demo`` ran with the README's arguments (none: its
    default, relative, output folder); returns (the directory, the demo's result)."""
    cwd = tmp_path_factory.mktemp("newcomer")
    readme_demo = [c for c in readme_commands() if c.split()[:2] == ["panocal", "demo"]]
    assert "panocal demo" in [c.strip() for c in readme_demo], readme_demo     # the Start-here command
    res = run_panocal(cwd, "demo", timeout=600)
    return cwd, res


def _values(cwd: Path) -> dict[str, list[str]]:
    calibs = [f"{DEMO}/calib/{c}.json" for c in CAMS]
    assert all((cwd / p).is_file() for p in calibs)
    return {"LAYOUT": ["vertical-square"], "CALIB.json": [calibs[0]], "CALIB...": calibs,
            "SPEC": [BOARD], "SESSION": [f"{DEMO}/session"], "SESSION...": [f"{DEMO}/session"]}


#: per README command: placeholder values beyond the common ones, optional parts kept, and what to
#: check afterwards (paths that must exist, relative to the working directory)
CASES: dict[str, dict] = {
    "demo": {},  # the fixture
    "unwarp": {"values": {"INPUT...": [f"{DEMO}/images/a.png"], "OUTDIR": ["unwarped"]},
               "exists": ["unwarped"]},
    "calibrate": {"values": {"IMAGES...": [f"{DEMO}/boards/a"]}, "copy": (f"{DEMO}/boards/a", "shots"),
                  "exists": ["calib.json"]},
    "info": {},
    "compare": {"values": {"A.json": [f"{DEMO}/calib/a.json"], "B.json": [f"{DEMO}/calib/b.json"],
                           "DIR": ["compare-out"]}, "keep": ("-o",),
                "exists": ["compare-out/diff.png", "compare-out/index.html"]},
    "rig layouts": {},
    "rig calibrate": {"values": {"DIR": [f"{DEMO}/rig-boards"], "OUT": ["rig-calib"]},
                      "exists": [f"rig-calib/{c}.json" for c in CAMS]},
    "rig check": {},
    "rig feasibility": {"values": {"DIR": ["feasibility"]}, "exists": ["feasibility"]},
    "reconstruct": {"values": {"IMAGES...": [f"{DEMO}/images/{c}.png" for c in CAMS], "OUTDIR": ["recon"]},
                    "exists": ["recon/points.ply"]},
    "capture": {"values": {"N": ["2"], "SESSION": ["take"]}, "keep": ("--sets",),
                "exists": ["take/manifest.json"]},
    "session info": {},
    "session verify": {},
    "session export": {"values": {"OUT": ["exported"]}, "keep": ("-o",), "exists": ["exported"]},
    "session repair": {"values": {"SESSION": ["session-copy"]}, "copy": (f"{DEMO}/session", "session-copy")},
    "reprocess": {"values": {"OUT": ["reprocessed"]}, "exists": ["reprocessed/session/report.html"]},
    "map": {"values": {"OUT": ["mapped"]}, "exists": ["mapped/session/map/report.html", "mapped/session/map/trajectory.tum"]},
    "catalog add": {"values": {"...": [f"{DEMO}/session", f"{DEMO}/calib/a.json", f"{DEMO}/reprocessed"]}},
    "catalog list": {"values": {"...": []}, "after": "catalog add"},
    "catalog show": {"values": {"...": [f"{DEMO}/session"]}, "after": "catalog add"},
    "catalog which-calibration": {"values": {"...": [f"{DEMO}/session"]}, "after": "catalog add"},
    "wizard": {"server": True, "values": {"DIR": ["wizard-out"]}},
}


def all_commands() -> list[tuple[str, str]]:
    return [kt for cmd in readme_commands() for kt in expand(cmd)]


def test_every_readme_command_is_run_here():
    keys = {k for k, _ in all_commands()}
    assert {"demo", "calibrate", "reconstruct", "reprocess", "session export"} <= keys, keys  # the parsing works
    assert keys <= set(CASES), f"README commands this test does not run: {sorted(keys - set(CASES))}"


def test_demo_with_its_default_relative_output(demo):
    cwd, res = demo
    _ok(res, "panocal demo")
    index = cwd / DEMO / "index.html"
    assert index.is_file()
    assert str(index.resolve()) in res.stdout.replace("\n", "")
    page = index.read_text(encoding="utf-8")
    for href in re.findall(r"""(?:href|src)=['"]([^'"#]+)['"]""", page):  # every link of the page resolves
        if not href.startswith(("data:", "http")):
            assert (index.parent / href).exists(), href


def _run_case(key: str, text: str, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    case = CASES[key]
    if "copy" in case and not (cwd / case["copy"][1]).exists():
        shutil.copytree(cwd / case["copy"][0], cwd / case["copy"][1])
    argv = concrete_args(key, text, _values(cwd) | case.get("values", {}), case.get("keep", ()))
    res = run_panocal(cwd, *argv, timeout=300, env=env)
    _ok(res, "panocal " + " ".join(argv))
    for p in case.get("exists", []):
        assert (cwd / p).exists(), (p, res.stdout)
    return res


READMES = [(k, t) for k, t in all_commands() if k in CASES and k != "demo" and not CASES[k].get("server")]


@pytest.mark.parametrize("key,text", READMES, ids=[f"{k} {t}"[:60] for k, t in READMES])
def test_readme_command_runs_as_written(demo, key, text):
    cwd, res = demo
    _ok(res, "panocal demo")
    env = {"PANOCAL_CATALOG": str(cwd / "catalog.sqlite")}
    after = CASES[key].get("after")
    if after:  # e.g. catalog list needs something in the catalogue
        for k, t in all_commands():
            if k == after:
                _run_case(k, t, cwd, env)
    out = _run_case(key, text, cwd, env)
    if key == "catalog list":
        assert "session" in out.stdout


@pytest.mark.skipif(not hasattr(signal, "SIGINT"), reason="needs SIGINT")
def test_readme_wizard_serves_and_stops(demo):
    cwd, _ = demo
    cmds = [(k, t) for k, t in all_commands() if k == "wizard"]
    assert cmds
    argv = concrete_args("wizard", cmds[0][1], _values(cwd) | CASES["wizard"]["values"])
    p = subprocess.Popen([PANOCAL, *argv], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=os.environ | {"COLUMNS": "1000", "NO_COLOR": "1"})
    try:
        url, t_end = None, time.monotonic() + 120
        while url is None and time.monotonic() < t_end:
            line = p.stdout.readline()
            if not line:
                break
            m = re.search(r"http://127\.0\.0\.1:\d+/\S*", line)
            url = m.group(0) if m else None
        assert url, p.stderr.read() if p.poll() is not None else "no URL printed"
        import urllib.request

        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.status == 200
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        try:
            rc = p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            rc = p.wait()
    err = p.stderr.read()
    assert "internal error" not in err and "Traceback" not in err, err
    assert rc in (0, 130, -signal.SIGINT), (rc, err)


def test_readme_parsing_fills_placeholders():
    argv = concrete_args("capture", "--rig LAYOUT --driver synthetic|oak [--device NAME=ID ...] "
                         "[--sets N | --duration S] -o SESSION", {"LAYOUT": ["v"], "N": ["2"], "SESSION": ["t"]},
                         keep=("--sets",))
    assert argv == ["capture", "--rig", "v", "--driver", "synthetic", "--sets", "2", "-o", "t"]
    assert expand("panocal session info|verify SESSION") == [("session info", "SESSION"), ("session verify", "SESSION")]
    with pytest.raises(AssertionError, match="no value for CALIB"):
        concrete_args("info", "CALIB.json", {})


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-v"]))
