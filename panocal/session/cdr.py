"""The ROS 2 CDR codecs of a session's messages: ``sensor_msgs/msg/Image`` (written from the
array's buffer, no copy), ``sensor_msgs/msg/CameraInfo``, ``tf2_msgs/msg/TFMessage``, ``std_msgs/msg/String``."""

from __future__ import annotations

import math
import struct
import sys
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from panocal.errors import PanocalError
from panocal.io.calibfile import calibration_from_dict
from panocal.io.limits import load_json_text
from panocal.session.format import _F_CAM_MIRROR, FISHEYE_DISTORTION_MODEL, UNIFIED_DISTORTION_MODEL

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
    has none (not a calibrated family, or a lens misalignment). A fisheye lens (a family whose
    ``opencv_params`` are cv2.fisheye's) gets ``distortion_model`` = ``"equidistant"`` and ``d`` =
    [k1, k2, k3, k4], with the frame and ``k`` as below.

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
    # every calibrated family converts to OpenCV's omnidir or fisheye model; a misaligned
    # (non-central) lens does not
    if not getattr(type(model), "calibratable", False) or \
            any(t in ("tilt", "offset") for t in model.fitted_terms()):
        return None
    if width is None or height is None:
        if size is None:
            return None
        width, height = size
    ocv = model.opencv_params()
    (fx, _, cx), (_, fy, cy), _ = ocv["K"].tolist()
    # p_cam = F p_mirror = (x, -y, -z) where OpenCV's frame has p_cv = (x, y, -z): the y of the
    # normalised point changes sign, so fy and p1 do
    if ocv.get("model", "omnidir") == "fisheye":  # the angle polynomial depends on |(x, y)| only
        model_name, values = FISHEYE_DISTORTION_MODEL, [float(v) for v in np.ravel(ocv["D"])]
    else:
        k1, k2, p1, p2 = np.ravel(ocv["D"]).tolist()
        model_name, values = UNIFIED_DISTORTION_MODEL, [float(ocv["xi"][0, 0]), k1, k2, -p1, p2]
    k = [fx, 0.0, cx, 0.0, -fy, float(cy), 0.0, 0.0, 1.0]
    if not all(math.isfinite(v) for v in values + k):
        return None
    return {"height": int(height), "width": int(width), "distortion_model": model_name,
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
    from scipy.spatial.transform import Rotation  # heavy: scipy, only on this path (panocal calibrate imports none)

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

    try:
        cal = calibration_from_dict(load_json_text(data.decode("utf-8")), source)
        info = camera_info(cal, 1, 1)
    except (PanocalError, ValueError, UnicodeDecodeError):
        return None, None
    if info is not None:
        info["size"] = tuple(cal.image_size) if cal.image_size is not None else None
    return info, (None if cal.T_rig_cam is None else np.asarray(cal.T_rig_cam, dtype=float).tolist())


