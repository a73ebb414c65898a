"""Versioned JSON calibration files: round trips, and a clear error for every kind of bad file."""

import json

import numpy as np
import pytest

from panocal.errors import CalibrationFileError
from panocal.io import FORMAT_VERSION, Calibration, load_calibration, save_calibration
from panocal.models import HyperbolicCamera, PanoramaCamera

CAM = HyperbolicCamera(a=0.015, b=0.0125, f=900.0, cx=639.5, cy=640.25, rim_radius=0.035, hole_radius=90.0,
                       distortion=(0.01, 0.0, 0.0, 0.0))


def test_round_trip_keeps_model_and_results(tmp_path):
    calib = Calibration(model=CAM, camera_name="a", image_size=(1280, 1280), sigma={"f": 0.8, "cx": 0.1},
                        rms_px=0.21, views=[{"file": "v1.png", "used": True, "rms_px": 0.2},
                                            {"file": "v2.png", "used": False, "reason": "board not found"}],
                        metadata={"board": "checkerboard 9x6"})
    path = save_calibration(tmp_path / "cam_a.json", calib)
    back = load_calibration(path)
    assert back.model == CAM and np.array_equal(back.model.params, CAM.params)
    assert back == calib
    d = json.loads(path.read_text())
    assert d["format"] == "panocal.calibration" and d["version"] == FORMAT_VERSION
    assert d["mirror"]["e"] == pytest.approx(CAM.e)
    assert d["units"]["a"] == "m" and d["units"]["f"] == "px"
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind


def test_a_one_sigma_beyond_the_format_s_bound_is_written_as_unknown_and_the_file_loads(tmp_path):
    """Sweep camera 19404 (an equisolid fisheye of 184 degrees at 3168 x 2376 px, called a hyperbola):
    panocal calibrate wrote f = 81367 ± 6.7e6 px, and its own reader refused the file ("'sigma.f'
    must be < 1e+06"). Such a 1-sigma, like an infinite one, is written as null and read as unknown."""
    calib = Calibration(model=CAM, sigma={"f": 6.7432e6, "b_over_a": float("inf"), "cx": 0.1})
    path = save_calibration(tmp_path / "c.json", calib)
    d = json.loads(path.read_text())
    assert d["sigma"] == {"f": None, "b_over_a": None, "cx": 0.1}
    back = load_calibration(path)
    assert np.isnan(back.sigma["f"]) and np.isnan(back.sigma["b_over_a"]) and back.sigma["cx"] == 0.1


def test_bare_model_round_trip(tmp_path):
    pano = PanoramaCamera.full_turn(2048, 0.3, -1.1, projection="cylindrical")
    assert load_calibration(save_calibration(tmp_path / "p.json", pano)).model == pano


def _write(tmp_path, content):
    path = tmp_path / "bad.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return path


def _good():
    return Calibration(model=CAM).to_json_dict()


def _with(**changes):
    d = _good()
    for key, value in changes.items():
        sec, _, name = key.partition("__")
        if name:
            if value is None:
                del d[sec][name]
            else:
                d[sec][name] = value
        else:
            d[sec] = value
    return d


@pytest.mark.parametrize("content, message", [
    ("", "not valid JSON"),
    ("{\"format\": ", "not valid JSON"),
    ([1, 2, 3], "not a panocal calibration"),
    ({"model": "hyperbolic"}, "not a panocal calibration"),
    (_with(version=2), "version 2 is newer than this panocal"),
    (_with(version="1"), "'version' must be an integer"),
    (_with(model="fisheye"), "unknown camera model 'fisheye'"),
    (_with(mirror__a=None), "missing key 'mirror.a'"),
    (_with(mirror="oops"), "missing section 'mirror'"),
    (_with(camera__f="900"), "'camera.f' must be a number"),
    (_with(camera__f=-5.0), "f must be > 0"),
    (_with(mirror__e=1.0), "'mirror.e' = 1.0 is inconsistent"),
    (_with(units={"a": "mm"}), "'a' is in 'mm', but model 'hyperbolic' expects 'm'"),
    (_with(image_size=[1280]), "'image_size' must be"),
    (_with(views={"file": "x"}), "'views' must be a list"),
])
def test_bad_files_give_one_clear_error_naming_the_file(tmp_path, content, message):
    path = _write(tmp_path, content)
    with pytest.raises(CalibrationFileError) as err:
        load_calibration(path)
    assert str(err.value).startswith(str(path) + ": ")
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_missing_and_binary_files(tmp_path):
    with pytest.raises(CalibrationFileError, match="nope.json: cannot read"):
        load_calibration(tmp_path / "nope.json")
    path = tmp_path / "img.json"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(CalibrationFileError, match="img.json: not a text file"):
        load_calibration(path)
