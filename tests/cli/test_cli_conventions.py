"""CLI conventions (issue 14 items 9 and 10): -o/--out/--output everywhere, --debug after any
subcommand, a description for every sub-subcommand, no reStructuredText in --help, full-width
output and plain progress lines when not on a terminal, bars that end where their work ends."""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from io import StringIO
from pathlib import Path

import numpy as np
import pytest

from panocal.cli import build_parser

PANOCAL = str(Path(sys.executable).parent / "panocal")
OUT_FLAGS = {"-o", "--out", "--output"}


def run(cwd, *args, timeout=120, env=None):
    """The installed script with stdout and stderr piped (not a terminal) and no $COLUMNS."""
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"} | {"NO_COLOR": "1"} | (env or {})
    return subprocess.run([PANOCAL, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=timeout,
                          env=env)


def one_line(res) -> str:
    assert res.returncode == 1, (res.returncode, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("panocal: "), res.stderr
    assert "internal error" not in lines[0] and "Traceback" not in res.stderr
    return lines[0]


def parsers(parser=None, path=("panocal",)):
    """(command path, parser) of every command and sub-subcommand."""
    parser = parser or build_parser()
    yield path, parser
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, child in a.choices.items():
                yield from parsers(child, (*path, name))


def test_every_output_option_takes_o_out_and_output():
    seen = []
    for path, p in parsers():
        for a in p._actions:
            if OUT_FLAGS & set(a.option_strings):
                seen.append(" ".join(path))
                assert OUT_FLAGS <= set(a.option_strings), (path, a.option_strings)
    for cmd in ("panocal capture", "panocal calibrate", "panocal unwarp", "panocal reconstruct", "panocal demo",
                "panocal reprocess", "panocal wizard", "panocal session export", "panocal rig calibrate",
                "panocal rig feasibility"):
        assert cmd in seen, cmd


def test_every_command_takes_debug_after_it_and_has_a_description():
    for path, p in parsers():
        assert "--debug" in p._option_string_actions, path
        if len(path) > 1:
            assert (p.description or "").strip(), f"{' '.join(path)} has no description"


def test_help_text_has_no_rst_markup():
    for path, p in parsers():
        text = p.format_help()
        assert "``" not in text and not re.search(r":[a-z]+:`", text), (path, text)


def test_strip_rst():
    from panocal.cli import strip_rst

    assert strip_rst("``panocal rig layouts`` lists them; see :mod:`panocal.io.limits` and `docs <https://x>`_") == \
        "panocal rig layouts lists them; see limits and docs"
    assert strip_rst("a file holds::\n\n    x") == "a file holds:\n\n    x"


def test_sub_subcommand_help_through_the_script(tmp_path):
    res = run(tmp_path, "rig", "check", "--help")
    assert res.returncode == 0 and "Check calibrated camera poses against the layout" in res.stdout
    assert "panocal rig check --rig LAYOUT" in res.stdout and "``" not in res.stdout


def test_debug_after_the_subcommand_through_the_script(tmp_path):
    args = ("rig", "check", "--rig", "vertical-square", "--calib", "nosuch.json")
    line = one_line(run(tmp_path, *args))
    assert "nosuch.json" in line
    res = run(tmp_path, *args, "--debug")
    assert res.returncode == 1 and "Traceback" in res.stderr, res.stderr
    assert res.stderr.strip().splitlines()[-1] == line


@pytest.mark.parametrize("args", [
    ("session", "info", "nosuch"),
    ("session", "verify", "nosuch"),
    ("info", "nosuch.json"),
    ("catalog", "--db", "cat.sqlite", "add", "nosuch"),
    ("rig", "layouts"),
])
def test_debug_after_any_subcommand(tmp_path, monkeypatch, args):
    from panocal.cli import main

    monkeypatch.chdir(tmp_path)
    ns = build_parser().parse_args([*args, "--debug"])
    assert ns.debug is True
    assert build_parser().parse_args(list(args)).debug is False
    assert main([*args, "--debug"]) in (0, 1)


def _capture(tmp_path, flag):
    from panocal.cli import main

    assert main(["capture", "--rig", "vertical-square", "--driver", "synthetic", "--sets", "2", "--fps", "20",
                 "--size", "64", flag, str(tmp_path / "take")]) == 0
    return tmp_path / "take"


def test_output_flags(tmp_path):
    from panocal.cli import main

    s = _capture(tmp_path, "--out")  # capture took only -o/--output
    assert (s / "manifest.json").is_file()
    for k, flag in enumerate(("-o", "--out")):
        assert main(["session", "export", str(s), flag, str(tmp_path / f"exp{k}")]) == 0
        assert len(list((tmp_path / f"exp{k}").glob("*/*.png"))) == 8
    res = run(tmp_path, "session", "export", "take", "--output", "exp2")  # and through the script
    assert res.returncode == 0, res.stderr
    assert len(list((tmp_path / "exp2").glob("*/*.png"))) == 8


def test_progress_is_plain_lines_when_not_on_a_terminal(tmp_path):
    _capture(tmp_path, "--output")
    res = run(tmp_path, "session", "verify", "take")
    assert res.returncode == 0 and res.stderr == "", res.stderr  # a quick job: no progress lines at all
    res = run(tmp_path, "session", "verify", "take", env={"PANOCAL_PROGRESS_S": "0"})  # a line per step
    assert res.returncode == 0, res.stderr
    assert "\r" not in res.stderr and "\x1b" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert lines and all(re.fullmatch(r"verify: \d+/\d+ \(\d+ %\)( done.*)?", ln) for ln in lines), lines
    total = lines[-1].split("/")[1].split()[0]
    assert lines[-1].startswith(f"verify: {total}/{total} (100 %) done")


def test_a_bar_ends_complete_when_its_work_ends():
    from panocal.progress import stage_progress
    from panocal.terminal import Console

    console = Console(file=StringIO(), force_terminal=True, width=100)
    with stage_progress(console) as (bar, progress):
        progress("verify", 24595621, 24601583)  # the last callback a few bytes short of the total
    (task,) = bar.tasks
    assert task.completed == task.total == 24601583
    with pytest.raises(RuntimeError), stage_progress(console) as (bar, progress):
        progress("verify", 10, 20)
        raise RuntimeError("stopped")
    assert bar.tasks[0].completed == 10  # a job that failed shows where it stopped


def test_line_progress_prints_every_few_seconds_and_at_the_end():
    from panocal.progress import LineProgress
    from panocal.terminal import Console

    t = [0.0]
    buf = StringIO()
    with LineProgress(Console(file=buf), interval_s=5.0, clock=lambda: t[0]) as p:
        task = p.add_task("unwarp", total=100)
        for i in range(100):
            t[0] = i * 0.5
            p.advance(task)
    lines = buf.getvalue().splitlines()
    assert lines[0] == "unwarp: 11/100 (11 %)" and lines[-1] == "unwarp: 100/100 (100 %) done in 49.5 s"
    assert len(lines) == 10  # one line per 5 s of a 50 s job, the last when it ends
    buf = StringIO()
    with LineProgress(Console(file=buf), interval_s=5.0, clock=lambda: 1.0) as p:  # a quick job: silent
        task = p.add_task("unwarp", total=3)
        for i in range(3):
            p.advance(task)
    assert buf.getvalue() == ""


def test_piped_tables_are_not_wrapped_or_cut(tmp_path):
    from panocal.session import CaptureSet, Frame, SessionWriter

    name = "a-session-folder-with-a-long-name-that-would-not-fit-in-eighty-columns-" + "x" * 40
    cams = ("left", "right")
    w = SessionWriter(tmp_path / name, cameras=cams)
    for i in range(2):
        w.write_set(CaptureSet.from_frames(i, {c: Frame(np.zeros((8, 8), np.uint8), c, 10**9 + i * 10**8, i)
                                               for c in cams}, cams))
    w.close()
    from panocal.cli import main

    assert main(["catalog", "--db", str(tmp_path / "cat.sqlite"), "add", str(tmp_path / name)]) == 0
    res = run(tmp_path, "catalog", "--db", "cat.sqlite", "list")
    assert res.returncode == 0, res.stderr
    assert any(str((tmp_path / name).resolve()) in ln for ln in res.stdout.splitlines()), res.stdout
    assert "\N{HORIZONTAL ELLIPSIS}" not in res.stdout


def test_piped_text_is_not_wrapped():
    from panocal.terminal import Console

    buf = StringIO()
    Console(file=buf).print("word " * 60)
    assert buf.getvalue().count("\n") == 1
    buf = StringIO()
    Console(file=buf, width=40).print("word " * 60)  # a width asked for is kept
    assert buf.getvalue().count("\n") > 1


def test_piped_capture_shows_its_status_as_plain_lines(tmp_path):
    """``panocal capture ... 2>&1 | tee log``: the live view (rich Live, which shows nothing when the
    console is not a terminal) becomes a plain status line every few seconds and one at the end."""
    from panocal.testing import run_panocal

    res = run_panocal(tmp_path, "capture", "--rig", "vertical-square", "--driver", "synthetic", "--size", "96",
                      "--sets", "6", "--fps", "10", "-o", "take", env={"PANOCAL_PROGRESS_S": "0.2"}, timeout=300)
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in (res.stdout + res.stderr).splitlines() if ln.startswith("capture: sets ")]
    assert len(lines) >= 2, res.stdout + res.stderr
    assert "\x1b[" not in res.stdout + res.stderr                      # no control codes
    assert lines[-1].startswith("capture: sets 6 ") and "a " in lines[-1] and "d " in lines[-1]


def test_a_command_imports_its_own_module_and_not_every_other_commands():
    """``panocal <command>`` builds that command's parser alone; ``panocal --help`` lists them all."""
    import subprocess
    import sys

    code = ("import sys; from panocal import cli; "
            "sys.argv = ['panocal', 'info', '--help']\n"
            "try:\n    cli.main()\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in cli.COMMANDS.values() if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "['panocal.cli.info']"
    listed = subprocess.run([sys.executable, "-m", "panocal.cli", "--help"], capture_output=True, text=True).stdout
    assert all(name in listed for name in ("calibrate", "wizard", "catalog", "reprocess"))
