"""Where panocal uses a library instead of hand-written code (issue 16 item 5): the rig layout's TOML
written by tomli-w, the point clouds by plyfile, the report pages by Jinja2 (one base template,
autoescape on) and one progress setup."""

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from panocal.rigs.layout import builtin_layouts, layout_from_dict, layout_from_toml, load_layout

REPO = Path(__file__).resolve().parents[1]


# =============================================================================================
# TOML: the rig layout writer
# =============================================================================================
def _same_layout(a, b) -> bool:
    return (a.to_dict() == b.to_dict() and a.names == b.names and np.array_equal(a.centres, b.centres)
            and a.description == b.description and a.dimensions == b.dimensions and a.tolerances == b.tolerances
            and [(c.tilt_deg, c.offset_mm, c.expr) for c in a.cameras]
            == [(c.tilt_deg, c.offset_mm, c.expr) for c in b.cameras])


@pytest.mark.parametrize("name", sorted(builtin_layouts()))
def test_every_shipped_layout_round_trips_through_toml(name):
    lay = load_layout(name)
    text = lay.to_toml()
    tomllib.loads(text)  # valid TOML
    assert _same_layout(layout_from_toml(text, "round-trip"), lay)


@pytest.mark.parametrize("desc", ["two lines\nof description", 'with "quotes" and \\backslashes\\ \\n',
                                  "unicode: Ω ü 測 🚀", "tab\tand\rcarriage return and \x01 control",
                                  "'''triple''' \"\"\"quotes\"\"\"", "ends with a backslash \\"])
def test_layout_description_round_trips_through_toml(desc):
    lay = load_layout("vertical-square")
    lay = layout_from_dict(lay.to_dict() | {"description": desc}, "test")
    text = lay.to_toml()
    back = layout_from_toml(text, "round-trip")  # raised RigLayoutError (invalid TOML) on a newline before
    assert back.description == desc and _same_layout(back, lay)


def test_layout_with_numbers_and_expressions_round_trips(tmp_path):
    doc = {"format": "panocal.rig-layout", "version": 1, "name": "mixed", "dimensions": {"d": 0.125},
           "tolerances": {"tilt_deg": 0.25, "offset_mm": 3.0, "max_derotation_deg": 1.5},
           "cameras": [{"name": "a", "position": [0, 1e-9, "-2*d"], "tilt_deg": 1.0},
                       {"name": "b.c", "position": [0.1, -0.2, "d"], "offset_mm": 0.5}]}
    lay = layout_from_dict(doc, "test")
    assert _same_layout(layout_from_toml(lay.to_toml(), "round-trip"), lay)
