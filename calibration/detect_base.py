"""What every stage of board detection shares (``panocal.calibration.detect_base``): the image
helpers that turn what a caller passes (an array or a path) into the grey images the stages work on,
the number of detection threads (:func:`detection_jobs`) and an in-order map over them, and the
ChArUco dictionaries tried to name the markers in view. See :mod:`panocal.calibration.detect`.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ParameterError
from panocal.io.images import read_image

#: The ChArUco dictionaries tried when a board's markers are not found, to name the one in view.
_OTHER_DICTIONARIES = ("DICT_4X4_50", "DICT_5X5_100", "DICT_6X6_250", "DICT_7X7_250", "DICT_ARUCO_ORIGINAL",
                       "DICT_APRILTAG_36h11")


# ---------------------------------------------------------------------------------------------
# image helpers
# ---------------------------------------------------------------------------------------------
def _check_image(image: ArrayLike, name: str = "image") -> NDArray:
    """The image as an array, after the checks :func:`_grey` makes: (H, W), (H, W, 1) or BGR(A)
    (H, W, 3|4), at least 16x16 px, of a depth it reads; else :class:`ParameterError`."""
    img = np.asarray(image)
    if not ((img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (1, 3, 4))) and min(img.shape[:2]) >= 16):
        raise ParameterError(f"detect: {name} must be a (H, W) or (H, W, 3) image of at least 16x16 px, "
                             f"got shape {img.shape}")
    if not (img.dtype in (np.uint8, np.uint16) or np.issubdtype(img.dtype, np.floating)
            or np.issubdtype(img.dtype, np.integer)):
        raise ParameterError(f"detect: {name} must be uint8, uint16 or float, got {img.dtype}")
    return img


def _grey(image: ArrayLike, name: str = "image") -> NDArray:
    """(H, W) float32 grey image in [0, 1] from a grey or BGR(A) uint8/uint16/float image."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        if img.dtype not in (np.uint8, np.uint16, np.float32):
            img = img.astype(np.float32)
        img = cv2.cvtColor(img, code)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim != 2 or min(img.shape) < 16:
        raise ParameterError(f"detect: {name} must be a (H, W) or (H, W, 3) image of at least 16x16 px, "
                             f"got shape {np.asarray(image).shape}")
    if img.dtype == np.uint8:
        return img.astype(np.float32) * (1.0 / 255.0)
    if img.dtype == np.uint16:
        g = img.astype(np.float32)
        top = float(np.percentile(g[::4, ::4], 99.9))
        return g / max(top, 1.0) if top < 0.5 * 65535 else g / 65535.0  # 10/12-bit data in 16-bit words
    if np.issubdtype(img.dtype, np.floating) or np.issubdtype(img.dtype, np.integer):
        g = img.astype(np.float32)
        top = float(np.nanpercentile(g[::4, ::4], 99.9))
        return g / top if top > 1.0 else g
    raise ParameterError(f"detect: {name} must be uint8, uint16 or float, got {img.dtype}")


def _u8(grey: NDArray) -> NDArray:
    """float [0, 1] -> uint8."""
    return np.clip(grey * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _grey8(image: ArrayLike, name: str = "image", *, lazy: bool = False) -> tuple[NDArray | None, NDArray]:
    """(grey, g8): :func:`_grey` of the image and its uint8 version, ``_u8(grey)``.

    For a uint8 image the uint8 grey is the image itself (or OpenCV's grey conversion of it),
    exactly what ``_u8(_grey(...))`` gives back, without the round trip through floats; with
    ``lazy`` the float grey of a uint8 image is not computed (None: a caller computes it when it
    needs it)."""
    img = np.asarray(image)
    if img.dtype == np.uint8:
        g8 = _uint8_grey(_check_image(img, name))
        return (None if lazy else _grey(img, name)), g8
    grey = _grey(img, name)
    return grey, _u8(grey)


def _uint8_grey(img: NDArray) -> NDArray:
    """(H, W) uint8 grey of a uint8 image (grey, or BGR(A) converted by OpenCV) that
    :func:`_grey` accepts."""
    if img.ndim == 2:
        return np.ascontiguousarray(img)
    if img.shape[2] == 1:
        return np.ascontiguousarray(img[..., 0])
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)


def _single_or_many(images) -> list:
    """A list of images from one image or an iterable of images."""
    if isinstance(images, np.ndarray) and (images.ndim == 2 or (images.ndim == 3 and images.shape[2] in (1, 3, 4))):
        return [images]
    if isinstance(images, (str, Path)):
        return [images]
    return list(images)


def _load(image, name: str = "image") -> NDArray:
    if isinstance(image, (str, Path)):
        return read_image(image)  # the header's size checked before decoding
    return np.asarray(image)




def detection_jobs(jobs: int | None = None) -> int:
    """Threads for detecting the board in several images at once: ``jobs``, else
    ``$PANOCAL_JOBS``, else every core this process may run on.

    OpenCV's detectors and most of numpy release the GIL, so threads run them in parallel.

    Raises
    ------
    ParameterError
        For a ``jobs`` or ``$PANOCAL_JOBS`` that is not a whole number from 1 to 1024.
    """
    source = "jobs"
    if jobs is None:
        env = os.environ.get("PANOCAL_JOBS", "").strip()
        if not env:
            try:
                return max(1, len(os.sched_getaffinity(0)))
            except AttributeError:  # not on Linux
                return max(1, os.cpu_count() or 1)
        source, jobs = "$PANOCAL_JOBS", env
    if isinstance(jobs, str):
        n = int(jobs.strip()) if jobs.strip().isdigit() else 0
    elif isinstance(jobs, (int, np.integer)) and not isinstance(jobs, bool):
        n = int(jobs)
    else:
        n = 0
    if not 1 <= n <= 1024:
        where = "" if source.startswith("$") else "detect: "
        raise ParameterError(f"{where}{source} must be a whole number of threads from 1 to 1024, got {jobs!r}")
    return n




def _in_order(fn: Callable, items, jobs: int, progress: Callable[[int, int], None] | None = None) -> list:
    """[fn(item) for item in items] computed in ``jobs`` threads; ``progress(i, n)`` called in the
    calling thread as the results come in, in order. The first exception (in input order) is
    raised once the work already running has stopped; work not yet started is cancelled."""
    items = list(items)
    n = len(items)
    out: list = []
    if jobs <= 1 or n <= 1:
        for i, item in enumerate(items):
            out.append(fn(item))
            if progress is not None:
                progress(i + 1, n)
        return out
    pool = ThreadPoolExecutor(max_workers=min(jobs, n), thread_name_prefix="panocal-detect")
    try:
        futures = [pool.submit(fn, item) for item in items]
        for i, fut in enumerate(futures):
            out.append(fut.result())
            if progress is not None:
                progress(i + 1, n)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return out
