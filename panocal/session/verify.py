"""Checking a session against its manifest and its records' crc32s (:func:`verify_session`)."""

from __future__ import annotations

import json
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

from panocal.session.checks import _Bad, _names
from panocal.session.files import _lock_session, _unlock_session
from panocal.session.format import MANIFEST, RECORDING, SEGMENTS, STATUSES, Progress
from panocal.session.manifest import _parse_manifest
from panocal.session.scan import _scan_segment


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


