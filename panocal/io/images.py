"""Reading image files: the size from the header first, then the pixels, within a pixel limit.

Every command that reads image files (``calibrate``, ``unwarp``, ``reconstruct``, ``rig calibrate``)
reads them through :func:`read_image`, which

1. reads the image's width and height from the file's header (:func:`image_size_from_header`:
   PNG ``IHDR``, JPEG ``SOFn``, TIFF / BigTIFF IFD 0, BMP, PNM/PAM/PFM, WebP ``VP8``/``VP8L``/``VP8X``,
   OpenEXR ``dataWindow``), without decoding anything;
2. refuses an image of more than ``max_pixels`` pixels (default :data:`DEFAULT_MAX_PIXELS`,
   100 megapixels; the ``--max-pixels`` flag of those commands raises it), so that a small file
   declaring a huge image (a 388 kB PNG of 20000 x 20000 px decodes to 400 MB, and to 22.5 GB
   inside a calibration) costs nothing;
3. only then reads the file (at most 32 bytes per declared pixel plus 16 MB of metadata: a file
   longer than its image can be is refused, and a FIFO cannot fill the memory) and decodes it
   with OpenCV, keeping its depth and channels.

Every failure is an :class:`ImageError` with one line naming the file.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import re
import stat
import struct
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from panocal.errors import PanocalError
from panocal.io.atomic import atomic_write_bytes

__all__ = ["DEFAULT_MAX_PIXELS", "ImageError", "ImageTooLargeError", "image_size_from_header", "check_image_size",
           "read_image", "decode_image", "write_image", "parse_max_pixels", "add_max_pixels_argument", "IMAGE_SUFFIXES",
           "collect_inputs"]

#: the largest image (width x height, pixels) read unless ``--max-pixels`` says otherwise: 100
#: megapixels, over any mirror camera's sensor, and at most 800 MB decoded (16-bit RGBA)
DEFAULT_MAX_PIXELS = 100_000_000

#: how far into a file a header may reach (JPEG segments before the frame header, TIFF IFDs, EXR
#: attributes), bytes
_HEADER_LIMIT = 16 << 20


#: an image file holds at most this many bytes per declared pixel (4 channels of float64) plus
#: this much metadata; reading stops there
_MAX_BYTES_PER_PIXEL = 32
_METADATA_BYTES = 16 << 20


class ImageError(PanocalError):
    """An image file is missing, has no readable header, cannot be decoded, or is too large.

    The message starts with the file name."""


class ImageTooLargeError(ImageError):
    """An image's header declares more pixels than the limit (``--max-pixels``)."""


class _BadHeader(Exception):
    pass


def _read(f: BinaryIO, n: int) -> bytes:
    b = f.read(n)
    if len(b) < n:
        raise _BadHeader("the header is truncated")
    return b


def _png(f: BinaryIO) -> tuple[int, int]:
    f.seek(8)
    length, kind = struct.unpack(">I4s", _read(f, 8))
    if kind != b"IHDR" or length != 13:
        raise _BadHeader("no IHDR chunk first")
    return struct.unpack(">II", _read(f, 8))


#: JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic...; not DHT C4, JPG C8, DAC CC)
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg(f: BinaryIO) -> tuple[int, int]:
    f.seek(2)
    while f.tell() < _HEADER_LIMIT:
        b = _read(f, 1)
        if b != b"\xff":  # stray bytes before a marker (libjpeg warns and goes on): find the next 0xFF
            at = f.tell()
            chunk = f.read(1 << 16)
            k = chunk.find(b"\xff")
            if k < 0:
                raise _BadHeader(f"no marker after byte {at - 1}")
            f.seek(at + k)
            continue
        m = _read(f, 1)[0]
        while m == 0xFF:  # fill bytes
            m = _read(f, 1)[0]
        if m in (0x01, 0xD8) or 0xD0 <= m <= 0xD7:  # no length
            continue
        if m in (0xD9, 0xDA):
            raise _BadHeader("no frame header (SOF) before the image data")
        (length,) = struct.unpack(">H", _read(f, 2))
        if length < 2:
            raise _BadHeader(f"segment length {length} at byte {f.tell() - 2}")
        if m in _SOF:
            _, h, w = struct.unpack(">BHH", _read(f, 5))
            if h == 0:
                raise _BadHeader("the height is defined later in the file (DNL), not supported")
            return w, h
        f.seek(length - 2, os.SEEK_CUR)
    raise _BadHeader("no frame header in the first 16 MB")


