"""Bad calibration and rig layout files: one line naming the file and the key, never an internal
error, a hang or the OOM killer (issue 13 items 5, 7 and 11)."""

import json

import numpy as np
import pytest

from panocal.errors import CalibrationFileError, RigCheckError, RigLayoutError
from panocal.io import Calibration, load_calibration, save_calibration
from panocal.rigs.layout import MAX_CAMERAS, MAX_LAYOUT_BYTES, load_layout
from panocal.synth.camera import default_camera

from panocal.testing import assert_one_line
from panocal.testing import run_panocal as panocal


# ---------------------------------------------------------------------------------------------
# calibration files
# ---------------------------------------------------------------------------------------------
def _good_doc(tmp_path) -> dict:
    cal = Calibration(model=default_camera(), camera_name="a", image_size=(640, 640), sigma={"f": 0.5}, rms_px=0.2,
                      T_rig_cam=np.eye(4), rig={"layout": "vertical-square", "reference": "a"})
    return json.loads(save_calibration(tmp_path / "good.json", cal).read_text())


def _edited(doc, edit):
    d = json.loads(json.dumps(doc))
    edit(d)
    return json.dumps(d)


def _set(path, value):
    def edit(d):
        *head, last = path
        for k in head:
            d = d[k]
        d[last] = value
    return edit


