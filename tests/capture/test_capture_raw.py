"""RAW stills: LibRaw (through rawpy) on small DNG files made by fixtures/raw/make_dng.py."""

from __future__ import annotations

import importlib.util
import threading
import time

import cv2
import numpy as np
import pytest

from panocal.capture.base import CaptureError, CaptureTimeout, DeviceNotFound, monotonic_ns
from panocal.capture.raw import RawDriver, RawFileError, decode_raw, read_make_model
from panocal.errors import ParameterError

from panocal.testing import FIXTURES

RAW_DIR = FIXTURES / "raw"
_spec = importlib.util.spec_from_file_location("make_dng", RAW_DIR / "make_dng.py")
make_dng = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_dng)

SCENE = make_dng.SCENE
BLACK, WHITE, FLAT = SCENE["black"], SCENE["white"], SCENE["flat"]
SCALE = 65535 / (WHITE - BLACK)           # LibRaw's linear scale: (counts - black) * SCALE
FLAT_AREA = (slice(36, 46), slice(4, 30))  # away from both patches and the image border


def _interior(sl: tuple[slice, slice], margin: int = 3) -> tuple[slice, slice]:
    return tuple(slice(s.start + margin, s.stop - margin) for s in sl)


def test_committed_fixtures_are_what_the_generator_writes(tmp_path):
    written = make_dng.write_fixtures(tmp_path)
    for p in written:
        committed = RAW_DIR / p.name
        assert committed.read_bytes() == p.read_bytes(), f"{committed} is stale: run fixtures/raw/make_dng.py"
        assert committed.stat().st_size < 50_000


@pytest.mark.parametrize("mode", ["rgb", "grey"])
def test_linear_decode_keeps_ratios(mode):
    img, meta = decode_raw(RAW_DIR / "flat_patches.dng", mode)
    assert img.dtype == np.uint16
    assert img.shape == ((48, 64, 3) if mode == "rgb" else (48, 64))
    flat = img[FLAT_AREA].astype(float)
    p2 = img[_interior(SCENE["patch2"])].astype(float)
    p4 = img[_interior(SCENE["patch4"])].astype(float)
    # flat regions come out flat, on LibRaw's fixed scale (rounded down), the same on every channel
    assert np.ptp(flat) == 0 and np.ptp(p2) == 0 and np.ptp(p4) == 0
    assert flat.flat[0] == pytest.approx(FLAT * SCALE, abs=1)
    # linear: twice (four times) the counts above black give twice (four times) the value
    assert p2.flat[0] / flat.flat[0] == pytest.approx(2.0, abs=1e-3)
    assert p4.flat[0] / flat.flat[0] == pytest.approx(4.0, abs=1e-3)
    assert meta["mode"] == mode and meta["white_balance"] == "none"


def test_scale_does_not_depend_on_the_picture(tmp_path):
    """A bright patch near white must not change the scale (LibRaw's adjust_maximum is off)."""
    img = make_dng.default_scene()
    img[40:48, 0:16] = BLACK + 15000            # 94 % of white
    make_dng.make_dng(tmp_path / "bright.dng", img)
    bright, _ = decode_raw(tmp_path / "bright.dng", "grey")
    plain, _ = decode_raw(RAW_DIR / "flat_patches.dng", "grey")
    assert bright[2:6, 2:30].max() == plain[2:6, 2:30].max() == int(FLAT * SCALE)
    assert bright[43, 6] == pytest.approx(15000 * SCALE, abs=1)


def test_camera_white_balance_option():
    """The fixture's AsShotNeutral (0.5, 1, 2/3) means multipliers R 2, G 1, B 1.5."""
    none, _ = decode_raw(RAW_DIR / "flat_patches.dng", "rgb")
    cam, meta = decode_raw(RAW_DIR / "flat_patches.dng", "rgb", white_balance="camera")
    r, g, b = (cam[FLAT_AREA][..., c].astype(float).mean() for c in range(3))
    assert g == pytest.approx(none[FLAT_AREA][..., 1].mean(), abs=1)
    assert r / g == pytest.approx(2.0, abs=2e-3) and b / g == pytest.approx(1.5, abs=2e-3)
    assert meta["white_balance"] == "camera"
    assert meta["camera_whitebalance"][:3] == pytest.approx([2.0, 1.0, 1.5], abs=1e-3)


@pytest.mark.parametrize("name, pattern", [("flat_patches.dng", "RGGB"), ("bggr.dng", "BGGR")])
def test_mosaic_is_the_raw_counts(name, pattern):
    img, meta = decode_raw(RAW_DIR / name, "mosaic")
    assert img.dtype == np.uint16 and img.shape == (48, 64)
    np.testing.assert_array_equal(img, make_dng.default_scene())
    assert meta["cfa_pattern"] == pattern and meta["channel_order"] == "CFA"
    assert meta["black_level"] == [BLACK] * 4 and meta["white_level"] == WHITE


