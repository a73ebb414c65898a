"""RAW stills through rawpy (LibRaw): linear decoding for calibration, from files or a watch folder.

:func:`decode_raw` turns a RAW file (DNG, CR2, NEF, ARW, ...) into a linear 16-bit image and its
metadata. The decode is chosen for measurement, not for looks:

* no automatic brightening (``no_auto_bright``), linear gamma ``(1, 1)``, 16-bit output;
* a fixed scale: LibRaw maps ``counts - black`` to ``(counts - black) * 65535 / (white - black)``
  (rounded down, clipped to 65535), with its content-dependent lowering of the white level turned
  off (``adjust_maximum_thr=0``), so a pixel with twice the light above black decodes to twice
  the value, in every file of a camera whatever else is in the picture;
* no white balance by default (unit multipliers): the channels keep the sensor's own relative
  sensitivities, the same in every frame whatever the camera chose. ``white_balance="camera"``
  applies the as-shot multipliers instead (those of the metadata's ``camera_whitebalance``,
  normalised by LibRaw to a smallest of 1), which clips highlights earlier;
* the camera's own colour space (``ColorSpace.raw``: no colour matrix, so no channel mixing);
* the sensor's orientation (``user_flip=0``): a camera turned to portrait still gives
  landscape images, as calibration needs.

``mode`` picks the output: ``"rgb"`` (H, W, 3) demosaiced (AHD), channels in R, G, B order;
``"grey"`` (H, W) the mean of those three channels (same scale); ``"mosaic"`` (H, W) the raw
Bayer mosaic as recorded (visible area, black level not subtracted, no scaling), with the colour
of each site given by ``metadata["cfa_pattern"]``.

A file LibRaw cannot decode raises :class:`RawFileError` with a one-line message that starts with
the file's name, e.g. ``x.dng: truncated or corrupt RAW data (LibRawIOError)``. (LibRaw itself may
print a line such as "Unexpected end of file" to stderr on such files.)

:class:`RawDriver` hands out the stills as frames, from a list of files or from a folder a
tethered camera writes into (:meth:`RawDriver.watch`): new files are taken once their size and
modification time have not changed for ``settle_s``; files present when the folder was first
opened, and files already taken, are skipped.

Frame timestamps are on the host monotonic clock, as every driver's: the moment the file reached
its final size (watch mode: that is when the tethered camera delivered it, so the stills of one
shot from several cameras fall together) or was read (list mode). The capture time the file
records (EXIF DateTimeOriginal, as LibRaw reads it: 1 s resolution, camera clock in camera local
time, read in the host's time zone), else the file's modification time, is in the metadata
(``capture_time``, ``capture_time_ns`` and ``device_timestamp_ns``, Unix epoch;
``timestamp_source``: ``"exif"`` or ``"mtime"``). Camera clocks are neither synchronised nor
fine enough to group stills by.
"""

from __future__ import annotations

import fnmatch
import os
import struct
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np
import rawpy
from numpy.typing import NDArray

from panocal.capture.base import (
    CaptureError, CaptureTimeout, DeviceNotFound, Driver, EndOfStream, Frame, as_image, monotonic_ns,
)
from panocal.errors import ParameterError
from panocal.io.images import DEFAULT_MAX_PIXELS

__all__ = ["RawFileError", "decode_raw", "RawDriver", "DECODE_MODES", "WHITE_BALANCES", "read_make_model"]

DECODE_MODES = ("rgb", "grey", "mosaic")
WHITE_BALANCES = ("none", "camera")


class RawFileError(CaptureError):
    """A file is not a RAW file LibRaw decodes, or is truncated or corrupt.

    The message is one line that starts with the file name and says what is wrong.
    """


