"""panocal: calibration, panoramas and reconstruction for rigs of hyperbolic catadioptric cameras.

Run ``panocal <command> --help`` for the options of a command.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import inspect
import os
import re
import sys
import threading
import traceback

from panocal.errors import PanocalError

#: subcommand -> module holding ``add_arguments(parser)`` and ``run(args) -> int`` (one module per
#: command in this package); the module's docstring is the command's help text.
COMMANDS = {
    "demo": "panocal.cli.demo",
    "info": "panocal.cli.info",
    "compare": "panocal.cli.compare",
    "unwarp": "panocal.cli.unwarp",
    "calibrate": "panocal.cli.calibrate",
    "rig": "panocal.cli.rig",
    "reconstruct": "panocal.cli.reconstruct",
    "session": "panocal.cli.session",
    "capture": "panocal.cli.capture",
    "wizard": "panocal.cli.wizard",
    "reprocess": "panocal.cli.reprocess",
    "map": "panocal.cli.map",
    "catalog": "panocal.cli.catalog",
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command line's parser; with ``only`` (a command's name), that command's alone, which
    imports that command's module alone (a command then starts without every other's imports)."""
    parser = argparse.ArgumentParser(prog="panocal", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        if only is not None and name != only:
            continue
        module = importlib.import_module(module_name)
        doc = (module.__doc__ or "").strip()
        p = sub.add_parser(name, help=doc.splitlines()[0] if doc else None, description=doc,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(p)
        p.set_defaults(_module=module)
        _finish_subcommands(p, module, [name])
    _strip_markup(parser)
    return parser


def strip_rst(text: str | None) -> str | None:
    """Help text without reStructuredText markup (docstrings are written in it; ``--help`` is not
    rendered): ````x```` and ```x``` -> ``x``, ``:func:`~a.b.c``` -> ``c``, ```text <url>`_`` ->
    ``text``, a literal block's ``::`` -> ``:``.

    >>> strip_rst("Run ``panocal <command> --help``; see :func:`~panocal.io.load_calibration`::")
    'Run panocal <command> --help; see load_calibration:'
    """
    if not text:
        return text
    text = re.sub(r":[a-z]+(?::[a-z]+)?:`~?([^`]*?)`", lambda m: _role_target(m.group(1)), text)
    text = re.sub(r"`([^`<]+?)\s*<[^`>]*>`_+", r"\1", text)
    text = re.sub(r"``(.+?)``", r"\1", text, flags=re.S)
    text = re.sub(r"(?<![\w`])`([^`]+)`(?![\w`])", r"\1", text)
    return re.sub(r"(?<=\S)::(?=\s*$)", ":", text, flags=re.M)


def _role_target(target: str) -> str:
    """The text a role shows: ``a.b.c`` -> ``c`` (as Sphinx does for ``~a.b.c``), ``text <x>`` -> ``text``."""
    if "<" in target:
        return target.split("<", 1)[0].strip()
    return target.rsplit(".", 1)[-1] if "." in target and " " not in target else target


def _sub_actions(parser: argparse.ArgumentParser) -> list:
    return [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]


def _finish_subcommands(parser: argparse.ArgumentParser, module, path: list[str]) -> None:
    """Give ``parser`` and every sub-subcommand below it ``--debug`` (so that it may follow the
    subcommand: ``panocal rig check --debug``) and a description: the sub-subcommand's help line,
    the module docstring's usage lines for it and the docstring of its ``_run_<name>`` function."""
    if "--debug" not in parser._option_string_actions:
        parser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                            help="show tracebacks on errors")
    for sub in _sub_actions(parser):
        helps = {a.dest: a.help for a in sub._choices_actions}
        for name, child in sub.choices.items():
            if not child.description:
                parts = [helps.get(name) or ""]
                usage = " ".join(["panocal", *path, name])
                lines = [ln.strip() for ln in (module.__doc__ or "").splitlines()
                         if ln.strip() == usage or ln.strip().startswith(usage + " ")]
                if lines:
                    parts.append("\n".join("    " + ln for ln in lines))
                fn = getattr(module, "_run_" + name.replace("-", "_"), None)
                if fn is not None and fn.__doc__:
                    parts.append(inspect.cleandoc(fn.__doc__))
                text = "\n\n".join(p for p in parts if p)
                if text:
                    child.description = text[0].upper() + text[1:]
                    child.formatter_class = argparse.RawDescriptionHelpFormatter
            _finish_subcommands(child, module, [*path, name])


def _strip_markup(parser: argparse.ArgumentParser) -> None:
    """:func:`strip_rst` on every description and help text of ``parser`` and its subcommands."""
    parser.description = strip_rst(parser.description)
    parser.epilog = strip_rst(parser.epilog)
    for a in parser._actions:
        if isinstance(a.help, str):
            a.help = strip_rst(a.help)
    for sub in _sub_actions(parser):
        for a in sub._choices_actions:
            a.help = strip_rst(a.help)
        for child in sub.choices.values():
            _strip_markup(child)


def _quiet_opencv() -> None:
    """OpenCV logs decoder warnings to stderr; panocal reports bad files itself, in one line."""
    try:
        import cv2

        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    except (ImportError, AttributeError):
        pass


#: lines C libraries write to file descriptor 2 that panocal drops: libpng's own warnings and errors
#: (e.g. "libpng warning: iCCP: known incorrect sRGB profile", printed by OpenCV's PNG decoder).
#: panocal reports a file it cannot read in its own line.
C_NOISE_PREFIXES = (b"libpng warning:", b"libpng error:")


@contextlib.contextmanager
def _filtered_c_stderr():
    """While the command runs, what C code writes to fd 2 goes through a filter that drops
    :data:`C_NOISE_PREFIXES` lines and passes every other line on; Python's ``sys.stderr`` (rich's
    consoles, panocal's one-line errors) writes to the terminal directly, so it stays a terminal.

    Only done when ``sys.stderr`` is the process's own fd 2 (not under pytest's capture)."""
    try:
        real = sys.stderr is sys.__stderr__ and sys.stderr is not None and sys.stderr.fileno() == 2
    except (AttributeError, OSError, ValueError):
        real = False
    if not real:
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)                       # the terminal (or whatever fd 2 was)
    read_end, write_end = os.pipe()
    py_stderr = os.fdopen(os.dup(saved), "w", buffering=1, encoding=sys.stderr.encoding,
                          errors=sys.stderr.errors)
    os.dup2(write_end, 2)                   # C code and child processes write into the filter
    os.close(write_end)

    def pump() -> None:
        buf = b""
        with os.fdopen(read_end, "rb", buffering=0) as r:
            while True:
                chunk = r.read(65536)
                if not chunk:
                    break
                buf += chunk
                *lines, buf = buf.split(b"\n")
                out = b"".join(line + b"\n" for line in lines if not line.lstrip().startswith(C_NOISE_PREFIXES))
                if out:
                    os.write(saved, out)
        if buf and not buf.lstrip().startswith(C_NOISE_PREFIXES):
            os.write(saved, buf)

    thread = threading.Thread(target=pump, name="panocal-stderr-filter", daemon=True)
    thread.start()
    old_stderr = sys.stderr
    sys.stderr = py_stderr
    try:
        yield
    finally:
        py_stderr.flush()
        sys.stderr = old_stderr
        os.dup2(saved, 2)                   # closes this process's write end of the pipe
        thread.join(timeout=1.0)            # a child still holding it must not keep us waiting
        py_stderr.close()
        if not thread.is_alive():
            os.close(saved)


def _version() -> str:
    from panocal import __version__

    return f"panocal {__version__}"


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``panocal`` console script; returns the exit status."""
    _quiet_opencv()
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    with _filtered_c_stderr():
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    try:
        return int(args._module.run(args) or 0)
    except KeyboardInterrupt:
        print("panocal: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `panocal ... | head`: the reader has gone; nothing to say, nobody to say it to
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except PanocalError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"panocal: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # an unexpected failure: one line, the traceback with --debug
        if args.debug:
            traceback.print_exc()
        print(f"panocal: internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback)",
              file=sys.stderr)
        return 3

