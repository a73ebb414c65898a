"""Rebuilding a damaged session beside it, verified, swapped in by a journal, originals kept
(:func:`repair_session`)."""

from __future__ import annotations

import json
import os
import shutil
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

from panocal.io.atomic import atomic_write_bytes
from panocal.io.names import output_path
from panocal.session.checks import _json
from panocal.session.files import _fsync_dir, _lock_session, _unlock_session
from panocal.session.format import (
    MANIFEST,
    REPAIR_BACKUP,
    REPAIR_TMP,
    RESERVE,
    SEGMENTS,
    STATUSES,
    Progress,
    SessionError,
)
from panocal.session.frames import Frame
from panocal.session.manifest import _info_cameras, _load_manifest, _parse_manifest, _session_info_from_segment
from panocal.session.reader import _capture_set, _read_image
from panocal.session.scan import _image_problem, _scan_segment, _SegScan, _SetLoc
from panocal.session.verify import _byte_progress, _ranges, verify_session
from panocal.session.writer import SessionWriter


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