_LIBRAW_REASONS = (  # (rawpy error class name, what it means for the user), most specific first
    ("LibRawFileUnsupportedError", "not a RAW file, or a RAW format LibRaw does not support"),
    ("LibRawIOError", "truncated or corrupt RAW data"),
    ("LibRawDataError", "corrupt RAW data"),
    ("LibRawTooBigError", "image too big for LibRaw"),
    ("LibRawUnsufficientMemoryError", "not enough memory to decode it"),
    ("LibRawRequestForNonexistentImageError", "the file has no such image"),
    ("LibRawNotImplementedError", "a RAW variant LibRaw cannot decode"),
)


def _file_error(path: Path, exc: BaseException) -> RawFileError:
    """The RawFileError for an exception rawpy raised on ``path``."""
    kind = type(exc).__name__
    for name, reason in _LIBRAW_REASONS:
        cls = getattr(rawpy, name, None)
        if cls is not None and isinstance(exc, cls):
            return RawFileError(f"{path}: {reason} ({kind})")
    detail = exc.args[0] if exc.args else ""
    if isinstance(detail, bytes):
        detail = detail.decode("utf-8", "replace")
    detail = " ".join(str(detail).split())
    return RawFileError(f"{path}: LibRaw cannot decode it: {detail or 'unknown error'} ({kind})")


def _check_file(path: Path) -> None:
    if not path.exists():
        raise RawFileError(f"{path}: no such file")
    if path.is_dir():
        raise RawFileError(f"{path}: is a directory, not a RAW file")
    try:
        size = path.stat().st_size
        with open(path, "rb"):
            pass
    except OSError as exc:
        raise RawFileError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if size == 0:
        raise RawFileError(f"{path}: empty file (0 bytes)")


def _check_options(mode: str, white_balance: str) -> None:
    if mode not in DECODE_MODES:
        raise ParameterError(f"raw: mode must be one of {', '.join(DECODE_MODES)}, got {mode!r}")
    if white_balance not in WHITE_BALANCES:
        raise ParameterError(f"raw: white_balance must be one of {', '.join(WHITE_BALANCES)}, got {white_balance!r}")


def _params(white_balance: str) -> rawpy.Params:
    wb = {"use_camera_wb": True} if white_balance == "camera" else {"user_wb": [1.0, 1.0, 1.0, 1.0]}
    return rawpy.Params(gamma=(1.0, 1.0), no_auto_bright=True, output_bps=16, output_color=rawpy.ColorSpace.raw,
                        user_flip=0, adjust_maximum_thr=0.0, **wb)


def decode_raw(path: str | os.PathLike, mode: str = "rgb", *, white_balance: str = "none",
               max_pixels: int = DEFAULT_MAX_PIXELS) -> tuple[NDArray[np.uint16], dict[str, Any]]:
    """Decode a RAW file to linear 16-bit data for calibration.

    Parameters
    ----------
    path : the RAW file.
    mode : ``"rgb"``, ``"grey"`` or ``"mosaic"`` (see the module docstring).
    white_balance : ``"none"`` (unit multipliers, the default) or ``"camera"`` (as shot);
        ignored for ``"mosaic"``.
    max_pixels : the largest sensor (raw width x raw height, pixels) decoded; the size is read
        from the file's header (LibRaw's identify) before anything is unpacked.

    Returns
    -------
    image : (H, W, 3) uint16 for ``"rgb"`` (R, G, B), (H, W) uint16 otherwise. ``"rgb"`` and
        ``"grey"`` are ``(counts - black) * 65535 / (white - black)`` (times the white-balance
        multiplier), ``"mosaic"`` is raw counts.
    metadata : JSON-serialisable dict: ``source``, ``mode``, ``white_balance``, ``make``, ``model``
        (None if unknown), ``black_level`` (per channel, counts), ``white_level`` (counts),
        ``cfa_pattern`` (e.g. ``"RGGB"``; None for non-Bayer sensors), ``iso``, ``exposure_us``,
        ``aperture``, ``focal_length_mm`` (None if not recorded), ``camera_whitebalance``,
        ``capture_time`` (ISO 8601, camera local time) and ``capture_time_ns`` (Unix epoch, ns;
        both None if not recorded), ``raw_type``, ``channel_order``.

    Raises
    ------
    RawFileError : missing, unreadable, non-RAW, unsupported, truncated or corrupt file.
    """
    path = Path(path)
    _check_options(mode, white_balance)
    _check_file(path)
    try:
        with rawpy.imread(str(path)) as raw:
            sizes = raw.sizes
            if sizes.raw_width * sizes.raw_height > max_pixels:
                raise RawFileError(f"{path}: its header declares a {sizes.raw_width}x{sizes.raw_height} px sensor, "
                                   f"over the limit of {max_pixels} pixels (--max-pixels raises it)")
            raw.unpack()
            meta = _metadata(raw, path)
            if mode == "mosaic":
                if raw.raw_type != rawpy.RawType.Flat or raw.raw_pattern is None:
                    raise RawFileError(f"{path}: no Bayer mosaic to return ({raw.raw_type.name} RAW); "
                                       "use mode='rgb' or 'grey'")
                image = np.array(raw.raw_image_visible, dtype=np.uint16, copy=True)
            else:
                rgb = raw.postprocess(_params(white_balance))
                image = rgb if mode == "rgb" else np.round(rgb.mean(axis=2)).astype(np.uint16)
    except (rawpy.LibRawError, rawpy.NotSupportedError) as exc:
        raise _file_error(path, exc) from None
    except OSError as exc:
        raise RawFileError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    meta.update(mode=mode, white_balance="none" if mode == "mosaic" else white_balance,
                channel_order={"rgb": "RGB", "grey": "grey", "mosaic": "CFA"}[mode])
    return as_image(image), meta


