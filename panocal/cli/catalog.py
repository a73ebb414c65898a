"""A catalogue of sessions, calibrations and outputs (SQLite): what was captured with which calibration.

    panocal catalog add PATH...
    panocal catalog list [sessions|calibrations|outputs] [--camera X] [--since DATE] [--json]
    panocal catalog show ID
    panocal catalog which-calibration SESSION

``add`` takes session folders (with the calibrations they hold), calibration files and reprocess
outputs (OUT/<session>/, or OUT itself); adding the same thing again changes nothing (sessions are
known by their id, calibrations by their sha256, outputs by their folder). ``list`` shows the newest
first; ``--camera`` keeps sessions with that camera, calibrations of it, outputs of sessions with
it; ``--since`` those created on or after DATE (2026-05-01 or 2026-05-01T14:30). ``show`` takes an
id (a unique prefix is enough) or a path. ``which-calibration`` tells what a session (path or id)
was captured with and what each of its outputs was processed with.

The database is ``--db DB``, else ``$PANOCAL_CATALOG``, else ~/.local/share/panocal/catalog.sqlite.
``panocal reprocess --catalog DB`` registers its sessions and outputs as it finishes.
"""

from __future__ import annotations

import argparse
import json

from rich.markup import escape
from rich.table import Table

from panocal.terminal import Console  # emoji codes off: paths print verbatim


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--db", metavar="DB", help="catalogue file (default: $PANOCAL_CATALOG or "
                                                   "~/.local/share/panocal/catalog.sqlite)")
    sub = parser.add_subparsers(dest="catalog_command", metavar="SUBCOMMAND", required=True)
    a = sub.add_parser("add", help="add session folders, calibration files and reprocess outputs")
    a.add_argument("paths", nargs="+", metavar="PATH")
    a.add_argument("--db", metavar="DB", default=argparse.SUPPRESS, help="catalogue file")
    ls = sub.add_parser("list", help="list sessions, calibrations or outputs")
    ls.add_argument("kind", nargs="?", default="sessions", choices=("sessions", "calibrations", "outputs"))
    ls.add_argument("--camera", metavar="X", help="only those of (or made with) camera X")
    ls.add_argument("--since", metavar="DATE", help="only those created on or after DATE")
    ls.add_argument("--json", action="store_true", help="print JSON")
    ls.add_argument("--db", metavar="DB", default=argparse.SUPPRESS, help="catalogue file")
    sh = sub.add_parser("show", help="one session, calibration or output, and what it is linked to")
    sh.add_argument("ident", metavar="ID", help="an id, a unique prefix of one, or a path")
    sh.add_argument("--json", action="store_true", help="print JSON")
    sh.add_argument("--db", metavar="DB", default=argparse.SUPPRESS, help="catalogue file")
    w = sub.add_parser("which-calibration", help="what a session was captured and processed with")
    w.add_argument("session", metavar="SESSION", help="session folder or id")
    w.add_argument("--json", action="store_true", help="print JSON")
    w.add_argument("--db", metavar="DB", default=argparse.SUPPRESS, help="catalogue file")


def _print(console: Console, text: str) -> None:
    console.print(escape(text), soft_wrap=True, highlight=False)


def _size(n) -> str:
    if n is None:
        return "-"
    for unit, k in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= k:
            return f"{n / k:.1f} {unit}"
    return f"{n} B"


