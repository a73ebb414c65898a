"""Calibration files of the paraboloid and unified families: good ones load, bad ones give one line
naming the file and the key (issue 15 item 2)."""

import json

import pytest

from panocal.errors import CalibrationFileError
from panocal.io import Calibration, load_calibration, save_calibration
from panocal.models import ParaboloidCamera, UnifiedCamera
from panocal.testing import assert_one_line
from panocal.testing import run_panocal as panocal

GOOD = {
    "paraboloid": ParaboloidCamera(h=0.02, magnification=25000.0, cx=639.5, cy=479.5, rim_radius=0.03,
                                   hole_radius=40.0, distortion=(0.02, -0.001, 0.0005, 0.0)),
    "unified": UnifiedCamera(xi=1.3, gamma=800.0, cx=639.5, cy=479.5, rim_radius=470.0, hole_radius=40.0,
                             distortion=(0.03, -0.002, 0.0, 0.0004)),
}


def _doc(tmp_path, family) -> dict:
    cal = Calibration(model=GOOD[family], camera_name="a", image_size=(1280, 960), rms_px=0.2)
    return json.loads(save_calibration(tmp_path / f"good_{family}.json", cal).read_text())


def _set(section, key, value):
    def edit(d):
        d[section][key] = value
    return edit


#: case -> (family, edit, what the message names)
CASES = {
    "paraboloid h 0": ("paraboloid", _set("mirror", "h", 0.0), ["mirror.h", "> 0"]),
    "paraboloid h negative": ("paraboloid", _set("mirror", "h", -0.02), ["mirror.h"]),
    "paraboloid h absurd": ("paraboloid", _set("mirror", "h", 1e200), ["mirror.h"]),
    "paraboloid magnification 0": ("paraboloid", _set("camera", "magnification", 0), ["camera.magnification"]),
    "paraboloid magnification absurd": ("paraboloid", _set("camera", "magnification", 1e300),
                                        ["camera.magnification"]),
    "paraboloid rim negative": ("paraboloid", _set("mirror", "rim_radius", -0.03), ["mirror.rim_radius"]),
    "paraboloid hole negative": ("paraboloid", _set("camera", "hole_radius", -1.0), ["camera.hole_radius"]),
    "paraboloid distortion absurd": ("paraboloid", _set("camera", "distortion", [0, 5e3, 0, 0]),
                                     ["camera.distortion[1]"]),
    "paraboloid h in px": ("paraboloid", lambda d: d["units"].update(h="px"), ["'h' is in 'px'"]),
    "paraboloid no magnification": ("paraboloid", lambda d: d["camera"].pop("magnification"),
                                    ["camera.magnification"]),
    "unified xi 11": ("unified", _set("camera", "xi", 11.0), ["camera.xi", "<= 10"]),
    "unified xi negative": ("unified", _set("camera", "xi", -0.2), ["camera.xi", ">= 0"]),
    "unified gamma 0": ("unified", _set("camera", "gamma", 0.0), ["camera.gamma"]),
    "unified gamma absurd": ("unified", _set("camera", "gamma", 1e300), ["camera.gamma"]),
    "unified rim 0": ("unified", _set("camera", "rim_radius", 0.0), ["camera.rim_radius"]),
    "unified distortion absurd": ("unified", _set("camera", "distortion", [1e300, 0, 0, 0]),
                                  ["camera.distortion[0]"]),
    "unified distortion short": ("unified", _set("camera", "distortion", [0.1, 0.0]), ["distortion"]),
    "unified distortion text": ("unified", _set("camera", "distortion", ["a", 0, 0, 0]), ["camera.distortion"]),
}


@pytest.mark.parametrize("family", sorted(GOOD))
def test_good_files_of_each_family_load(tmp_path, family):
    p = tmp_path / "c.json"
    p.write_text(json.dumps(_doc(tmp_path, family)))
    cal = load_calibration(p)
    assert cal.model == GOOD[family] and cal.image_size == (1280, 960)


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_family_files_name_the_file_and_the_key(tmp_path, case):
    family, edit, expected = CASES[case]
    doc = _doc(tmp_path, family)
    edit(doc)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(CalibrationFileError) as err:
        load_calibration(p)
    msg = str(err.value)
    assert msg.startswith(f"{p}: ") and "\n" not in msg, msg
    for e in expected:
        assert e in msg, msg


@pytest.mark.parametrize("case", ["unified xi 11", "paraboloid h 0"])
def test_cli_reports_a_bad_family_file_in_one_line(tmp_path, case):
    family, edit, expected = CASES[case]
    doc = _doc(tmp_path, family)
    edit(doc)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(doc))
    assert_one_line(panocal(tmp_path, "info", p), str(p), *expected)


def test_cli_shows_files_of_both_families(tmp_path):
    paths = []
    for family in sorted(GOOD):
        p = tmp_path / f"{family}.json"
        p.write_text(json.dumps(_doc(tmp_path, family)))
        paths.append(p)
    res = panocal(tmp_path, "info", "--json", *paths)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert [o["model"] for o in out] == sorted(GOOD)
    assert out[0]["unified"]["xi"] == 1.0 and out[1]["unified"]["xi"] == 1.3
