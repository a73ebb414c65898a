"""Duplicate views: the rule the wizard refuses them by and ``calibrate`` drops them by.

Two detections of a board are *near duplicates* when the mean distance between the corners they
share (:func:`corner_distance`, at least ``min_common`` of them) is at most a threshold, by default
:data:`DUPLICATE_FRACTION` (2 %) of the image's shorter side (:func:`duplicate_threshold_px`). A
repeated view adds no information, but a least-squares fit counts it as if it did: 100 copies of
12 board images gave f +-0.42 px against +-0.69 px for the 12 alone. So :func:`find_duplicates`
keeps the first view of each group (in input order) and names, for every other, the view it
repeats. The wizard (:mod:`panocal.wizard.session`) refuses a new view by that rule at 2 % (a view
so near another adds little: the crew is asked for another pose); ``calibrate`` drops only repeats
of the same pose, at :data:`REPEAT_FRACTION` (0.25 %): a near view is still a view.

Identical images are found before any detection, by a hash of their pixels (:func:`identical_images`).

Pixels are (x, y) with (0, 0) at the centre of the top-left pixel.
"""

from __future__ import annotations

import hashlib
import math
from typing import Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.calibration.result import Detection
from panocal.errors import check_shape

__all__ = ["DUPLICATE_FRACTION", "REPEAT_FRACTION", "duplicate_threshold_px", "corner_distance", "find_duplicates",
           "identical_images"]

#: default near-duplicate threshold, as a fraction of the image's shorter side
DUPLICATE_FRACTION = 0.02


#: ``calibrate``'s threshold, as a fraction of the shorter side (at least 1 px): a repeat of the same
#: pose (a second exposure, a re-encoded copy: corners within a few tenths of a pixel), not a view
#: the wizard would refuse for adding little. Two poses 10 px apart in a 608 px image are two views
#: (random sweep camera 1007: dropped at 2 %, one view fewer than OpenCV's pipeline used).
REPEAT_FRACTION = 0.0025


def duplicate_threshold_px(image_size: tuple[int, int], duplicate_px: float | None = None, *,
                           fraction: float = DUPLICATE_FRACTION) -> float:
    """The near-duplicate threshold, px: ``duplicate_px``, or ``fraction`` (default 2 %, the
    wizard's) of the shorter side of ``image_size`` (width, height) px, at least 1 px.

    >>> duplicate_threshold_px((1280, 960))
    19.2
    >>> duplicate_threshold_px((1280, 960), fraction=REPEAT_FRACTION)
    2.4
    """
    return float(duplicate_px) if duplicate_px is not None else max(1.0, fraction * min(image_size))


def corner_distance(q_a: ArrayLike, ids_a: ArrayLike, q_b: ArrayLike, ids_b: ArrayLike, *,
                    n_corners: int | None = None, min_common: int = 4) -> float:
    """Mean distance between the corners two detections share, px (inf when they share too few).

    ``q_a`` (N, 2) and ``q_b`` (M, 2) are corner pixels, ``ids_a`` (N,) and ``ids_b`` (M,) their
    board indices. With ``n_corners`` (a checkerboard's corner count), the board's half turn is
    allowed for: a plain checkerboard's ids are known only up to it, so the smaller of the distances
    with ids ``i`` and ``n_corners - 1 - i`` is taken.

    Examples
    --------
    >>> q = np.array([[0.0, 0], [1, 0], [2, 0], [3, 0]])
    >>> corner_distance(q, [0, 1, 2, 3], q + [0, 2], [0, 1, 2, 3])
    2.0
    >>> corner_distance(q[::-1], [0, 1, 2, 3], q, [0, 1, 2, 3], n_corners=4)
    0.0
    """
    qa = check_shape(q_a, "N,2", "q_a")
    qb = check_shape(q_b, "N,2", "q_b")
    ia = np.asarray(ids_a, dtype=int).reshape(-1)
    ib = np.asarray(ids_b, dtype=int).reshape(-1)
    best = math.inf
    turns = [ib] if n_corners is None else [ib, n_corners - 1 - ib]
    for jb in turns:
        common, xa, xb = np.intersect1d(ia, jb, return_indices=True)
        if len(common) < min_common:
            continue
        best = min(best, float(np.mean(np.linalg.norm(qa[xa] - qb[xb], axis=1))))
    return best


def find_duplicates(detections: Sequence[Detection], threshold_px: float, *,
                    n_corners: int | None = None) -> dict[int, tuple[int, float]]:
    """Near-duplicate views among found detections: ``{index: (index of the kept view it repeats,
    corner distance px)}``; the first of each group (in order) is kept.

    Detections not found are ignored. Each view is compared with the views kept so far only.

    >>> q = np.array([[0.0, 0], [10, 0], [0, 10], [10, 10]])
    >>> d = [Detection("a", True, q, np.arange(4)), Detection("b", True, q + 0.3, np.arange(4)),
    ...      Detection("c", True, q + 50, np.arange(4))]
    >>> {k: (j, round(e, 2)) for k, (j, e) in find_duplicates(d, 5.0).items()}
    {1: (0, 0.42)}
    """
    kept: list[int] = []
    out: dict[int, tuple[int, float]] = {}
    for k, d in enumerate(detections):
        if not d.found:
            continue
        best_j, best_d = -1, math.inf
        for j in kept:
            e = corner_distance(d.corners_px, d.ids, detections[j].corners_px, detections[j].ids, n_corners=n_corners)
            if e < best_d:
                best_j, best_d = j, e
        if best_d <= threshold_px:
            out[k] = (best_j, best_d)
        else:
            kept.append(k)
    return out


def identical_images(images: Mapping[str, NDArray]) -> dict[str, str]:
    """Images whose pixels (shape, dtype and values) equal an earlier one's: ``{name: name of the
    first}``, by a BLAKE2 hash of each image.

    >>> a = np.zeros((4, 4), np.uint8)
    >>> identical_images({"a": a, "b": a.copy(), "c": a + 1})
    {'b': 'a'}
    """
    first: dict[bytes, str] = {}
    out: dict[str, str] = {}
    for name, img in images.items():
        arr = np.ascontiguousarray(img)
        h = hashlib.blake2b(f"{arr.shape}{arr.dtype.str}".encode(), digest_size=20)
        h.update(memoryview(arr).cast("B"))
        key = h.digest()
        if key in first:
            out[name] = first[key]
        else:
            first[key] = name
    return out
