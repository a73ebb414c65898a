"""Recorded capture sessions that survive a crash: MCAP segments, a manifest, the rig's files.

A session is a folder::

    SESSION/
      manifest.json          what the session holds: format version, cameras, status, and for each
                             segment its file, bytes and crc32, and for each set its segment,
                             complete flag and timestamps; replaced atomically after every set
      rig.toml               copy of the rig layout (when one was given)
      calib/<camera>.json    copies of the cameras' calibrations (when given)
      segments/000000.mcap   the images and the set records, in MCAP files of at most
      segments/000001.mcap   ``segment_sets`` sets or ``segment_bytes`` bytes each
      ...

Why this layout
---------------
* **MCAP with the ``ros2`` profile, so ROS 2 tools and Foxglove read it** (``rosbags``,
  ``mcap-ros2-support``; both in the tests). Every channel is CDR with a ``ros2msg``
  schema, the real ROS 2 definitions with their dependencies concatenated as rosbag2 writes them:

  - ``/<camera>/image``: ``sensor_msgs/msg/Image``, ``frame_id`` the camera's name;
  - ``/<camera>/camera_info``: ``sensor_msgs/msg/CameraInfo``, one per image (same stamp and
    frame), for each camera whose calibration is a central hyperbolic model of that image size:
    Mei's unified model, ``distortion_model = "mei"``, ``d = [xi, k1, k2, p1, p2]``,
    ``k = [fx, 0, cx, 0, fy, cy, 0, 0, 1]`` with ``fy = -fx`` (see :func:`camera_info` for exactly
    what the fields hold and why);
  - ``/tf_static``: ``tf2_msgs/msg/TFMessage``, once at the start of every segment (before its first
    set, offered transient-local like rosbag2 records it): parent ``rig``, one child per camera whose
    calibration has ``T_rig_cam`` (:func:`rig_transform`);
  - ``/panocal/set``: the per-set record (index, time, skew, trigger, drops, missing cameras, the
    frames' timestamps, sequence numbers, metadata and crc32) as JSON text in a
    ``std_msgs/msg/String`` (its JSON schema is in the channel's metadata), written *after* the set's
    images and camera infos: a set is complete exactly when its set record is there.

  **Clocks.** Log times, publish times and header stamps are on the wall clock (ns since 1970,
  UTC), so tools show the date of the take: ``wall = created_unix_ns + (monotonic -
  created_monotonic_ns)``, through the pair of clock readings taken when the session was created
  (in the manifest's ``clock`` and the segment's ``panocal.session`` metadata; repair keeps it).
  A message's log time is its set's time, an image's header stamp and publish time its frame's
  capture time. The host monotonic clock the capture works in stays in the set records
  (``timestamp_ns`` of the set and of each frame) and in the manifest, and is what
  :class:`SessionReader` gives back. Every segment also carries the rig layout and calibrations as
  attachments and the session's description as a metadata record, so a lone segment explains
  itself. (Sessions written before the ``ros2`` profile, with JSON set records and monotonic log
  times, still read.)
* **Crash safety by construction.** Each image is its own MCAP chunk (with its CRC), the set record
  another; after every set the segment is fsync'd, so everything written is readable by a stream
  reader even though the footer (summary, indexes) only comes when the segment is closed. A writer
  killed mid-set leaves a readable prefix and a torn tail that the readers recognise and
  :func:`repair_session` cuts off. On a full disk the set being written is cut off the file
  (``ftruncate``) and a small reserve file is released so the footer and the manifest still fit.
* **Segments** bound the loss from a damaged file, keep each file below file-system limits, and
  let tools open a part of a long session; finished segments are never written again.
* **The manifest** is the fast index (``panocal session info`` reads nothing else) and the record
  of how the session ended (``complete``, ``interrupted``, ``device-lost``, ``disk-full``,
  ``failed``; ``recording`` while it is written, so a session whose writer died says so). It is
  written to a temporary file, fsync'd and renamed over the old one, so it is always whole; it may
  lag the segments by one set after a crash, and :func:`repair_session` rebuilds it from them.
* **Integrity**: the crc32 of every image's bytes is computed once while writing (it also gives
  the chunk CRC and the segment's running crc32 without a second pass) and stored in the set
  record, so :func:`verify_session` names the set and camera of a damaged image.
* **Damage costs only what it touches.** The readers trust a record's length only when the record's
  own length fields agree with it; at a damaged record they resynchronise on the next sound chunk
  (one holding a message and followed by its message index), so a flipped header byte loses at most
  the set it is in. :func:`repair_session` never destroys its input: it builds the repaired files
  beside the session, verifies them, swaps them in (journalled, so a killed repair is finished by the
  next) and keeps every file it replaced as ``<file>.orig``. Every name and number read from a
  manifest or a set record is checked (camera names with :func:`panocal.io.names.check_name`)
  before it is used.
* **Speed**: images are written straight from the array's buffer (``writev`` of the small MCAP/CDR
  headers and a memoryview of the pixels; no copy into a chunk buffer, which mcap's own Writer
  would make several times), each image's crc32 is computed by a worker thread while its pixels
  are written (zlib-ng's vectorised crc32, :func:`crc32`; the chunk CRC is filled in once known),
  write-back of each image is started at once (``sync_file_range`` on Linux) so the disk works
  while the next one is handed over, and the manifest is written while the segment is fsync'd
  (renamed in once both are on disk). Little CPU beyond the kernel's copies, so a competing load
  (a live view) slows recording little: ``bench/record.py`` measures it.

The API::

    with SessionWriter("run1", cameras=["a", "b"], rig_layout="rig.toml",
                       calibrations={"a": "a.json", "b": "b.json"}) as w:
        for cs in capture_sets:          # panocal.capture.base.CaptureSet
            w.write_set(cs)              # durable when it returns; DiskFullError on a full disk
    # leaving the block: close("complete"), or "disk-full" / "interrupted" / "device-lost" /
    # "failed" after an exception
    r = SessionReader("run1"); cs = r.read_set(0)      # frames with the original arrays
    verify_session("run1").problems                    # one line each, naming file, set, camera
    repair_session("run1"); export_session("run1", "out")

While a session is written its folder also holds ``.reserve``, a file of a few MiB released to
make room for closing when the disk fills up, and the writer holds an advisory lock (``flock``) on
the folder, so that :func:`repair_session` refuses a session that is still being recorded.
"""

from __future__ import annotations

import copy
import csv
import ctypes
import errno
import io
import json
import math
import os
import re
import shutil
import struct
import sys
import time
import uuid
import zlib
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from panocal.capture.base import CaptureSet, Frame
from panocal.errors import PanocalError
from panocal.io.atomic import atomic_write_bytes

__all__ = [
    "SessionError", "DiskFullError", "SessionWriter", "SessionReader", "VerifyReport", "RepairReport",
    "ExportReport", "verify_session", "repair_session", "export_session", "encode_image", "decode_image",
    "RosImage", "image_encoding", "crc32_combine", "STATUSES", "FORMAT_VERSION", "IMAGE_SCHEMA", "SET_TOPIC",
    "CAMERA_INFO_SCHEMA", "TF_SCHEMA", "TF_STATIC_TOPIC", "RIG_FRAME", "camera_info", "encode_camera_info",
    "encode_tf_message", "rig_transform", "encode_string", "set_record_json", "STRING_SCHEMA",
]

FORMAT_NAME = "panocal-session"
FORMAT_VERSION = 1
#: how a session ended; "recording" while it is being written (or when its writer died)
STATUSES = ("complete", "interrupted", "device-lost", "disk-full", "failed")
RECORDING = "recording"
SET_TOPIC = "/panocal/set"
MANIFEST = "manifest.json"
SEGMENTS = "segments"
RESERVE = ".reserve"
REPAIR_TMP = ".repair"
REPAIR_BACKUP = ".repair-backup"
_DISK_FULL = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
_CAMERA_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")  # as panocal.io.names.check_name, which the readers use
Progress = Callable[[str, int, int], None]

#: ROS 2 sensor_msgs/msg/Image with its dependencies, in the concatenated form rosbag2 writes
IMAGE_SCHEMA = """\
# This message contains an uncompressed image
# (0, 0) is at top-left corner of image

std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data

================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

#: ROS 2 std_msgs/msg/String: the set records' JSON
STRING_SCHEMA = "string data\n"

#: ROS 2 sensor_msgs/msg/CameraInfo with its dependencies (concatenated as rosbag2 writes them)
CAMERA_INFO_SCHEMA = """\
# Meta information for a camera (panocal: the unified model of the camera's calibration, see
# panocal.capture.session.camera_info)

std_msgs/Header header
uint32 height
uint32 width
string distortion_model
float64[] d
float64[9] k
float64[9] r
float64[12] p
uint32 binning_x
uint32 binning_y
sensor_msgs/RegionOfInterest roi

================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec

================================================================================
MSG: sensor_msgs/RegionOfInterest
uint32 x_offset
uint32 y_offset
uint32 height
uint32 width
bool do_rectify
"""

#: ROS 2 tf2_msgs/msg/TFMessage with its dependencies (concatenated as rosbag2 writes them)
TF_SCHEMA = """\
geometry_msgs/TransformStamped[] transforms

================================================================================
MSG: geometry_msgs/TransformStamped
std_msgs/Header header
string child_frame_id
geometry_msgs/Transform transform

================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec

================================================================================
MSG: geometry_msgs/Transform
geometry_msgs/Vector3 translation
geometry_msgs/Quaternion rotation

================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z

