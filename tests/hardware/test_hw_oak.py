"""Each attached OAK (depthai 3), through OAKDriver as ``panocal capture --driver oak`` opens it.

``pytest --hardware tests/hardware/test_hw_oak.py -rs [--oak-id ID ...]``; one test per device.
"""

import pytest

from tests.hardware import hw_checks
from panocal.capture.base import CameraSettings, SettingError

pytestmark = pytest.mark.hardware


@pytest.fixture
def oak(oak_id):
    from panocal.capture.oak import OAKDriver

    with OAKDriver(oak_id, name=f"oak-{oak_id}") as cam:
        yield cam


def test_oak_streams_frames_on_the_host_clock(oak, oak_id):
    report = hw_checks.check_stream(oak, n=30)
    meta = report.last.metadata
    assert meta["device_id"] == oak.device_info.device_id
    assert oak_id in (oak.device_info.device_id, oak.device_info.name)
    assert report.rate_hz > 1.0, f"{oak.name}: {report.rate_hz:.2f} Hz"
    # capture counts drops and warns; losing more frames than it delivers means the host cannot keep up
    assert report.dropped < report.frames, f"{oak.name}: {report.dropped} frames dropped for {report.frames} " \
        "delivered (a lower --fps, or a faster USB port)"


def test_oak_exposure_and_iso_are_set_and_read_back(oak):
    # two different values each, so a camera that ignores its controls cannot pass by chance;
    # the driver checks them in the frames' metadata (ImgFrame.getExposureTime / getSensitivity)
    hw_checks.check_settings(oak, CameraSettings(exposure_us=5000, gain=200),
                             CameraSettings(exposure_us=15000, gain=800), metadata=("exposure_us", "gain"))


def test_oak_focus_is_set_and_read_back(oak):
    try:
        oak.configure(CameraSettings(focus=60))
    except SettingError as exc:
        if "fixed-focus" in str(exc):
            pytest.skip(f"{oak.name}: fixed-focus lens on {oak.socket.name} (no focus to set)")
        raise
    hw_checks.check_settings(oak, CameraSettings(focus=60), CameraSettings(focus=180), metadata=("focus",))


def test_oak_unplug_and_replug(oak, oak_id, prompt):
    oak.configure(CameraSettings(exposure_us=8000, gain=400))
    report = hw_checks.check_camera_replug(
        oak, lambda: prompt.ask(f"Unplug the OAK {oak_id}"),
        lambda: prompt.ask(f"Plug the OAK {oak_id} back in (same port or another)"),
        lost_within_s=10.0, attempts=10, backoff_s=0.5)
    assert report.last.metadata["device_id"] == oak.device_info.device_id