def test_mosaic_sites_follow_the_pattern(tmp_path):
    """Different counts on each CFA site: the mosaic puts them where the pattern says, and the
    RGB decode sends each site's value to its colour."""
    cfa = np.empty((48, 64), np.uint16)
    levels = {"R": 1000, "G": 2000, "B": 3000}
    for pattern in ("RGGB", "GBRG"):
        for k, c in enumerate(pattern):
            cfa[k // 2::2, k % 2::2] = BLACK + levels[c]
        make_dng.make_dng(tmp_path / "x.dng", cfa, pattern=pattern)
        mosaic, meta = decode_raw(tmp_path / "x.dng", "mosaic")
        assert meta["cfa_pattern"] == pattern
        np.testing.assert_array_equal(mosaic, cfa)
        rgb, _ = decode_raw(tmp_path / "x.dng", "rgb")
        centre = rgb[8:40, 8:56].reshape(-1, 3).astype(float).mean(axis=0)
        assert centre / centre[0] == pytest.approx([1.0, 2.0, 3.0], abs=5e-3)


def test_metadata():
    _, meta = decode_raw(RAW_DIR / "flat_patches.dng")
    assert meta["make"] == "Panocal" and meta["model"] == "SynthCam 1"
    assert meta["iso"] == 200 and meta["exposure_us"] == pytest.approx(8000, abs=0.01)
    assert meta["capture_time"] == "2024-05-01T12:34:56"
    assert meta["black_level"] == [BLACK] * 4 and meta["white_level"] == WHITE
    assert meta["source"] == str(RAW_DIR / "flat_patches.dng")
    _, meta = decode_raw(RAW_DIR / "bggr.dng")
    assert meta["model"] == "SynthCam 2"
    assert meta["iso"] is None and meta["exposure_us"] is None and meta["capture_time_ns"] is None
    assert read_make_model(RAW_DIR / "make_dng.py") == (None, None)


def _bad_files(tmp_path):
    jpeg = tmp_path / "photo.jpg"
    cv2.imwrite(str(jpeg), np.full((16, 16, 3), 128, np.uint8))
    noise = tmp_path / "noise.dng"
    noise.write_bytes(np.random.default_rng(7).bytes(6000))
    text = tmp_path / "notes.cr2"
    text.write_text("not a raw file\n" * 50)
    full = (RAW_DIR / "flat_patches.dng").read_bytes()
    cut = tmp_path / "cut.dng"                  # cut in the middle of the image data
    cut.write_bytes(full[:len(full) - 48 * 64])
    header = tmp_path / "header.dng"            # cut inside the first IFD
    header.write_bytes(full[:60])
    empty = tmp_path / "empty.nef"
    empty.touch()
    return [
        (RAW_DIR / "truncated.dng", "truncated or corrupt RAW data (LibRawIOError)"),
        (cut, "truncated or corrupt RAW data (LibRawIOError)"),
        (header, "truncated or corrupt RAW data (LibRawIOError)"),
        (jpeg, "not a RAW file, or a RAW format LibRaw does not support (LibRawFileUnsupportedError)"),
        (noise, "not a RAW file, or a RAW format LibRaw does not support (LibRawFileUnsupportedError)"),
        (text, "not a RAW file, or a RAW format LibRaw does not support (LibRawFileUnsupportedError)"),
        (empty, "empty file (0 bytes)"),
        (tmp_path / "missing.dng", "no such file"),
        (tmp_path, "is a directory, not a RAW file"),
    ]


@pytest.mark.parametrize("mode", ["rgb", "mosaic"])
def test_bad_files_raise_one_line_raw_file_error(tmp_path, mode):
    for path, what in _bad_files(tmp_path):
        with pytest.raises(RawFileError) as err:
            decode_raw(path, mode)
        assert str(err.value) == f"{path}: {what}"
        assert isinstance(err.value, CaptureError)
        assert err.value.__cause__ is None  # no rawpy traceback chained to it
        assert err.value.__context__ is None or err.value.__suppress_context__


def test_bad_options():
    with pytest.raises(ParameterError, match="mode must be one of rgb, grey, mosaic"):
        decode_raw(RAW_DIR / "flat_patches.dng", "bayer")
    with pytest.raises(ParameterError, match="white_balance"):
        decode_raw(RAW_DIR / "flat_patches.dng", white_balance="auto")
    with pytest.raises(ParameterError, match="either files or folder"):
        RawDriver()


# ---- RawDriver: a list of files --------------------------------------------------------------
def test_driver_over_files(tmp_path):
    files = [RAW_DIR / "flat_patches.dng", RAW_DIR / "bggr.dng"]
    before = time.time_ns()
    t_open = monotonic_ns()
    with RawDriver(files, name="still", mode="grey") as cam:
        frames = list(cam)
        assert cam.exhausted
        with pytest.raises(CaptureTimeout, match=r"^still: no more files \(all 2 taken\)"):
            cam.grab()
    assert [f.sequence for f in frames] == [0, 1]
    assert all(f.camera == "still" and f.image.shape == (48, 64) for f in frames)
    a, b = (f.metadata for f in frames)
    assert a["source"] == str(files[0]) and a["model"] == "SynthCam 1" and a["iso"] == 200
    # the first file records its capture time, the second has none: its mtime stands in
    assert a["timestamp_source"] == "exif" and a["device_timestamp_ns"] == a["capture_time_ns"]
    assert b["timestamp_source"] == "mtime" and b["device_timestamp_ns"] == files[1].stat().st_mtime_ns
    # frame times are the host monotonic clock's (when read); the files' own times are metadata
    assert t_open <= frames[0].timestamp_ns < frames[1].timestamp_ns <= monotonic_ns()
    assert a["device_timestamp_ns"] < before


def test_driver_missing_file_and_bad_file(tmp_path):
    with pytest.raises(DeviceNotFound, match=r"^raw: no such file .*nope\.dng"):
        RawDriver([RAW_DIR / "flat_patches.dng", tmp_path / "nope.dng"]).open()
    with RawDriver([RAW_DIR / "truncated.dng", RAW_DIR / "flat_patches.dng"]) as cam:
        with pytest.raises(RawFileError, match=r"truncated\.dng: truncated"):
            cam.grab()
        assert cam.grab().metadata["source"].endswith("flat_patches.dng")  # the bad one counts as taken


# ---- RawDriver: a watch folder ---------------------------------------------------------------
def test_watch_takes_a_file_written_in_two_halves_once_complete(tmp_path):
    data = make_dng.make_dng()
    target = tmp_path / "IMG_0001.DNG"
    done = {}

    def camera_writes():
        with open(target, "wb") as f:
            f.write(data[: len(data) // 2])
            f.flush()
            time.sleep(0.2)                        # a pause shorter than settle_s
            f.write(data[len(data) // 2:])
        done["t"] = monotonic_ns()

    with RawDriver.watch(tmp_path, "*.dng", settle_s=1.0, poll_s=0.02, mode="mosaic") as cam:
        writer = threading.Thread(target=camera_writes)
        writer.start()
        frame = cam.grab(timeout_s=10)
        t_got = monotonic_ns()
        writer.join()
    # decoded intact, so it was read complete; and only once it had held still for settle_s
    np.testing.assert_array_equal(frame.image, make_dng.default_scene())
    assert frame.metadata["source"] == str(target) and frame.sequence == 0
    assert t_got - done["t"] >= 0.9e9
    # its time is when it reached its final size (on the host clock), not when it settled
    assert abs(frame.timestamp_ns - done["t"]) < 0.3e9


def test_watch_takes_a_half_file_that_stops_growing(tmp_path):
    """The other side of settle_s: a file that stops changing is taken, complete or not; a broken
    one raises RawFileError and is not taken again."""
    data = make_dng.make_dng()
    with RawDriver.watch(tmp_path, "*.dng", settle_s=0.05, poll_s=0.01) as cam:
        (tmp_path / "a.dng").write_bytes(data[: len(data) // 2])
        with pytest.raises(RawFileError, match=r"a\.dng: truncated or corrupt RAW data"):
            cam.grab(timeout_s=5)
        with pytest.raises(CaptureTimeout):
            cam.grab(timeout_s=0.2)


def test_watch_skips_files_already_there_and_already_taken(tmp_path):
    data = make_dng.make_dng()
    (tmp_path / "old.dng").write_bytes(data)
    (tmp_path / "other.jpg").write_bytes(b"\xff\xd8 not a raw")
    with RawDriver.watch(tmp_path, ("*.dng", "*.nef"), settle_s=0.05, poll_s=0.01) as cam:
        t0 = time.monotonic()
        with pytest.raises(CaptureTimeout, match=rf"^raw: no new file matching \*\.dng or \*\.nef in {tmp_path}"):
            cam.grab(timeout_s=0.3)
        assert 0.29 <= time.monotonic() - t0 < 2.0
        (tmp_path / ".partial.dng").write_bytes(data)   # a hidden temporary file: never taken
        (tmp_path / "NEW.DNG").write_bytes(data)        # case-insensitive pattern
        f = cam.grab(timeout_s=5)
        assert f.metadata["source"] == str(tmp_path / "NEW.DNG")
        with pytest.raises(CaptureTimeout):
            cam.grab(timeout_s=0.2)
        # a reconnection keeps what was seen, and takes what came meanwhile
        (tmp_path / "next.dng").write_bytes(data)
        cam.reconnect(attempts=1)
        assert cam.grab(timeout_s=5).metadata["source"] == str(tmp_path / "next.dng")
    with RawDriver.watch(tmp_path, "*.dng", settle_s=0.0, include_existing=True) as cam:
        names = sorted(cam.grab(timeout_s=1).metadata["source"] for _ in range(3))
    assert names == sorted(str(tmp_path / n) for n in ("NEW.DNG", "next.dng", "old.dng"))


def test_watch_missing_folder(tmp_path):
    with pytest.raises(DeviceNotFound, match=r"^raw: no such folder"):
        RawDriver.watch(tmp_path / "nope").open()