================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
"""

#: the distortion_model of the CameraInfo messages: Mei's unified model, d = [xi, k1, k2, p1, p2]
UNIFIED_DISTORTION_MODEL = "mei"
TF_STATIC_TOPIC = "/tf_static"
RIG_FRAME = "rig"
#: how rosbag2 records /tf_static (transient local, reliable, keep last 1), so ``ros2 bag play``
#: republishes it latched
_TF_STATIC_QOS = ("- history: 1\n  depth: 1\n  reliability: 1\n  durability: 1\n"
                  "  deadline:\n    sec: 9223372036\n    nsec: 854775807\n"
                  "  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n  liveliness: 1\n"
                  "  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n"
                  "  avoid_ros_namespace_conventions: false\n")
#: the camera's ROS frame (its frame_id) from its mirror frame: a half turn about x, p_cam = F p_mirror
_F_CAM_MIRROR = np.diag([1.0, -1.0, -1.0])

SET_SCHEMA = {
    "title": "panocal.SetRecord",
    "description": "One synchronised capture set; written after its images, so the set is complete when this is present.",
    "type": "object",
    "properties": {
        "index": {"type": "integer", "description": "the set's number in its session"},
        "timestamp_ns": {"type": "integer", "description": "the set's time (host monotonic clock), ns"},
        "skew_ns": {"type": "integer", "description": "spread of the frames' timestamps, ns"},
        "trigger": {"type": ["integer", "null"], "description": "trigger pulse number"},
        "dropped": {"type": "object", "additionalProperties": {"type": "integer"}},
        "cameras": {"type": "array", "items": {"type": "string"}},
        "missing": {"type": "array", "items": {"type": "string"}},
        "complete": {"type": "boolean"},
        "frames": {"type": "object", "additionalProperties": {
            "type": "object",
            "properties": {
                "timestamp_ns": {"type": "integer"}, "sequence": {"type": "integer"},
                "shape": {"type": "array", "items": {"type": "integer"}}, "dtype": {"type": "string"},
                "encoding": {"type": "string"}, "crc32": {"type": "integer"}, "metadata": {"type": "object"},
            },
        }},
    },
    "required": ["index", "timestamp_ns", "frames"],
}


class SessionError(PanocalError):
    """A session could not be written or read. The message starts with the session's or file's path."""


class DiskFullError(SessionError):
    """The disk filled up (ENOSPC, EDQUOT or EFBIG) while writing a set: that set was discarded,
    everything before it is intact, and the writer can still be closed (status ``disk-full``)."""


# ---- crc32 -------------------------------------------------------------------------------------

try:  # zlib-ng's SIMD crc32 (PCLMULQDQ/VPCLMULQDQ): ~16 GB/s against zlib 1.2's 1.5-3.5 GB/s
    from zlib_ng.zlib_ng import crc32 as _crc32
except ImportError:  # pragma: no cover - zlib-ng is a dependency; zlib gives the same values
    _crc32 = zlib.crc32


def crc32(data, value: int = 0) -> int:
    """``zlib.crc32(data, value)``, bit for bit (CRC-32/ISO-HDLC, the one of MCAP and of every
    crc32 in a session), through zlib-ng's vectorised code when it is installed.

    The writer computes one per image (48 MB per set of four 12-megapixel cameras): with zlib's
    own that was the writer's main CPU cost, which decides its speed while another process takes
    a core. Releases the GIL for large buffers, as zlib's does.

    >>> crc32(b"123456789") == zlib.crc32(b"123456789") == 0xCBF43926
    True
    """
    return _crc32(data, value)


def _gf2_times(mat: list[int], vec: int) -> int:
    s = 0
    i = 0
    while vec:
        if vec & 1:
            s ^= mat[i]
        vec >>= 1
        i += 1
    return s


def _gf2_square(mat: list[int]) -> list[int]:
    return [_gf2_times(mat, mat[n]) for n in range(32)]


_ZERO_OPS: list[list[int]] = []


def _zero_op(k: int) -> list[int]:
    """The crc32 operator appending 2**k zero bytes (zlib's crc32_combine matrices, cached)."""
    if not _ZERO_OPS:
        odd = [0xEDB88320] + [1 << (n - 1) for n in range(1, 32)]  # one zero bit
        m = _gf2_square(_gf2_square(_gf2_square(odd)))  # 2, 4, 8 bits = one byte
        _ZERO_OPS.append(m)
    while len(_ZERO_OPS) <= k:
        _ZERO_OPS.append(_gf2_square(_ZERO_OPS[-1]))
    return _ZERO_OPS[k]


def crc32_combine(crc1: int, crc2: int, len2: int) -> int:
    """crc32 of A + B from crc32(A), crc32(B) and len(B) (as zlib's ``crc32_combine``).

    >>> a, b = b"panoramic ", b"catadioptric"
    >>> crc32_combine(zlib.crc32(a), zlib.crc32(b), len(b)) == zlib.crc32(a + b)
    True
    """
    k = 0
    while len2:
        if len2 & 1:
            crc1 = _gf2_times(_zero_op(k), crc1)
        len2 >>= 1
        k += 1
    return crc1 ^ crc2


# ---- CDR: sensor_msgs/msg/Image ----------------------------------------------------------------

#: ROS image encoding -> (dtype, channels)
_ENCODINGS: dict[str, tuple[str, int]] = {
    "mono8": ("uint8", 1), "mono16": ("uint16", 1),
    "bgr8": ("uint8", 3), "rgb8": ("uint8", 3), "bgra8": ("uint8", 4), "rgba8": ("uint8", 4),
    "bgr16": ("uint16", 3), "rgb16": ("uint16", 3), "bgra16": ("uint16", 4), "rgba16": ("uint16", 4),
    **{f"bayer_{p}{b}": ("uint8" if b == 8 else "uint16", 1) for p in ("rggb", "bggr", "gbrg", "grbg") for b in (8, 16)},
    **{f"{b}UC{c}": ("uint8" if b == 8 else "uint16", c) for b in (8, 16) for c in (1, 2, 3, 4)},
}
_CDR_LE = b"\x00\x01\x00\x00"


def image_encoding(image: NDArray, requested: str | None = None) -> str:
    """The ROS encoding of a uint8/uint16 (H, W[, C]) image: ``mono8``, ``mono16``, ``bgr8``,
    ``16UC3``, ``bgra8``...; ``requested`` (e.g. ``"rgb8"``, ``"bayer_rggb8"``) when it fits.

    >>> image_encoding(np.zeros((2, 3, 3), np.uint16))
    '16UC3'
    """
    channels = 1 if image.ndim == 2 else int(image.shape[2])
    dt = np.dtype(image.dtype).name
    if requested in _ENCODINGS and _ENCODINGS[requested] == (dt, channels):
        return requested
    default = {("uint8", 1): "mono8", ("uint16", 1): "mono16", ("uint8", 3): "bgr8", ("uint8", 4): "bgra8"}
    return default.get((dt, channels), f"{8 if dt == 'uint8' else 16}UC{channels}")


def _cdr_str(buf: bytearray, s: str) -> None:
    buf += b"\0" * (-len(buf) % 4)
    b = s.encode("utf-8")
    buf += struct.pack("<I", len(b) + 1) + b + b"\0"


def _image_prefix(stamp_ns: int, frame_id: str, height: int, width: int, encoding: str, is_bigendian: int,
                  step: int, n_data: int) -> bytes:
    """The CDR bytes of an Image message up to (not including) its pixel data."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    if not -2**31 <= sec < 2**31:
        raise ValueError(f"stamp {stamp_ns} ns does not fit a ROS Time (int32 seconds)")
    body = bytearray(struct.pack("<iI", sec, nanosec))  # alignment counts from here (after the header)
    _cdr_str(body, frame_id)
    body += b"\0" * (-len(body) % 4)
    body += struct.pack("<II", height, width)
    _cdr_str(body, encoding)
    body += struct.pack("<B", is_bigendian)
    body += b"\0" * (-len(body) % 4)
    body += struct.pack("<II", step, n_data)
    return _CDR_LE + bytes(body)


def _byte_view(image: NDArray) -> memoryview:
    return memoryview(image).cast("B") if image.size else memoryview(b"")


def _image_layout(image: NDArray) -> tuple[int, int, int, int]:
    """height, width, is_bigendian, step of a C-contiguous image."""
    h, w = int(image.shape[0]), int(image.shape[1])
    big = int(image.dtype.byteorder == ">" or (image.dtype.byteorder == "=" and sys.byteorder == "big"))
    return h, w, big, int(image.strides[0]) if image.size else w * image.itemsize * (image.shape[2] if image.ndim == 3 else 1)


def encode_image(image: NDArray, frame_id: str, stamp_ns: int, encoding: str | None = None) -> bytes:
    """A CDR-encoded (little-endian, with its 4-byte encapsulation header) ``sensor_msgs/msg/Image``.

    >>> msg = encode_image(np.arange(6, dtype=np.uint8).reshape(2, 3), "a", 1_500_000_000)
    >>> m = decode_image(msg); (m.frame_id, m.stamp_ns, m.height, m.width, m.encoding, m.step, bytes(m.data))
    ('a', 1500000000, 2, 3, 'mono8', 3, b'\\x00\\x01\\x02\\x03\\x04\\x05')
    """
    img = np.ascontiguousarray(image)
    h, w, big, step = _image_layout(img)
    enc = image_encoding(img, encoding)
    return _image_prefix(stamp_ns, frame_id, h, w, enc, big, step, img.nbytes) + _byte_view(img).tobytes()


@dataclass(frozen=True)
class RosImage:
    """A decoded ``sensor_msgs/msg/Image``; ``data`` is a view into the message bytes."""

    stamp_ns: int
    frame_id: str
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: memoryview
    data_offset: int  # where the pixel bytes start in the message

    def to_array(self, shape: Sequence[int] | None = None, dtype: str | None = None) -> NDArray:
        """The pixels as an array of ``dtype`` and ``shape`` (default: from the encoding), a copy."""
        dt_name, channels = _ENCODINGS.get(self.encoding, ("uint8", max(1, self.step // max(self.width, 1))))
        dt = np.dtype(dtype or dt_name).newbyteorder(">" if self.is_bigendian else "<")
        if shape is None:
            shape = (self.height, self.width) if channels == 1 else (self.height, self.width, channels)
        arr = np.frombuffer(self.data, dtype=dt).reshape(tuple(shape))
        return arr.astype(arr.dtype.newbyteorder("="), copy=True)


class _Short(Exception):
    """The buffer ends before the field being read."""


def _parse_image_prefix(buf) -> tuple[dict, int, int]:
    """Fields of a CDR Image message up to its data; returns (fields, data offset, data length)."""
    mv = memoryview(buf)
    if len(mv) < 12:
        raise _Short
    if bytes(mv[:2]) != b"\x00\x01":
        raise ValueError(f"not little-endian CDR (encapsulation {bytes(mv[:4]).hex()})")
    o = 4

    def align(o):
        return o + (-(o - 4) % 4)

    def u32(o):
        if o + 4 > len(mv):
            raise _Short
        return struct.unpack_from("<I", mv, o)[0]

    def string(o):
        o = align(o)
        n = u32(o)
        if n == 0 or o + 4 + n > len(mv):
            if n == 0:
                raise ValueError("bad CDR string length 0")
            raise _Short
        return bytes(mv[o + 4:o + 3 + n]).decode("utf-8"), o + 4 + n

    sec, nanosec = struct.unpack_from("<iI", mv, o)
    o += 8
    frame_id, o = string(o)
    o = align(o)
    height, width = u32(o), u32(o + 4)
    o += 8
    encoding, o = string(o)
    if o + 1 > len(mv):
        raise _Short
    is_bigendian = mv[o]
    o = align(o + 1)
    step, n = u32(o), u32(o + 4)
    o += 8
    return (dict(stamp_ns=sec * 1_000_000_000 + nanosec, frame_id=frame_id, height=height, width=width,
                 encoding=encoding, is_bigendian=is_bigendian, step=step), o, n)


def decode_image(data) -> RosImage:
    """Decode a CDR ``sensor_msgs/msg/Image`` (see :func:`encode_image`); raises ``ValueError``."""
    try:
        fields, off, n = _parse_image_prefix(data)
    except _Short:
        raise ValueError("Image message cut short") from None
    except struct.error as exc:
        raise ValueError(f"Image message cut short ({exc})") from None
    mv = memoryview(data)
    if off + n > len(mv):
        raise ValueError(f"Image message cut short: {n} data bytes announced, {len(mv) - off} present")
    return RosImage(**fields, data=mv[off:off + n], data_offset=off)


# ---- CDR: sensor_msgs/msg/CameraInfo and tf2_msgs/msg/TFMessage ------------------------------------

class _Cdr:
    """Little-endian CDR (XCDR1, as ROS 2's rmw writes it); alignment counts from after the 4-byte
    encapsulation header."""

    def __init__(self):
        self.b = bytearray()

    def align(self, n: int) -> None:
        self.b += b"\0" * (-len(self.b) % n)

    def u32(self, *v: int) -> None:
        self.align(4)
        self.b += struct.pack(f"<{len(v)}I", *v)

    def f64(self, *v: float) -> None:
        self.align(8)
        self.b += struct.pack(f"<{len(v)}d", *v)

    def string(self, s: str) -> None:
        _cdr_str(self.b, s)

    def header(self, stamp_ns: int, frame_id: str) -> None:
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        if not -2**31 <= sec < 2**31:
            raise ValueError(f"stamp {stamp_ns} ns does not fit a ROS Time (int32 seconds)")
        self.align(4)
        self.b += struct.pack("<iI", sec, nanosec)
        self.string(frame_id)

    def message(self) -> bytes:
        return _CDR_LE + bytes(self.b)


def camera_info(calibration, width: int | None = None, height: int | None = None) -> dict | None:
    """The fields of the ``sensor_msgs/msg/CameraInfo`` equivalent to a calibration, or None when it
    has none (not a central hyperbolic camera: another model, or a lens misalignment).

    ``calibration`` is a :class:`panocal.io.calibfile.Calibration` or a
    :class:`~panocal.models.HyperbolicCamera`; ``width``, ``height`` (px) default to its
    ``image_size``. The fields describe Mei's unified model exactly as cv2.omnidir (and Kalibr's
    ``omni`` + ``radtan``) use it, for points in the camera's ROS frame (``frame_id`` = the camera's
    name), which is the mirror frame turned half a turn about its x axis (``p_cam = diag(1, -1, -1)
    p_mirror``: z from the mirror's focus towards the lens, a proper rotation so that tf can carry it):

    * ``distortion_model`` = ``"mei"``; ``d`` = [xi, k1, k2, p1, p2]: the mirror parameter and
      omnidir's radial (k1, k2) and tangential (p1, p2) coefficients;
    * ``k`` = [fx, 0, cx, 0, fy, 0, 0, 0, 1] (row-major 3x3, px) with fx = gamma, **fy = -gamma**:
      a mirror image has odd parity, so in a right-handed camera frame one focal length is negative;
      pixel (0, 0) is the centre of the top-left pixel (ROS's convention too);
    * ``r`` = identity, ``p`` = [k | 0] (no rectification: the image is the raw mirror image).

    Then ``cv2.omnidir.projectPoints(p_cam, 0, 0, K, xi, [k1, k2, p1, p2])`` gives the pixel that
    panocal's model gives for ``p_mirror``. The unified model also images directions the mirror does
    not reflect: only the annulus between the lens' hole and the mirror's rim holds image.

    >>> from panocal.models import HyperbolicCamera
    >>> ci = camera_info(HyperbolicCamera(a=0.015, b=0.0125, f=900.0, cx=639.5, cy=639.5), 1280, 1280)
    >>> ci["distortion_model"], round(ci["d"][0], 4), ci["k"][4] == -ci["k"][0] < 0
    ('mei', 0.9082, True)
    """
    model = getattr(calibration, "model", calibration)
    size = getattr(calibration, "image_size", None)
    # every catadioptric family converts to the unified model; a misaligned (non-central) lens does not
    if not callable(getattr(model, "opencv_params", None)) or any(getattr(model, "misalignment", ())):
        return None
    if width is None or height is None:
        if size is None:
            return None
        width, height = size
    ocv = model.opencv_params()
    (g, _, cx), _, _ = ocv["K"].tolist()
    k1, k2, p1, p2 = ocv["D"][0].tolist()
    # p_cam = F p_mirror = (x, -y, -z) where omnidir's frame has p_cv = (x, y, -z): the y of the
    # normalised point changes sign, so fy and p1 do
    values = [float(ocv["xi"][0, 0]), k1, k2, -p1, p2]
    k = [g, 0.0, cx, 0.0, -g, float(model.cy), 0.0, 0.0, 1.0]
    if not all(math.isfinite(v) for v in values + k):
        return None
    return {"height": int(height), "width": int(width), "distortion_model": UNIFIED_DISTORTION_MODEL,
            "d": values, "k": k, "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
            "p": [k[0], 0.0, k[2], 0.0, 0.0, k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0]}


def encode_camera_info(info: Mapping, frame_id: str, stamp_ns: int) -> bytes:
    """A CDR-encoded ``sensor_msgs/msg/CameraInfo`` of the fields of :func:`camera_info`."""
    c = _Cdr()
    c.header(stamp_ns, frame_id)
    c.u32(int(info["height"]), int(info["width"]))
    c.string(info["distortion_model"])
    c.u32(len(info["d"]))
    if info["d"]:
        c.f64(*info["d"])
    c.f64(*info["k"])
    c.f64(*info["r"])
    c.f64(*info["p"])
    c.u32(0, 0)  # binning
    c.u32(0, 0, 0, 0)  # roi: the whole image
    c.b += b"\0"  # do_rectify: false
    return c.message()


def rig_transform(T_rig_cam) -> tuple[list[float], list[float]]:
    """The tf transform (translation [x, y, z] in the calibration's length unit, rotation quaternion
    [x, y, z, w]) from the rig frame to a camera's ROS frame (see :func:`camera_info`), from its
    ``T_rig_cam`` (4, 4): mirror frame -> rig frame.

    >>> rig_transform(np.eye(4))
    ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    """
    from scipy.spatial.transform import Rotation

    T = np.asarray(T_rig_cam, dtype=float)
    R = T[:3, :3] @ _F_CAM_MIRROR
    q = Rotation.from_matrix(R).as_quat()
    q = -q if q[3] < 0 else q
    return [float(v) for v in T[:3, 3]], [float(v) + 0.0 for v in q]


def encode_tf_message(transforms: Sequence[tuple[str, str, Sequence[float], Sequence[float]]], stamp_ns: int) -> bytes:
    """A CDR-encoded ``tf2_msgs/msg/TFMessage`` of (parent frame, child frame, translation [x, y, z],
    rotation [x, y, z, w]) transforms, all stamped ``stamp_ns``."""
    c = _Cdr()
    c.u32(len(transforms))
    for parent, child, t, q in transforms:
        c.header(stamp_ns, parent)
        c.string(child)
        c.f64(*t)
        c.f64(*q)
    return c.message()


def encode_string(text: str) -> bytes:
    """A CDR-encoded ``std_msgs/msg/String`` (how a set record's JSON is carried, see the module doc)."""
    c = _Cdr()
    c.string(text)
    return c.message()


def set_record_json(data: bytes) -> bytes:
    """The JSON text of a set record message: a CDR ``std_msgs/msg/String`` (sessions written since
    the ros2 profile), or bare JSON (older sessions); ValueError when it is neither."""
    data = bytes(data)
    if data[:1] == b"{":
        return data
    if len(data) < 9 or data[:4] != _CDR_LE:
        raise ValueError("neither JSON nor a CDR std_msgs/msg/String")
    n = struct.unpack_from("<I", data, 4)[0]
    if not (n >= 1 and 8 + n <= len(data) <= 8 + n + 3 and data[7 + n] == 0):
        raise ValueError(f"its CDR string length ({n}) does not match its {len(data)} bytes")
    return data[8:7 + n]


def _ros_calibration(data: bytes, source: str) -> tuple[dict | None, list | None]:
    """(camera_info fields without the image size, T_rig_cam) of a calibration file's bytes; None
    for what it does not give (or when it is not a panocal calibration: the session keeps the file
    anyway)."""
    from panocal.io.calibfile import calibration_from_dict
    from panocal.io.limits import load_json_text

    try:
        cal = calibration_from_dict(load_json_text(data.decode("utf-8")), source)
        info = camera_info(cal, 1, 1)
    except (PanocalError, ValueError, UnicodeDecodeError):
        return None, None
    if info is not None:
        info["size"] = tuple(cal.image_size) if cal.image_size is not None else None
    return info, (None if cal.T_rig_cam is None else np.asarray(cal.T_rig_cam, dtype=float).tolist())


# ---- MCAP records --------------------------------------------------------------------------------

from mcap.data_stream import ReadDataStream, RecordBuilder  # noqa: E402
from mcap.opcode import Opcode  # noqa: E402
from mcap.records import (  # noqa: E402
    Attachment, AttachmentIndex, Channel, ChunkIndex, DataEnd, Footer, Header, Metadata, MetadataIndex, Schema,
    Statistics, SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
_KNOWN_OPCODES = {int(o) for o in Opcode}
_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel id, sequence, log time, publish time
_MSG_INDEX_ONE = struct.Struct("<BQHIQQ")  # opcode, length, channel id, array bytes, (log time, offset)


def _record_bytes(*records) -> bytes:
    b = RecordBuilder()
    for r in records:
        r.write(b)
    return b.end()


def _jsonable(v):
    """Frame metadata as JSON: numpy scalars and arrays become numbers and lists, non-finite floats
    None, anything else unknown its str()."""
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, np.generic):
        return _jsonable(v.item())
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if v is None or isinstance(v, (bool, int, str)):
        return v
    return str(v)


def _compressor(kind: str):
    """A function (pieces, total) -> list of compressed pieces for one chunk."""
    if kind == "zstd":
        import zstandard

        cctx = zstandard.ZstdCompressor(level=1)

        def zstd(pieces, total):
            c = cctx.compressobj(size=total)
            out = [c.compress(p) for p in pieces]
            out.append(c.flush())
            return [p for p in out if p]

        return zstd
    if kind == "lz4":
        import lz4.frame

        def lz4f(pieces, total):
            c = lz4.frame.LZ4FrameCompressor()
            out = [c.begin(source_size=total)] + [c.compress(p) for p in pieces]
            out.append(c.flush())
            return [p for p in out if p]

        return lz4f
    return None


def _decompress(kind: str, data: bytes, size: int) -> bytes:
    if kind == "":
        return data
    if kind == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unknown chunk compression {kind!r}")


def _start_writeback_fn():
    """``sync_file_range(fd, off, n, SYNC_FILE_RANGE_WRITE)`` on Linux (starts write-back without
    waiting), else None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.sync_file_range
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return lambda fd, off, n: fn(fd, off, n, 2)


_start_writeback = _start_writeback_fn()


def _writev_all(fd: int, bufs: list) -> int:
    """Write every buffer (in order, at the file position); returns the byte count."""
    views = [memoryview(b).cast("B") for b in bufs if len(memoryview(b).cast("B"))]
    total = sum(v.nbytes for v in views)
    while views:
        n = os.writev(fd, views[:1024])
        if n <= 0:
            raise OSError(errno.EIO, "write returned 0")
        while views and n >= views[0].nbytes:
            n -= views[0].nbytes
            views.pop(0)
        if views and n:
            views[0] = views[0][n:]
    return total


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _lock_session(path: Path) -> int | None:
    """An exclusive advisory lock on the session folder (held by a writer or a repair), or None
    when another process holds it. Released when the fd is closed or the process dies. Where
    ``flock`` does not exist, -1 (no locking)."""
    try:
        import fcntl
    except ImportError:
        return -1
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def _unlock_session(fd: int | None) -> None:
    if fd is not None and fd >= 0:
        os.close(fd)


def _utc_iso(unix_ns: int) -> str:
    return datetime.fromtimestamp(unix_ns / 1e9, tz=timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


# ---- writing -------------------------------------------------------------------------------------

class _Segment:
    """One MCAP file being written: its running offset and crc32, and what its summary will need."""

    def __init__(self, path: Path, number: int, compression: str):
        self.path = path
        self.number = number
        self.name = f"{SEGMENTS}/{path.name}"
        self.compression = "" if compression == "none" else compression
        self.compress = _compressor(compression)
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
        self.offset = 0
        self.crc = 0
        self.chunks: list[tuple] = []  # (start, length, channel, log time, msg index offset, msg index length, compressed, uncompressed)
        self.schemas: list[Schema] = []
        self.channels: list[Channel] = []
        self.attachment_indexes: list[AttachmentIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.sets = 0
        self.first_set: int | None = None
        self.last_set: int | None = None
        self.data_end = 0  # offset after the last complete set (or after the header)
        self.finished = False
        self.deferred: list | None = None  # chunks whose CRC is still to be filled in (see settle)
        self.statics = False  # whether /tf_static was written (before the segment's first set)

    # pieces: (buffer, crc32 of it or None to compute)
    def write(self, pieces: list[tuple[Any, int | None]]) -> int:
        assert not self.deferred, "settle() the chunks written with a future crc first"
        n = _writev_all(self.fd, [p for p, _ in pieces])
        crc = self.crc
        for p, c in pieces:
            crc = crc32(p, crc) if c is None else crc32_combine(crc, c, memoryview(p).nbytes)
        self.crc = crc
        self.offset += n
        return n

    def mark(self) -> tuple:
        self.settle()
        return (self.offset, self.crc, len(self.chunks), self.sets, self.first_set, self.last_set, self.data_end,
                self.statics)

    def rollback(self, mark: tuple) -> None:
        """Cut the file back to ``mark`` (the space of what came after is freed)."""
        (self.offset, self.crc, n_chunks, self.sets, self.first_set, self.last_set, self.data_end, self.statics) = mark
        del self.chunks[n_chunks:]
        self.deferred = None
        os.ftruncate(self.fd, self.offset)
        os.lseek(self.fd, self.offset, os.SEEK_SET)

    def start(self, library: str, schemas, channels, metadata: Metadata, attachments: list[Attachment]) -> None:
        pieces = [MAGIC, _record_bytes(Header(profile="ros2", library=library))]
        self.schemas, self.channels = list(schemas), list(channels)
        pieces.append(_record_bytes(*self.schemas, *self.channels))
        at = sum(len(p) for p in pieces)
        rec = _record_bytes(metadata)
        self.metadata_indexes.append(MetadataIndex(offset=at, length=len(rec), name=metadata.name))
        pieces.append(rec)
        at += len(rec)
        for a in attachments:
            rec = _record_bytes(a)
            self.attachment_indexes.append(AttachmentIndex(offset=at, length=len(rec), log_time=a.log_time,
                                                           create_time=a.create_time, data_size=len(a.data),
                                                           name=a.name, media_type=a.media_type))
            pieces.append(rec)
            at += len(rec)
        self.write([(p, None) for p in pieces])
        self.data_end = self.offset

    def add_message(self, channel: int, sequence: int, log_time: int, publish_time: int, head: bytes,
                    body: memoryview | None = None, body_crc=None, *, compress: bool = True) -> None:
        """One message as its own chunk (``head`` + ``body``), followed by its message index.

        ``body_crc`` is crc32(body), or a future of it: then the chunk is written at once with a
        placeholder CRC that :meth:`settle` fills in, so the checksum is computed while the pixels
        are written.
        """
        n_body = body.nbytes if body is not None else 0
        n_data = len(head) + n_body
        inner = _MSG_HEAD.pack(Opcode.MESSAGE, 22 + n_data, channel, sequence, log_time, publish_time) + head
        n_records = len(inner) + n_body
        kind = self.compression if (compress and self.compress) else ""
        deferred = body is not None and not isinstance(body_crc, int) and not kind
        if body is not None and not isinstance(body_crc, int) and not deferred:
            body_crc = body_crc.result()
        inner_crc = zlib.crc32(inner)
        crc = 0 if deferred else (crc32_combine(inner_crc, body_crc, n_body) if body is not None else inner_crc)
        if kind:
            payload = [(p, None) for p in self.compress([inner] + ([body] if n_body else []), n_records)]
            n_payload = sum(len(p) for p, _ in payload)
            if n_payload >= n_records:  # incompressible (sensor noise): store it as it is
                kind, payload, n_payload = "", None, n_records
        else:
            payload = None
            n_payload = n_records
        name = kind.encode()
        chunk_head = (struct.pack("<BQQQQI", Opcode.CHUNK, 8 * 3 + 4 + 4 + len(name) + 8 + n_payload, log_time,
                                  log_time, n_records, crc) + struct.pack("<I", len(name)) + name
                      + struct.pack("<Q", n_payload))
        start = self.offset
        mi_offset = start + len(chunk_head) + n_payload
        msg_index = _MSG_INDEX_ONE.pack(Opcode.MESSAGE_INDEX, 2 + 4 + 16, channel, 16, log_time, 0)
        if deferred:
            if self.deferred is None:
                self.deferred = []
            self.offset += _writev_all(self.fd, [chunk_head + inner, body, msg_index])
            self.deferred.append((start, chunk_head + inner, inner_crc, body_crc, n_body, msg_index))
        else:
            self.settle()
            if payload is None:
                pieces = [(chunk_head + inner, None)] + ([(body, body_crc)] if n_body else []) + [(msg_index, None)]
            else:
                pieces = [(chunk_head, None)] + payload + [(msg_index, None)]
            self.write(pieces)
        self.chunks.append((start, len(chunk_head) + n_payload, channel, log_time, mi_offset, len(msg_index),
                            n_payload, n_records, kind))
        if _start_writeback is not None and n_body > (1 << 20):
            _start_writeback(self.fd, start, self.offset - start)

    def settle(self) -> None:
        """Fill in the CRCs of the chunks written with a future crc (in file order) and account
        their bytes in the segment's running crc32."""
        if not self.deferred:
            return
        crc = self.crc
        for start, head, inner_crc, fut, n_body, msg_index in self.deferred:
            body_crc = fut.result()
            field = struct.pack("<I", crc32_combine(inner_crc, body_crc, n_body))
            at = 1 + 8 * 4  # opcode, length, start and end times, uncompressed size
            if os.pwrite(self.fd, field, start + at) != 4:
                raise OSError(errno.EIO, "short write of a chunk CRC")
            crc = zlib.crc32(head[:at] + field + head[at + 4:], crc)
            crc = zlib.crc32(msg_index, crc32_combine(crc, body_crc, n_body))
        self.crc = crc
        self.deferred = []

    def finish(self, meta_name: str = "") -> None:
        """Write the data end, the summary (schemas, channels, statistics, chunk/attachment/metadata
        indexes, summary offsets) and the footer; fsync."""
        if self.finished:
            return
        data_end = DataEnd(data_section_crc=self.crc)
        summary_start = self.offset + len(_record_bytes(data_end))
        b = RecordBuilder()
        offsets = []

        def group(opcode, records):
            start = b.count
            for r in records:
                r.write(b)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start, group_length=b.count - start))

        counts: dict[int, int] = {}
        for c in self.chunks:
            counts[c[2]] = counts.get(c[2], 0) + 1
        times = [c[3] for c in self.chunks]
        stats = Statistics(message_count=len(self.chunks), schema_count=len(self.schemas),
                           channel_count=len(self.channels), attachment_count=len(self.attachment_indexes),
                           metadata_count=len(self.metadata_indexes), chunk_count=len(self.chunks),
                           message_start_time=min(times, default=0), message_end_time=max(times, default=0),
                           channel_message_counts=counts)
        chunk_indexes = [ChunkIndex(message_start_time=t, message_end_time=t, chunk_start_offset=s, chunk_length=n,
                                    message_index_offsets={ch: mi}, message_index_length=mil, compression=kind,
                                    compressed_size=cs, uncompressed_size=us)
                         for (s, n, ch, t, mi, mil, cs, us, kind) in self.chunks]
        group(Opcode.SCHEMA, self.schemas)
        group(Opcode.CHANNEL, self.channels)
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self.attachment_indexes)
        group(Opcode.METADATA_INDEX, self.metadata_indexes)
        summary_offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        summary_crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start),
                                 zlib.crc32(summary))
        footer = _record_bytes(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                                      summary_crc=summary_crc))
        mark = self.mark()
        try:
            self.write([(_record_bytes(data_end), None), (summary, None), (footer, None), (MAGIC, None)])
            os.fsync(self.fd)
        except BaseException:
            self.rollback(mark)
            raise
        self.finished = True

    def close_fd(self) -> None:
        if self.fd >= 0:
            try:
                os.close(self.fd)
            finally:
                self.fd = -1

    def entry(self) -> dict:
        return {"file": self.name, "bytes": self.offset, "crc32": f"{self.crc:08x}", "sets": self.sets,
                "first_set": self.first_set, "last_set": self.last_set, "finished": self.finished}


