"""Writing a session: MCAP segments with ``writev`` from the images' buffers, an fsync per set,
the manifest replaced atomically after every set (:class:`SessionWriter`)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
import copy
import errno
import json
import os
import shutil
import struct
import time
import uuid
import zlib
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from panocal import __version__
from panocal.errors import PanocalError
from panocal.io.atomic import atomic_write_bytes
from panocal.rigs.layout import builtin_layouts, layout_file
from panocal.session.cdr import (
    _byte_view,
    _image_layout,
    _image_prefix,
    _ros_calibration,
    encode_camera_info,
    encode_string,
    encode_tf_message,
    image_encoding,
    rig_transform,
)
from panocal.session.files import _fsync_dir, _lock_session, _start_writeback, _unlock_session, _writev_all
from panocal.session.format import (
    _CAMERA_NAME,
    _DISK_FULL,
    _MSG_HEAD,
    _MSG_INDEX_ONE,
    _SMALL,
    _TF_STATIC_QOS,
    CAMERA_INFO_SCHEMA,
    FORMAT_NAME,
    FORMAT_VERSION,
    IMAGE_SCHEMA,
    MAGIC,
    MANIFEST,
    RECORDING,
    RESERVE,
    RIG_FRAME,
    SEGMENTS,
    SET_SCHEMA,
    SET_TOPIC,
    STATUSES,
    STRING_SCHEMA,
    TF_SCHEMA,
    TF_STATIC_TOPIC,
    FISHEYE_DISTORTION_MODEL,
    UNIFIED_DISTORTION_MODEL,
    DiskFullError,
    SessionError,
    _compressor,
    _jsonable,
    _record_bytes,
    crc32,
    crc32_combine,
)
from panocal.session.frames import CaptureSet
from panocal.session.scan import _SegScan


#: what a CameraInfo channel's d holds, by distortion model
_D_NOTE = {UNIFIED_DISTORTION_MODEL: "xi, k1, k2, p1, p2 (cv2.omnidir)",
           FISHEYE_DISTORTION_MODEL: "k1, k2, k3, k4 (cv2.fisheye)"}


def _utc_iso(unix_ns: int) -> str:
    return datetime.fromtimestamp(unix_ns / 1e9, tz=timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")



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
    (an exception whose class names its ``session_status``, as :class:`panocal.capture.base.DeviceLost`
    does) or ``failed``.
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
                                 schema_id=3, metadata={"camera": c,
                                                        "distortion_model": self._camera_infos[c]["distortion_model"],
                                                        "d": _D_NOTE.get(self._camera_infos[c]["distortion_model"], "")})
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
        if issubclass(exc_type, DiskFullError):
            status = "disk-full"
        elif issubclass(exc_type, KeyboardInterrupt):
            status = "interrupted"
        elif getattr(exc_type, "session_status", None) in STATUSES:  # a driver's error says (DeviceLost)
            status = exc_type.session_status
        else:
            status = "failed"
        try:
            self.close(status, f"{exc_type.__name__}: {exc}" if str(exc) else exc_type.__name__)
        except PanocalError:
            pass  # the original exception is the one to see

    def __repr__(self) -> str:
        return f"SessionWriter({str(self._path)!r}, cameras={list(self.cameras)}, sets={self.sets_written})"


def _read_rig_layout(session: Path, rig_layout) -> bytes:

    p = layout_file(rig_layout)
    if not p.is_file():
        raise SessionError(f"{rig_layout}: no such rig layout file or built-in layout ({', '.join(builtin_layouts())})")
    try:
        return p.read_bytes()
    except OSError as exc:
        raise SessionError(f"{p}: cannot read the rig layout: {exc.strerror}") from None


