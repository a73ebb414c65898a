"""The session format's constants, ROS 2 schemas, errors, crc32 and MCAP record helpers."""

from __future__ import annotations

import errno
import math
import re
import struct
import zlib
from typing import Callable, Mapping

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode

from panocal.errors import PanocalError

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
#: ... and of a fisheye lens's: ROS's equidistant (cv2.fisheye's) model, d = [k1, k2, k3, k4]
FISHEYE_DISTORTION_MODEL = "equidistant"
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
        import zstandard  # optional: only for a zstd-compressed chunk

        cctx = zstandard.ZstdCompressor(level=1)

        def zstd(pieces, total):
            c = cctx.compressobj(size=total)
            out = [c.compress(p) for p in pieces]
            out.append(c.flush())
            return [p for p in out if p]

        return zstd
    if kind == "lz4":
        import lz4.frame  # optional: only for an lz4-compressed chunk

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
        import zstandard  # optional: only for a zstd-compressed chunk

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if kind == "lz4":
        import lz4.frame  # optional: only for an lz4-compressed chunk

        return lz4.frame.decompress(data)
    raise ValueError(f"unknown chunk compression {kind!r}")


_SMALL = 1 << 20  # messages below this are kept in memory by scans (set records)
