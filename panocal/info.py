"""Show what a calibration file holds: the model, its parameters with units, and derived values.

    panocal info CALIB.json [CALIB.json ...]
"""

from __future__ import annotations

import argparse

from rich.markup import escape
from rich.table import Table

from panocal.io import load_calibration
from panocal.terminal import Console


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("calib", nargs="+", help="calibration file(s)")


def run(args: argparse.Namespace) -> int:
    console = Console()
    for path in args.calib:
        calib = load_calibration(path)
        model = calib.model
        title = escape(f"{path}: {model.name}" + (f" ({calib.camera_name})" if calib.camera_name else ""))
        console.print(title, soft_wrap=True, highlight=False)  # a path is never wrapped or cut
        table = Table()
        table.add_column("section")
        table.add_column("parameter")
        table.add_column("value", justify="right")
        table.add_column("1-sigma", justify="right")
        table.add_column("unit")
        d = model.to_dict()
        units = d["units"]
        for section, values in d.items():
            if section in ("model", "units"):
                continue
            for name, value in values.items():
                if value is None:
                    continue
                sigma = calib.sigma.get(name)
                table.add_row(escape(section), escape(name), escape(_fmt(value)), "" if sigma is None else _fmt(sigma), units.get(name, ""))
        if hasattr(model, "to_unified"):
            xi, gamma = model.to_unified()
            table.add_row("unified", "xi", _fmt(xi), "", "1")
            table.add_row("unified", "gamma", _fmt(gamma), "", "px")
        if calib.rms_px is not None:
            table.add_row("fit", "rms", _fmt(calib.rms_px), "", "px")
        console.print(table)
    return 0


def _fmt(v) -> str:
    if isinstance(v, (list, tuple)):
        return ", ".join(f"{x:.6g}" for x in v)
    if isinstance(v, str):
        return v
    return f"{v:.6g}"