def _tiff(f: BinaryIO) -> tuple[int, int]:
    f.seek(0)
    head = _read(f, 4)
    e = "<" if head[:2] == b"II" else ">"
    (version,) = struct.unpack(e + "H", head[2:])
    if version == 42:
        (ifd,) = struct.unpack(e + "I", _read(f, 4))
        count_fmt, entry_fmt, entry_size = "H", "HHI4s", 12
    elif version == 43:  # BigTIFF
        size, _, ifd = struct.unpack(e + "HHQ", _read(f, 12))
        if size != 8:
            raise _BadHeader(f"BigTIFF offset size {size}")
        count_fmt, entry_fmt, entry_size = "Q", "HHQ8s", 20
    else:
        raise _BadHeader(f"TIFF version {version}")
    if not 0 < ifd < _HEADER_LIMIT:
        raise _BadHeader(f"the first IFD is at byte {ifd}")
    f.seek(ifd)
    (n,) = struct.unpack(e + count_fmt, _read(f, struct.calcsize(count_fmt)))
    if n > 4096:
        raise _BadHeader(f"{n} IFD entries")
    raw = _read(f, n * entry_size)
    tags: dict[int, int] = {}
    for k in range(n):
        tag, typ, _count, value = struct.unpack(e + entry_fmt, raw[k * entry_size:(k + 1) * entry_size])
        if tag in (256, 257):
            fmt = {3: "H", 4: "I", 16: "Q"}.get(typ)
            if fmt is None:
                raise _BadHeader(f"tag {tag} has type {typ}")
            (tags[tag],) = struct.unpack_from(e + fmt, value)
    if 256 not in tags or 257 not in tags:
        raise _BadHeader("no ImageWidth / ImageLength tag")
    return tags[256], tags[257]


def _bmp(f: BinaryIO) -> tuple[int, int]:
    f.seek(14)
    (dib,) = struct.unpack("<I", _read(f, 4))
    if dib == 12:
        return struct.unpack("<HH", _read(f, 4))
    if dib < 16:
        raise _BadHeader(f"DIB header of {dib} bytes")
    w, h = struct.unpack("<ii", _read(f, 8))
    return w, abs(h)


def _pnm(f: BinaryIO) -> tuple[int, int]:
    f.seek(0)
    head = f.read(4096)
    if head[:2] == b"P7":  # PAM: "WIDTH w" and "HEIGHT h" lines up to ENDHDR
        text = head.split(b"ENDHDR")[0].decode("ascii", "replace")
        w = re.search(r"^\s*WIDTH\s+(\d+)", text, re.M)
        h = re.search(r"^\s*HEIGHT\s+(\d+)", text, re.M)
        if not (w and h):
            raise _BadHeader("no WIDTH / HEIGHT line")
        return int(w.group(1)), int(h.group(1))
    body = re.sub(rb"#[^\n\r]*", b" ", head[2:])  # comments
    tokens = body.split(maxsplit=2)
    if len(tokens) < 2 or not (tokens[0].isdigit() and tokens[1].isdigit()) or len(tokens[0]) > 9 or len(tokens[1]) > 9:
        raise _BadHeader("no width and height after the magic number")
    return int(tokens[0]), int(tokens[1])