class SessionWriter:
    """Write a recorded capture session (see the module's docstring for the layout).

    Parameters
    ----------
    path : the session's folder; created, and refused (:class:`SessionError`) when it exists and
        is not empty.
    cameras : the rig's cameras, in order; names become topics (``/<camera>/image``) and file names.
    rig_layout : a rig layout file (TOML) or a built-in layout's name, copied to ``rig.toml``.
    calibrations : camera -> calibration file, copied to ``calib/<camera>.json``.
    compression : ``"none"`` (fastest: the disk is the limit), ``"zstd"`` (level 1) or ``"lz4"``;
        each image is a chunk compressed on its own.
    metadata : JSON-serialisable description of the session (operator, site, settings...).
    segment_sets, segment_bytes : start a new segment after this many sets or bytes.

    ``write_set`` returns once the set is on disk (fsync'd). Use the writer as a context manager:
    leaving the block closes the session with status ``complete``, or after an exception
    ``disk-full`` (:class:`DiskFullError`), ``interrupted`` (KeyboardInterrupt), ``device-lost``
    (:class:`panocal.capture.base.DeviceLost`) or ``failed``.
    """

    def __init__(self, path: str | os.PathLike, *, cameras: Sequence[str], rig_layout: str | os.PathLike | None = None,
                 calibrations: Mapping[str, str | os.PathLike] | None = None,
                 compression: Literal["none", "zstd", "lz4"] = "none", metadata: Mapping | None = None,
                 segment_sets: int = 1000, segment_bytes: int = 2 * 1024**3, _created: Mapping | None = None,
                 _rig_bytes: bytes | None = None, _calib_bytes: Mapping[str, bytes] | None = None):
        self._path = Path(path)
        self._closed = True  # until the folder is set up
        cams = tuple(str(c) for c in cameras)
        if not cams:
            raise SessionError(f"{self._path}: a session needs at least one camera")
        for c in cams:
            if not _CAMERA_NAME.match(c):
                raise SessionError(f"{self._path}: camera name {c!r} must be 1 to 64 letters, digits, '_', '-' or "
                                   f"'.', not starting with '.' or '-' (it names a topic and a file)")
        if len(set(cams)) != len(cams):
            raise SessionError(f"{self._path}: camera names must be unique, got {', '.join(cams)}")
        if compression not in ("none", "zstd", "lz4"):
            raise SessionError(f"{self._path}: compression must be none, zstd or lz4, got {compression!r}")
        try:
            _compressor(compression)
        except ImportError as exc:
            raise SessionError(f"{self._path}: compression {compression} needs a missing package ({exc})") from None
        if int(segment_sets) < 1 or int(segment_bytes) < 1:
            raise SessionError(f"{self._path}: segment_sets and segment_bytes must be >= 1, got "
                               f"{segment_sets}, {segment_bytes}")
        try:
            self._metadata = json.loads(json.dumps(dict(metadata or {}), allow_nan=False))
        except (TypeError, ValueError) as exc:
            raise SessionError(f"{self._path}: session metadata must be JSON-serialisable ({exc})") from None
        calibrations = dict(calibrations or {})
        for c in calibrations:
            if c not in cams:
                raise SessionError(f"{self._path}: calibration given for {c!r}, which is not a camera of the "
                                   f"session ({', '.join(cams)})")
        rig_text = _read_rig_layout(self._path, rig_layout) if rig_layout is not None else _rig_bytes
        calib_texts = dict(_calib_bytes or {})
        for c, p in calibrations.items():
            try:
                calib_texts[c] = Path(p).read_bytes()
            except OSError as exc:
                raise SessionError(f"{p}: cannot read the calibration of camera {c}: {exc.strerror}") from None

        if self._path.exists():
            if not self._path.is_dir():
                raise SessionError(f"{self._path}: exists and is not a folder")
            if any(self._path.iterdir()):
                raise SessionError(f"{self._path}: already exists and is not empty; a session is written "
                                   f"into a new folder")
        self.cameras = cams
        self._compression = compression
        self._segment_sets = int(segment_sets)
        self._segment_bytes = int(segment_bytes)
        created = dict(_created or {})
        self._created_unix_ns = int(created.get("unix_ns", time.time_ns()))
        self._created_mono_ns = int(created.get("monotonic_ns", time.monotonic_ns()))
        self._created = created.get("created", _utc_iso(self._created_unix_ns))
        self._uuid = str(created.get("uuid") or uuid.uuid4())  # the session's identity, kept by repair
        # what ROS 2 tools get of the calibrations: camera infos and the rig's static transforms
        self._camera_infos: dict[str, dict] = {}
        tf = []
        for c in cams:
            if c in calib_texts:
                info, T = _ros_calibration(calib_texts[c], f"calib/{c}.json")
                if info is not None:
                    self._camera_infos[c] = info
                if T is not None:
                    tf.append((RIG_FRAME, c, *rig_transform(T)))
        self._tf_static = tf
        self._status = RECORDING
        self._reason = ""
        self._closed_at: str | None = None
        self._set_lines: list[str] = []
        self._stats = {"sets": 0, "complete_sets": 0, "dropped_frames": 0, "dropped_by_camera": {},
                       "max_skew_ns": 0, "first_timestamp_ns": None, "last_timestamp_ns": None}
        self._last_index: int | None = None
        self._done_segments: list[dict] = []
        self._seg: _Segment | None = None
        self._reserve_size = 0
        self._manifest_size = 0
        self._pool = None
        self._lock = None
        try:
            (self._path / SEGMENTS).mkdir(parents=True, exist_ok=True)
            self._lock = _lock_session(self._path)
            if self._lock is None:
                raise SessionError(f"{self._path}: another process is writing or repairing this session")
            self._files: dict[str, str] = {}
            if rig_text is not None:
                atomic_write_bytes(self._path / "rig.toml", rig_text)
                self._rig = {"file": "rig.toml", "crc32": f"{zlib.crc32(rig_text):08x}"}
            else:
                self._rig = None
            self._calibs = {}
            for c, data in calib_texts.items():
                atomic_write_bytes(self._path / "calib" / f"{c}.json", data)
                self._calibs[c] = {"file": f"calib/{c}.json", "crc32": f"{zlib.crc32(data):08x}"}
            self._attachments = ([Attachment(create_time=self._created_unix_ns, log_time=self._created_unix_ns,
                                             name="rig.toml", media_type="application/toml", data=rig_text)]
                                 if rig_text is not None else [])
            self._attachments += [Attachment(create_time=self._created_unix_ns, log_time=self._created_unix_ns,
                                             name=f"calib/{c}.json", media_type="application/json", data=d)
                                  for c, d in calib_texts.items()]
            self._grow_reserve(1 << 20)
            self._open_segment(0)
            self._closed = False
            self._write_manifest()
            _fsync_dir(self._path / SEGMENTS)
            _fsync_dir(self._path)
        except OSError as exc:
            self._abandon()
            cls = DiskFullError if exc.errno in _DISK_FULL else SessionError
            raise cls(f"{self._path}: cannot create the session: {exc.strerror or exc}") from None

    # ---- properties ---------------------------------------------------------------------------
    @property
    def path(self) -> Path:
        return self._path

    @property
    def sets_written(self) -> int:
        return self._stats["sets"]

    @property
    def bytes_written(self) -> int:
        return sum(s["bytes"] for s in self._done_segments) + (self._seg.offset if self._seg else 0)

    @property
    def status(self) -> str:
        return self._status

    # ---- writing --------------------------------------------------------------------------------
    def write_set(self, capture_set: CaptureSet) -> None:
        """Append one set (its images, then its set record); durable (fsync'd) on return.

        Raises :class:`DiskFullError` on a full disk (the set is discarded, what came before stays)
        and :class:`SessionError` for a set that does not fit the session (index not increasing,
        unknown camera, image not uint8/uint16 (H, W[, C])).
        """
        if self._closed:
            raise SessionError(f"{self._path}: the session is closed")
        cs = capture_set
        index = int(cs.index)
        where = f"{self._path}: set {index}"
        if self._last_index is not None and index <= self._last_index:
            raise SessionError(f"{where}: set indices must increase (the last set written was {self._last_index})")
        if int(cs.timestamp_ns) < 0:
            raise SessionError(f"{where}: timestamp_ns must be >= 0, got {cs.timestamp_ns}")
        frames = []
        for cam, fr in cs.frames.items():
            if cam not in self.cameras:
                raise SessionError(f"{where}: camera {cam!r} is not a camera of the session ({', '.join(self.cameras)})")
            img = fr.image
            if not isinstance(img, np.ndarray) or img.dtype not in (np.uint8, np.uint16) or img.ndim not in (2, 3):
                raise SessionError(f"{where} camera {cam}: image must be a (H, W) or (H, W, C) uint8/uint16 array, "
                                   f"got {getattr(img, 'dtype', type(img).__name__)} {getattr(img, 'shape', '')}")
            if int(fr.timestamp_ns) < 0:
                raise SessionError(f"{where} camera {cam}: timestamp_ns must be >= 0, got {fr.timestamp_ns}")
            frames.append((cam, fr, np.ascontiguousarray(img)))
        order = {c: i for i, c in enumerate(self.cameras)}
        frames.sort(key=lambda f: order[f[0]])
        missing = [c for c in self.cameras if c not in cs.frames]
        try:
            self._grow_reserve(self._reserve_needed())
            seg = self._seg
            if seg is not None and seg.sets and (seg.sets >= self._segment_sets or seg.offset >= self._segment_bytes):
                self._roll()
            if self._seg is None:  # a roll that failed half-way
                self._open_segment(len(self._done_segments))
        except OSError as exc:
            self._raise_os(exc, index, "before writing")
        seg = self._seg
        mark = seg.mark()
        log_time = self._wall_ns(cs.timestamp_ns)  # the set's time, on the wall clock (see the module doc)
        # the images' crc32 are computed by a worker thread, each while the one before is written
        bodies = [_byte_view(img) for _, _, img in frames]
        crcs = [self._crc_pool().submit(crc32, b) if b.nbytes >= _SMALL else None for b in bodies]
        try:
            if self._tf_static and not seg.statics:  # the rig's transforms open every segment
                seg.add_message(2 * len(self.cameras) + 2, 0, log_time, log_time,
                                encode_tf_message(self._tf_static, log_time), compress=False)
                seg.statics = True
            frame_records = {}
            infos = []
            for (cam, fr, img), body, crc in zip(frames, bodies, crcs):
                h, w, big, step = _image_layout(img)
                enc = image_encoding(img, fr.metadata.get("encoding") if isinstance(fr.metadata.get("encoding"), str) else None)
                stamp = self._wall_ns(fr.timestamp_ns)
                head = _image_prefix(stamp, cam, h, w, enc, big, step, img.nbytes)
                crc = crc32(body) if crc is None else crc
                seg.add_message(order[cam] + 1, index, log_time, stamp, head, body, crc)
                info = self._camera_infos.get(cam)
                if info is not None and info["size"] in (None, (w, h)):  # (not for another image size)
                    infos.append((self._info_channel(cam), stamp,
                                  encode_camera_info(dict(info, width=w, height=h), cam, stamp)))
                frame_records[cam] = {"timestamp_ns": int(fr.timestamp_ns), "sequence": int(fr.sequence),
                                      "shape": list(img.shape), "dtype": img.dtype.name, "encoding": enc,
                                      "crc32": crc, "metadata": _jsonable(dict(fr.metadata))}
            for channel, stamp, msg in infos:  # after the images: their crc32s are still being computed
                seg.add_message(channel, index, log_time, stamp, msg, compress=False)
            seg.settle()
            for rec in frame_records.values():
                if not isinstance(rec["crc32"], int):
                    rec["crc32"] = rec["crc32"].result()
            record = {"index": index, "timestamp_ns": int(cs.timestamp_ns), "skew_ns": int(cs.skew_ns),
                      "trigger": None if cs.trigger is None else int(cs.trigger),
                      "dropped": {str(k): int(v) for k, v in cs.dropped.items()},
                      "cameras": list(cs.cameras) or list(self.cameras), "missing": missing,
                      "complete": not missing, "frames": frame_records}
            data = encode_string(json.dumps(record, separators=(",", ":"), allow_nan=False))
            seg.add_message(len(self.cameras) + 1, index, log_time, log_time, data, compress=False)
            seg.sets += 1  # (the mark restores these if the set is discarded)
            seg.first_set = index if seg.first_set is None else seg.first_set
            seg.last_set = index
            seg.data_end = seg.offset
            entry = {"index": index, "segment": seg.number, "complete": not missing, "missing": missing,
                     "timestamp_ns": int(cs.timestamp_ns), "skew_ns": int(cs.skew_ns), "trigger": record["trigger"],
                     "dropped": record["dropped"]}
            self._set_lines.append(json.dumps(entry, separators=(",", ":")))
            stats_before = copy.deepcopy(self._stats)
            self._count(entry)
            try:
                self._commit_set(seg)
            except BaseException:
                self._set_lines.pop()
                self._stats = stats_before
                raise
        except BaseException as exc:
            try:
                seg.rollback(mark)
            except OSError:
                pass
            if isinstance(exc, OSError):
                self._raise_os(exc, index, "while writing")
            if isinstance(exc, (ValueError, TypeError)):  # e.g. a value that does not fit its field
                raise SessionError(f"{where}: cannot be recorded ({exc}); the set was discarded") from None
            raise
        self._last_index = index

    def _commit_set(self, seg: _Segment) -> None:
        """Make the set just written durable and list it in the manifest.

        The segment is fsync'd while the crc thread writes the new manifest, fsync'd, under a
        temporary name (``.manifest.json.next``; the two flushes share the file system's journal
        commit instead of queueing one after the other, ~20 ms per set); only once both are on disk
        is it renamed over ``manifest.json``. So the manifest never lists a set that is not durable,
        and is always whole; an error in either discards the set (the caller rolls it back).
        """
        text = self._manifest_text().encode()
        nxt = self._path / f".{MANIFEST}.next"
        fut = self._crc_pool().submit(atomic_write_bytes, nxt, text)
        try:
            try:
                os.fsync(seg.fd)
            finally:
                exc = fut.exception()  # waits for it, whatever the fsync did
            if exc is not None:
                raise exc
            os.replace(nxt, self._path / MANIFEST)
        except BaseException:
            nxt.unlink(missing_ok=True)
            raise
        self._manifest_size = len(text)

    def _adopt_segment(self, scan: "_SegScan") -> None:
        """Repair: take a sound, finished segment of another copy of this session as it is (a hard
        link, or a copy where links are not possible) as the next segment."""
        if self._seg is not None:
            if self._seg.sets:
                old = self._seg
                old.finish()
                old.close_fd()
                self._done_segments.append(old.entry())
            else:  # the empty segment just opened
                self._seg.close_fd()
                self._seg.path.unlink()
            self._seg = None
        number = len(self._done_segments)
        dst = self._path / SEGMENTS / f"{number:06d}.mcap"
        try:
            os.link(scan.path, dst)
        except OSError:
            shutil.copyfile(scan.path, dst)
        sets = scan.sets
        self._done_segments.append({"file": f"{SEGMENTS}/{dst.name}", "bytes": scan.size, "crc32": f"{scan.crc_prefix:08x}",
                                    "sets": len(sets), "first_set": sets[0].index if sets else None,
                                    "last_set": sets[-1].index if sets else None, "finished": True})
        for st in sets:
            rec = st.record
            missing = list(rec.get("missing", []))
            entry = {"index": st.index, "segment": number, "complete": not missing, "missing": missing,
                     "timestamp_ns": int(rec["timestamp_ns"]), "skew_ns": int(rec.get("skew_ns", 0)),
                     "trigger": rec.get("trigger"), "dropped": dict(rec.get("dropped") or {})}
            self._set_lines.append(json.dumps(entry, separators=(",", ":")))
            self._count(entry)
            self._last_index = st.index
        self._write_manifest()

    def _crc_pool(self):
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="panocal-session-crc")
        return self._pool

    def _raise_os(self, exc: OSError, index: int, when: str):
        n = self.sets_written
        if exc.errno in _DISK_FULL:
            raise DiskFullError(f"{self._path}: disk full {when} set {index} ({exc.strerror}); the set was "
                                f"discarded, the {n} set(s) before it are intact") from None
        raise SessionError(f"{self._path}: cannot write set {index}: {exc.strerror or exc}; the set was "
                           f"discarded, the {n} set(s) before it are intact") from None

    def _count(self, e: dict) -> None:
        s = self._stats
        s["sets"] += 1
        s["complete_sets"] += int(e["complete"])
        for cam, n in e["dropped"].items():
            s["dropped_frames"] += n
            s["dropped_by_camera"][cam] = s["dropped_by_camera"].get(cam, 0) + n
        s["max_skew_ns"] = max(s["max_skew_ns"], e["skew_ns"])
        if s["first_timestamp_ns"] is None:
            s["first_timestamp_ns"] = e["timestamp_ns"]
        s["last_timestamp_ns"] = e["timestamp_ns"]

    def _session_info(self) -> Metadata:
        return Metadata(name="panocal.session", metadata={
            "format": FORMAT_NAME, "version": str(FORMAT_VERSION), "cameras": json.dumps(list(self.cameras)),
            "uuid": self._uuid, "created": self._created, "created_unix_ns": str(self._created_unix_ns),
            "created_monotonic_ns": str(self._created_mono_ns), "compression": self._compression,
            "segment_sets": str(self._segment_sets), "segment_bytes": str(self._segment_bytes),
            "metadata": json.dumps(self._metadata)})

    def _open_segment(self, number: int) -> None:
        from panocal import __version__

        seg = _Segment(self._path / SEGMENTS / f"{number:06d}.mcap", number, self._compression)
        schemas = [Schema(id=1, name="sensor_msgs/msg/Image", encoding="ros2msg", data=IMAGE_SCHEMA.encode()),
                   Schema(id=2, name="std_msgs/msg/String", encoding="ros2msg", data=STRING_SCHEMA.encode())]
        channels = [Channel(id=i + 1, topic=f"/{c}/image", message_encoding="cdr", schema_id=1,
                            metadata={"camera": c}) for i, c in enumerate(self.cameras)]
        channels.append(Channel(id=len(self.cameras) + 1, topic=SET_TOPIC, message_encoding="cdr", schema_id=2,
                                metadata={"content": "application/json", "json_schema": json.dumps(SET_SCHEMA)}))
        if self._camera_infos:
            schemas.append(Schema(id=3, name="sensor_msgs/msg/CameraInfo", encoding="ros2msg",
                                  data=CAMERA_INFO_SCHEMA.encode()))
            channels += [Channel(id=self._info_channel(c), topic=f"/{c}/camera_info", message_encoding="cdr",
                                 schema_id=3, metadata={"camera": c, "distortion_model": UNIFIED_DISTORTION_MODEL,
                                                        "d": "xi, k1, k2, p1, p2 (cv2.omnidir)"})
                         for c in self.cameras if c in self._camera_infos]
        if self._tf_static:
            schemas.append(Schema(id=4, name="tf2_msgs/msg/TFMessage", encoding="ros2msg", data=TF_SCHEMA.encode()))
            channels.append(Channel(id=2 * len(self.cameras) + 2, topic=TF_STATIC_TOPIC, message_encoding="cdr",
                                    schema_id=4, metadata={"offered_qos_profiles": _TF_STATIC_QOS}))
        try:
            seg.start(f"panocal {__version__}", schemas, channels, self._session_info(), self._attachments)
            os.fsync(seg.fd)
        except BaseException:
            seg.close_fd()
            seg.path.unlink(missing_ok=True)
            raise
        self._seg = seg

    def _info_channel(self, camera: str) -> int:
        """The channel of a camera's CameraInfo: N+2 .. 2N+1 after the N image channels and the set
        records' (N+1); /tf_static is 2N+2."""
        return len(self.cameras) + 2 + self.cameras.index(camera)

    def _wall_ns(self, monotonic_ns: int) -> int:
        """A time of the host's monotonic clock (ns) on the wall clock (ns since 1970, UTC), through
        the pair of readings taken when the session was created (kept by repair)."""
        return max(0, self._created_unix_ns + (int(monotonic_ns) - self._created_mono_ns))

    def _roll(self) -> None:
        """Finish the current segment and start the next."""
        old = self._seg
        old.finish()
        old.close_fd()
        self._done_segments.append(old.entry())
        self._seg = None
        self._open_segment(len(self._done_segments))
        self._write_manifest()
        _fsync_dir(self._path / SEGMENTS)

    # ---- the reserve ----------------------------------------------------------------------------
    def _reserve_needed(self) -> int:
        n_chunks = len(self._seg.chunks) if self._seg else 0
        return 2 * self._manifest_size + 120 * n_chunks + (256 << 10)

    def _grow_reserve(self, needed: int) -> None:
        """Keep a file of ``needed`` bytes that is deleted to make room for closing on a full disk."""
        if needed <= self._reserve_size:
            return
        size = max(needed * 2, 1 << 20)
        fd = os.open(self._path / RESERVE, os.O_WRONLY | os.O_CREAT, 0o600)
        try:
            try:
                os.posix_fallocate(fd, 0, size)
            except (AttributeError, OSError) as exc:
                if isinstance(exc, OSError) and exc.errno in _DISK_FULL:
                    raise
                os.lseek(fd, self._reserve_size, os.SEEK_SET)
                _writev_all(fd, [bytes(size - self._reserve_size)])
                os.fsync(fd)
        finally:
            os.close(fd)
        self._reserve_size = size

    def _release_reserve(self) -> None:
        (self._path / RESERVE).unlink(missing_ok=True)
        self._reserve_size = 0

    # ---- the manifest --------------------------------------------------------------------------
    def _manifest_text(self) -> str:
        segments = list(self._done_segments)
        if self._seg is not None:
            segments.append(self._seg.entry())
        stats = dict(self._stats, bytes=self.bytes_written, segments=len(segments))
        head = {
            "format": FORMAT_NAME, "version": FORMAT_VERSION, "uuid": self._uuid, "cameras": list(self.cameras),
            "created": self._created, "clock": {"unix_ns": self._created_unix_ns, "monotonic_ns": self._created_mono_ns},
            "status": self._status, "reason": self._reason, "closed": self._closed_at,
            "compression": self._compression, "segment_sets": self._segment_sets, "segment_bytes": self._segment_bytes,
            "metadata": self._metadata, "rig_layout": self._rig, "calibrations": self._calibs,
            "stats": stats, "segments": segments,
        }
        text = json.dumps(head, indent=2)
        sets = ",\n    ".join(self._set_lines)
        return text[:-2] + (',\n  "sets": [\n    ' + sets + "\n  ]\n}\n" if sets else ',\n  "sets": []\n}\n')

    def _write_manifest(self) -> None:
        text = self._manifest_text().encode()
        atomic_write_bytes(self._path / MANIFEST, text)
        self._manifest_size = len(text)

    # ---- closing --------------------------------------------------------------------------------
    def close(self, status: str = "complete", reason: str = "") -> None:
        """Finish the last segment and write the final manifest with ``status`` (one of
        :data:`STATUSES`) and ``reason``. Safe to call twice; needs little new space (the reserve
        file is released first)."""
        if self._closed:
            return
        if status not in STATUSES:
            raise SessionError(f"{self._path}: status must be one of {', '.join(STATUSES)}, got {status!r}")
        self._closed = True
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self._release_reserve()
        notes = [reason] if reason else []
        seg = self._seg
        if seg is not None:
            try:
                seg.finish()
            except OSError as exc:
                notes.append(f"{seg.name} was left without its footer ({exc.strerror})")
            finally:
                seg.close_fd()
            self._done_segments.append(seg.entry())
            self._seg = None
        self._status = status
        self._reason = "; ".join(notes)
        self._closed_at = _utc_iso(time.time_ns())
        try:
            self._write_manifest()
        except OSError as exc:
            cls = DiskFullError if exc.errno in _DISK_FULL else SessionError
            raise cls(f"{self._path}: cannot write the final manifest ({exc.strerror}); the segments are "
                      f"intact, run `panocal session repair`") from None
        finally:
            _unlock_session(self._lock)
            self._lock = None
        _fsync_dir(self._path)

    def _abandon(self) -> None:
        """After a failure while setting up: release what is held (the folder stays for inspection)."""
        if self._seg is not None:
            self._seg.close_fd()
        try:
            self._release_reserve()
        except OSError:
            pass
        _unlock_session(self._lock)
        self._lock = None

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._closed:
            return
        if exc_type is None:
            self.close("complete")
            return
        from panocal.capture.base import DeviceLost

        if issubclass(exc_type, DiskFullError):
            status = "disk-full"
        elif issubclass(exc_type, KeyboardInterrupt):
            status = "interrupted"
        elif issubclass(exc_type, DeviceLost):
            status = "device-lost"
        else:
            status = "failed"
        try:
            self.close(status, f"{exc_type.__name__}: {exc}" if str(exc) else exc_type.__name__)
        except PanocalError:
            pass  # the original exception is the one to see

    def __repr__(self) -> str:
        return f"SessionWriter({str(self._path)!r}, cameras={list(self.cameras)}, sets={self.sets_written})"


