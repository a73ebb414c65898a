"""Exporting a session's images as files and a ``timestamps.csv`` (:func:`export_session`)."""

from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from panocal.io.atomic import atomic_write_bytes
from panocal.io.names import output_path
from panocal.session.format import _DISK_FULL, MANIFEST, Progress, SessionError
from panocal.session.manifest import _parse_manifest
from panocal.session.reader import SessionReader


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
    import cv2  # heavy: OpenCV, only when an image is handled here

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