def _webp(f: BinaryIO) -> tuple[int, int]:
    f.seek(12)
    kind, _ = struct.unpack("<4sI", _read(f, 8))
    if kind == b"VP8X":
        b = _read(f, 10)
        return 1 + int.from_bytes(b[4:7], "little"), 1 + int.from_bytes(b[7:10], "little")
    if kind == b"VP8L":
        b = _read(f, 5)
        if b[0] != 0x2F:
            raise _BadHeader("no VP8L signature")
        bits = int.from_bytes(b[1:5], "little")
        return 1 + (bits & 0x3FFF), 1 + ((bits >> 14) & 0x3FFF)
    if kind == b"VP8 ":
        b = _read(f, 10)
        if b[3:6] != b"\x9d\x01\x2a":
            raise _BadHeader("no VP8 start code")
        w, h = struct.unpack("<HH", b[6:10])
        return w & 0x3FFF, h & 0x3FFF
    raise _BadHeader(f"unknown WebP chunk {kind!r}")


def _cstring(f: BinaryIO) -> bytes:
    out = bytearray()
    while True:
        c = _read(f, 1)
        if c == b"\0":
            return bytes(out)
        out += c
        if len(out) > 255:
            raise _BadHeader("an attribute name longer than 255 bytes")


def _exr(f: BinaryIO) -> tuple[int, int]:
    f.seek(8)
    while f.tell() < _HEADER_LIMIT:
        name = _cstring(f)
        if not name:
            break
        typ = _cstring(f)
        (size,) = struct.unpack("<i", _read(f, 4))
        if size < 0:
            raise _BadHeader(f"attribute {name!r} of {size} bytes")
        if name == b"dataWindow" and typ == b"box2i" and size == 16:
            x0, y0, x1, y1 = struct.unpack("<iiii", _read(f, 16))
            return x1 - x0 + 1, y1 - y0 + 1
        f.seek(size, os.SEEK_CUR)
    raise _BadHeader("no dataWindow attribute")


#: magic bytes -> (format name, header reader)
_FORMATS = [
    (b"\x89PNG\r\n\x1a\n", "PNG", _png),
    (b"\xff\xd8", "JPEG", _jpeg),
    (b"II*\x00", "TIFF", _tiff), (b"MM\x00*", "TIFF", _tiff),
    (b"II+\x00", "TIFF", _tiff), (b"MM\x00+", "TIFF", _tiff),
    (b"BM", "BMP", _bmp),
    (b"v/1\x01", "OpenEXR", _exr),
] + [(f"P{k}".encode(), "PNM", _pnm) for k in "1234567fF"]
_SUPPORTED = "PNG, JPEG, TIFF, BMP, PNM, WebP or OpenEXR"


def _size_of(f: BinaryIO, source) -> tuple[int, int, str]:
    magic = f.read(16)
    if magic[:4] == b"RIFF" and magic[8:12] == b"WEBP":
        fmt, reader = "WebP", _webp
    else:
        fmt, reader = next(((n, r) for m, n, r in _FORMATS if magic.startswith(m)), (None, None))
        if reader is None:
            raise ImageError(f"{source}: cannot read image (not a {_SUPPORTED} file)")
    try:
        w, h = reader(f)
    except (_BadHeader, struct.error) as exc:
        raise ImageError(f"{source}: cannot read image (bad {fmt} header: {exc})") from None
    if not (w > 0 and h > 0):
        raise ImageError(f"{source}: cannot read image (its {fmt} header declares {w}x{h} px)")
    return int(w), int(h), fmt


def image_size_from_header(path: str | os.PathLike) -> tuple[int, int, str]:
    """``(width, height, format)`` of an image file, from its header only (nothing is decoded).

    Raises :class:`ImageError` (one line naming the file) for a missing file, an unknown format or
    a truncated or malformed header.

    >>> import tempfile, zlib
    >>> png = b"\\x89PNG\\r\\n\\x1a\\n" + (13).to_bytes(4, "big") + b"IHDR" + (20000).to_bytes(4, "big") * 2
    >>> with tempfile.NamedTemporaryFile(suffix=".png") as t:
    ...     _ = t.write(png + bytes(5)); t.flush()
    ...     image_size_from_header(t.name)
    (20000, 20000, 'PNG')
    """
    p = Path(path)
    with _file_errors(p):
        with open(p, "rb") as f:
            return _size_of(f, p)