def _read_rig_layout(session: Path, rig_layout) -> bytes:
    from panocal.rigs.layout import builtin_layouts, layout_file

    p = layout_file(rig_layout)
    if not p.is_file():
        raise SessionError(f"{rig_layout}: no such rig layout file or built-in layout ({', '.join(builtin_layouts())})")
    try:
        return p.read_bytes()
    except OSError as exc:
        raise SessionError(f"{p}: cannot read the rig layout: {exc.strerror}") from None


# ---- reading: scanning a segment -----------------------------------------------------------------

@dataclass
class _Msg:
    """A message found in a segment: where it is, and (deep scans) what its image looks like."""

    channel: int | None  # None: a compressed chunk read shallowly (its message index names the channel)
    sequence: int | None  # the set's index (None when not read)
    log_time: int
    publish_time: int
    chunk_offset: int
    compression: str
    payload_offset: int  # the chunk's (possibly compressed) records in the file
    payload_len: int
    uncompressed_size: int
    msg_offset: int | None = None  # the message data's offset within the uncompressed records
    msg_len: int | None = None
    camera: str = ""
    data: bytes | None = None  # small messages (set records)
    crc: int | None = None  # deep scans: crc32 of the pixel bytes
    fields: dict | None = None  # deep scans: the Image header fields
    n_data: int | None = None
    problem: str | None = None  # deep scans: why the image cannot be decoded
    chunk_crc_bad: bool = False


@dataclass
class _SetLoc:
    index: int
    record: dict
    images: dict[str, _Msg]
    end: int  # file offset just after the set (its record's chunk and message index)
    stray: list[_Msg] = field(default_factory=list)  # images before the record that it does not list


@dataclass
class _SegScan:
    path: Path
    name: str
    size: int
    info: dict | None = None  # the panocal.session metadata record
    attachments: dict[str, bytes] = field(default_factory=dict)
    topics: dict[int, str] = field(default_factory=dict)
    sets: list[_SetLoc] = field(default_factory=list)
    tail: list[_Msg] = field(default_factory=list)  # images after the last set record
    data_end: int = 0  # offset just after the last complete set (after the header when none)
    footer: bool = False
    stop: str | None = None  # why the scan stopped before the end of the file
    stop_offset: int | None = None
    problems: list[str] = field(default_factory=list)  # deep scans: one line each
    bad_sets: list[tuple[int | None, str]] = field(default_factory=list)  # unreadable set records / chunks
    crc_prefix: int | None = None  # deep scans with crc_limit: crc32 of the first crc_limit bytes
    chunks: int = 0
    skipped: list[tuple[int, int, str]] = field(default_factory=list)  # damage resynchronised past: (start, end, why)

    def set_by_index(self) -> dict[int, _SetLoc]:
        return {s.index: s for s in self.sets}


class _Src:
    """A file read by offset; while every read follows the previous one, keeps the crc32 of the first
    ``limit`` bytes."""

    def __init__(self, f, limit: int | None, progress: Callable[[int], None] | None = None):
        self.f = f
        self.pos = 0
        self.crc = 0
        self.limit = limit
        self.sequential = True
        self.progress = progress

    def read(self, offset: int, n: int) -> bytes:
        if offset != self.pos:
            self.f.seek(offset)
            self.sequential = False
        data = self.f.read(n)
        if self.limit is not None and self.sequential and offset < self.limit:
            self.crc = zlib.crc32(memoryview(data)[:self.limit - offset], self.crc)
        self.pos = offset + len(data)
        if self.progress is not None and n > 65536:
            self.progress(self.pos)
        return data

    def crc_to_limit(self) -> int | None:
        """crc32 of the first ``limit`` bytes (reading what was not read yet), or None."""
        if self.limit is None or not self.sequential:
            return None
        while self.pos < self.limit:
            if not self.read(self.pos, min(1 << 24, self.limit - self.pos)):
                return None
        return self.crc


_SMALL = 1 << 20  # messages below this are kept in memory by scans (set records)
_RECORD_MAX = 64 << 20  # the longest record outside a chunk a scan reads (attachments are rig files)

#: the records a panocal segment holds outside its chunks, and the mcap class that parses each
_RECORD_CLASSES = {Opcode.HEADER: Header, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata,
                   Opcode.ATTACHMENT: Attachment, Opcode.STATISTICS: Statistics, Opcode.CHUNK_INDEX: ChunkIndex,
                   Opcode.ATTACHMENT_INDEX: AttachmentIndex, Opcode.METADATA_INDEX: MetadataIndex,
                   Opcode.SUMMARY_OFFSET: SummaryOffset, Opcode.FOOTER: Footer, Opcode.DATA_END: DataEnd}
_RESYNC_HEADER_OPS = np.array([Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.ATTACHMENT, Opcode.CHUNK],
                              np.uint8)
_CHUNK_KINDS = (b"", b"zstd", b"lz4")


class _BadFrame(ValueError):
    """A chunk whose own length fields disagree with its record's length: its length cannot be trusted."""


def _record_sound(op: int, data) -> bool:
    """Whether ``data`` is exactly one body of a record of opcode ``op`` (not a chunk): it parses, and
    the lengths inside it add up to its record's length. A record that passes is trusted to say where
    the next one starts; one that fails is damage that the scan skips (:func:`_resync`)."""
    if op == Opcode.MESSAGE_INDEX:
        return len(data) >= 6 and (n := struct.unpack_from("<I", data, 2)[0]) % 16 == 0 and 6 + n == len(data)
    cls = _RECORD_CLASSES.get(op)
    if cls is None:
        return False
    stream = ReadDataStream(io.BytesIO(data))
    try:
        cls.read(stream)
    except Exception:  # a length that runs past the body, bad UTF-8: not this record
        return False
    return stream.count == len(data)


def _chunk_sound(src: "_Src", pos: int, ln: int) -> bool:
    """Whether the chunk header at ``pos`` (``ln`` bytes of body) is consistent: a known compression,
    its records length adding up to the record's length, a plausible uncompressed size."""
    if ln < 40:
        return False
    start, end, usize, _crc, clen = struct.unpack("<QQQII", src.read(pos + 9, 32))
    if clen > 4 or 40 + clen > ln or usize > _MAX_CHUNK or start > end:
        return False
    more = src.read(pos + 9 + 32, clen + 8)
    kind, plen = more[:clen], struct.unpack_from("<Q", more, clen)[0]
    return kind in _CHUNK_KINDS and 40 + clen + plen == ln and (kind != b"" or usize == plen)