def _table(kind: str, rows: list[dict]) -> Table:
    t = Table(title=f"{len(rows)} {kind}", title_justify="left")
    if kind == "sessions":
        cols = ("id", "created", "name", "cameras", "sets", "status", "layout", "size", "path")
        fmt = [lambda r: r["id"][:16], lambda r: r["created"] or "-", lambda r: r["name"],
               lambda r: ",".join(r["cameras"]), lambda r: str(r["sets"]), lambda r: r["status"],
               lambda r: r["rig_layout"] or "-", lambda r: _size(r["size_bytes"]), lambda r: r["path"]]
    elif kind == "calibrations":
        cols = ("sha256", "created", "camera", "model", "rms px", "rig pose", "layout", "path")
        fmt = [lambda r: r["sha256"][:12], lambda r: r["created"] or "-", lambda r: r["camera"] or "-",
               lambda r: r["model"], lambda r: "-" if r["rms_px"] is None else f"{r['rms_px']:.3f}",
               lambda r: "yes" if r["has_rig_pose"] else "no", lambda r: r["layout"] or "-", lambda r: r["path"]]
    else:
        cols = ("id", "created", "session", "sets", "range", "failed", "executor", "path")
        fmt = [lambda r: r["id"], lambda r: r["created"] or "-", lambda r: r["session_name"], lambda r: str(r["sets"]),
               lambda r: "-" if r["set_first"] is None else f"{r['set_first']}-{r['set_last']}",
               lambda r: str(r["failed"]), lambda r: r["executor"] or "-", lambda r: r["path"]]
    for c in cols:
        t.add_column(c, overflow="fold")
    for r in rows:
        t.add_row(*(escape(f(r)) for f in fmt))
    return t


def _calib_line(c: dict) -> str:
    params = ", ".join(f"{k}={v:.6g}" for k, v in (c.get("params") or {}).items())
    scale = {"relative": "; lengths relative (b = 1)", "absolute": "; lengths in m"}.get(c.get("scale") or "", "")
    return (f"  {c['camera']}: {c['sha256'][:12]} {c['path']} ({c.get('created') or '-'}; {c['model']} {params}"
            f"{scale})")


def run(args: argparse.Namespace) -> int:
    from panocal.catalog import Catalog

    out = Console()
    cmd = args.catalog_command
    with Catalog(args.db, create=(cmd == "add")) as cat:
        if cmd == "add":
            rep = cat.add(args.paths)
            for line in rep.lines():
                _print(out, line)
            _print(out, f"{cat.path}: {len(rep.added)} added, {len(rep.updated)} updated, "
                        f"{len(rep.unchanged)} unchanged")
            return 0
        if cmd == "list":
            rows = cat.list(args.kind, camera=args.camera, since=args.since)
            if args.json:
                print(json.dumps(rows, indent=2))
            else:
                out.print(_table(args.kind, rows))
            return 0
        if cmd == "show":
            item = cat.show(args.ident)
            if args.json:
                print(json.dumps(item, indent=2))
                return 0
            for k, v in item.items():
                if isinstance(v, list) and v and isinstance(v[0], dict):
                    _print(out, f"{k}:")
                    for x in v:
                        _print(out, "  " + ", ".join(f"{a}={b}" for a, b in x.items() if not isinstance(b, dict)))
                elif isinstance(v, dict):
                    _print(out, f"{k}: " + ", ".join(f"{a}={b}" for a, b in v.items() if not isinstance(b, dict)))
                else:
                    _print(out, f"{k}: {v}")
            return 0
        w = cat.which_calibration(args.session)
        if args.json:
            print(json.dumps(w, indent=2))
            return 0
        s = w["session"]
        _print(out, f"session {s['id']} {s['path']} (created {s['created'] or '-'})")
        _print(out, "captured with:" if w["captured"] else "captured with: no calibration recorded in the session")
        for c in w["captured"]:
            _print(out, _calib_line(c))
        if not w["processed"]:
            _print(out, "processed with: no reprocess output in the catalogue")
        for p in w["processed"]:
            o = p["output"]
            same = {c["sha256"] for c in p["calibrations"]} == {c["sha256"] for c in w["captured"]}
            _print(out, f"processed with ({o['path']}, {o['created'] or '-'}, {o['executor'] or '-'})"
                        + (": the capture's calibrations" if same and w["captured"] else ":"))
            if not (same and w["captured"]):
                for c in p["calibrations"]:
                    _print(out, _calib_line(c))
        return 0