@contextlib.contextmanager
def _file_errors(p: Path):
    """Opening or reading ``p`` fails as one :class:`ImageError` line naming it."""
    try:
        yield
    except FileNotFoundError:
        raise ImageError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise ImageError(f"{p}: is a folder, not an image") from None
    except OSError as exc:
        raise ImageError(f"{p}: cannot read ({exc.strerror or exc})") from None
    except MemoryError:
        raise ImageError(f"{p}: not enough memory to read it") from None


def _too_large(source, w: int, h: int, fmt: str, max_pixels: int) -> ImageTooLargeError:
    need = max(w * h, 1)
    return ImageTooLargeError(f"{source}: the {fmt} declares {w}x{h} px ({need / 1e6:.1f} megapixels), over the "
                              f"limit of {max_pixels / 1e6:g} megapixels; pass --max-pixels {need} to read it anyway")


def check_image_size(path: str | os.PathLike, max_pixels: int = DEFAULT_MAX_PIXELS) -> tuple[int, int]:
    """``(width, height)`` of an image file from its header; :class:`ImageTooLargeError` (naming
    the file, its size and ``--max-pixels``) when it has more than ``max_pixels`` pixels."""
    w, h, fmt = image_size_from_header(path)
    if w * h > max_pixels:
        raise _too_large(path, w, h, fmt, max_pixels)
    return w, h


def decode_image(data: NDArray, source) -> NDArray:
    """Decode the (N,) uint8 bytes of an image file with OpenCV, keeping depth and channels:
    (H, W) or (H, W, C) in OpenCV's channel order (BGR[A]), uint8, uint16 or float32.

    Call it only on bytes whose header passed :func:`check_image_size`."""
    import cv2  # heavy: OpenCV, only when an image is handled here

    try:
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    except cv2.error as exc:  # e.g. over OpenCV's own pixel limit
        detail = str(exc).strip().splitlines()[-1] if str(exc).strip() else "decoder error"
        raise ImageError(f"{source}: OpenCV cannot decode it ({detail.strip()})") from None
    except MemoryError:
        raise ImageError(f"{source}: not enough memory to decode it") from None
    if img is None:
        raise ImageError(f"{source}: cannot read image (corrupt or unsupported format)")
    return img


def read_image(path: str | os.PathLike, max_pixels: int = DEFAULT_MAX_PIXELS) -> NDArray:
    """Read an image file with its depth and channels, after checking its header's size.

    Parameters
    ----------
    path : the file (PNG, JPEG, TIFF, BMP, PNM, WebP or OpenEXR).
    max_pixels : refuse images of more pixels (width x height) than this.

    Returns
    -------
    (H, W) or (H, W, C) array, uint8, uint16 or float32, channels in OpenCV's order (BGR[A]).

    Raises
    ------
    ImageTooLargeError
        The header declares more than ``max_pixels`` pixels (nothing is decoded).
    ImageError
        The file is missing, not an image, or corrupt; one line naming it.
    """
    p = Path(path)
    with _file_errors(p):
        with open(p, "rb") as f:
            regular = stat.S_ISREG(os.fstat(f.fileno()).st_mode)
            # a pipe or device cannot seek: its header is looked for in its first megabyte
            head = b"" if regular else f.read(1 << 20)
            w, h, fmt = _size_of(f if regular else io.BytesIO(head), p)
            if w * h > max_pixels:
                raise _too_large(p, w, h, fmt, max_pixels)
            limit = w * h * _MAX_BYTES_PER_PIXEL + _METADATA_BYTES
            if regular:
                f.seek(0)
            rest = _read_at_most(f, limit - len(head), regular)  # never more than an image can hold
            raw = None if rest is None else head + rest
            if raw is None:
                raise ImageError(f"{p}: cannot read image (the file holds more than {limit} bytes, more than a "
                                 f"{w}x{h} px image can)")
            data = np.frombuffer(raw, dtype=np.uint8)
    return decode_image(data, p)