def _index_after(src: "_Src", q: int, size: int) -> bool:
    """Whether a sound, non-empty message index starts at ``q`` (a panocal writer follows every chunk
    with one)."""
    if q + 15 > size:
        return False
    op, ln, _ch, n = struct.unpack("<BQHI", src.read(q, 15))
    return op == Opcode.MESSAGE_INDEX and n >= 16 and n % 16 == 0 and ln == 6 + n and q + 9 + ln <= size


def _sound_at(src: "_Src", q: int, size: int, *, header: bool) -> bool:
    """Whether the scan can resume at offset ``q``: a chunk that holds a message, is consistent
    (:func:`_chunk_sound`) and is followed by its message index; or, in the header part of the file
    (``header``: before the first chunk), a schema, channel, metadata or attachment record that
    parses to exactly its length. Random bytes (pixels) pass these checks with a probability far
    below 2**-64; the summary's records are not resumed at (the footer is, see :func:`_resync`)."""
    op, ln = struct.unpack("<BQ", src.read(q, 9))
    if q + 9 + ln > size:
        return False
    if op == Opcode.CHUNK:
        if not (ln >= 40 + 31 and _chunk_sound(src, q, ln)):
            return False
        clen = struct.unpack("<I", src.read(q + 9 + 28, 4))[0]
        if clen == 0:  # uncompressed: its records start with a message that fits in them
            iop, iln = struct.unpack("<BQ", src.read(q + 9 + 40, 9))
            if iop != Opcode.MESSAGE or not 22 <= iln <= ln - 40 - 9:
                return False
        return _index_after(src, q + 9 + ln, size)
    if header and op in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.ATTACHMENT) and ln <= _RECORD_MAX:
        return _record_sound(op, src.read(q + 9, ln))
    return False


def _u_at(a: NDArray, idx: NDArray, n: int) -> NDArray:
    """The little-endian unsigned integers of ``n`` (4 or 8) bytes at offsets ``idx`` of ``a``."""
    return np.ascontiguousarray(a[idx[:, None] + np.arange(n)]).view(f"<u{n}")[:, 0]


def _resync(src: "_Src", start: int, size: int, *, header: bool = False) -> int | None:
    """Where the scan resumes after damage at ``start - 1``: the first offset >= ``start`` where
    :func:`_sound_at` holds, else the data end or the footer of a whole file, else None.

    Searched in windows of 1 MiB: numpy keeps the chunk opcodes whose length stays in the file and
    whose records length and compression agree with it (none, in pixel data), and each of those is
    checked in full."""
    summary = _footer_summary_start(src, size)
    ends = []  # the data end record and the footer, when the file is whole
    if summary is not None and summary - 13 >= start:
        op, ln = struct.unpack("<BQ", src.read(summary - 13, 9))
        if op == Opcode.DATA_END and ln == 4:
            ends.append(summary - 13)
    if size - 37 >= start and summary is not None:
        ends.append(size - 37)
    limit = ends[0] if ends else size
    window = 1 << 20
    ops = _RESYNC_HEADER_OPS if header else np.array([Opcode.CHUNK], np.uint8)
    p = start
    while p + 9 <= limit:
        a = np.frombuffer(src.read(p, min(window + 64, size - p)), np.uint8)
        span = min(window, a.size - 8, limit - p)
        if span <= 0:
            break
        cand = np.flatnonzero(np.isin(a[:span], ops))
        if cand.size:
            room = (size - p - 9 - cand).astype(np.uint64)
            lens = _u_at(a, cand + 1, 8)
            keep = lens <= room
            chunk = (a[cand] == Opcode.CHUNK) & (cand + 53 <= a.size)
            if chunk.any():  # a chunk's records length must agree: ln == 40 + clen + plen, clen in 0, 3, 4
                c = cand[chunk]
                clen = _u_at(a, c + 37, 4).astype(np.int64)
                ok = np.isin(clen, (0, 3, 4))
                plen = np.where(ok, _u_at(a, c + 41 + np.where(ok, clen, 0), 8), 0)
                agree = ok & (plen == lens[chunk] - np.uint64(40) - clen.astype(np.uint64)) & (lens[chunk] >= 71)
                keep[np.flatnonzero(chunk)] &= agree
            for c in cand[keep]:
                if p + int(c) < limit and _sound_at(src, p + int(c), size, header=header):
                    return p + int(c)
        p += span
    return ends[0] if ends else None


def _footer_summary_start(src: "_Src", size: int) -> int | None:
    """The summary start that a whole file's footer gives, or None."""
    if size < 8 + 9 + 20 + 8 or src.read(size - 8, 8) != MAGIC:
        return None
    op, ln, summary_start = struct.unpack("<BQQ", src.read(size - 8 - 29, 17))
    return summary_start if op == Opcode.FOOTER and ln == 20 else None


def _scan_segment(path: Path, *, deep: bool = False, crc_limit: int | None = None, name: str | None = None,
                  progress: Callable[[int], None] | None = None, cameras: Sequence[str] | None = None) -> _SegScan:
    """Read a segment's records: the session description, attachments, the sets (set record + the
    images it lists) and the torn tail. A deep scan reads every byte: it checks the chunk CRCs and
    the pixels' crc32 against the set records and collects one-line problems.

    Every record's own lengths are checked before its length is trusted; at a damaged record the
    scan resynchronises: it skips to the next sound record (:func:`_resync`), notes the skipped
    bytes (``skipped``, and a problem), and goes on, so damage costs only the sets it touches. When
    no sound record follows (a torn tail), the scan stops there (``stop``). A channel whose record
    was lost is known from the session's cameras (the segment's description, else ``cameras``)."""
    name = name or f"{SEGMENTS}/{path.name}"
    size = path.stat().st_size
    scan = _SegScan(path=path, name=name, size=size)
    with open(path, "rb", buffering=0 if deep else 65536) as f:
        src = _Src(f, crc_limit if deep else None, progress)
        magic_ok = src.read(0, 8) == MAGIC
        scan.data_end = pos = 8
        pending: list[_Msg] = []
        last_chunk: list[_Msg] = []
        seen_chunk = False
        sound = 0  # records read
        filled = False

        def topic_of(ch: int) -> str:
            return scan.topics.get(ch, "")

        def fill_topics() -> None:
            """Channels whose record is lost: the writer numbers them 1..N for the cameras, N+1 the sets."""
            cams = None
            try:
                cams = _names(json.loads(scan.info["cameras"]), "camera") if scan.info else None
            except (ValueError, KeyError, TypeError):
                cams = None
            cams = cams or (list(cameras) if cameras else None)
            if not cams:
                return
            want = {i + 1: f"/{c}/image" for i, c in enumerate(cams)}
            want[len(cams) + 1] = SET_TOPIC
            want.update({len(cams) + 2 + i: f"/{c}/camera_info" for i, c in enumerate(cams)})
            want[2 * len(cams) + 2] = TF_STATIC_TOPIC
            used = set(scan.topics.values())
            for ch, topic in want.items():
                if ch not in scan.topics and topic not in used:
                    scan.topics[ch] = topic

        while pos < size:
            why = None
            op = ln = 0
            if size - pos < 9:
                why = f"truncated: a partial record at offset {pos}"
            else:
                op, ln = struct.unpack("<BQ", src.read(pos, 9))
                body, nxt = pos + 9, pos + 9 + ln
                if op not in _KNOWN_OPCODES or op == Opcode.MESSAGE:
                    why = f"unreadable record at offset {pos} (opcode 0x{op:02x})"
                elif nxt > size:
                    why = f"truncated: the record at offset {pos} needs {ln} bytes, {size - body} are left"
                elif op != Opcode.CHUNK and ln > _RECORD_MAX:
                    why = f"damaged record at offset {pos} (opcode 0x{op:02x}, length {ln})"
            if why is None and op == Opcode.CHUNK:
                if not filled:
                    fill_topics()
                    filled = True
                try:
                    msgs = _chunk_messages(src, pos, ln, deep, scan.topics)
                except _BadFrame as exc:
                    why = f"damaged chunk header at offset {pos} ({exc})"
                except ValueError as exc:
                    # unreadable: a placeholder that the message index after it names, so the set
                    # record can name the camera whose image this was
                    msgs = [_Msg(channel=None, sequence=None, log_time=0, publish_time=0, chunk_offset=pos,
                                 compression="?", payload_offset=body, payload_len=ln, uncompressed_size=0,
                                 problem=f"chunk unreadable: {exc}")]
                if why is None:
                    seen_chunk = True
                    scan.chunks += 1
                    last_chunk = []
                    for m in msgs:
                        topic = topic_of(m.channel) if m.channel is not None else None
                        if topic == SET_TOPIC:
                            _add_set(scan, m, pending, nxt)
                            pending = []
                        elif topic is None or topic.endswith("/image"):
                            m.camera = topic[1:-len("/image")] if topic else ""
                            pending.append(m)
                            last_chunk.append(m)
            elif why is None and op == Opcode.MESSAGE_INDEX:
                data = src.read(body, ln)
                if not _record_sound(op, data):
                    why = f"damaged message index at offset {pos}"
                else:
                    ch = struct.unpack_from("<H", data)[0]
                    for m in last_chunk:
                        if m.channel is None:
                            m.channel = ch
                            m.camera = topic_of(ch)[1:-len("/image")]
                            if topic_of(ch) and not topic_of(ch).endswith("/image") and topic_of(ch) != SET_TOPIC:
                                pending.remove(m)  # a camera info or /tf_static: not part of the set's data
                            elif topic_of(ch) == SET_TOPIC:  # it was a set record
                                pending.remove(m)
                                scan.problems.append(f"{name}: chunk at offset {m.chunk_offset}: set record "
                                                     f"{m.problem or 'unreadable'}")
                                scan.bad_sets.append((None, f"set record {m.problem or 'unreadable'}"))
                    if scan.data_end == pos:
                        scan.data_end = nxt
            elif why is None and op == Opcode.FOOTER:
                if ln != 20:
                    why = f"damaged footer at offset {pos} (length {ln})"
                else:
                    src.read(body, ln)
                    if nxt + 8 > size or src.read(nxt, 8) != MAGIC:
                        scan.stop, scan.stop_offset = "truncated: no closing magic after the footer", nxt
                    else:
                        scan.footer = True
                        if nxt + 8 != size:
                            scan.stop, scan.stop_offset = (f"{size - nxt - 8} stray bytes after the end of the file",
                                                           nxt + 8)
                    sound += 1
                    break
            elif why is None and op == Opcode.DATA_END and not deep:
                # the summary follows: a shallow scan only needs to know the file is whole (the
                # footer says its summary starts right after this record)
                if ln == 4 and _footer_summary_start(src, size) == nxt:
                    scan.footer = True
                    sound += 1
                    break
                if ln != 4:
                    why = f"damaged data end record at offset {pos}"
                else:
                    src.read(body, ln)
            elif why is None:
                data = src.read(body, ln)
                if not _record_sound(op, data):
                    why = f"damaged record at offset {pos} (opcode 0x{op:02x}, length {ln})"
                elif op in (Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.ATTACHMENT):
                    _small_record(scan, op, data, pos)
                    if not seen_chunk:
                        scan.data_end = nxt
            if why is not None:
                q = _resync(src, pos + 1, size, header=not seen_chunk)
                if q is None:
                    scan.stop, scan.stop_offset = why, pos
                    if not magic_ok and not sound:
                        scan.stop, scan.stop_offset = "not an MCAP file (bad magic)", 0
                    break
                scan.skipped.append((pos, q, why))
                scan.problems.append(f"{name}: {why}; skipped {q - pos} bytes to the next sound record "
                                     f"at offset {q}")
                last_chunk = []
                pos = q
                continue
            sound += 1
            if op not in (Opcode.CHUNK, Opcode.MESSAGE_INDEX):
                last_chunk = []
            pos = nxt
        if not magic_ok and sound:
            scan.problems.insert(0, f"{name}: bad magic at offset 0 (the records after it are sound)")
            scan.skipped.insert(0, (0, 8, "bad magic"))
        scan.tail = pending
        if deep:
            scan.crc_prefix = src.crc_to_limit()
            _check_sets(scan)
    return scan


def _small_record(scan: _SegScan, op: int, data: bytes, pos: int) -> None:
    try:
        stream = ReadDataStream(io.BytesIO(data))
        if op == Opcode.CHANNEL:
            ch = Channel.read(stream)
            scan.topics[ch.id] = ch.topic
        elif op == Opcode.METADATA:
            md = Metadata.read(stream)
            if md.name == "panocal.session":
                scan.info = dict(md.metadata)
        elif op == Opcode.ATTACHMENT:
            at = Attachment.read(stream)
            if len(data) >= 4 and zlib.crc32(data[:-4]) != struct.unpack_from("<I", data, len(data) - 4)[0]:
                scan.problems.append(f"{scan.name}: attachment {at.name}: checksum mismatch")
            else:
                scan.attachments[at.name] = at.data
    except Exception as exc:  # a damaged small record: named, not fatal
        scan.problems.append(f"{scan.name}: record at offset {pos} (opcode 0x{op:02x}) unreadable ({exc})")


def _check_set_record(rec) -> int:
    """A set record's fields (types, ranges, camera names; :class:`_Bad`); returns its index."""
    if not isinstance(rec, dict):
        raise _Bad("not an object")
    index = _int(rec.get("index"), "index")
    _int(rec.get("timestamp_ns"), "timestamp_ns")
    _int(rec.get("skew_ns", 0), "skew_ns")
    if rec.get("trigger") is not None:
        _int(rec["trigger"], "trigger", -_I64)
    _names(rec.get("cameras") or [], "cameras: camera")
    _names(rec.get("missing") or [], "missing: camera")
    dropped = rec.get("dropped") or {}
    if not isinstance(dropped, dict):
        raise _Bad(f"dropped must be an object, got {_shown(dropped)}")
    for cam, n in dropped.items():
        _int(n, f"dropped.{_name(cam, 'dropped: camera name')}")
    frames = rec.get("frames")
    if not isinstance(frames, dict):
        raise _Bad("no frames")
    for cam, fr in frames.items():
        _name(cam, "camera name")
        if not isinstance(fr, dict):
            raise _Bad(f"frames.{cam} must be an object")
        shape = fr.get("shape")
        if not isinstance(shape, list) or len(shape) not in (2, 3):
            raise _Bad(f"frames.{cam}.shape must be [height, width] or [height, width, channels], got {_shown(shape)}")
        for k, x in enumerate(shape):
            _int(x, f"frames.{cam}.shape[{k}]", 1, 1 << 16 if k < 2 else 64)
        if fr.get("dtype") not in ("uint8", "uint16"):
            raise _Bad(f"frames.{cam}.dtype must be uint8 or uint16, got {_shown(fr.get('dtype'))}")
        if fr.get("crc32") is not None:
            _int(fr["crc32"], f"frames.{cam}.crc32", 0, 0xFFFFFFFF)
        _int(fr.get("timestamp_ns"), f"frames.{cam}.timestamp_ns")
        _int(fr.get("sequence"), f"frames.{cam}.sequence", -_I64)
        if fr.get("metadata") is not None and not isinstance(fr["metadata"], dict):
            raise _Bad(f"frames.{cam}.metadata must be an object")
    return index


def _add_set(scan: _SegScan, m: _Msg, pending: list[_Msg], end: int) -> None:
    """A set record was found: it claims the pending images it lists."""
    what = f"set {m.sequence}" if m.sequence is not None else f"chunk at offset {m.chunk_offset}"
    try:
        if m.chunk_crc_bad:
            raise ValueError("checksum mismatch")
        if m.data is None:
            raise ValueError("too long for a set record")
        rec = _json(set_record_json(m.data), "the set record")
        index = _check_set_record(rec)
    except (ValueError, UnicodeDecodeError) as exc:
        scan.problems.append(f"{scan.name}: {what}: set record unreadable ({exc})")
        scan.bad_sets.append((m.sequence, f"set record unreadable ({exc})"))
        return
    images: dict[str, _Msg] = {}
    stray: list[_Msg] = []
    for loc in pending:
        if loc.camera in rec["frames"] and loc.sequence in (None, index):
            if loc.camera in images:
                stray.append(images[loc.camera])
            images[loc.camera] = loc
        else:
            stray.append(loc)
    scan.sets.append(_SetLoc(index=index, record=rec, images=images, end=end, stray=stray))
    scan.data_end = end


