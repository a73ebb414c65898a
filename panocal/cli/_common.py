"""Argument helpers that more than one command uses; a command imports another's helpers only from here."""

from __future__ import annotations

import argparse


def add_mirror_arguments(parser: argparse.ArgumentParser, b_help: str = "transverse semi-axis b") -> None:
    """The mirror's datasheet options (shared by ``calibrate`` and ``wizard``)."""
    g = parser.add_argument_group("mirror datasheet (metres; one fixes the size)")
    g.add_argument("--mirror-a", type=float, help="conjugate semi-axis a")
    g.add_argument("--mirror-b", type=float, help=b_help)
    g.add_argument("--mirror-e", type=float, help="half the focal distance, e = sqrt(a² + b²)")
    g.add_argument("--rim-radius", type=float, help="radius of the mirror's rim")
    g.add_argument("--mirror-ratio", type=float, help="the mirror's b/a (fixes its shape, i.e. xi)")
