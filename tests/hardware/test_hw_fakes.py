"""The camera checks of the hardware tests (hw_checks), run without hardware against synthetic cameras.

A synthetic camera is a real :class:`~panocal.capture.base.Driver` (the interface OAKDriver and
UVCDriver implement), with faults to show: so the checks that a crew runs on its cameras are
exercised here, and shown to catch what they are meant to catch.
"""

import numpy as np
import pytest

from tests.hardware import hw_checks
from panocal.capture.base import CameraSettings
from panocal.capture.synthetic import Faults, SyntheticDriver


def camera(faults=None, fps=200.0):
    return SyntheticDriver("cam", lambda s: np.full((6, 8), s % 256, np.uint8), fps=fps, faults=faults)


def test_stream_check_measures_size_rate_and_drops():
    with camera(Faults(drop=frozenset({5, 6}))) as cam:
        report = hw_checks.check_stream(cam, n=20)
    assert report.shape == (6, 8) and report.frames == 20
    assert report.dropped == 2
    assert 0 < report.rate_hz <= 200 * 19 / 21 * 1.05   # 200 Hz: 19 intervals over 21 frame periods (or longer)


def test_stream_check_finds_timestamps_on_another_clock():
    # e.g. a device clock or Unix time instead of the host monotonic clock: sets could not be formed
    with camera(Faults(latency_ns=-3_600 * 10 ** 9)) as cam:
        with pytest.raises(AssertionError, match="not on the host monotonic clock"):
            hw_checks.check_stream(cam, n=5)


def test_settings_check_reads_back_two_values_from_the_frames():
    with camera() as cam:
        got = hw_checks.check_settings(cam, CameraSettings(exposure_us=5000, gain=200),
                                       CameraSettings(exposure_us=15000, gain=800), metadata=("exposure_us", "gain"))
    assert [(g.exposure_us, g.gain) for g in got] == [(5000, 200), (15000, 800)]


def test_settings_check_finds_a_setting_that_does_not_show_in_the_frames():
    class Ignores(SyntheticDriver):   # says it took the exposure, but the sensor keeps its own
        def _apply(self, settings):
            super()._apply(settings)
            return settings

        def _grab(self, timeout_s):
            frame = super()._grab(timeout_s)
            return type(frame)(frame.image, frame.camera, frame.timestamp_ns, frame.sequence,
                               dict(frame.metadata, exposure_us=10_000))

    with Ignores("cam", lambda s: np.zeros((4, 4), np.uint8), fps=200) as cam:
        with pytest.raises(AssertionError, match=r"exposure_us 5000 asked, frame \d+ reports 10000"):
            hw_checks.check_settings(cam, CameraSettings(exposure_us=5000), metadata=("exposure_us",))


def test_replug_check_reconnects_and_keeps_the_settings():
    faults = Faults(comes_back_after=2)            # two reopening attempts fail before it is back
    with camera(faults) as cam:
        cam.configure(CameraSettings(exposure_us=8000, gain=400))
        steps = []

        def unplug():
            steps.append("unplug")
            faults.unplug_at = 0                   # the next grab finds it gone

        report = hw_checks.check_camera_replug(cam, unplug, lambda: steps.append("replug"), backoff_s=0.01)
    assert steps == ["unplug", "replug"]
    assert report.last.metadata["exposure_us"] == 8000 and report.last.metadata["gain"] == 400


def test_replug_check_fails_when_the_camera_was_not_unplugged():
    with camera() as cam:
        with pytest.raises(AssertionError, match="still delivering frames 0.3 s after it was unplugged"):
            hw_checks.check_camera_replug(cam, lambda: None, lambda: None, lost_within_s=0.3)


def test_uvc_discovery_takes_the_capture_node_of_uvcvideo_cameras_only(tmp_path):
    dev, sysfs = tmp_path / "dev", tmp_path / "sys"
    drivers = tmp_path / "drivers"
    for d in ("uvcvideo", "bcm2835-codec"):
        (drivers / d).mkdir(parents=True)
    nodes = {"video0": ("uvcvideo", 0), "video1": ("uvcvideo", 1),      # a webcam: capture + metadata node
             "video2": ("bcm2835-codec", 0), "video3": ("uvcvideo", 0)}  # a codec, a second webcam
    dev.mkdir()
    for name, (driver, index) in nodes.items():
        (dev / name).touch()
        node = sysfs / name
        (node / "device").mkdir(parents=True)
        (node / "name").write_text("cam\n")
        (node / "index").write_text(f"{index}\n")
        (node / "device" / "driver").symlink_to(drivers / driver)
    (dev / "video4").touch()                                              # no sysfs entry: kept
    assert hw_checks.find_uvc_cameras(dev, sysfs) == [str(dev / n) for n in ("video0", "video3", "video4")]