def _chunk_messages(src: _Src, pos: int, ln: int, deep: bool, topics: Mapping[int, str]) -> list[_Msg]:
    """The messages of the chunk record at ``pos`` (``ln`` bytes of body)."""
    body = pos + 9
    fixed = src.read(body, 32)
    start, _end, usize, ucrc, clen = struct.unpack("<QQQII", fixed)
    if 32 + clen + 8 > ln:
        raise _BadFrame("bad chunk header")
    more = src.read(body + 32, clen + 8)
    kind = more[:clen].decode("utf-8", "replace")
    plen = struct.unpack_from("<Q", more, clen)[0]
    poff = body + 32 + clen + 8
    if poff + plen != body + ln:
        raise _BadFrame(f"its records length ({plen}) does not match its record length")
    if usize > _MAX_CHUNK:
        raise ValueError(f"it says it holds {usize} bytes, more than {_MAX_CHUNK}")
    base = dict(chunk_offset=pos, compression=kind, payload_offset=poff, payload_len=plen, uncompressed_size=usize)
    if not deep and kind:
        # compressed, read shallowly: a panocal chunk holds one image (set records are never
        # compressed); the message index after it names the channel
        return [_Msg(channel=None, sequence=None, log_time=start, publish_time=0, **base)]
    out: list[_Msg] = []
    if not deep:  # uncompressed: walk the records in place
        o = poff
        while o + 9 <= poff + plen:
            op, rl = struct.unpack("<BQ", src.read(o, 9))
            if o + 9 + rl > poff + plen:
                raise ValueError(f"the record at offset {o} runs past the end of its chunk")
            if op == Opcode.MESSAGE and rl >= 22:
                ch, seq, lt, pt = struct.unpack("<HIQQ", src.read(o + 9, 22))
                m = _Msg(channel=ch, sequence=seq, log_time=lt, publish_time=pt, msg_offset=o + 31 - poff,
                         msg_len=rl - 22, **base)
                if topics.get(ch) == SET_TOPIC and rl - 22 < _SMALL:
                    m.data = src.read(o + 31, rl - 22)
                out.append(m)
            o += 9 + rl
        return out
    payload = src.read(poff, plen)
    try:
        records = _decompress(kind, payload, usize)
    except Exception as exc:
        raise ValueError(f"cannot decompress it ({kind}: {exc})") from None
    del payload
    if len(records) != usize:
        raise ValueError(f"it decompresses to {len(records)} bytes, it says {usize}")
    crc_bad = ucrc != 0 and zlib.crc32(records) != ucrc
    mv = memoryview(records)
    o = 0
    while o + 9 <= len(mv):
        op, rl = struct.unpack_from("<BQ", mv, o)
        if o + 9 + rl > len(mv):
            if crc_bad:
                raise ValueError("checksum mismatch")
            raise ValueError(f"the record at {o} in it runs past its end")
        if op == Opcode.MESSAGE and rl >= 22:
            ch, seq, lt, pt = struct.unpack_from("<HIQQ", mv, o + 9)
            data = mv[o + 31:o + 9 + rl]
            m = _Msg(channel=ch, sequence=seq, log_time=lt, publish_time=pt, msg_offset=o + 31, msg_len=rl - 22,
                     chunk_crc_bad=crc_bad, **base)
            if topics.get(ch) == SET_TOPIC:
                m.data = bytes(data)
            elif topics.get(ch, "/image").endswith("/image"):  # (camera infos and /tf_static are not read)
                try:
                    img = decode_image(data)
                    m.crc, m.n_data = zlib.crc32(img.data), len(img.data)
                    m.fields = dict(height=img.height, width=img.width, encoding=img.encoding, step=img.step,
                                    frame_id=img.frame_id, is_bigendian=img.is_bigendian, stamp_ns=img.stamp_ns)
                except ValueError as exc:
                    m.problem = f"undecodable Image message ({exc})"
            out.append(m)
        o += 9 + rl
    if crc_bad and not out:
        raise ValueError("checksum mismatch")
    return out


def _check_sets(scan: _SegScan) -> None:
    """Deep scans: compare every set's images with its record."""
    name = scan.name
    for s in scan.sets:
        for cam, fr in s.record["frames"].items():
            where = f"{name}: set {s.index} camera {cam}"
            loc = s.images.get(cam)
            if loc is None:
                scan.problems.append(f"{where}: image missing")
                continue
            why = _image_problem(loc, fr, cam)
            if why:
                scan.problems.append(f"{where}: {why}")
        for loc in s.stray:
            scan.problems.append(f"{name}: set {s.index}: an image of camera {loc.camera or '?'} that the set "
                                 f"record does not list")


def _image_problem(loc: _Msg, fr: Mapping, cam: str) -> str | None:
    """Why a deep-scanned image does not match its set record's entry, or None."""
    if loc.problem and loc.crc is None:
        return loc.problem
    if loc.crc != fr.get("crc32"):
        return "checksum mismatch"
    if loc.chunk_crc_bad:
        return "chunk checksum mismatch (a message header is damaged)"
    f = loc.fields or {}
    try:
        shape = [int(x) for x in fr["shape"]]
        itemsize = np.dtype(fr["dtype"]).itemsize
    except (KeyError, TypeError, ValueError):
        return "the set record's shape/dtype is unreadable"
    if int(np.prod(shape)) * itemsize != loc.n_data or f.get("height") != shape[0] or f.get("width") != shape[1]:
        return (f"image header ({f.get('height')}x{f.get('width')}, {loc.n_data} bytes) disagrees with the set "
                f"record ({'x'.join(map(str, shape))} {fr['dtype']})")
    if f.get("frame_id") != cam:
        return f"image says frame_id {f.get('frame_id')!r}"
    return None


# ---- reading ------------------------------------------------------------------------------------

_I64 = (1 << 63) - 1
_MAX_CHUNK = 1 << 31  # the largest chunk (uncompressed) a reader accepts: an image of 2 GiB


class _Bad(ValueError):
    """A value read from a session file that is not what the format allows (the message names it)."""


def _shown(v) -> str:
    s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def _int(v, what: str, lo: int = 0, hi: int = _I64) -> int:
    """``v`` if it is an integer (not a bool) in [lo, hi], else :class:`_Bad`."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise _Bad(f"{what} must be an integer, got {_shown(v)}")
    if not lo <= v <= hi:
        raise _Bad(f"{what} must be in [{lo}, {hi}], got {_shown(v)}")
    return v


def _name(v, what: str) -> str:
    from panocal.io.names import UnsafeNameError, check_name

    try:
        return check_name(v, what)
    except UnsafeNameError as exc:
        raise _Bad(str(exc)) from None


def _names(v, what: str) -> list[str]:
    if not isinstance(v, list):
        raise _Bad(f"{what} must be a list of names, got {_shown(v)}")
    return [_name(x, f"{what} name") for x in v]


def _rel(v, what: str, folder: str | None) -> str:
    """A path inside the session: ``name`` (folder None) or ``folder/name``, each part a safe name."""
    parts = v.split("/") if isinstance(v, str) else None
    if parts is None or len(parts) != (1 if folder is None else 2) or (folder is not None and parts[0] != folder):
        want = "a file name" if folder is None else f"'{folder}/<name>'"
        raise _Bad(f"{what} must be {want}, got {_shown(v)}")
    _name(parts[-1], what)
    return v


def _reject_constant(c: str):
    raise _Bad(f"{c} is not a number this format allows")


def _finite_float(s: str) -> float:
    x = float(s)
    if not math.isfinite(x):
        raise _Bad(f"{s[:20]} is not a finite number")
    return x


def _json(data, what: str):
    """Parse JSON, refusing NaN, Infinity, numbers that overflow and nesting that exhausts the stack
    (:class:`_Bad` with one line)."""
    try:
        return json.loads(data, parse_constant=_reject_constant, parse_float=_finite_float)
    except _Bad:
        raise
    except RecursionError:
        raise _Bad(f"{what} is nested too deeply") from None
    except ValueError as exc:
        if isinstance(exc, json.JSONDecodeError):
            raise _Bad(f"{exc.msg} at line {exc.lineno}") from None
        raise _Bad(str(exc).split(";")[0].split(":")[0]) from None


def _check_manifest(m: dict) -> None:
    """Every field of the manifest a reader uses: types, ranges, names (:class:`_Bad`)."""
    cams = _names(m["cameras"], "cameras: camera")
    if not cams or len(set(cams)) != len(cams):
        raise _Bad(f"cameras must be unique names, at least one, got {_shown(cams)}")
    if m.get("compression", "none") not in ("none", "zstd", "lz4"):
        raise _Bad(f"compression must be none, zstd or lz4, got {_shown(m.get('compression'))}")
    for key in ("segment_sets", "segment_bytes"):
        if key in m:
            _int(m[key], key, 1)
    for key, typ in (("metadata", dict), ("clock", dict), ("stats", dict), ("reason", str)):
        if m.get(key) is not None and not isinstance(m[key], typ):
            raise _Bad(f"{key} must be a {typ.__name__}, got {_shown(m[key])}")
    for k, v in (m.get("clock") or {}).items():
        _int(v, f"clock.{k}")
    if (m.get("stats") or {}).get("sets") is not None:
        _int(m["stats"]["sets"], "stats.sets")

    def file_entry(e, what, folder):
        if not isinstance(e, dict):
            raise _Bad(f"{what} must be an object, got {_shown(e)}")
        _rel(e.get("file"), f"{what}.file", folder)
        crc = e.get("crc32")
        if crc is not None and not (isinstance(crc, str) and re.fullmatch(r"[0-9a-fA-F]{8}", crc)):
            raise _Bad(f"{what}.crc32 must be 8 hex digits, got {_shown(crc)}")

    if m.get("rig_layout") is not None:
        file_entry(m["rig_layout"], "rig_layout", None)
    calibs = m.get("calibrations")
    if calibs is not None:
        if not isinstance(calibs, dict):
            raise _Bad(f"calibrations must be an object, got {_shown(calibs)}")
        for cam, e in calibs.items():
            if _name(cam, "calibrations: camera name") not in cams:
                raise _Bad(f"calibrations: {cam} is not a camera of the session")
            file_entry(e, f"calibrations.{cam}", "calib")
    n_seg = len(m["segments"])
    for k, e in enumerate(m["segments"]):
        what = f"segments[{k}]"
        if not isinstance(e, dict):
            raise _Bad(f"{what} must be an object, got {_shown(e)}")
        _rel(e.get("file"), f"{what}: segment file", SEGMENTS)
        _int(e.get("bytes"), f"{what}.bytes")
        for key in ("sets", "first_set", "last_set"):
            if e.get(key) is not None:
                _int(e[key], f"{what}.{key}")
        if not isinstance(e.get("finished", True), bool):
            raise _Bad(f"{what}.finished must be true or false, got {_shown(e.get('finished'))}")
        crc = e.get("crc32")
        if crc is not None and not (isinstance(crc, str) and re.fullmatch(r"[0-9a-fA-F]{8}", crc)):
            raise _Bad(f"{what}.crc32 must be 8 hex digits, got {_shown(crc)}")
    for k, e in enumerate(m["sets"]):
        what = f"sets[{k}]"
        if not isinstance(e, dict):
            raise _Bad(f"{what} must be an object, got {_shown(e)}")
        _int(e.get("index"), f"{what}.index")
        _int(e.get("segment"), f"{what}.segment", 0, max(n_seg - 1, 0))
        if not n_seg:
            raise _Bad(f"{what}.segment: the manifest lists no segments")
        _int(e.get("timestamp_ns"), f"{what}.timestamp_ns")
        _int(e.get("skew_ns", 0), f"{what}.skew_ns")
        if e.get("trigger") is not None:
            _int(e["trigger"], f"{what}.trigger", -_I64)
        if not isinstance(e.get("complete", True), bool):
            raise _Bad(f"{what}.complete must be true or false, got {_shown(e.get('complete'))}")
        _names(e.get("missing") or [], f"{what}.missing: camera")
        dropped = e.get("dropped") or {}
        if not isinstance(dropped, dict):
            raise _Bad(f"{what}.dropped must be an object of camera: count, got {_shown(dropped)}")
        for cam, n in dropped.items():
            _int(n, f"{what}.dropped.{_name(cam, f'{what}.dropped: camera name')}")


def _parse_manifest(root: Path) -> tuple[dict | None, str | None]:
    """The manifest, or None and why not (one line, without the path)."""
    p = root / MANIFEST
    try:
        text = p.read_bytes().decode("utf-8")
    except FileNotFoundError:
        return None, "missing"
    except (OSError, UnicodeDecodeError) as exc:
        return None, f"unreadable ({getattr(exc, 'strerror', None) or exc})"
    try:
        m = _json(text, "the manifest")
    except _Bad as exc:
        return None, f"unreadable: {exc} (truncated or edited?)"
    if not isinstance(m, dict) or m.get("format") != FORMAT_NAME:
        return None, f"not a panocal session manifest (format {_shown(m.get('format')) if isinstance(m, dict) else None})"
    if m.get("version") != FORMAT_VERSION:
        return None, f"format version {_shown(m.get('version'))}; this panocal reads version {FORMAT_VERSION}"
    for key, typ in (("cameras", list), ("segments", list), ("sets", list), ("status", str)):
        if not isinstance(m.get(key), typ):
            return None, f"no valid {key!r}"
    try:
        _check_manifest(m)
    except _Bad as exc:
        return None, str(exc)
    return m, None


def _load_manifest(root: Path) -> dict:
    if not root.is_dir():
        raise SessionError(f"{root}: no such session folder")
    m, why = _parse_manifest(root)
    if m is None:
        raise SessionError(f"{root / MANIFEST}: {why}; `panocal session repair {root}` rebuilds it from the segments")
    return m


def _read_image(f, loc: _Msg, fr: Mapping, *, verify: bool, where: str) -> NDArray:
    """One image of a set, as an array of the dtype and shape its set record gives."""
    if loc.compression == "" and loc.msg_offset is not None:
        base = loc.payload_offset + loc.msg_offset
        want = min(loc.msg_len, 4096)
        while True:
            f.seek(base)
            head = f.read(want)
            try:
                fields, doff, n = _parse_image_prefix(head)
                break
            except _Short:
                if want >= loc.msg_len:
                    raise SessionError(f"{where}: the Image message is cut short") from None
                want = loc.msg_len
            except (ValueError, struct.error) as exc:
                raise SessionError(f"{where}: undecodable Image message ({exc})") from None
        if doff + n > loc.msg_len:
            raise SessionError(f"{where}: the Image message is cut short")
        raw = np.empty(n, np.uint8)
        f.seek(base + doff)
        view, got = memoryview(raw), 0
        while got < n:
            k = f.readinto(view[got:])
            if not k:
                raise SessionError(f"{where}: the image is cut short ({got} of {n} bytes)")
            got += k
    else:
        f.seek(loc.payload_offset)
        payload = f.read(loc.payload_len)
        try:
            records = _decompress(loc.compression, payload, loc.uncompressed_size)
            mv = memoryview(records)
            op, rl = struct.unpack_from("<BQ", mv, 0)
            if op != Opcode.MESSAGE:
                raise ValueError("the chunk does not start with a message")
            img = decode_image(mv[31:9 + rl])
        except (ValueError, struct.error) as exc:
            raise SessionError(f"{where}: undecodable image ({exc})") from None
        except Exception as exc:  # decompressor errors
            raise SessionError(f"{where}: cannot decompress the image ({exc})") from None
        fields = dict(height=img.height, width=img.width, encoding=img.encoding, is_bigendian=img.is_bigendian)
        raw = np.frombuffer(img.data, np.uint8).copy()
    if verify and fr.get("crc32") is not None and zlib.crc32(raw) != fr["crc32"]:
        raise SessionError(f"{where}: checksum mismatch (the image is damaged; `panocal session verify` lists "
                           f"all damage)")
    enc = fields["encoding"]
    dt_name, channels = _ENCODINGS.get(enc, (fr.get("dtype", "uint8"), 1))
    dtype = np.dtype(fr.get("dtype") or dt_name)
    shape = tuple(int(x) for x in fr["shape"]) if fr.get("shape") else (
        (fields["height"], fields["width"]) if channels == 1 else (fields["height"], fields["width"], channels))
    if int(np.prod(shape)) * dtype.itemsize != raw.nbytes:
        raise SessionError(f"{where}: {raw.nbytes} image bytes do not make a {'x'.join(map(str, shape))} {dtype.name} image")
    if fields["is_bigendian"] != (sys.byteorder == "big") and dtype.itemsize > 1:
        return raw.view(dtype.newbyteorder("S")).reshape(shape).astype(dtype)
    return raw.view(dtype).reshape(shape)


def _capture_set(rec: Mapping, frames: dict[str, Frame], cameras: Sequence[str]) -> CaptureSet:
    return CaptureSet(index=int(rec["index"]), frames=frames, cameras=tuple(rec.get("cameras") or cameras),
                      timestamp_ns=int(rec["timestamp_ns"]), skew_ns=int(rec.get("skew_ns", 0)),
                      trigger=rec.get("trigger"), dropped=rec.get("dropped") or {})


class SessionReader:
    """Read a recorded session.

    Attributes
    ----------
    manifest : the parsed ``manifest.json``.
    cameras : the session's cameras, in the rig's order.
    rig_layout : the rig layout's TOML text, or None.
    calibrations : camera -> calibration file text.

    ``len(reader)`` is the number of sets, ``reader.read_set(i)`` (or ``reader[i]``) the i-th as a
    :class:`~panocal.capture.base.CaptureSet` whose frames hold the images in their original dtype
    and shape; iterating yields every set. Each image's crc32 is checked as it is read.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.manifest = _load_manifest(self.path)
        self.cameras: tuple[str, ...] = tuple(self.manifest["cameras"])
        self._entries = list(self.manifest["sets"])
        self._scans: dict[int, _SegScan] = {}
        self._files: dict[int, Any] = {}

    @classmethod
    def _from_segments(cls, path: str | os.PathLike) -> "SessionReader":
        """A reader of a session whose manifest is unusable: the sets its segments hold, found by
        scanning them (read only; export uses it, so a damaged session on read-only media is
        exported). :class:`SessionError` when no segment has a usable session description."""
        root = Path(path)
        files = sorted((root / SEGMENTS).glob("*.mcap")) if (root / SEGMENTS).is_dir() else []
        scans = [_scan_segment(p) for p in files]
        cams, why = None, "no segment files"
        for sc in scans:
            try:
                cams = _session_info_from_segment(sc.info or {})["cameras"]
                break
            except (KeyError, ValueError, TypeError) as exc:
                why = f"{sc.name}: {exc}"
        if not cams:
            raise SessionError(f"{root}: no segment has a usable session description ({why})")
        self = cls.__new__(cls)
        self.path = root
        entries, seen = [], set()
        for k, sc in enumerate(scans):
            for s in sc.sets:
                if s.index in seen:
                    continue
                seen.add(s.index)
                rec = s.record
                entries.append({"index": s.index, "segment": k, "timestamp_ns": int(rec["timestamp_ns"]),
                                "skew_ns": int(rec.get("skew_ns", 0)), "missing": list(rec.get("missing") or []),
                                "complete": not rec.get("missing"), "dropped": dict(rec.get("dropped") or {})})
        self.manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "cameras": list(cams), "status": RECORDING,
                         "segments": [{"file": sc.name, "bytes": sc.size} for sc in scans], "sets": entries}
        self.cameras = tuple(cams)
        self._entries = entries
        self._scans = dict(enumerate(scans))
        self._files = {}
        return self

    @property
    def status(self) -> str:
        return self.manifest["status"]

    @property
    def rig_layout(self) -> str | None:
        rig = self.manifest.get("rig_layout")
        if not rig:
            return None
        return self._session_file(rig["file"], rig["file"])

    @property
    def calibrations(self) -> dict[str, str]:
        return {cam: self._session_file(e["file"], e["file"]) for cam, e in (self.manifest.get("calibrations") or {}).items()}

    def _session_file(self, rel: str, attachment: str) -> str:
        try:
            return (self.path / rel).read_text("utf-8")
        except FileNotFoundError:
            for k in range(len(self.manifest["segments"])):  # fall back to the copy inside the segments
                try:
                    scan = self._scan(k)
                except SessionError:
                    continue
                if attachment in scan.attachments:
                    return scan.attachments[attachment].decode("utf-8")
            raise SessionError(f"{self.path / rel}: missing (and no segment holds a copy)") from None

    def __len__(self) -> int:
        return len(self._entries)

    def __iter__(self) -> Iterator[CaptureSet]:
        for i in range(len(self)):
            yield self.read_set(i)

    def __getitem__(self, i: int) -> CaptureSet:
        return self.read_set(i)

    def _scan(self, k: int) -> _SegScan:
        if k not in self._scans:
            segs = self.manifest["segments"]
            if not 0 <= k < len(segs):
                raise SessionError(f"{self.path / MANIFEST}: a set refers to segment {k}, the manifest lists {len(segs)}")
            p = self.path / segs[k]["file"]
            if not p.is_file():
                raise SessionError(f"{p}: missing; `panocal session verify {self.path}` checks the session")
            self._scans[k] = _scan_segment(p, name=segs[k]["file"], cameras=self.cameras)
        return self._scans[k]

    def _file(self, k: int):
        if k not in self._files:
            self._files[k] = open(self._scans[k].path, "rb", buffering=0)
        return self._files[k]

    def set_info(self, i: int) -> dict:
        """The manifest's entry of the i-th set (index, segment, complete, timestamps...), no I/O."""
        return dict(self._entries[i])

    def read_set(self, i: int, *, verify: bool = True) -> CaptureSet:
        """The i-th set (0 <= i < len); ``verify`` checks each image's crc32."""
        k, scan, loc = self._locate(i)
        frames = {cam: self._read_frame(k, scan, loc, cam, fr, verify=verify) for cam, fr in loc.record["frames"].items()}
        return _capture_set(loc.record, frames, self.cameras)

    def _locate(self, i: int) -> tuple[int, _SegScan, _SetLoc]:
        """The i-th set's segment number, the segment's scan and where the set is in it."""
        n = len(self._entries)
        if not -n <= i < n:
            raise IndexError(f"{self.path}: set position {i} out of range (the session has {n} sets)")
        e = self._entries[i]
        k, index = int(e["segment"]), int(e["index"])
        scan = self._scan(k)
        loc = next((s for s in scan.sets if s.index == index), None)
        if loc is None:
            raise SessionError(f"{scan.path}: set {index} is in the manifest but not in the segment; "
                               f"`panocal session verify {self.path}` checks the session")
        return k, scan, loc

    def _read_frame(self, k: int, scan: _SegScan, loc: _SetLoc, cam: str, fr: Mapping, *, verify: bool = True) -> Frame:
        where = f"{scan.path}: set {loc.index} camera {cam}"
        m = loc.images.get(cam)
        if m is None:
            raise SessionError(f"{where}: image missing")
        img = _read_image(self._file(k), m, fr, verify=verify, where=where)
        return Frame(image=img, camera=cam, timestamp_ns=int(fr["timestamp_ns"]), sequence=int(fr["sequence"]),
                     metadata=fr.get("metadata") or {})

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()

    def __enter__(self) -> "SessionReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SessionReader({str(self.path)!r}, cameras={list(self.cameras)}, sets={len(self)}, status={self.status!r})"


