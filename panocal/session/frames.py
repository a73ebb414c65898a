"""What a session records: a :class:`Frame` (one camera's image) and a :class:`CaptureSet` (one
moment across a rig), on the host monotonic clock (:func:`monotonic_ns`).

The capture drivers hand these out (``panocal.capture.base`` re-exports them as part of the driver
interface); the session format stores and reads them back, so they live with the format and
reading a session needs no driver package.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

__all__ = ["Frame", "CaptureSet", "monotonic_ns"]


def monotonic_ns() -> int:
    """The host clock every frame timestamp is on (``time.monotonic_ns``), ns."""
    return time.monotonic_ns()


@dataclass(frozen=True, eq=False)
class Frame:
    """One image from one camera.

    Attributes
    ----------
    image : (H, W) or (H, W, C) image, uint8 or uint16 (RAW stills: linear 16-bit).
    camera : name of the camera (the rig layout's name where there is a rig).
    timestamp_ns : capture time on the host monotonic clock (:func:`monotonic_ns`), ns.
    sequence : the device's frame counter; a gap means frames were dropped.
    metadata : anything else the device reports (``exposure_us``, ``gain``, ``focus``,
        ``device_id``, ``device_timestamp_ns``, ``source``...); JSON-serialisable values.
    """

    image: NDArray
    camera: str
    timestamp_ns: int
    sequence: int
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "metadata", MappingProxyType(dict(self.metadata)))

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.image.shape)


@dataclass(frozen=True, eq=False)
class CaptureSet:
    """The frames of one moment across a rig.

    Attributes
    ----------
    index : the set's number in its session (0, 1, ...).
    frames : camera name -> frame, for the cameras that delivered one.
    cameras : every camera of the rig, in the rig's order (delivered or not).
    timestamp_ns : the set's time: the trigger pulse's host time for hardware-triggered sets,
        otherwise the median of the frames' timestamps, ns.
    skew_ns : spread (max - min) of the frames' timestamps, ns.
    trigger : the trigger pulse number, or None for software-grouped sets.
    dropped : camera name -> frames dropped just before this set (sequence gaps).
    """

    index: int
    frames: Mapping[str, Frame]
    cameras: tuple[str, ...]
    timestamp_ns: int
    skew_ns: int = 0
    trigger: int | None = None
    dropped: Mapping[str, int] = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "frames", MappingProxyType(dict(self.frames)))
        object.__setattr__(self, "dropped", MappingProxyType(dict(self.dropped)))
        object.__setattr__(self, "cameras", tuple(self.cameras))

    @property
    def missing(self) -> tuple[str, ...]:
        """Cameras of the rig that have no frame in this set."""
        return tuple(c for c in self.cameras if c not in self.frames)

    @property
    def complete(self) -> bool:
        return not self.missing

    @classmethod
    def from_frames(cls, index: int, frames: Mapping[str, Frame], cameras, *, trigger: int | None = None,
                    timestamp_ns: int | None = None, dropped: Mapping[str, int] | None = None) -> "CaptureSet":
        """A set from its frames; the timestamp and skew are computed from them."""
        ts = np.array([f.timestamp_ns for f in frames.values()], dtype=np.int64)
        skew = int(ts.max() - ts.min()) if ts.size else 0
        if timestamp_ns is None:
            timestamp_ns = int(np.median(ts)) if ts.size else monotonic_ns()
        return cls(index=index, frames=frames, cameras=tuple(cameras), timestamp_ns=int(timestamp_ns),
                   skew_ns=skew, trigger=trigger, dropped=dropped or {})
