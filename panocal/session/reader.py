"""Reading a session: the manifest checked name by name and number by number, and
:class:`SessionReader` (the manifest's index, or the segments' scans when there is none)."""

from __future__ import annotations

import os
import struct
import sys
import zlib
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
from mcap.opcode import Opcode
from numpy.typing import NDArray

from panocal.session.cdr import _ENCODINGS, _parse_image_prefix, _Short, decode_image
from panocal.session.format import FORMAT_NAME, FORMAT_VERSION, MANIFEST, RECORDING, SEGMENTS, SessionError, _decompress
from panocal.session.frames import CaptureSet, Frame
from panocal.session.manifest import _load_manifest, _session_info_from_segment
from panocal.session.scan import _Msg, _scan_segment, _SegScan, _SetLoc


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