def _metadata(raw: "rawpy.RawPy", path: Path) -> dict[str, Any]:
    make, model = read_make_model(path)
    pattern = raw.raw_pattern
    desc = raw.color_desc.decode("ascii", "replace")
    cfa = "".join(desc[int(i)] for i in np.asarray(pattern).ravel()) if pattern is not None else None
    meta: dict[str, Any] = {
        "source": str(path), "make": make, "model": model,
        "black_level": [int(v) for v in raw.black_level_per_channel], "white_level": int(raw.white_level),
        "cfa_pattern": cfa, "raw_type": raw.raw_type.name,
        "camera_whitebalance": [float(v) for v in raw.camera_whitebalance],
        "iso": None, "exposure_us": None, "aperture": None, "focal_length_mm": None,
        "capture_time": None, "capture_time_ns": None,
    }
    try:
        other = raw.other
    except (ValueError, OverflowError, OSError):  # a capture time datetime cannot hold
        return meta
    for key, value, scale in (("iso", other.iso_speed, 1.0), ("exposure_us", other.shutter_speed, 1e6),
                              ("aperture", other.aperture, 1.0), ("focal_length_mm", other.focal_length, 1.0)):
        if value and value > 0:
            meta[key] = round(float(value) * scale, 3)  # LibRaw stores float32
    epoch_s = other.timestamp.timestamp() if other.timestamp is not None else 0  # naive local, as LibRaw read it
    if epoch_s > 0:
        meta["capture_time"] = other.timestamp.isoformat()
        meta["capture_time_ns"] = int(round(epoch_s)) * 1_000_000_000
    return meta


