"""OAKDriver against depthai's own host-side pipeline (the fake OAK of oak_fakes.py):
discovery, frames and settings."""

from __future__ import annotations

import time

import numpy as np
import pytest

dai = pytest.importorskip("depthai")

from tests.capture.oak_fakes import ID_A, ID_B, Command, FakeDevice, controls_with  # noqa: E402
from panocal.capture.base import CameraSettings, CaptureTimeout, DeviceNotFound, SettingError, monotonic_ns  # noqa: E402
from panocal.capture.oak import OAKDriver, ns_from_timedelta  # noqa: E402


# ---- discovery ------------------------------------------------------------------------------------
def test_list_devices_reports_id_name_state(bus):
    devices = OAKDriver.list_devices()
    assert [(d.device_id, d.name, d.state) for d in devices] == [(ID_A, "1.1", "X_LINK_UNBOOTED"),
                                                                   (ID_B, "1.2", "X_LINK_UNBOOTED")]
    assert devices[0].protocol == "X_LINK_USB_VSC" and devices[0].platform == "X_LINK_MYRIAD_X"
    bus.devices[ID_A].present = False
    assert [d.device_id for d in OAKDriver.list_devices()] == [ID_B]


def test_open_by_id_by_name_and_first(bus, make):
    with make(ID_B, name="cam1") as cam:
        f = cam.grab()
        assert f.metadata["device_id"] == ID_B and cam.device_info.device_id == ID_B
    assert bus.devices[ID_A].connects == 0 and bus.devices[ID_B].connects == 1
    with make("1.1") as cam:  # the USB name works as well
        assert cam.grab().metadata["device_id"] == ID_A
    with make(None) as cam:  # the first connected device
        assert cam.name == "oak" and cam.grab().metadata["device_id"] == ID_A


def test_open_unknown_id_raises_device_not_found_naming_it(bus, make):
    cam = make("DEADBEEF", name="left")
    with pytest.raises(DeviceNotFound, match=r"^left: OAK device DEADBEEF not found; connected: 18443010A1B2C3D400"):
        cam.open()
    assert not cam.is_open
    bus.devices[ID_A].present = bus.devices[ID_B].present = False
    with pytest.raises(DeviceNotFound, match="no OAK device connected"):
        make(None).open()


