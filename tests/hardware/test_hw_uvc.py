"""Each attached UVC camera, through UVCDriver (OpenCV, V4L2) as ``panocal capture --driver uvc`` opens it.

``pytest --hardware tests/hardware/test_hw_uvc.py -rs [--uvc-index N ...]``; one test per camera.
The driver reads every setting back from the device (``VideoCapture.get``) and raises
``SettingError`` when it did not take. A control the camera does not have at all (it refuses the
property) skips that test, saying so: capture would refuse that setting the same way.
"""

import math

import cv2
import pytest

from tests.hardware import hw_checks
from panocal.capture.base import CameraSettings, SettingError

pytestmark = pytest.mark.hardware


@pytest.fixture
def uvc(uvc_device):
    from panocal.capture.uvc import UVCDriver

    with UVCDriver(uvc_device) as cam:
        yield cam


def _current(cam, prop, control: str) -> float:
    """What the device reports for a property now (the driver's own read-back); skips if nothing."""
    value = cam._get(prop)
    if not math.isfinite(value):
        pytest.skip(f"{cam.name}: reports no {control} (VideoCapture.get gives {value})")
    return value


def _settings_or_skip(cam, control: str, *values: CameraSettings):
    try:
        return hw_checks.check_settings(cam, *values, metadata=())
    except SettingError as exc:
        if "refused" in str(exc):  # the camera has no such control (set() returned false)
            pytest.skip(f"{cam.name}: no manual {control} control ({exc})")
        raise


def test_uvc_streams_frames_on_the_host_clock(uvc):
    report = hw_checks.check_stream(uvc, n=30, timeout_s=11.0)   # V4L2 reads block up to 10 s
    assert report.rate_hz > 1.0, f"{uvc.name}: {report.rate_hz:.2f} Hz"
    assert report.last.metadata["backend"].upper() == "V4L2", report.last.metadata["backend"]
    assert report.last.image.ndim == 3 and report.last.image.shape[2] == 3, report.shape


def test_uvc_exposure_is_set_and_read_back(uvc):
    _settings_or_skip(uvc, "exposure", CameraSettings(exposure_us=5000), CameraSettings(exposure_us=15000))


def test_uvc_gain_is_set_and_read_back(uvc):
    now = _current(uvc, cv2.CAP_PROP_GAIN, "gain")
    other = now + 1 if now < 1 else now - 1     # native units: the range is the camera's
    _settings_or_skip(uvc, "gain", CameraSettings(gain=other), CameraSettings(gain=now))


def test_uvc_focus_is_set_and_read_back(uvc):
    now = int(round(_current(uvc, cv2.CAP_PROP_FOCUS, "focus")))
    other = now + 10 if now < 10 else now - 10  # V4L2 focus_absolute steps are often 5
    _settings_or_skip(uvc, "focus", CameraSettings(focus=other), CameraSettings(focus=now))


def test_uvc_unplug_and_replug(uvc, uvc_device, prompt):
    hw_checks.check_camera_replug(
        uvc, lambda: prompt.ask(f"Unplug the UVC camera {uvc_device}"),
        lambda: prompt.ask(f"Plug the UVC camera {uvc_device} back in, into the same port"),
        lost_within_s=15.0, attempts=10, backoff_s=0.5)
