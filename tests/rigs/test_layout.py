"""Rig layout files: the shipped layouts, round trips, and every documented error."""

import subprocess
import sys

import numpy as np
import pytest

from panocal.errors import RigLayoutError
from panocal.rigs.layout import builtin_layouts, layout_from_toml, load_layout
from panocal.synth.scene import SyntheticRig

GOOD = """
format = "panocal.rig-layout"
version = 1
name = "pair"

[dimensions]
tz = 0.25

[tolerances]
tilt_deg = 0.4

[[cameras]]
name = "top"
position = [0.0, 0.0, "tz"]

[[cameras]]
name = "bottom"
position = [0.0, 0.0, "-tz"]
offset_mm = 2.0
"""


def test_builtin_layouts_are_the_papers_rigs():
    assert set(builtin_layouts()) == {"vertical-square", "horizontal-square", "box"}
    for name, rig in (("vertical-square", SyntheticRig.vertical_square()),
                      ("horizontal-square", SyntheticRig.horizontal_square()),
                      ("box", SyntheticRig.box())):
        lay = load_layout(name)
        assert lay.names == rig.names
        assert np.allclose(lay.centres, rig.centres)
        assert lay.tolerances.tilt_deg == 0.5 and lay.tolerances.offset_mm == 5.0
    assert len(load_layout("box").pairs()) == 28


def test_dimensions_override_and_toml_round_trip(tmp_path):
    lay = load_layout("vertical-square", dimensions={"tz": 0.5, "tx": 0.2})
    assert lay.centres[3].tolist() == [-0.2, -0.3, -0.5]
    back = layout_from_toml(lay.to_toml(), "round-trip")
    assert np.array_equal(back.centres, lay.centres) and back.names == lay.names
    assert back.dimensions == lay.dimensions
    p = tmp_path / "pair.toml"
    p.write_text(GOOD)
    pair = load_layout(p)
    assert pair.centres.tolist() == [[0, 0, 0.25], [0, 0, -0.25]]
    assert [c.tilt_deg for c in pair.cameras] == [0.4, 0.4] and [c.offset_mm for c in pair.cameras] == [5.0, 2.0]
    assert SyntheticRig.from_layout(load_layout(tmp_path / "pair.toml")).names == ("top", "bottom")


def _edit(old, new):
    assert old in GOOD
    return GOOD.replace(old, new)


BAD = {
    "not TOML": ("name = [", "not valid TOML"),
    "not a layout": (_edit('format = "panocal.rig-layout"', 'format = "something"'), "format: not a panocal rig layout"),
    "a newer version": (_edit("version = 1", "version = 7"), "version: layout version 7 is not supported"),
    "no cameras": (GOOD.split("[[cameras]]")[0], "cameras: missing"),
    "one camera": ("[[cameras]]".join(GOOD.split("[[cameras]]")[:2]), "a rig needs two or more cameras, the layout has 1"),
    "a camera without a position": (_edit('position = [0.0, 0.0, "-tz"]\n', ""),
                                    "cameras[1] (bottom).position: missing"),
    "a camera without a name": (_edit('name = "bottom"\n', ""), "cameras[1].name: missing"),
    "a negative size": (_edit("tz = 0.25", "tz = -0.25"), "dimensions.tz: must be > 0 m, got -0.25"),
    "a zero tolerance": (_edit("tilt_deg = 0.4", "tilt_deg = 0"), "tolerances.tilt_deg: must be > 0 degrees"),
    "a negative camera tolerance": (_edit("offset_mm = 2.0", "offset_mm = -2.0"),
                                    "cameras[1] (bottom).offset_mm: must be > 0 mm"),
    "duplicate names": (_edit('name = "bottom"', 'name = "top"'),
                        "cameras[1] (top).name: duplicate camera name 'top' (also cameras[0])"),
    "coincident centres": (_edit('"-tz"]', '"tz"]'), "cameras[1] (bottom).position: coincides with cameras[0] (top)"),
    "an unknown dimension": (_edit('"-tz"]', '"-tzz"]'), "position[2]: unknown dimension 'tzz'"),
    "an expression": (_edit('"-tz"]', '"__import__(\'os\')"]'), "is not a number or [sign][factor*]dimension"),
    "a short position": (_edit('position = [0.0, 0.0, "-tz"]', "position = [0.0, 1.0]"),
                         "position: must be [x, y, z] (3 entries)"),
    "a misspelt key": (_edit("offset_mm = 2.0", "ofset_mm = 2.0"),
                       "cameras[1].ofset_mm: unknown key (did you mean 'offset_mm'?)"),
    "derotation below tolerance": (_edit("tilt_deg = 0.4", "tilt_deg = 0.4\nmax_derotation_deg = 0.2"),
                                   "tolerances.max_derotation_deg: 0.2 degrees is below tilt_deg"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_layout_files_name_the_file_the_key_and_the_problem(tmp_path, case):
    text, expected = BAD[case]
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(RigLayoutError) as err:
        load_layout(p)
    msg = str(err.value)
    assert msg.startswith(str(p)) and expected in msg, msg
    assert "\n" not in msg


def test_missing_layout_file_lists_the_builtin_ones(tmp_path):
    with pytest.raises(RigLayoutError, match="no such layout file .*vertical-square"):
        load_layout(tmp_path / "nope.toml")


def test_cli_reports_a_bad_layout_in_one_line(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(BAD["duplicate names"][0])
    res = subprocess.run([sys.executable, "-m", "panocal.cli", "rig", "feasibility", "--rig", str(p), "-o",
                          str(tmp_path / "out")], capture_output=True, text=True)
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and str(p) in lines[0] and "duplicate camera name" in lines[0], res.stderr
    assert "Traceback" not in res.stderr
