"""A tethered RAW camera's watch folder, through RawDriver.watch as ``panocal capture --driver raw`` uses it.

``pytest --hardware tests/hardware/test_hw_raw.py -rs --raw-folder DIR [--raw-pattern '*.cr2']``.
The camera sets its own exposure and ISO; what panocal reads back is what the file records
(LibRaw's metadata), so these tests check that it is there and that this panocal's LibRaw decodes
the camera's files linearly.
"""

import math
import time

import numpy as np
import pytest

from panocal.capture.base import CaptureTimeout, monotonic_ns
from panocal.capture.raw import RawDriver

pytestmark = pytest.mark.hardware


def check_raw_frame(frame, folder):
    """A decoded still as calibration needs it: linear 16-bit RGB with its levels and exposure."""
    img, meta = frame.image, frame.metadata
    assert img.dtype == np.uint16 and img.ndim == 3 and img.shape[2] == 3, (img.dtype, img.shape)
    assert img.max() > 0, f"{meta['source']}: the decoded image is black"
    assert meta["white_level"] > max(meta["black_level"]), (meta["white_level"], meta["black_level"])
    for key in ("iso", "exposure_us"):
        value = meta[key]
        assert value is None or (math.isfinite(value) and value > 0), f"{meta['source']}: {key} = {value}"
    assert meta["iso"] is not None and meta["exposure_us"] is not None, \
        f"{meta['source']}: the file records no ISO ({meta['iso']}) or exposure ({meta['exposure_us']})"
    assert meta["device_id"] == str(folder)
    assert meta["capture_time_ns"] is not None and meta["timestamp_source"] in ("exif", "mtime")


def test_raw_files_in_the_folder_decode(raw_folder, raw_pattern):
    with RawDriver.watch(raw_folder, raw_pattern, settle_s=0.0, include_existing=True, name="raw") as cam:
        try:
            frame = cam.grab(timeout_s=2.0)
        except CaptureTimeout:
            pytest.skip(f"no RAW file matching {raw_pattern} in {raw_folder} yet: take one picture first")
    check_raw_frame(frame, raw_folder)


def test_raw_watch_takes_a_new_shot(raw_folder, raw_pattern, prompt):
    with RawDriver.watch(raw_folder, raw_pattern, name="raw") as cam:
        t0 = monotonic_ns()
        prompt.say(f"Take one picture with the camera tethered to {raw_folder} "
                   f"(waiting {prompt.timeout_s:g} s)")
        started = time.monotonic()
        try:
            frame = cam.grab(timeout_s=prompt.timeout_s)
        except CaptureTimeout:
            pytest.fail(f"no new RAW file matching {raw_pattern} in {raw_folder} within {prompt.timeout_s:g} s "
                        "of the prompt: is the camera tethered to this folder?", pytrace=False)
    assert frame.timestamp_ns >= t0, "the frame is from a file older than the prompt"
    assert time.monotonic() - started >= cam.settle_s
    check_raw_frame(frame, raw_folder)
