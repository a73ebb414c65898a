"""The manifest (``manifest.json``) checked field by field, and the session description a
segment carries (what repair and a reader without a manifest rebuild from)."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Mapping

from panocal.session.checks import _I64, _Bad, _int, _json, _name, _names, _rel, _shown
from panocal.session.format import FORMAT_NAME, FORMAT_VERSION, MANIFEST, RECORDING, SEGMENTS, SessionError
from panocal.session.scan import _SegScan


def _check_manifest(m: dict) -> None:
    """Every field of the manifest a reader uses: types, ranges, names (:class:`_Bad`)."""
    cams = _names(m["cameras"], "cameras: camera")
    if not cams or len(set(cams)) != len(cams):
        raise _Bad(f"cameras must be unique names, at least one, got {_shown(cams)}")
    if m.get("compression", "none") not in ("none", "zstd", "lz4"):
        raise _Bad(f"compression must be none, zstd or lz4, got {_shown(m.get('compression'))}")
    for key in ("segment_sets", "segment_bytes"):
        if key in m:
            _int(m[key], key, 1)
    for key, typ in (("metadata", dict), ("clock", dict), ("stats", dict), ("reason", str)):
        if m.get(key) is not None and not isinstance(m[key], typ):
            raise _Bad(f"{key} must be a {typ.__name__}, got {_shown(m[key])}")
    for k, v in (m.get("clock") or {}).items():
        _int(v, f"clock.{k}")
    if (m.get("stats") or {}).get("sets") is not None:
        _int(m["stats"]["sets"], "stats.sets")

    def file_entry(e, what, folder):
        if not isinstance(e, dict):
            raise _Bad(f"{what} must be an object, got {_shown(e)}")
        _rel(e.get("file"), f"{what}.file", folder)
        crc = e.get("crc32")
        if crc is not None and not (isinstance(crc, str) and re.fullmatch(r"[0-9a-fA-F]{8}", crc)):
            raise _Bad(f"{what}.crc32 must be 8 hex digits, got {_shown(crc)}")

    if m.get("rig_layout") is not None:
        file_entry(m["rig_layout"], "rig_layout", None)
    calibs = m.get("calibrations")
    if calibs is not None:
        if not isinstance(calibs, dict):
            raise _Bad(f"calibrations must be an object, got {_shown(calibs)}")
        for cam, e in calibs.items():
            if _name(cam, "calibrations: camera name") not in cams:
                raise _Bad(f"calibrations: {cam} is not a camera of the session")
            file_entry(e, f"calibrations.{cam}", "calib")
    n_seg = len(m["segments"])
    for k, e in enumerate(m["segments"]):
        what = f"segments[{k}]"
        if not isinstance(e, dict):
            raise _Bad(f"{what} must be an object, got {_shown(e)}")
        _rel(e.get("file"), f"{what}: segment file", SEGMENTS)
        _int(e.get("bytes"), f"{what}.bytes")
        for key in ("sets", "first_set", "last_set"):
            if e.get(key) is not None:
                _int(e[key], f"{what}.{key}")
        if not isinstance(e.get("finished", True), bool):
            raise _Bad(f"{what}.finished must be true or false, got {_shown(e.get('finished'))}")
        crc = e.get("crc32")
        if crc is not None and not (isinstance(crc, str) and re.fullmatch(r"[0-9a-fA-F]{8}", crc)):
            raise _Bad(f"{what}.crc32 must be 8 hex digits, got {_shown(crc)}")
    for k, e in enumerate(m["sets"]):
        what = f"sets[{k}]"
        if not isinstance(e, dict):
            raise _Bad(f"{what} must be an object, got {_shown(e)}")
        _int(e.get("index"), f"{what}.index")
        _int(e.get("segment"), f"{what}.segment", 0, max(n_seg - 1, 0))
        if not n_seg:
            raise _Bad(f"{what}.segment: the manifest lists no segments")
        _int(e.get("timestamp_ns"), f"{what}.timestamp_ns")
        _int(e.get("skew_ns", 0), f"{what}.skew_ns")
        if e.get("trigger") is not None:
            _int(e["trigger"], f"{what}.trigger", -_I64)
        if not isinstance(e.get("complete", True), bool):
            raise _Bad(f"{what}.complete must be true or false, got {_shown(e.get('complete'))}")
        _names(e.get("missing") or [], f"{what}.missing: camera")
        dropped = e.get("dropped") or {}
        if not isinstance(dropped, dict):
            raise _Bad(f"{what}.dropped must be an object of camera: count, got {_shown(dropped)}")
        for cam, n in dropped.items():
            _int(n, f"{what}.dropped.{_name(cam, f'{what}.dropped: camera name')}")


def _parse_manifest(root: Path) -> tuple[dict | None, str | None]:
    """The manifest, or None and why not (one line, without the path)."""
    p = root / MANIFEST
    try:
        text = p.read_bytes().decode("utf-8")
    except FileNotFoundError:
        return None, "missing"
    except (OSError, UnicodeDecodeError) as exc:
        return None, f"unreadable ({getattr(exc, 'strerror', None) or exc})"
    try:
        m = _json(text, "the manifest")
    except _Bad as exc:
        return None, f"unreadable: {exc} (truncated or edited?)"
    if not isinstance(m, dict) or m.get("format") != FORMAT_NAME:
        return None, f"not a panocal session manifest (format {_shown(m.get('format')) if isinstance(m, dict) else None})"
    if m.get("version") != FORMAT_VERSION:
        return None, f"format version {_shown(m.get('version'))}; this panocal reads version {FORMAT_VERSION}"
    for key, typ in (("cameras", list), ("segments", list), ("sets", list), ("status", str)):
        if not isinstance(m.get(key), typ):
            return None, f"no valid {key!r}"
    try:
        _check_manifest(m)
    except _Bad as exc:
        return None, str(exc)
    return m, None


def _load_manifest(root: Path) -> dict:
    if not root.is_dir():
        raise SessionError(f"{root}: no such session folder")
    m, why = _parse_manifest(root)
    if m is None:
        raise SessionError(f"{root / MANIFEST}: {why}; `panocal session repair {root}` rebuilds it from the segments")
    return m


def _info_cameras(scan: _SegScan) -> list[str] | None:
    try:
        return _names(json.loads(scan.info["cameras"]), "camera") if scan.info else None
    except (ValueError, KeyError, TypeError):
        return None


def _session_info_from_segment(i: Mapping) -> dict:
    """What a segment's description says of its session (:class:`_Bad`, ValueError, KeyError or
    TypeError when it is unusable)."""
    cameras = _names(json.loads(i["cameras"]), "camera")
    if not cameras:
        raise _Bad("no cameras")
    metadata = json.loads(i.get("metadata", "{}"))
    if not isinstance(metadata, dict):
        raise _Bad("metadata is not an object")
    return {"cameras": cameras, "compression": i.get("compression", "none"),
            "segment_sets": _int(int(i.get("segment_sets", 1000)), "segment_sets", 1),
            "segment_bytes": _int(int(i.get("segment_bytes", 2 * 1024**3)), "segment_bytes", 1),
            "metadata": metadata, "created": i.get("created"), "uuid": i.get("uuid"),
            "clock": {"unix_ns": _int(int(i.get("created_unix_ns", 0)), "created_unix_ns"),
                      "monotonic_ns": _int(int(i.get("created_monotonic_ns", 0)), "created_monotonic_ns")},
            "status": RECORDING, "reason": ""}


def session_id(manifest: dict) -> str:
    """The session's id: the manifest's ``uuid``/``id`` if it has one, else a hash of its creation
    time and cameras (the same for every copy of the session)."""
    for k in ("uuid", "id", "session_id"):
        if isinstance(manifest.get(k), str) and manifest[k]:
            return manifest[k]
    clock = manifest.get("clock") or {}
    doc = json.dumps([manifest.get("created"), clock.get("unix_ns"), clock.get("monotonic_ns"),
                      list(manifest.get("cameras") or [])], separators=(",", ":"))
    return hashlib.sha256(doc.encode()).hexdigest()[:16]