# ---- verify ------------------------------------------------------------------------------------

@dataclass
class VerifyReport:
    """What :func:`verify_session` found. ``problems`` are one line each, naming the file, the set
    and the camera (``segments/000000.mcap: set 3 camera b: checksum mismatch``)."""

    path: Path
    problems: list[str] = field(default_factory=list)
    sets_checked: int = 0
    images_checked: int = 0
    bytes_checked: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    def __bool__(self) -> bool:
        return self.ok

    def summary(self) -> str:
        if self.ok:
            return (f"{self.path}: ok: {self.sets_checked} sets, {self.images_checked} images, "
                    f"{_size(self.bytes_checked)} checked")
        return f"{self.path}: {len(self.problems)} problem(s) in {self.sets_checked} sets checked"


def _size(n: int) -> str:
    for unit, k in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= k:
            return f"{n / k:.1f} {unit}"
    return f"{n} B"


def number_ranges(indices: Sequence[int]) -> str:
    """Set numbers as runs: ``'3-7, 9'`` (``''`` for none).

    >>> number_ranges([9, 3, 4, 5, 6, 7])
    '3-7, 9'
    """
    xs = sorted(set(int(i) for i in indices))
    parts, i = [], 0
    while i < len(xs):
        j = i
        while j + 1 < len(xs) and xs[j + 1] == xs[j] + 1:
            j += 1
        parts.append(str(xs[i]) if i == j else f"{xs[i]}-{xs[j]}")
        i = j + 1
    return ", ".join(parts)


def _ranges(indices: Sequence[int]) -> str:
    """'set 3', 'sets 3-7, 9'."""
    return ("set " if len(set(indices)) == 1 else "sets ") + number_ranges(indices)


def _byte_progress(progress: Progress | None, stage: str, done_before: int, total: int):
    if progress is None:
        return None
    return lambda pos: progress(stage, min(total, done_before + pos), total)


def verify_session(path: str | os.PathLike, *, progress: Progress | None = None) -> VerifyReport:
    """Check a session end to end: the manifest, every segment's bytes and crc32, every record, every
    image's crc32 against its set record, and that the manifest agrees with the segments.

    Finds a flipped byte anywhere in the image data (named by set and camera), a missing or
    truncated segment, a manifest that disagrees with the segments, and a session whose writer
    died (status still ``recording``). ``progress(stage, done, total)`` is called as bytes are read.
    """
    root = Path(path)
    rep = VerifyReport(path=root)
    P = rep.problems
    if not root.is_dir():
        P.append(f"{root}: no such session folder")
        return rep
    manifest, why = _parse_manifest(root)
    if manifest is None:
        P.append(f"{MANIFEST}: {why}")
    seg_dir = root / SEGMENTS
    on_disk = sorted(p.name for p in seg_dir.glob("*.mcap")) if seg_dir.is_dir() else []
    if manifest is not None:
        status = manifest["status"]
        if status == RECORDING:
            lock = _lock_session(root)
            _unlock_session(lock)
            P.append(f"{MANIFEST}: status is 'recording': " + (
                "the session is being written (a writer holds its lock)" if lock is None else
                "its writer stopped without closing it (`panocal session repair` salvages its complete sets)"))
        elif status not in STATUSES:
            P.append(f"{MANIFEST}: unknown status {status!r}")
        entries = manifest["segments"]
        listed = {e["file"] for e in entries}
        for n in on_disk:
            if f"{SEGMENTS}/{n}" not in listed:
                P.append(f"{SEGMENTS}/{n}: not listed in the manifest")
        _verify_files(root, manifest, P)
        indices = [int(e["index"]) for e in manifest["sets"]]
        if any(b <= a for a, b in zip(indices, indices[1:])):
            P.append(f"{MANIFEST}: set indices do not increase")
        st = manifest.get("stats") or {}
        if st.get("sets") is not None and st.get("sets") != len(indices):
            P.append(f"{MANIFEST}: its stats count {st.get('sets')} sets, it lists {len(indices)}")
    else:
        entries = [{"file": f"{SEGMENTS}/{n}"} for n in on_disk]
        if not on_disk:
            P.append(f"{SEGMENTS}/: no segment files")
    by_seg: dict[int, list[dict]] = {}
    if manifest is not None:
        for e in manifest["sets"]:
            by_seg.setdefault(int(e["segment"]), []).append(e)
    sizes = {}
    for e in entries:
        try:
            sizes[e["file"]] = (root / e["file"]).stat().st_size
        except OSError:
            sizes[e["file"]] = 0
    total, done = sum(sizes.values()), 0
    seen: dict[int, str] = {}
    hint = list(manifest["cameras"]) if manifest is not None else None
    copies: dict[str, tuple[bytes, str]] = {}
    for k, e in enumerate(entries):
        name = e["file"]
        p = root / name
        listed_sets = [int(x["index"]) for x in by_seg.get(k, [])]
        if not p.is_file():
            P.append(f"{name}: missing" + (f" (the manifest lists {_ranges(listed_sets)} in it)" if listed_sets else ""))
            continue
        size = sizes[name]
        expected = e.get("bytes")
        finished = bool(e.get("finished", True))
        limit = expected if expected is not None and size >= expected else None
        scan = _scan_segment(p, deep=True, crc_limit=limit, name=name, cameras=hint,
                             progress=_byte_progress(progress, "verify", done, total))
        done += size
        rep.bytes_checked += size
        rep.sets_checked += len(scan.sets)
        rep.images_checked += sum(len(s.images) for s in scan.sets)
        before = len(P)
        P.extend(scan.problems)
        if scan.info is None:
            P.append(f"{name}: no panocal.session description record")
        else:
            try:
                cams = _names(json.loads(scan.info.get("cameras", "[]")), "camera")
            except _Bad as exc:
                P.append(f"{name}: its session description: {exc}")
                cams = None
            except ValueError:
                cams = None
            if manifest is not None and cams != list(manifest["cameras"]):
                P.append(f"{name}: its cameras {cams} differ from the manifest's {list(manifest['cameras'])}")
        for k_, v_ in scan.attachments.items():
            copies.setdefault(k_, (v_, name))
        torn = expected is not None and not finished and size > expected
        if expected is not None and size < expected:
            P.append(f"{name}: truncated: {size} bytes, the manifest says {expected}")
        elif expected is not None and finished and size > expected:
            P.append(f"{name}: {size - expected} bytes more than the manifest says ({expected})")
        elif torn:
            cams_tail = sorted({m.camera for m in scan.tail})
            seqs = sorted({m.sequence for m in scan.tail if m.sequence is not None})
            what = (f" (images of {_ranges(seqs) if seqs else 'a set'}: {', '.join(cams_tail)})" if cams_tail else "")
            P.append(f"{name}: {size - expected} bytes after the last set the manifest knows of: a set being "
                     f"written when the writer stopped{what}")
        if scan.stop and not (torn and (scan.stop_offset or 0) >= expected):
            P.append(f"{name}: {scan.stop}")
        elif finished and not scan.footer and not scan.stop:
            P.append(f"{name}: no footer (the file was not closed)")
        if scan.tail and not torn:
            seqs = sorted({m.sequence for m in scan.tail if m.sequence is not None})
            P.append(f"{name}: {'images of ' + _ranges(seqs) if seqs else 'images'} "
                     f"({', '.join(sorted({m.camera for m in scan.tail}))}) without a set record")
        if manifest is not None and limit is not None and scan.crc_prefix is not None and len(P) == before:
            if f"{scan.crc_prefix:08x}" != str(e.get("crc32", "")).lower():
                P.append(f"{name}: checksum mismatch (crc32 of its first {expected} bytes is {scan.crc_prefix:08x}, "
                         f"the manifest says {e.get('crc32')})")
        found = scan.set_by_index()
        for idx, s in found.items():
            if idx in seen:
                P.append(f"{name}: set {idx}: also in {seen[idx]}")
            seen[idx] = name
        if manifest is None:
            continue
        missing = [i for i in listed_sets if i not in found]
        if missing:
            P.append(f"{MANIFEST}: {_ranges(missing)} listed in {name} but not found there")
        mine = {int(x["index"]): x for x in by_seg.get(k, [])}
        extra = [i for i, s in found.items() if i not in mine]
        behind = [i for i in extra if expected is not None and found[i].end > expected]
        if behind:
            P.append(f"{name}: {_ranges(behind)} complete in the segment but not in the manifest (the manifest "
                     f"is behind)")
        if set(extra) - set(behind):
            P.append(f"{name}: {_ranges(sorted(set(extra) - set(behind)))} not in the manifest")
        for i, x in mine.items():
            s = found.get(i)
            if s is None:
                continue
            rec = s.record
            for key, theirs in (("complete", not rec.get("missing")), ("timestamp_ns", rec.get("timestamp_ns")),
                                ("missing", rec.get("missing", [])), ("skew_ns", rec.get("skew_ns", 0))):
                if x.get(key) != theirs:
                    P.append(f"{MANIFEST}: set {i}: {key} is {x.get(key)!r}, the set record in {name} says {theirs!r}")
        n_listed = e.get("sets")
        if n_listed is not None and n_listed != len(listed_sets):
            P.append(f"{MANIFEST}: {name} is said to hold {n_listed} sets, {len(listed_sets)} are listed in it")
    if manifest is not None:
        _verify_copies(root, manifest, copies, P)
    return rep


def _verify_copies(root: Path, manifest: Mapping, copies: Mapping[str, tuple[bytes, str]], P: list[str]) -> None:
    """rig.toml and calib/<camera>.json against the copies recorded in the segments (an edit that
    also rewrote the manifest's crc32)."""
    items = ([manifest["rig_layout"]] if manifest.get("rig_layout") else []) + list((manifest.get("calibrations") or {}).values())
    for it in items:
        rel = it["file"]
        if rel not in copies:
            continue
        try:
            data = (root / rel).read_bytes()
        except OSError:
            continue  # reported by _verify_files
        if data != copies[rel][0] and not (it.get("crc32") and f"{zlib.crc32(data):08x}" != it["crc32"]):
            P.append(f"{rel}: differs from the copy recorded in {copies[rel][1]}")


def _verify_files(root: Path, manifest: Mapping, P: list[str]) -> None:
    """rig.toml and calib/<camera>.json against the manifest's crc32."""
    items = []
    if manifest.get("rig_layout"):
        items.append(manifest["rig_layout"])
    items += list((manifest.get("calibrations") or {}).values())
    for it in items:
        try:
            data = (root / it["file"]).read_bytes()
        except FileNotFoundError:
            P.append(f"{it['file']}: missing")
            continue
        except (OSError, KeyError, TypeError) as exc:
            P.append(f"{it.get('file', '?') if isinstance(it, dict) else '?'}: unreadable ({exc})")
            continue
        if it.get("crc32") and f"{zlib.crc32(data):08x}" != it["crc32"]:
            P.append(f"{it['file']}: checksum mismatch (changed since it was recorded)")


# ---- repair ------------------------------------------------------------------------------------

@dataclass
class RepairReport:
    """What :func:`repair_session` did."""

    path: Path
    salvaged: list[int] = field(default_factory=list)  # set indices now in the session
    dropped: list[str] = field(default_factory=list)  # one line per set (or stretch) that was lost
    rewritten: bool = False  # False: the session was already sound, nothing changed
    segments_kept: int = 0  # sound, finished segments kept as they were (hard-linked)
    segments_rewritten: int = 0
    status: str = ""
    originals: list[Path] = field(default_factory=list)  # the files it replaced, kept as <file>.orig
    notes: list[str] = field(default_factory=list)  # what was left out or restored without losing a set

    def summary(self) -> str:
        if not self.rewritten:
            return f"{self.path}: sound, nothing to repair ({len(self.salvaged)} sets)"
        s = (f"{self.path}: salvaged {len(self.salvaged)} set(s)"
             + (f" ({_ranges(self.salvaged)})" if self.salvaged else "")
             + f", dropped {len(self.dropped)}; status {self.status}")
        if self.originals:
            names = [str(p.relative_to(self.path)) for p in self.originals]
            s += f"; the originals are kept as {', '.join(names[:4])}" + (f" and {len(names) - 4} more" if len(names) > 4 else "")
        return s


REPAIR_JOURNAL = "journal.json"  # in REPAIR_TMP: the swap to finish, written once the repaired copy verified


def _restore_interrupted_repair(root: Path) -> None:
    """A repair that stopped part-way. If its repaired copy was complete and verified (its journal
    is there), finish the swap; otherwise drop the copy (the originals were not touched yet). Also
    puts back the originals that a repair of an older panocal moved to ``.repair-backup/``."""
    journal = root / REPAIR_TMP / REPAIR_JOURNAL
    if journal.is_file():
        try:
            plan = _json(journal.read_bytes(), "the repair journal")
            moves = [(_journal_path(root / REPAIR_TMP, n), _journal_path(root, d), _journal_path(root, o))
                     for n, d, o in plan["moves"]]
            discard = bool(plan.get("discard_original"))
        except (ValueError, KeyError, TypeError, OSError) as exc:
            raise SessionError(f"{journal}: an interrupted repair's journal is unreadable ({exc}); the files it "
                               f"names are in {root / REPAIR_TMP} and beside the originals (*.orig)") from None
        _apply_moves(root, moves, discard)
    backup = root / REPAIR_BACKUP
    if backup.is_dir():
        for item in backup.iterdir():
            dst = root / item.name
            if dst.exists() or dst.is_symlink():
                if dst.is_dir() and not dst.is_symlink():
                    shutil.rmtree(dst)
                else:
                    dst.unlink()
            os.replace(item, dst)
        backup.rmdir()
    shutil.rmtree(root / REPAIR_TMP, ignore_errors=True)


def _journal_path(root: Path, rel) -> Path | None:
    from panocal.io.names import output_path

    return None if rel is None else output_path(root, str(rel))


def _apply_moves(root: Path, moves: Sequence[tuple[Path | None, Path, Path | None]], discard: bool) -> None:
    """The swap of a repair: for each (new, dst, orig), move ``dst`` aside to ``orig`` (when given)
    and ``new`` to ``dst`` (when given). Idempotent, so an interrupted swap is finished by running it
    again: a move whose ``new`` is gone was done."""
    for new, dst, orig in moves:
        if new is not None and not (new.exists() or new.is_symlink()):
            continue  # done
        if orig is not None and (dst.exists() or dst.is_symlink()) and not orig.exists():
            os.replace(dst, orig)
        if new is not None:
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(new, dst)
    for d in {dst.parent for _, dst, _ in moves} | {root}:
        _fsync_dir(d)
    if discard:
        for _, _, orig in moves:
            if orig is not None:
                orig.unlink(missing_ok=True)