def read_make_model(path: str | os.PathLike) -> tuple[str | None, str | None]:
    """Camera make and model from a TIFF-based RAW file's first IFD (DNG, CR2, NEF, ARW, ...).

    rawpy does not expose LibRaw's make/model, so the TIFF tags Make (271) and Model (272) are read
    directly; (None, None) for other containers (CR3, RAF, ...) or if they are missing.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8 or head[:2] not in (b"II", b"MM"):
                return None, None
            e = "<" if head[:2] == b"II" else ">"
            (ifd,) = struct.unpack(e + "I", head[4:8])
            f.seek(ifd)
            (n,) = struct.unpack(e + "H", f.read(2))
            if not 0 < n < 1000:
                return None, None
            table = f.read(12 * n)
            found = {}
            for i in range(n):
                tag, typ, count, value = struct.unpack(e + "HHI4s", table[12 * i:12 * i + 12])
                if tag in (271, 272) and typ == 2 and 0 < count < 256:
                    if count <= 4:
                        data = value[:count]
                    else:
                        f.seek(struct.unpack(e + "I", value)[0])
                        data = f.read(count)
                    found[tag] = data.split(b"\0", 1)[0].decode("utf-8", "replace").strip() or None
            return found.get(271), found.get(272)
    except (OSError, struct.error):
        return None, None


class RawDriver(Driver):
    """RAW stills as frames: from a list of files, or from a folder a tethered camera writes into.

    Parameters
    ----------
    files : the RAW files, taken in the order given (list mode).
    folder : watch this folder for new files instead (watch mode; see :meth:`watch`).
    pattern : watch mode: file name pattern(s), case-insensitive (``"*.dng"``, ``("*.cr2", "*.nef")``).
        Names starting with "." (temporary files) are never taken.
    settle_s : watch mode: a file is taken once its size and mtime have not changed for this long, s.
    poll_s : watch mode: how often the folder is looked at, s (default: ``min(0.1, settle_s / 2)``).
    include_existing : watch mode: also take the files already in the folder when it is first
        opened (default: skip them).
    name : the camera's name in frames and messages.
    mode, white_balance : how files are decoded (:func:`decode_raw`).

    ``grab()`` raises :class:`~panocal.capture.base.CaptureTimeout` when the list is used up
    (:attr:`exhausted` is then True) or, in watch mode, when no new file has settled within the
    timeout; :class:`RawFileError` for a file that does not decode (it counts as taken, the next
    ``grab()`` moves on). Iterating over the driver yields the frames until the list is used up
    (in watch mode, until ``grab()`` raises, e.g. on a timeout).
    """

    def __init__(self, files: Iterable[str | os.PathLike] | None = None, *, folder: str | os.PathLike | None = None,
                 pattern: str | Sequence[str] = "*", settle_s: float = 0.5, poll_s: float | None = None,
                 include_existing: bool = False, name: str = "raw", mode: str = "rgb", white_balance: str = "none"):
        super().__init__(name)
        if (files is None) == (folder is None):
            which = "both" if files is not None else "neither"
            raise ParameterError(f"{self.name}: give either files or folder, not {which}")
        _check_options(mode, white_balance)
        if not settle_s >= 0:
            raise ParameterError(f"{self.name}: settle_s must be >= 0 s, got {settle_s!r}")
        self.files = None if files is None else [Path(p) for p in files]
        self.folder = None if folder is None else Path(folder)
        self.patterns = tuple(p.lower() for p in ([pattern] if isinstance(pattern, str) else pattern))
        self.settle_s = float(settle_s)
        self.poll_s = float(poll_s) if poll_s is not None else max(0.005, min(0.1, self.settle_s / 2))
        self.include_existing = bool(include_existing)
        self.mode, self.white_balance = mode, white_balance
        self._next = 0                   # list mode: index of the next file
        self._seen: set[str] = set()     # watch mode: files taken or skipped
        self._pending: dict[str, tuple[int, int, int]] = {}  # watch mode: path -> (size, mtime_ns, since_ns)
        self._snapshot_taken = False
        self._sequence = 0

    @classmethod
    def watch(cls, folder: str | os.PathLike, pattern: str | Sequence[str] = "*", settle_s: float = 0.5,
              **kwargs) -> "RawDriver":
        """A driver over the new files a tethered camera writes into ``folder`` (see the class)."""
        return cls(folder=folder, pattern=pattern, settle_s=settle_s, **kwargs)

    @property
    def exhausted(self) -> bool:
        """List mode: every file has been taken. Always False in watch mode."""
        return self.files is not None and self._next >= len(self.files)

    # ---- lifecycle ---------------------------------------------------------------------------
    def _open(self) -> None:
        if self.files is not None:
            missing = [p for p in self.files[self._next:] if not p.is_file()]
            if missing:
                more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
                raise DeviceNotFound(f"{self.name}: no such file {missing[0]}{more}")
            return
        if not self.folder.is_dir():
            raise DeviceNotFound(f"{self.name}: no such folder {self.folder}")
        if not self._snapshot_taken:  # only the first open: a reconnect must not skip new files
            if not self.include_existing:
                self._seen.update(str(p) for p in self._candidates())
            self._snapshot_taken = True

    def _close(self) -> None:
        self._pending.clear()

    def __iter__(self) -> Iterator[Frame]:
        if not self.is_open:
            self.open()
        while not self.exhausted:
            yield self.grab()

    # ---- frames ------------------------------------------------------------------------------
    def _grab(self, timeout_s: float) -> Frame:
        if self.files is not None:
            if self.exhausted:
                raise EndOfStream(f"{self.name}: no more files (all {len(self.files)} taken)")
            path = self.files[self._next]
            self._next += 1
            return self._frame(path)
        deadline = monotonic_ns() + int(max(0.0, timeout_s) * 1e9)
        while True:
            path = self._settled_file()
            if path is not None:
                self._seen.add(str(path))
                pending = self._pending.pop(str(path), None)
                return self._frame(path, pending[2] if pending else None)  # when it reached its size
            now = monotonic_ns()
            if now >= deadline:
                raise CaptureTimeout(f"{self.name}: no new file matching {' or '.join(self.patterns)} "
                                     f"in {self.folder} within {timeout_s:g} s")
            time.sleep(min(self.poll_s, (deadline - now) / 1e9))

    def _candidates(self) -> list[Path]:
        try:
            entries = list(os.scandir(self.folder))
        except OSError as exc:
            raise DeviceNotFound(f"{self.name}: cannot list {self.folder} ({exc.strerror or exc})") from None
        out = []
        for e in entries:
            low = e.name.lower()
            if e.name.startswith(".") or not any(fnmatch.fnmatchcase(low, p) for p in self.patterns):
                continue
            try:
                if e.is_file():
                    out.append(Path(e.path))
            except OSError:
                continue
        return out

    def _settled_file(self) -> Path | None:
        """The oldest new file whose size and mtime have held for ``settle_s``, or None."""
        now = monotonic_ns()
        settle_ns = int(self.settle_s * 1e9)
        ready = []
        present = set()
        for p in self._candidates():
            key = str(p)
            if key in self._seen:
                continue
            present.add(key)
            try:
                st = p.stat()
            except OSError:  # gone (renamed, deleted) since the listing
                continue
            size, mtime = st.st_size, st.st_mtime_ns
            prev = self._pending.get(key)
            if prev is None or prev[:2] != (size, mtime):
                self._pending[key] = (size, mtime, now)
                if not (settle_ns == 0 and size > 0):
                    continue
                since = now
            else:
                since = prev[2]
            if size > 0 and now - since >= settle_ns:
                ready.append((mtime, p.name, p))
        for key in list(self._pending):
            if key not in present:
                del self._pending[key]
        return min(ready)[2] if ready else None

    def _frame(self, path: Path, arrived_ns: int | None = None) -> Frame:
        image, meta = decode_raw(path, self.mode, white_balance=self.white_balance)
        if meta["capture_time_ns"] is not None:
            wall_ns, source = meta["capture_time_ns"], "exif"
        else:
            wall_ns, source = path.stat().st_mtime_ns, "mtime"
            meta["capture_time_ns"] = int(wall_ns)
            meta["capture_time"] = datetime.fromtimestamp(wall_ns / 1e9, tz=timezone.utc).astimezone().isoformat()
        meta["timestamp_source"] = source
        meta["device_timestamp_ns"] = int(wall_ns)
        meta["device_id"] = str(self.folder if self.folder is not None else path.parent)
        frame = Frame(image=image, camera=self.name, timestamp_ns=monotonic_ns() if arrived_ns is None else arrived_ns,
                      sequence=self._sequence, metadata=meta)
        self._sequence += 1
        return frame