#: case -> (edit of a good document, or the text itself; what the message names)
CALIB_CASES = {
    "f 1e308": (_set(["camera", "f"], 1e308), ["camera.f", "1e+308"]),
    "f inf": ("inf", ["camera.f"]),
    "f NaN": ("nan", ["camera.f"]),
    "f 5000 digits": ("digits", ["5000 digits"]),
    "nested 100k deep": ("nested", ["nested"]),
    "cx absurd": (_set(["camera", "cx"], -1e300), ["camera.cx"]),
    "a absurd": (_set(["mirror", "a"], 1e200), ["mirror.a"]),
    "distortion absurd": (_set(["camera", "distortion"], [1e300, 0, 0, 0]), ["camera.distortion"]),
    "misalignment absurd": (_set(["camera", "misalignment"], [0, 0, 1e300, 0, 0]), ["camera.misalignment"]),
    "image_size bools": (_set(["image_size"], [True, True]), ["image_size", "True"]),
    "image_size huge": (_set(["image_size"], [100001, 640]), ["image_size"]),
    "image_size float": (_set(["image_size"], [640.5, 640]), ["image_size"]),
    "camera_name ..": (_set(["camera_name"], ".."), ["camera_name", "'..'"]),
    "camera_name .": (_set(["camera_name"], "."), ["camera_name"]),
    "camera_name traversal": (_set(["camera_name"], "../../x"), ["camera_name", "../../x"]),
    "camera_name absolute": (_set(["camera_name"], "/abs/x"), ["camera_name"]),
    "camera_name a/b": (_set(["camera_name"], "a/b"), ["camera_name"]),
    "rig reference traversal": (_set(["rig", "reference"], "../x"), ["rig.reference"]),
    "rms absurd": (_set(["rms_px"], 1e308), ["rms_px"]),
    "rms negative": (_set(["rms_px"], -1.0), ["rms_px"]),
    "sigma absurd": (_set(["sigma", "f"], 1e308), ["sigma.f"]),
    "sigma negative": (_set(["sigma", "f"], -0.5), ["sigma.f"]),
    "T_rig_cam far away": (_set(["T_rig_cam"], [[1, 0, 0, 1e300], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
                           ["T_rig_cam"]),
    "version 5000 digits": ("version-digits", ["5000 digits"]),
}


def _calib_text(tmp_path, case) -> str:
    edit, _ = CALIB_CASES[case]
    doc = _good_doc(tmp_path)
    if callable(edit):
        return _edited(doc, edit)
    text = json.dumps(doc)
    f = json.dumps(doc["camera"]["f"])
    if edit == "inf":
        return text.replace(f'"f": {f}', '"f": 1e400')
    if edit == "nan":
        return text.replace(f'"f": {f}', '"f": NaN')
    if edit == "digits":
        return text.replace(f'"f": {f}', '"f": ' + "9" * 5000)
    if edit == "version-digits":
        return text.replace('"version": 1', '"version": 1' + "0" * 4999)
    if edit == "nested":
        return text[:-1] + ', "metadata": {"x": ' + "[" * 100_000 + "]" * 100_000 + "}}"
    raise AssertionError(edit)


@pytest.mark.parametrize("case", sorted(CALIB_CASES))
def test_bad_calibration_files_name_the_file_and_the_key(tmp_path, case):
    p = tmp_path / "bad.json"
    p.write_text(_calib_text(tmp_path, case))
    with pytest.raises(CalibrationFileError) as err:
        load_calibration(p)
    msg = str(err.value)
    assert msg.startswith(f"{p}: ") and "\n" not in msg, msg
    for e in CALIB_CASES[case][1]:
        assert e in msg, msg


def test_sane_calibrations_still_load(tmp_path):
    """The limits are far from real values: a 100000 px wide image, f just below 1e6 px."""
    doc = _good_doc(tmp_path)
    doc["image_size"] = [100000, 1]
    doc["camera"]["f"] = 999999.0
    p = tmp_path / "ok.json"
    p.write_text(json.dumps(doc))
    cal = load_calibration(p)
    assert cal.image_size == (100000, 1) and cal.model.f == 999999.0 and cal.camera_name == "a"


def test_an_oversized_calibration_file_is_refused_before_parsing(tmp_path):
    from panocal.io.calibfile import MAX_CALIBRATION_BYTES

    doc = _good_doc(tmp_path)
    doc["metadata"] = {"pad": "x" * (MAX_CALIBRATION_BYTES + 10)}
    p = tmp_path / "big.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(CalibrationFileError, match=r"big\.json: .*larger than"):
        load_calibration(p)


@pytest.mark.parametrize("case", ["f 1e308", "f 5000 digits", "nested 100k deep", "image_size bools",
                                  "camera_name .."])
def test_cli_reports_a_bad_calibration_in_one_line(tmp_path, case):
    p = tmp_path / "bad.json"
    p.write_text(_calib_text(tmp_path, case))
    assert_one_line(panocal(tmp_path, "info", p), str(p), *CALIB_CASES[case][1])


# ---------------------------------------------------------------------------------------------
# rig layouts
# ---------------------------------------------------------------------------------------------
PAIR = """format = "panocal.rig-layout"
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


def _layout(old, new):
    assert old in PAIR
    return PAIR.replace(old, new)


def _many_cameras(n):
    head = PAIR.split("[[cameras]]")[0]
    cams = "".join(f'\n[[cameras]]\nname = "c{i}"\nposition = [{i * 0.01:.2f}, 0.0, 0.0]\n' for i in range(n))
    return head + cams


LAYOUT_CASES = {
    "camera ..": (_layout('name = "bottom"', 'name = ".."'), "cameras[1].name"),
    "camera .": (_layout('name = "bottom"', 'name = "."'), "cameras[1].name"),
    "camera /x": (_layout('name = "bottom"', 'name = "/x"'), "cameras[1].name"),
    "camera a/b": (_layout('name = "bottom"', 'name = "a/b"'), "cameras[1].name"),
    "camera hidden": (_layout('name = "bottom"', 'name = ".hidden"'), "cameras[1].name"),
    "tx 1e308": (_layout("tz = 0.25", "tz = 1e308"), "dimensions.tz"),
    "dimension inf": (_layout("tz = 0.25", "tz = inf"), "dimensions.tz"),
    "position 1e308": (_layout('position = [0.0, 0.0, "tz"]', "position = [1e308, 0.0, 0.0]"),
                       "cameras[0] (top).position[0]"),
    "position nan": (_layout('position = [0.0, 0.0, "tz"]', "position = [nan, 0.0, 0.0]"),
                     "cameras[0] (top).position[0]"),
    "factor huge": (_layout('"-tz"]', '"-99999999*tz"]'), "cameras[1] (bottom).position[2]"),
    "tilt nan": (_layout("tilt_deg = 0.4", "tilt_deg = nan"), "tolerances.tilt_deg"),
    "tilt 1e308": (_layout("tilt_deg = 0.4", "tilt_deg = 1e308\nmax_derotation_deg = 1e308"),
                   "tolerances.tilt_deg"),
    "derotation absurd": (_layout("tilt_deg = 0.4", "tilt_deg = 0.4\nmax_derotation_deg = 1000.0"),
                          "tolerances.max_derotation_deg"),
    "offset inf": (_layout("offset_mm = 2.0", "offset_mm = inf"), "cameras[1] (bottom).offset_mm"),
    "offset absurd": (_layout("offset_mm = 2.0", "offset_mm = 1e300"), "cameras[1] (bottom).offset_mm"),
    "5000 digits": (_layout("tz = 0.25", "tz = " + "9" * 5000), "not valid TOML"),
    "nested arrays": (_layout("tz = 0.25", "tz = 0.25\nx = " + "[" * 100_000 + "]" * 100_000), "not valid TOML"),
    "too many cameras": (_many_cameras(MAX_CAMERAS + 1), "cameras"),
}


@pytest.mark.parametrize("case", sorted(LAYOUT_CASES))
def test_bad_layouts_name_the_file_and_the_key(tmp_path, case):
    text, key = LAYOUT_CASES[case]
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(RigLayoutError) as err:
        load_layout(p)
    msg = str(err.value)
    assert msg.startswith(f"{p}: ") and key in msg and "\n" not in msg, msg


def test_the_camera_limit_and_the_size_limit_leave_real_layouts_alone(tmp_path):
    p = tmp_path / "many.toml"
    p.write_text(_many_cameras(MAX_CAMERAS))
    assert len(load_layout(p)) == MAX_CAMERAS
    big = tmp_path / "big.toml"
    big.write_text(PAIR + "#" * MAX_LAYOUT_BYTES)
    with pytest.raises(RigLayoutError, match=r"big\.toml: .*larger than"):
        load_layout(big)


def test_cli_refuses_a_20000_camera_layout_in_one_line_without_the_oom_killer(tmp_path):
    p = tmp_path / "huge.toml"
    p.write_text(_many_cameras(20_000))
    assert p.stat().st_size > 1_000_000
    assert_one_line(panocal(tmp_path, "rig", "feasibility", "--rig", p, "-o", tmp_path / "out", timeout=60), str(p))


def test_cli_refuses_a_layout_of_65_cameras(tmp_path):
    p = tmp_path / "many.toml"
    p.write_text(_many_cameras(MAX_CAMERAS + 1))
    assert_one_line(panocal(tmp_path, "rig", "feasibility", "--rig", p, "-o", tmp_path / "out", timeout=60),
                    str(p), "cameras", str(MAX_CAMERAS))


@pytest.mark.parametrize("case", ["camera ..", "tx 1e308", "tilt nan"])
def test_cli_reports_a_bad_layout_in_one_line(tmp_path, case):
    text, key = LAYOUT_CASES[case]
    p = tmp_path / "bad.toml"
    p.write_text(text)
    assert_one_line(panocal(tmp_path, "rig", "feasibility", "--rig", p, "-o", tmp_path / "out", timeout=60),
                    str(p), key)
    assert not (tmp_path / "out").exists()


def test_rig_check_refuses_a_non_finite_or_absurd_pose_instead_of_hanging():
    from panocal.rigs.check import check_rig

    layout = load_layout("vertical-square")
    poses = {n: np.eye(4) for n in layout.names}
    for i, n in enumerate(layout.names):
        poses[n][:3, 3] = layout.centres[i]
    bad = dict(poses)
    bad["b"] = poses["b"].copy()
    bad["b"][0, 3] = 1e308
    with pytest.raises(RigCheckError, match="b: .*T_rig_cam"):
        check_rig(layout, bad)
    bad["b"][0, 3] = np.nan
    with pytest.raises(RigCheckError, match="b: .*T_rig_cam"):
        check_rig(layout, bad)
    assert check_rig(layout, poses).ok


def test_layout_text_from_a_session_is_held_to_the_same_limits():
    """Sessions and the reprocess jobs parse a copy of rig.toml: the same size and camera limits."""
    from panocal.rigs.layout import layout_from_toml

    with pytest.raises(RigLayoutError, match=r"rig\.toml: larger than"):
        layout_from_toml(PAIR + "#" * MAX_LAYOUT_BYTES, "rig.toml")
    with pytest.raises(RigLayoutError, match=rf"rig\.toml: cameras: a layout has at most {MAX_CAMERAS}"):
        layout_from_toml(_many_cameras(MAX_CAMERAS + 1), "rig.toml")