def repair_session(path: str | os.PathLike, *, discard_original: bool = False,
                   progress: Progress | None = None) -> RepairReport:
    """Salvage every complete set of a session whose writer was killed (or whose files were damaged).

    The segments are scanned record by record (the manifest may be a set behind or ahead, or
    gone); at a damaged record the scan resynchronises on the next sound one, so every set whose
    record is there and whose images all match their crc32 is kept, wherever the damage is. Sound,
    finished segments are kept as they are (hard links); the others' good sets are rewritten into
    new segments; a consistent manifest is written. An edited ``rig.toml`` or calibration is put
    back from the segments' own copy (or the repair is refused, naming it), never blessed.

    The repair never destroys its input: the new files are written into ``SESSION/.repair/``,
    verified, and only then swapped in; every file they replace is kept beside it as
    ``<file>.orig`` (``segments/000001.mcap.orig``, ``manifest.json.orig``), unless
    ``discard_original``. A repair killed during the swap is finished by the next one. Status: the
    recorded one if the writer had closed the session, otherwise ``interrupted``.
    """
    root = Path(path)
    if not root.is_dir():
        raise SessionError(f"{root}: no such session folder")
    lock = _lock_session(root)
    if lock is None:
        raise SessionError(f"{root}: the session is being written (or repaired) by another process; "
                           f"repair it once that has stopped")
    try:
        return _repair(root, discard_original, progress)
    finally:
        _unlock_session(lock)


def _info_cameras(scan: _SegScan) -> list[str] | None:
    try:
        return _names(json.loads(scan.info["cameras"]), "camera") if scan.info else None
    except (ValueError, KeyError, TypeError):
        return None


def _session_info_from_segment(i: Mapping) -> dict:
    """What a segment's description says of its session (:class:`_Bad`, ValueError, KeyError or
    TypeError when it is unusable)."""
    cameras = _names(json.loads(i["cameras"]), "camera")
    if not cameras:
        raise _Bad("no cameras")
    metadata = json.loads(i.get("metadata", "{}"))
    if not isinstance(metadata, dict):
        raise _Bad("metadata is not an object")
    return {"cameras": cameras, "compression": i.get("compression", "none"),
            "segment_sets": _int(int(i.get("segment_sets", 1000)), "segment_sets", 1),
            "segment_bytes": _int(int(i.get("segment_bytes", 2 * 1024**3)), "segment_bytes", 1),
            "metadata": metadata, "created": i.get("created"), "uuid": i.get("uuid"),
            "clock": {"unix_ns": _int(int(i.get("created_unix_ns", 0)), "created_unix_ns"),
                      "monotonic_ns": _int(int(i.get("created_monotonic_ns", 0)), "created_monotonic_ns")},
            "status": RECORDING, "reason": ""}


def _recorded_file(root: Path, rel: str, crc: str | None, copies: Mapping[str, tuple[bytes, str]],
                   notes: list[str]) -> bytes | None:
    """The bytes of ``rig.toml`` or ``calib/<camera>.json`` that the repaired session keeps.

    The recorded file is the segments' copy (an attachment whose CRC holds), else the manifest's
    crc32. The session's file is kept when it matches; an edited or lost one is put back from the
    segments' copy (noted); an edited one that cannot be put back refuses the repair
    (:class:`SessionError` naming it): repair never blesses a changed file."""
    try:
        have = (root / rel).read_bytes()
    except FileNotFoundError:
        have = None
    except OSError as exc:
        raise SessionError(f"{root / rel}: unreadable ({exc.strerror}); repair needs it or the file gone") from None
    copy, where = copies.get(rel, (None, None))
    if have is not None and (copy is None or have == copy) and (crc is None or f"{zlib.crc32(have):08x}" == crc.lower()):
        return have
    if copy is not None:
        notes.append(f"{rel}: {'missing' if have is None else 'differed from the recorded file'}; restored it from "
                     f"the copy in {where}")
        return copy
    if have is None:
        notes.append(f"{rel}: missing, and no segment holds a copy; left out of the repaired session")
        return None
    raise SessionError(f"{root / rel}: differs from the recorded file (crc32 {zlib.crc32(have):08x}, the manifest "
                       f"says {crc}) and no segment holds a readable copy; repair will not bless it: put the "
                       f"recorded file back, or delete it to repair without it")


def _salvage_plan(scans: Sequence[_SegScan], cameras: Sequence[str], rep: RepairReport
                  ) -> list[tuple[_SegScan, bool, list[_SetLoc]]]:
    """Which sets are good (their record read, every image matching its crc32, indices increasing)
    and which segments can be kept whole; what was lost goes to ``rep.dropped``, what was skipped
    without a loss to ``rep.notes``."""
    plan: list[tuple[_SegScan, bool, list[_SetLoc]]] = []
    last = -1
    for sc in scans:
        good: list[_SetLoc] = []
        for idx, why in sc.bad_sets:
            rep.dropped.append(f"{sc.name}: {'set ' + str(idx) if idx is not None else 'a set'}: {why}")
        for s in sc.sets:
            bad = [f"camera {cam}: " + (_image_problem(s.images[cam], fr, cam) or "") if cam in s.images
                   else f"camera {cam}: image missing" for cam, fr in s.record["frames"].items()
                   if cam not in s.images or _image_problem(s.images[cam], fr, cam)]
            if bad:
                rep.dropped.append(f"{sc.name}: set {s.index}: {'; '.join(bad)}")
            elif s.index <= last:
                rep.dropped.append(f"{sc.name}: set {s.index}: duplicate or out-of-order index (after set {last})")
            else:
                good.append(s)
                last = s.index
        for start, end, why in sc.skipped:
            rep.notes.append(f"{sc.name}: {why}; skipped bytes {start}-{end - 1}, read on from the next sound record")
        if sc.tail:
            seqs = sorted({m.sequence for m in sc.tail if m.sequence is not None})
            rep.dropped.append(f"{sc.name}: {_ranges(seqs) if seqs else 'a set'}: incomplete (images of "
                               f"{', '.join(sorted({m.camera for m in sc.tail}))} without a set record: the set "
                               f"being written when the writer stopped)")
        if sc.stop and not sc.chunks and not sc.sets and not sc.bad_sets:
            rep.notes.append(f"{sc.name}: no set in it ({sc.stop}); left out")
        elif sc.stop and not (sc.tail or sc.stop.startswith("truncated")):
            rep.dropped.append(f"{sc.name}: {sc.stop}; anything after it is lost")
        elif sc.stop and not sc.tail and sc.stop_offset is not None and sc.stop_offset >= sc.data_end:
            rep.dropped.append(f"{sc.name}: a set being written when the writer stopped ({sc.stop})")
        keep = (sc.footer and not sc.stop and not sc.problems and not sc.tail and not sc.bad_sets
                and not sc.skipped and len(good) == len(sc.sets) and _info_cameras(sc) == list(cameras)
                and sc.crc_prefix is not None)
        plan.append((sc, keep, good))
    return plan


def _orig_name(p: Path, taken: set[Path]) -> Path:
    """``p.orig``, or ``p.orig.1``, ... the first name not in use."""
    k = 0
    while True:
        q = p.with_name(p.name + ".orig" + (f".{k}" if k else ""))
        if not (q.exists() or q.is_symlink()) and q not in taken:
            taken.add(q)
            return q
        k += 1


def _repair(root: Path, discard_original: bool, progress: Progress | None) -> RepairReport:
    _restore_interrupted_repair(root)
    pre = verify_session(root)
    if pre.ok:
        m = _load_manifest(root)
        (root / RESERVE).unlink(missing_ok=True)
        return RepairReport(path=root, salvaged=[int(e["index"]) for e in m["sets"]], status=m["status"])
    rep = RepairReport(path=root, rewritten=True)
    manifest, why = _parse_manifest(root)
    if manifest is None and (root / MANIFEST).exists():
        rep.notes.append(f"{MANIFEST}: {why}; rebuilt from the segments")
    seg_files = sorted((root / SEGMENTS).glob("*.mcap")) if (root / SEGMENTS).is_dir() else []
    total = sum(p.stat().st_size for p in seg_files)
    hint = list(manifest["cameras"]) if manifest is not None else None
    scans, done = [], 0
    for p in seg_files:
        size = p.stat().st_size
        scans.append(_scan_segment(p, deep=True, crc_limit=size, cameras=hint,
                                   progress=_byte_progress(progress, "scan", done, total)))
        done += size
    info = None
    if manifest is not None:
        info = {"cameras": list(manifest["cameras"]), "compression": manifest.get("compression", "none"),
                "segment_sets": manifest.get("segment_sets", 1000), "segment_bytes": manifest.get("segment_bytes", 2 * 1024**3),
                "metadata": manifest.get("metadata") or {}, "created": manifest.get("created"),
                "uuid": manifest.get("uuid"),
                "clock": manifest.get("clock") or {}, "status": manifest["status"], "reason": manifest.get("reason", "")}
    else:
        unusable = []
        for sc in scans:
            if sc.info:
                try:
                    info = _session_info_from_segment(sc.info)
                    break
                except (KeyError, ValueError, TypeError) as exc:
                    unusable.append(f"{sc.name}: {exc}")
        if info is None:
            raise SessionError(f"{root}: cannot repair: no readable manifest ({MANIFEST}: {why}) and no segment with "
                               f"a usable session description" + (f" ({unusable[0]})" if unusable else ""))
    cameras = [str(c) for c in info["cameras"]]
    # the rig files: the segments' copies are the recorded ones
    copies: dict[str, tuple[bytes, str]] = {}
    for sc in scans:
        for k, v in sc.attachments.items():
            copies.setdefault(k, (v, sc.name))
    entries = {"rig.toml": (manifest or {}).get("rig_layout")}
    entries.update({f"calib/{c}.json": ((manifest or {}).get("calibrations") or {}).get(c) for c in cameras})
    rig = None
    calibs: dict[str, bytes] = {}
    for rel, entry in entries.items():
        if entry is None and rel not in copies and not (root / rel).exists():
            continue
        data = _recorded_file(root, rel, (entry or {}).get("crc32"), copies, rep.notes)
        if data is None:
            continue
        if rel == "rig.toml":
            rig = data
        else:
            calibs[rel[len("calib/"):-len(".json")]] = data

    plan = _salvage_plan(scans, cameras, rep)
    status = info["status"] if info["status"] in STATUSES else "interrupted"
    reason = info["reason"] if info["status"] in STATUSES else "the writer stopped without closing the session"
    tmp = root / REPAIR_TMP
    shutil.rmtree(tmp, ignore_errors=True)
    n_sets = sum(len(g) for _, _, g in plan)
    try:
        w = SessionWriter(tmp, cameras=cameras, compression=info["compression"], metadata=info["metadata"],
                          segment_sets=info["segment_sets"], segment_bytes=info["segment_bytes"],
                          _created={"created": info["created"], "uuid": info.get("uuid"),
                                    "unix_ns": info["clock"].get("unix_ns", time.time_ns()),
                                    "monotonic_ns": info["clock"].get("monotonic_ns", time.monotonic_ns())}
                          if info.get("created") else None,
                          _rig_bytes=rig, _calib_bytes=calibs)
        written = 0
        for sc, keep, good in plan:
            if keep:
                w._adopt_segment(sc)
                rep.segments_kept += 1
                written += len(good)
            elif good:
                rep.segments_rewritten += 1
                with open(sc.path, "rb", buffering=0) as f:
                    for s in good:
                        frames = {}
                        for cam, fr in s.record["frames"].items():
                            img = _read_image(f, s.images[cam], fr, verify=True, where=f"{sc.path}: set {s.index} camera {cam}")
                            frames[cam] = Frame(image=img, camera=cam, timestamp_ns=int(fr["timestamp_ns"]),
                                                sequence=int(fr["sequence"]), metadata=fr.get("metadata") or {})
                        w.write_set(_capture_set(s.record, frames, cameras))
                        written += 1
                        if progress is not None:
                            progress("rewrite", written, n_sets)
            rep.salvaged += [s.index for s in good]
        w.close(status, reason)
        (tmp / RESERVE).unlink(missing_ok=True)
        check = verify_session(tmp)
        if not check.ok:
            raise SessionError(f"{root}: the repaired copy does not verify ({check.problems[0]}); nothing was "
                               f"changed")
        moves = _plan_moves(root, tmp)
        atomic_write_bytes(tmp / REPAIR_JOURNAL, json.dumps({
            "discard_original": bool(discard_original),
            "moves": [[None if n is None else str(n.relative_to(tmp)), str(d.relative_to(root)),
                       None if o is None else str(o.relative_to(root))] for n, d, o in moves]}).encode())
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    # from here on the swap is journalled: a repair killed now is finished by the next one
    _apply_moves(root, moves, discard_original)
    shutil.rmtree(tmp, ignore_errors=True)
    (root / RESERVE).unlink(missing_ok=True)
    if not discard_original:
        rep.originals = [o for _, _, o in moves if o is not None]
    rep.status = status
    return rep


def _plan_moves(root: Path, tmp: Path) -> list[tuple[Path | None, Path, Path | None]]:
    """The swap of a verified repaired copy ``tmp`` into ``root``: (new, dst, orig) for every file
    that changes (segments, rig.toml, calib/, the manifest last); every file replaced or left
    over is kept as ``orig``. A segment adopted as it was (the same file) is not moved."""
    taken: set[Path] = set()
    moves: list[tuple[Path | None, Path, Path | None]] = []

    def move(new: Path | None, dst: Path) -> None:
        there = dst.exists() or dst.is_symlink()
        moves.append((new, dst, _orig_name(dst, taken) if there else None))

    new_segs = sorted((tmp / SEGMENTS).glob("*.mcap"))
    for n in new_segs:
        d = root / SEGMENTS / n.name
        if d.exists() and os.path.samefile(d, n):
            continue
        move(n, d)
    names = {n.name for n in new_segs}
    for d in sorted((root / SEGMENTS).glob("*.mcap")) if (root / SEGMENTS).is_dir() else []:
        if d.name not in names:
            move(None, d)
    for n in [tmp / "rig.toml"] + sorted((tmp / "calib").glob("*.json")):
        if not n.is_file():
            continue
        d = root / n.relative_to(tmp)
        try:
            if d.read_bytes() == n.read_bytes():
                continue
        except OSError:
            pass
        move(n, d)
    move(tmp / MANIFEST, root / MANIFEST)
    return moves


# ---- export --------------------------------------------------------------------------------------

@dataclass
class ExportReport:
    outdir: Path
    sets: int
    images: int
    skipped: list[str] = field(default_factory=list)  # one line per image or set not exported, and why
    manifest_problem: str | None = None  # why the manifest was unusable (the sets were found in the segments)


def _export_error(path: Path, exc: OSError, n: int) -> SessionError:
    done = f"the {n} image(s) exported before it are whole"
    if exc.errno in _DISK_FULL:
        return SessionError(f"{path}: disk full ({exc.strerror}); {done}; free some space and export again")
    return SessionError(f"{path}: cannot write ({exc.strerror or exc}); {done}")


def export_session(path: str | os.PathLike, outdir: str | os.PathLike, *, progress: Progress | None = None) -> ExportReport:
    """Write a session as plain files: ``outdir/<camera>/<set:06d>.png`` (16-bit PNG for uint16
    images; 2- or 5+-channel images, which PNG cannot hold, as ``.npy``) and ``outdir/timestamps.csv``
    with one row per set and camera: set, camera, timestamp_ns, sequence, skew_ns, complete
    (timestamp and sequence empty for a camera missing from the set or whose image was skipped; a
    set that could not be found has no rows).

    Every file is written atomically (a temporary name, then renamed), so an export stopped by a
    full disk (:class:`SessionError`, one line) or a kill leaves only whole files. A damaged session
    is exported as far as it is readable: an image that fails its checksum, or a set its segment
    does not hold, is skipped and named in ``skipped``; with an unusable manifest, the sets are
    found in the segments (``manifest_problem`` says why). The session is only read, so read-only
    media do. Output paths are built from the manifest's checked camera names and never leave ``outdir``."""
    import cv2

    from panocal.io.names import output_path

    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise SessionError(f"{out}: exists and is not a folder")
    n_images = 0
    skipped: list[str] = []
    manifest_problem = None
    try:
        reader = SessionReader(path)
    except SessionError:
        root = Path(path)
        m, why = _parse_manifest(root) if root.is_dir() else (None, None)
        if why is None:
            raise
        try:
            reader = SessionReader._from_segments(root)
        except SessionError as exc:
            raise SessionError(f"{root / MANIFEST}: {why}; and {str(exc).split(': ', 1)[-1]}") from None
        manifest_problem = why
    with reader as r:
        try:
            for cam in r.cameras:
                output_path(out, cam).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise _export_error(out, exc, 0) from None
        rows = []
        for i in range(len(r)):
            e = r.set_info(i)
            index = int(e["index"])
            try:
                k, scan, loc = r._locate(i)
            except SessionError as exc:
                skipped.append(f"set {index}: {str(exc).split(': ', 1)[-1]}")
                if progress is not None:
                    progress("export", i + 1, len(r))
                continue
            rec = loc.record
            for cam in r.cameras:
                fr = rec["frames"].get(cam)
                frame = None
                if fr is not None:
                    try:
                        frame = r._read_frame(k, scan, loc, cam, fr)
                    except SessionError as exc:
                        where = f"{scan.path}: set {index} camera {cam}: "
                        msg = str(exc)
                        skipped.append(f"set {index} camera {cam}: {msg[len(where):] if msg.startswith(where) else msg}")
                if frame is not None:
                    img = frame.image
                    ch = 1 if img.ndim == 2 else img.shape[2]
                    target = output_path(out, cam, f"{index:06d}.{'png' if ch in (1, 3, 4) else 'npy'}")
                    if ch in (1, 3, 4):
                        ok, buf = cv2.imencode(".png", img)
                        if not ok:
                            skipped.append(f"set {index} camera {cam}: cannot be encoded as PNG")
                            frame = None
                        data = buf.tobytes() if ok else b""
                    else:
                        b = io.BytesIO()
                        np.save(b, img, allow_pickle=False)
                        data = b.getvalue()
                    if frame is not None:
                        try:
                            atomic_write_bytes(target, data)
                        except OSError as exc:
                            raise _export_error(target, exc, n_images) from None
                        n_images += 1
                rows.append([index, cam, "" if frame is None else frame.timestamp_ns,
                             "" if frame is None else frame.sequence, int(rec.get("skew_ns", 0)),
                             int(not rec.get("missing"))])
            if progress is not None:
                progress("export", i + 1, len(r))
        buf = io.StringIO()
        wr = csv.writer(buf, lineterminator="\n")
        wr.writerow(["set", "camera", "timestamp_ns", "sequence", "skew_ns", "complete"])
        wr.writerows(rows)
        try:
            atomic_write_bytes(out / "timestamps.csv", buf.getvalue().encode("utf-8"))
        except OSError as exc:
            raise _export_error(out / "timestamps.csv", exc, n_images) from None
        return ExportReport(outdir=out, sets=len(r), images=n_images, skipped=skipped, manifest_problem=manifest_problem)