# ---- frames ---------------------------------------------------------------------------------------
def test_frames_carry_image_camera_timestamp_sequence_metadata(bus, make):
    dev = bus.devices[ID_A]
    with make(ID_A, name="front") as cam:
        t0 = monotonic_ns()
        frames = [cam.grab() for _ in range(5)]
        t1 = monotonic_ns()
    for f in frames:
        assert f.camera == "front"
        assert f.image.dtype == np.uint8 and f.image.shape == (48, 64, 3)  # BGR (H, W, 3)
        assert np.all(f.image[..., 0] == f.sequence % 256)  # this frame's own pixels, channels in order
        assert np.array_equal(f.image[0, :, 1], np.arange(64) * 3 % 256)
        assert np.array_equal(f.image[:, 0, 2], np.arange(48) * 5 % 256)
        m = f.metadata
        assert m["exposure_us"] == 8_000 and m["iso"] == 200 and m["lens_position"] == 100
        assert m["device_id"] == ID_A and m["socket"] == "CAM_A" and m["fsync"] == "NONE"
        # timestamps: host monotonic clock, at the start of the exposure (end - exposure time)
        assert f.timestamp_ns == (dev.ends_us[f.sequence] - 8_000) * 1000
        assert t0 - 1e9 < f.timestamp_ns < t1
        assert m["device_timestamp_ns"] == f.timestamp_ns - dev.boot_offset_us * 1000
    seqs = [f.sequence for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == 5
    assert all(b.timestamp_ns > a.timestamp_ns for a, b in zip(frames, frames[1:]))
    # the full sensor resolution was asked for
    assert dev.requests[0].resolution is None and dev.requests[0].socket == dai.CameraBoardSocket.CAM_A


def test_timestamp_at_end_and_middle_of_exposure(bus, make):
    dev = bus.devices[ID_A]
    with make(timestamp_at="end") as cam:
        f = cam.grab()
    assert f.timestamp_ns == dev.ends_us[f.sequence] * 1000
    assert f.metadata["device_timestamp_ns"] == f.timestamp_ns - dev.boot_offset_us * 1000
    with make(timestamp_at="middle") as cam:
        g = cam.grab()
    assert g.timestamp_ns == (dev.ends_us[g.sequence] - 4_000) * 1000


@pytest.mark.parametrize("frame_type", ["GRAY8", "NV12"])
def test_mono_socket_gives_grey_images(bus, make, frame_type):
    bus.devices[ID_A].mono = True
    bus.devices[ID_A].frame_type = frame_type
    with make(socket="CAM_B") as cam:
        f = cam.grab()
    assert f.image.shape == (48, 64) and f.image.dtype == np.uint8
    assert np.abs(f.image[5].astype(int) - np.arange(64) * 3 % 256).max() <= (0 if frame_type == "GRAY8" else 3)
    assert f.metadata["socket"] == "CAM_B" and f.metadata["frame_type"] == frame_type
    assert bus.devices[ID_A].requests[0].socket == dai.CameraBoardSocket.CAM_B


def test_nv12_frames_come_out_as_bgr(bus, make):
    bus.devices[ID_A].frame_type = "NV12"
    with make() as cam:
        f = cam.grab()
    assert f.image.shape == (48, 64, 3) and f.metadata["frame_type"] == "NV12"
    # NV12 is lossy (4:2:0 chroma); the mean colour survives
    assert abs(float(f.image[..., 1].mean()) - float((np.arange(64) * 3 % 256).mean())) < 20


def test_timeout_raises_capture_timeout(bus, make):
    with make() as cam:
        cam.grab()
        bus.devices[ID_A].paused.set()
        time.sleep(0.05)
        while cam._frames.tryGet() is not None:  # drain what is queued
            pass
        t = time.monotonic()
        with pytest.raises(CaptureTimeout, match=rf"^oak-{ID_A}: OAK {ID_A}: no frame within 0.2 s"):
            cam.grab(timeout_s=0.2)
        assert 0.15 < time.monotonic() - t < 1.0
        bus.devices[ID_A].paused.clear()
        cam.grab()


def test_dropped_frames_show_as_sequence_gaps(bus, make):
    bus.devices[ID_A].drop = {4, 5}  # the sensor skips two frames
    with make(queue_size=32) as cam:  # a queue long enough that the host drops none
        seqs = [cam.grab().sequence]
        while seqs[-1] < 8:
            seqs.append(cam.grab().sequence)
    assert seqs == [s for s in range(seqs[0], 9) if s not in (4, 5)]
    gaps = [b - a for a, b in zip(seqs, seqs[1:])]
    assert gaps.count(3) == 1 and gaps.count(1) == len(gaps) - 1


def test_host_queue_overflow_shows_as_sequence_gap(bus, make):
    with make(queue_size=2) as cam:
        a = cam.grab()
        time.sleep(0.3)  # ~30 frames made, the queue keeps the 2 newest
        b = cam.grab()
    assert b.sequence - a.sequence > 3


# ---- settings -------------------------------------------------------------------------------------
def test_configure_sends_camera_control_and_reads_back(bus, make):
    dev = bus.devices[ID_A]
    with make() as cam:
        cam.grab()
        got = cam.configure(CameraSettings(exposure_us=5_000, gain=400, focus=120))
        assert got == CameraSettings(exposure_us=5_000, gain=400.0, focus=120) == cam.settings
        (ae,) = controls_with(dev, Command.AE_MANUAL)
        assert ns_from_timedelta(ae.getExposureTime()) == 5_000_000 and ae.getSensitivity() == 400
        (lens,) = controls_with(dev, Command.MOVE_LENS)
        assert lens.getLensPosition() == 120
        m = cam.grab().metadata
        assert (m["exposure_us"], m["iso"], m["lens_position"]) == (5_000, 400, 120)
        # exposure alone keeps the ISO the camera has
        got = cam.configure(CameraSettings(exposure_us=2_500))
        assert got.exposure_us == 2_500 and got.gain == 400.0
        assert controls_with(dev, Command.AE_MANUAL)[-1].getSensitivity() == 400


def test_configure_exposure_alone_freezes_the_current_iso(bus, make):
    dev = bus.devices[ID_A]
    with make() as cam:
        got = cam.configure(CameraSettings(exposure_us=3_000))
        assert got == CameraSettings(exposure_us=3_000, gain=200.0)
        assert controls_with(dev, Command.AE_MANUAL)[-1].getSensitivity() == 200
        assert not controls_with(dev, Command.MOVE_LENS, timeout_s=0.05)


def test_refused_settings_raise_setting_error(bus, make):
    dev = bus.devices[ID_A]
    with make(name="cam0") as cam:
        cam.configure(CameraSettings(exposure_us=4_000, gain=100))
        # the sensor clamps the exposure to its frame time: it did not take
        with pytest.raises(SettingError, match=r"^cam0: OAK .*exposure_us 50000 asked, the camera reports 33000"):
            cam.configure(CameraSettings(exposure_us=50_000))
        assert cam.settings.exposure_us == 4_000  # unchanged after a refusal
        # out of range: refused before anything is sent
        n = len(dev.received)
        with pytest.raises(SettingError, match=r"^cam0: gain must be an ISO in \[100, 1600\], got 3200"):
            cam.configure(CameraSettings(gain=3200))
        with pytest.raises(SettingError, match="focus must be a lens position"):
            cam.configure(CameraSettings(focus=300))
        assert len(dev.received) == n


def test_focus_on_a_fixed_focus_camera_is_refused(bus, make):
    bus.devices[ID_B] = dev = FakeDevice(ID_B, "1.2", has_autofocus=False)
    with make(ID_B, name="wide") as cam:
        with pytest.raises(SettingError, match="^wide: the camera on CAM_A has a fixed-focus lens"):
            cam.configure(CameraSettings(focus=90))
    assert not controls_with(dev, Command.MOVE_LENS, timeout_s=0.05)


def test_focus_that_does_not_move_raises(bus, make):
    bus.devices[ID_A].lens_works = False  # the motor is stuck
    with make(settle_frames=4) as cam:
        with pytest.raises(SettingError, match="lens position 90 asked, the camera reports 100 after 4 frames"):
            cam.configure(CameraSettings(focus=90))


def test_resolution_rebuilds_the_pipeline(bus, make):
    dev = bus.devices[ID_A]
    with make() as cam:
        got = cam.configure(CameraSettings(resolution=(32, 24)))
        assert got.resolution == (32, 24) and cam.grab().shape == (24, 32, 3)
    assert [r.resolution for r in dev.requests] == [None, (32, 24)] and dev.connects == 2