#: the suffixes of the files a folder given as input contributes (:func:`collect_inputs`)
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".webp", ".exr"}


def collect_inputs(inputs: list[str]) -> list[Path]:
    """Expand folders into their image files (by :data:`IMAGE_SUFFIXES`, sorted); keep files as given."""
    files: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            files.extend(sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES))
        else:
            files.append(p)
    return files


def _read_at_most(f: BinaryIO, limit: int, regular: bool) -> bytes | None:
    """The rest of ``f`` from its position, or None if it holds more than ``limit`` bytes (a
    regular file by its size, anything else by reading 16 MB chunks up to the limit)."""
    if regular:
        return f.read() if os.fstat(f.fileno()).st_size - f.tell() <= limit else None
    chunks, total = [], 0
    while total <= limit:
        b = f.read(min(1 << 24, limit + 1 - total))
        if not b:
            return b"".join(chunks)
        chunks.append(b)
        total += len(b)
    return None


_SUFFIX = {"": 1, "k": 10 ** 3, "m": 10 ** 6, "g": 10 ** 9}


def parse_max_pixels(text: str | int | None, flag: str = "--max-pixels") -> int:
    """The pixel limit from a flag's text: an integer, a number with a ``k``/``M``/``G`` suffix
    (``100M``) or in e-notation (``2e8``); :class:`ImageError` naming the flag otherwise.

    >>> parse_max_pixels("100M"), parse_max_pixels("2.5e8"), parse_max_pixels(None)
    (100000000, 250000000, 100000000)
    """
    if text is None:
        return DEFAULT_MAX_PIXELS
    s = str(text).strip()
    m = re.fullmatch(r"([0-9]+(?:\.[0-9]*)?(?:[eE][+-]?[0-9]{1,3})?)\s*([kKmMgG]?)", s)
    value = float(m.group(1)) * _SUFFIX[m.group(2).lower()] if m else math.nan
    if not (math.isfinite(value) and 1 <= value <= 1e12):
        raise ImageError(f"{flag}: expected a pixel count between 1 and 1e12 such as 100M or 250000000, "
                         f"got {s[:40]!r}")
    return int(value)


def add_max_pixels_argument(parser: argparse.ArgumentParser) -> None:
    """``--max-pixels N`` (read with :func:`parse_max_pixels`), for every command reading images."""
    parser.add_argument("--max-pixels", metavar="N", default=None,
                        help=f"refuse images of more pixels than this, from their header before decoding "
                             f"(default {DEFAULT_MAX_PIXELS // 10 ** 6}M; e.g. 250M)")


def write_image(path: str | os.PathLike, img: NDArray, *, fsync: bool = False) -> Path:
    """Encode ``img`` by ``path``'s suffix and write it atomically (a temporary name, then a rename).

    A crash or a full disk leaves no partial file under ``path``. Float images go to ``.tiff``
    (the returned path says so).

    Parameters
    ----------
    path : path
        The output file; its suffix picks the format (``.png``, ``.jpg``, ``.tiff``, ...).
    img : (H, W) or (H, W, C) ndarray
        The image, in OpenCV's channel order (BGR), any depth OpenCV writes.
    """
    import cv2  # heavy: OpenCV, only when an image is handled here

    path = Path(path)
    if img.dtype in (np.float32, np.float64):
        path = path.with_suffix(".tiff")
    ok, buf = cv2.imencode(path.suffix, img)
    if not ok:
        raise ImageError(f"{path}: cannot encode the image as {path.suffix or 'no format'}")
    return atomic_write_bytes(path, buf.tobytes(), fsync=fsync)
