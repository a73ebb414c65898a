"""Recorded capture sessions: show, check, repair and export them.

    panocal session info SESSION [--json]
    panocal session verify SESSION
    panocal session repair SESSION [--discard-original]
    panocal session export SESSION -o OUT

SESSION is a session folder (manifest.json, rig.toml, calib/, segments/*.mcap; the segments open in
Foxglove, one image topic per camera). ``info`` reads only the manifest: cameras, sets, duration,
rate, dropped frames, skew, size and how the recording ended. ``verify`` reads everything and checks
every image's checksum; it prints one line per problem and exits with status 1 when there is any.
``repair`` salvages every complete set of a session whose recorder was killed or whose files were
damaged (it reads on past a damaged record, so only the sets the damage touches are lost), puts back
an edited rig.toml or calibration from the segments' own copy, and rewrites a consistent manifest;
it never destroys its input: every file it replaces is kept beside it as <file>.orig unless
--discard-original is given. ``export`` writes OUT/<camera>/<set>.png (16-bit PNG for 16-bit images)
and OUT/timestamps.csv, each file atomically; it exports every good image of a damaged session, lists
what it skipped and then exits with status 1.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rich.markup import escape

from panocal.terminal import Console  # emoji codes off: paths print verbatim


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="session_command", metavar="SUBCOMMAND", required=True)
    i = sub.add_parser("info", help="cameras, sets, duration, rate, drops, skew, size, status (from the manifest)")
    i.add_argument("session", metavar="SESSION", help="session folder")
    i.add_argument("--json", action="store_true", help="print JSON (the same facts, in their units: ns, s, bytes)")
    v = sub.add_parser("verify", help="check every file and image checksum; exit status 1 on any problem")
    v.add_argument("session", metavar="SESSION", help="session folder")
    r = sub.add_parser("repair", help="salvage the complete sets of a damaged or unclosed session")
    r.add_argument("session", metavar="SESSION", help="session folder")
    r.add_argument("--discard-original", action="store_true",
                   help="delete the files the repair replaced (by default each is kept beside it as <file>.orig)")
    # the originals are always kept now (as <file>.orig); the old flag that asked for it still parses
    r.add_argument("--keep-backup", action="store_true", help=argparse.SUPPRESS)
    e = sub.add_parser("export", help="write OUT/<camera>/<set>.png and OUT/timestamps.csv")
    e.add_argument("session", metavar="SESSION", help="session folder")
    e.add_argument("-o", "--out", "--output", required=True, metavar="OUT", help="output folder")


def _duration(s: float) -> str:
    if s >= 3600:
        return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"
    if s >= 60:
        return f"{int(s // 60)} min {s % 60:04.1f} s"
    return f"{s:.2f} s"


def _print(console: Console, text: str) -> None:
    console.print(escape(text), soft_wrap=True, highlight=False)


def _run_info(args) -> int:
    """What the manifest says: cameras, sets, duration, rate, dropped frames, skew, size, status
    (``--json``: the same as a JSON object)."""
    from panocal.session import SessionReader
    from panocal.session.verify import _size

    r = SessionReader(args.session)
    m = r.manifest
    out = Console()
    sets = m["sets"]
    n = len(sets)
    complete = sum(1 for e in sets if e.get("complete"))
    if getattr(args, "json", False):
        print(json.dumps(_info_dict(r), indent=2, allow_nan=False))
        return 0
    status = m["status"] + (f" ({m['reason']})" if m.get("reason") else "")
    if m["status"] == "recording":
        status += " - not closed: the recorder is running or was killed (`panocal session repair` fixes it)"
    lines = [f"session:    {r.path}", f"status:     {status}", f"id:         {m.get('uuid', '-')}",
             f"created:    {m.get('created', '?')}",
             f"cameras:    {', '.join(r.cameras)} ({len(r.cameras)})",
             f"sets:       {n} ({complete} complete, {n - complete} incomplete)"]
    missing: dict[str, int] = {}
    for e in sets:
        for c in e.get("missing") or []:
            missing[c] = missing.get(c, 0) + 1
    if missing:
        lines.append("missing:    " + ", ".join(f"{c}: {k} set(s)" for c, k in missing.items()))
    if n >= 2:
        span = (int(sets[-1]["timestamp_ns"]) - int(sets[0]["timestamp_ns"])) / 1e9
        rate = (n - 1) / span if span > 0 else float("nan")
        lines.append(f"duration:   {_duration(span)}, {rate:.2f} sets/s")
    else:
        lines.append("duration:   -")
    dropped = {}
    for e in sets:
        for c, k in (e.get("dropped") or {}).items():
            dropped[c] = dropped.get(c, 0) + int(k)
    total_drop = sum(dropped.values())
    lines.append(f"dropped:    {total_drop} frame(s)" + (" (" + ", ".join(f"{c}: {k}" for c, k in dropped.items() if k) + ")"
                                                        if total_drop else ""))
    skew = max((int(e.get("skew_ns", 0)) for e in sets), default=0)
    lines.append(f"max skew:   {skew / 1e6:.3f} ms")
    size = sum(int(s.get("bytes", 0)) for s in m["segments"])
    lines.append(f"size:       {_size(size)} in {len(m['segments'])} segment(s), compression {m.get('compression', 'none')}")
    if m.get("rig_layout"):
        lines.append(f"rig:        {m['rig_layout']['file']}")
    if m.get("calibrations"):
        lines.append(f"calib:      {', '.join(sorted(m['calibrations']))}")
    for line in lines:
        _print(out, line)
    return 0


def _info_dict(r) -> dict:
    """``session info --json``: path, status, reason, id, created, cameras, sets (total, complete,
    incomplete), missing (camera -> sets without it), duration_s and rate_sets_per_s (None below
    two sets), dropped (camera -> frames), max_skew_ns, bytes, segments, compression, rig_layout
    (file or None), calibrations (camera names)."""
    m = r.manifest
    sets = m["sets"]
    n = len(sets)
    complete = sum(1 for e in sets if e.get("complete"))
    missing: dict[str, int] = {}
    dropped: dict[str, int] = {}
    for e in sets:
        for c in e.get("missing") or []:
            missing[c] = missing.get(c, 0) + 1
        for c, k in (e.get("dropped") or {}).items():
            dropped[c] = dropped.get(c, 0) + int(k)
    span = (int(sets[-1]["timestamp_ns"]) - int(sets[0]["timestamp_ns"])) / 1e9 if n >= 2 else None
    return {"path": str(r.path), "status": m["status"], "reason": m.get("reason"), "id": m.get("uuid"),
            "created": m.get("created"), "cameras": list(r.cameras),
            "sets": {"total": n, "complete": complete, "incomplete": n - complete}, "missing": missing,
            "duration_s": span, "rate_sets_per_s": (n - 1) / span if span else None, "dropped": dropped,
            "max_skew_ns": max((int(e.get("skew_ns", 0)) for e in sets), default=0),
            "bytes": sum(int(s.get("bytes", 0)) for s in m["segments"]), "segments": len(m["segments"]),
            "compression": m.get("compression", "none"),
            "rig_layout": (m.get("rig_layout") or {}).get("file"), "calibrations": sorted(m.get("calibrations") or [])}


def _run_verify(args) -> int:
    from panocal.session import verify_session
    from panocal.progress import stage_progress

    err = Console(stderr=True)
    with stage_progress(err) as (_bar, progress):
        rep = verify_session(args.session, progress=progress)
        if rep.bytes_checked:  # the reader reports large reads only: the last records end the bar here
            progress("verify", rep.bytes_checked, rep.bytes_checked)
    out = Console()
    for p in rep.problems:
        _print(out, p)
    _print(out, rep.summary())
    return 0 if rep.ok else 1


def _run_repair(args) -> int:
    from panocal.session import repair_session
    from panocal.progress import stage_progress

    err = Console(stderr=True)
    with stage_progress(err) as (_bar, progress):
        rep = repair_session(args.session, discard_original=args.discard_original, progress=progress)
    out = Console()
    for d in rep.dropped:
        _print(out, f"dropped: {d}")
    for n in rep.notes:
        _print(out, f"note: {n}")
    if rep.rewritten:
        _print(out, f"kept {rep.segments_kept} sound segment(s) as they were, rewrote the sets of "
                    f"{rep.segments_rewritten}")
    _print(out, rep.summary())
    return 0


def _run_export(args) -> int:
    from panocal.session import export_session
    from panocal.progress import stage_progress

    err = Console(stderr=True)
    with stage_progress(err) as (_bar, progress):
        rep = export_session(args.session, args.out, progress=progress)
    out = Console()
    for s in rep.skipped:
        _print(out, f"skipped: {s}")
    _print(out, f"exported {rep.images} image(s) of {rep.sets} set(s) to {rep.outdir} (timestamps.csv beside them)")
    from panocal.session import MANIFEST, SessionError

    skipped = (f"{len(rep.skipped)} image(s) skipped (damaged or missing; listed above), the others are exported"
               if rep.skipped else "")
    if rep.manifest_problem:
        raise SessionError(f"{Path(args.session) / MANIFEST}: {rep.manifest_problem}; exported the sets the segments "
                           f"hold instead" + (f"; {skipped}" if skipped else "")
                           + f" (`panocal session repair {args.session}` rebuilds the manifest)")
    if rep.skipped:
        raise SessionError(f"{args.session}: {skipped} to {rep.outdir}")
    return 0


def run(args: argparse.Namespace) -> int:
    return {"info": _run_info, "verify": _run_verify, "repair": _run_repair,
            "export": _run_export}[args.session_command](args)
