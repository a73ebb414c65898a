"""panocal: calibration, panoramas and reconstruction for rigs of hyperbolic catadioptric cameras.

Run ``panocal <command> --help`` for the options of a command.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback

from panocal.errors import PanocalError

#: subcommand -> module holding ``add_arguments(parser)`` and ``run(args) -> int``; the module's
#: docstring is the command's help text.
COMMANDS = {
    "demo": "panocal.demo",
    "info": "panocal.info",
    "unwarp": "panocal.unwarp",
    "calibrate": "panocal.calibrate_cli",
    "rig": "panocal.rig_cli",
    "reconstruct": "panocal.reconstruct_cli",
    "session": "panocal.session_cli",
    "capture": "panocal.capture_cli",
    "wizard": "panocal.wizard_cli",
    "reprocess": "panocal.reprocess_cli",
    "catalog": "panocal.catalog_cli",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="panocal", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        doc = (module.__doc__ or "").strip()
        p = sub.add_parser(name, help=doc.splitlines()[0] if doc else None, description=doc,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def _quiet_opencv() -> None:
    """OpenCV logs decoder warnings to stderr; panocal reports bad files itself, in one line."""
    try:
        import cv2

        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    except (ImportError, AttributeError):
        pass


def _version() -> str:
    from panocal import __version__

    return f"panocal {__version__}"


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``panocal`` console script; returns the exit status."""
    _quiet_opencv()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args._module.run(args) or 0)
    except KeyboardInterrupt:
        print("panocal: interrupted", file=sys.stderr)
        return 130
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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
