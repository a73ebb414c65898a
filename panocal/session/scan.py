"""Scanning a segment: every record's framing checked, resynchronisation at damage, the sets
and images found (what the reader, verify and repair build on)."""

from __future__ import annotations

import io
import json
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
from mcap.data_stream import ReadDataStream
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
from numpy.typing import NDArray

from panocal.session.cdr import decode_image, set_record_json
from panocal.session.checks import _I64, _MAX_CHUNK, _Bad, _int, _json, _name, _names, _shown
from panocal.session.format import _KNOWN_OPCODES, _SMALL, MAGIC, SEGMENTS, SET_TOPIC, TF_STATIC_TOPIC, _decompress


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


