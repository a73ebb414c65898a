"""A catalogue of recorded sessions, calibrations and reprocessing outputs, in SQLite.

So that a team can find what was captured, with which calibration, and what was made of it. The
database is one file (stdlib :mod:`sqlite3`, WAL journal so readers never block the writer; keep it
on a local disk, WAL does not work over network file systems). Its default place is
``~/.local/share/panocal/catalog.sqlite``; ``$PANOCAL_CATALOG`` or an explicit path overrides it.

Tables (schema version 2, in ``PRAGMA user_version``; a version 1 catalogue gains the ``scale``
column when it is opened)::

    sessions              id (the manifest's uuid/id, else a hash of its creation time and cameras),
                          path, name, created, cameras (JSON list), sets, status, rig_layout (name),
                          size_bytes, metadata (JSON), added
    calibrations          sha256 (of the file's bytes), path, camera, created (the file's date or
                          mtime), model, params (JSON: name -> value), rms_px, layout, has_rig_pose, added,
                          scale ('absolute': lengths in m, 'relative': in units of b; NULL if added by
                          version 1)
    session_calibrations  session_id, calibration (sha256), camera, role ('captured': the session's
                          own copy; 'processed': what an output was made with), output_id ('' when captured)
    outputs               id, session_id, path, set_first, set_last, sets, failed, executor, created,
                          options (JSON), record_sha256, added

:meth:`Catalog.add` is idempotent: a session is known by its id, a calibration by its sha256, an
output by its folder; adding one again updates what changed (a moved path, a rerun) and reports it
as unchanged otherwise.

It is also safe when several processes add to one catalogue at once (``panocal catalog add`` in
parallel, reprocess runs with ``--catalog``): every change, and the creation of the schema, is one
``BEGIN IMMEDIATE`` transaction (writers queue on SQLite's lock, waiting up to ``busy_timeout``),
and rows are upserts (``INSERT ... ON CONFLICT DO UPDATE``), so two adders of the same item give
one row and no error.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sqlite3
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

from panocal.errors import PanocalError
from panocal.io.calibfile import calibration_from_dict
from panocal.rigs.layout import layout_from_toml
from panocal.session import SessionReader, session_id
from panocal.session.outputs import RECORD

__all__ = ["Catalog", "CatalogError", "AddReport", "default_db_path", "SCHEMA_VERSION", "KINDS"]

SCHEMA_VERSION = 2
KINDS = ("sessions", "calibrations", "outputs")
BUSY_TIMEOUT_S = 60.0  # how long a writer waits for another's transaction before giving up

_SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY,
    path TEXT NOT NULL,
    name TEXT NOT NULL,
    created TEXT,
    cameras TEXT NOT NULL,
    sets INTEGER NOT NULL,
    status TEXT NOT NULL,
    rig_layout TEXT,
    size_bytes INTEGER,
    metadata TEXT,
    added TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS calibrations (
    sha256 TEXT PRIMARY KEY,
    path TEXT NOT NULL,
    camera TEXT,
    created TEXT,
    model TEXT NOT NULL,
    params TEXT NOT NULL,
    rms_px REAL,
    layout TEXT,
    has_rig_pose INTEGER NOT NULL,
    added TEXT NOT NULL,
    scale TEXT
);
CREATE TABLE IF NOT EXISTS outputs (
    id TEXT PRIMARY KEY,
    session_id TEXT NOT NULL REFERENCES sessions(id),
    path TEXT NOT NULL UNIQUE,
    set_first INTEGER,
    set_last INTEGER,
    sets INTEGER NOT NULL,
    failed INTEGER NOT NULL,
    executor TEXT,
    created TEXT,
    options TEXT,
    record_sha256 TEXT NOT NULL,
    added TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS session_calibrations (
    session_id TEXT NOT NULL REFERENCES sessions(id),
    calibration TEXT NOT NULL REFERENCES calibrations(sha256),
    camera TEXT NOT NULL,
    role TEXT NOT NULL CHECK (role IN ('captured', 'processed')),
    output_id TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (session_id, camera, role, output_id)
);
CREATE INDEX IF NOT EXISTS sessions_created ON sessions(created);
CREATE INDEX IF NOT EXISTS calibrations_camera ON calibrations(camera);
CREATE INDEX IF NOT EXISTS outputs_session ON outputs(session_id);
CREATE INDEX IF NOT EXISTS session_calibrations_calibration ON session_calibrations(calibration);
"""


class CatalogError(PanocalError):
    """The catalogue cannot be opened, or an item cannot be added or found. The message starts with
    the database's or the item's path."""


def default_db_path() -> Path:
    """``$PANOCAL_CATALOG``, else ``~/.local/share/panocal/catalog.sqlite``."""
    env = os.environ.get("PANOCAL_CATALOG")
    if env:
        return Path(env).expanduser()
    return Path.home() / ".local" / "share" / "panocal" / "catalog.sqlite"


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")


def _mtime_iso(p: Path) -> str:
    return datetime.fromtimestamp(p.stat().st_mtime, tz=timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")


def parse_date(text: str) -> str:
    """An ISO date or date-time (``2026-05-01``, ``2026-05-01T12:00``, with an optional zone) as the
    UTC text the catalogue stores, for comparisons.

    >>> parse_date("2026-05-01"), parse_date("2026-05-01T14:30+02:00")
    ('2026-05-01T00:00:00', '2026-05-01T12:30:00')
    """
    try:
        d = datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    except ValueError:
        raise CatalogError(f"--since: expected a date such as 2026-05-01 or 2026-05-01T14:30, got {text!r}") from None
    if d.tzinfo is None:
        d = d.replace(tzinfo=timezone.utc)
    return d.astimezone(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _folder_size(root: Path) -> int:
    n = 0
    for dirpath, _, files in os.walk(root):
        for f in files:
            try:
                n += os.lstat(os.path.join(dirpath, f)).st_size
            except OSError:
                pass
    return n


@dataclass
class AddReport:
    """What :meth:`Catalog.add` did: one (kind, id, path) per item, by outcome."""

    added: list[tuple[str, str, str]] = field(default_factory=list)
    updated: list[tuple[str, str, str]] = field(default_factory=list)
    unchanged: list[tuple[str, str, str]] = field(default_factory=list)

    def merge(self, other: "AddReport") -> None:
        self.added += other.added
        self.updated += other.updated
        self.unchanged += other.unchanged

    def dedupe(self) -> "AddReport":
        """Each item once, under its strongest outcome (added > updated > unchanged)."""
        seen: set[tuple[str, str]] = set()
        for items in (self.added, self.updated, self.unchanged):
            keep = []
            for it in items:
                if (it[0], it[1]) not in seen:
                    seen.add((it[0], it[1]))
                    keep.append(it)
            items[:] = keep
        return self

    def lines(self) -> list[str]:
        out = []
        for what, items in (("added", self.added), ("updated", self.updated), ("unchanged", self.unchanged)):
            out += [f"{what} {kind[:-1]} {ident[:16]} {path}" for kind, ident, path in items]
        return out


class Catalog:
    """The catalogue database.

    Parameters
    ----------
    path : the database file (default :func:`default_db_path`).
    create : create the file (and its folder) when missing; otherwise a missing file is an error.

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, path: str | os.PathLike | None = None, *, create: bool = True):
        self.path = Path(path).expanduser() if path is not None else default_db_path()
        p = self.path
        if p.is_dir():
            raise CatalogError(f"{p}: is a folder; the catalogue is a file (e.g. {p / 'catalog.sqlite'})")
        if not p.exists():
            if not create:
                raise CatalogError(f"{p}: no catalogue there yet; `panocal catalog add PATH...` creates it")
            try:
                p.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise CatalogError(f"{p}: cannot create the catalogue's folder {p.parent}: "
                                   f"{exc.strerror or exc}") from None
        try:
            # autocommit mode: the transactions are ours (BEGIN IMMEDIATE in _write), and the timeout
            # is SQLite's busy_timeout, which makes a writer wait for the lock another one holds
            self.db = sqlite3.connect(str(p), timeout=BUSY_TIMEOUT_S, isolation_level=None)
        except sqlite3.Error as exc:
            raise CatalogError(f"{p}: cannot open the catalogue: {exc}") from None
        self.db.row_factory = sqlite3.Row
        try:
            deadline = time.monotonic() + BUSY_TIMEOUT_S
            while True:
                try:
                    self._set_up()
                    break
                except sqlite3.OperationalError as exc:
                    # a journal-mode switch or a first read racing another process's is refused
                    # at once (SQLITE_BUSY without the busy handler): try again shortly
                    if "locked" not in str(exc) and "busy" not in str(exc) or time.monotonic() > deadline:
                        raise
                    self._rollback()
                    time.sleep(0.02)
        except sqlite3.DatabaseError as exc:
            self.db.close()
            raise CatalogError(f"{p}: not a panocal catalogue ({exc})") from None
        except CatalogError:
            self.db.close()
            raise

    def _set_up(self) -> None:
        """WAL journal, foreign keys, and the schema when the file is new (idempotent)."""
        self._check_version()
        if self.db.execute("PRAGMA journal_mode").fetchone()[0].lower() != "wal":
            self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA foreign_keys=ON")
        if self._check_version() == 0:
            self.db.execute("BEGIN IMMEDIATE")  # one creator; the others wait, then find the schema there
            try:
                if self._check_version() == 0:
                    for stmt in _SCHEMA.split(";"):
                        if stmt.strip():
                            self.db.execute(stmt)
                    self.db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                self.db.execute("COMMIT")
            except BaseException:
                self._rollback()
                raise
        if self._check_version() == 1:
            self._migrate_from_1()

    def _migrate_from_1(self) -> None:
        """Version 1 -> 2: calibrations record their scale (NULL for those added before)."""
        self.db.execute("BEGIN IMMEDIATE")  # one migrator; the others wait, then find version 2
        try:
            if self._check_version() == 1:
                self.db.execute("ALTER TABLE calibrations ADD COLUMN scale TEXT")
                self.db.execute("PRAGMA user_version = 2")
            self.db.execute("COMMIT")
        except BaseException:
            self._rollback()
            raise

    def _check_version(self) -> int:
        """The schema version; a newer one, or tables of another program, are errors."""
        p = self.path
        # one statement, so one snapshot: the version and the tables another process commits together
        version, names = self.db.execute(
            "SELECT (SELECT user_version FROM pragma_user_version), "
            "(SELECT group_concat(name, char(10)) FROM sqlite_master WHERE type = 'table')").fetchone()
        if version > SCHEMA_VERSION:
            raise CatalogError(f"{p}: catalogue schema version {version} is newer than this panocal's "
                               f"({SCHEMA_VERSION}); update panocal")
        if version == 0:
            tables = set(names.split("\n")) if names else set()
            if tables:
                raise CatalogError(f"{p}: an SQLite database but not a panocal catalogue (tables: "
                                   f"{', '.join(sorted(tables))})")
        return int(version)

    @contextlib.contextmanager
    def _write(self):
        """One write transaction, taken at once (``BEGIN IMMEDIATE``): what it reads stays true until
        it commits, as no other writer can start in between. Rolled back on any error."""
        try:
            self.db.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:
            raise CatalogError(f"{self.path}: cannot write to the catalogue ({exc}; another process held it "
                               f"for more than {BUSY_TIMEOUT_S:.0f} s?)") from None
        try:
            yield
            self.db.execute("COMMIT")
        except sqlite3.Error as exc:
            self._rollback()
            raise CatalogError(f"{self.path}: cannot write to the catalogue ({exc})") from None
        except BaseException:
            self._rollback()
            raise

    def _rollback(self) -> None:
        if self.db.in_transaction:
            self.db.execute("ROLLBACK")

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> "Catalog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- adding ------------------------------------------------------------------------------
    def add(self, paths: Iterable[str | os.PathLike]) -> AddReport:
        """Add session folders, calibration files and reprocess outputs (``OUT/<session>/`` or OUT
        with one folder per session); a folder that is none of these is searched one level down."""
        rep = AddReport()
        for path in paths:
            p = Path(path).expanduser().absolute()
            if not p.exists():
                raise CatalogError(f"{p}: no such file or folder")
            kind = _kind(p)
            if kind == "session":
                rep.merge(self.add_session(p))
            elif kind == "output":
                rep.merge(self.add_output(p))
            elif kind == "calibration":
                rep.merge(self.add_calibration(p))
            elif p.is_dir():
                found = [c for c in sorted(p.iterdir()) if _kind(c) is not None]
                if not found:
                    raise CatalogError(f"{p}: neither a session (manifest.json), a reprocess output (reprocess.json) "
                                       f"nor a calibration file, and holds none of them")
                rep.merge(self.add(found))
            else:
                raise CatalogError(f"{p}: not a panocal calibration file, session folder or reprocess output")
        return rep.dedupe()

    def add_session(self, path: str | os.PathLike) -> AddReport:
        """Add a session folder and the calibrations it was captured with (its ``calib/`` copies)."""
        root = Path(path).absolute()
        r = SessionReader(root)
        try:
            m = r.manifest
            calibs = {}
            for cam, e in (m.get("calibrations") or {}).items():
                f = root / e["file"]
                try:
                    calibs[cam] = (f, f.read_bytes())
                except OSError:
                    continue
            layout = None
            try:
                text = r.rig_layout
                if text is not None:
                    layout = layout_from_toml(text, str(root / "rig.toml")).name
            except PanocalError:
                layout = None
            layout = layout or (m.get("metadata") or {}).get("rig")
            row = {"id": session_id(m), "path": str(root), "name": root.name, "created": m.get("created"),
                   "cameras": json.dumps(list(m["cameras"])), "sets": len(m["sets"]), "status": m["status"],
                   "rig_layout": layout, "size_bytes": _folder_size(root),
                   "metadata": json.dumps(m.get("metadata") or {}, sort_keys=True)}
        finally:
            r.close()
        rep = AddReport()
        with self._write():
            self._upsert("sessions", "id", row, ("path", "name", "created", "cameras", "sets", "status", "rig_layout",
                                                  "size_bytes", "metadata"), rep, "sessions")
            for cam, (f, data) in sorted(calibs.items()):
                sha = self._calibration(f, data, rep, camera=cam)
                self.db.execute("INSERT OR REPLACE INTO session_calibrations VALUES (?, ?, ?, 'captured', '')",
                                (row["id"], sha, cam))
        return rep

    def add_calibration(self, path: str | os.PathLike) -> AddReport:
        """Add one calibration file."""
        p = Path(path).absolute()
        try:
            data = p.read_bytes()
        except OSError as exc:
            raise CatalogError(f"{p}: cannot read ({exc.strerror or exc})") from None
        rep = AddReport()
        with self._write():
            self._calibration(p, data, rep)
        return rep

    def add_output(self, path: str | os.PathLike) -> AddReport:
        """Add a reprocess output (``OUT/<session>/`` with its reprocess.json), its session (from
        the session folder if it is still there, else from the record) and the calibrations it was
        processed with."""
        root = Path(path).absolute()
        try:
            raw = (root / RECORD).read_bytes()
            rec = json.loads(raw)
            s = rec["session"]
            sid = s["id"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise CatalogError(f"{root / RECORD}: not a readable reprocess record ({exc})") from None
        rep = AddReport()
        known = self.db.execute("SELECT 1 FROM sessions WHERE id = ?", (sid,)).fetchone()
        if not known:
            if Path(s.get("path", "")).is_dir() and (Path(s["path"]) / "manifest.json").exists():
                rep.merge(self.add_session(s["path"]))
            known = self.db.execute("SELECT 1 FROM sessions WHERE id = ?", (sid,)).fetchone()
        out_id = hashlib.sha256(f"{root}\n{sid}".encode()).hexdigest()[:16]
        counts = rec.get("counts") or {}
        rng = rec.get("set_range") or [None, None]
        row = {"id": out_id, "session_id": sid, "path": str(root), "set_first": rng[0], "set_last": rng[1],
               "sets": len(rec.get("sets") or []), "failed": int(counts.get("failed", 0)),
               "executor": rec.get("executor"), "created": rec.get("finished"),
               "options": json.dumps(rec.get("options") or {}, sort_keys=True), "record_sha256": _sha256(raw)}
        with self._write():
            known = self.db.execute("SELECT 1 FROM sessions WHERE id = ?", (sid,)).fetchone()
            if not known:  # the session folder is gone: what the record says of it
                self.db.execute("INSERT INTO sessions (id, path, name, created, cameras, sets, status, rig_layout, "
                                "size_bytes, metadata, added) VALUES (?, ?, ?, ?, ?, ?, ?, ?, NULL, '{}', ?) "
                                "ON CONFLICT (id) DO NOTHING",
                                (sid, s.get("path", ""), s.get("name", ""), s.get("created"),
                                 json.dumps(s.get("cameras") or []), int(s.get("sets") or 0), s.get("status") or "",
                                 (rec.get("rig_layout") or {}).get("name"), _now()))
                rep.added.append(("sessions", sid, s.get("path", "")))
            self.db.execute("DELETE FROM session_calibrations WHERE output_id = ?", (out_id,))
            self._upsert("outputs", "id", row, ("session_id", "path", "set_first", "set_last", "sets", "failed",
                                                 "executor", "created", "options", "record_sha256"), rep, "outputs")
            for cam, c in sorted((rec.get("calibrations") or {}).items()):
                copy = root / c.get("file", f"calib/{cam}.json")
                src = Path(c.get("source") or "")
                try:
                    data = copy.read_bytes()
                except OSError:
                    continue
                where = src if src.is_file() and _sha256(src.read_bytes()) == _sha256(data) else copy
                sha = self._calibration(where, data, rep, camera=cam)
                self.db.execute("INSERT OR REPLACE INTO session_calibrations VALUES (?, ?, ?, 'processed', ?)",
                                (sid, sha, cam, out_id))
        return rep

    def _calibration(self, path: Path, data: bytes, rep: AddReport, camera: str | None = None) -> str:
        try:
            doc = json.loads(data)
            cal = calibration_from_dict(doc, source=str(path))
        except ValueError as exc:
            raise CatalogError(f"{path}: not a calibration file ({exc})") from None
        meta = cal.metadata or {}
        created = next((str(meta[k]) for k in ("created", "date", "calibrated") if meta.get(k)), None)
        if created is None:
            try:
                created = _mtime_iso(path)
            except OSError:
                created = None
        model = cal.model
        params = {n: float(v) for n, v in zip(model.param_names(), model.params)}
        row = {"sha256": _sha256(data), "path": str(path), "camera": cal.camera_name or camera, "created": created,
               "model": model.name, "params": json.dumps(params), "rms_px": cal.rms_px,
               "layout": (cal.rig or {}).get("layout"), "has_rig_pose": int(cal.T_rig_cam is not None),
               "scale": cal.scale_kind}
        old = self.db.execute("SELECT path, scale FROM calibrations WHERE sha256 = ?", (row["sha256"],)).fetchone()
        if old is not None and Path(old["path"]).exists():
            if old["scale"] is not None:
                rep.unchanged.append(("calibrations", row["sha256"], old["path"]))  # keep where it was first found
                return row["sha256"]
            row["path"] = old["path"]  # added by schema version 1: record its scale, keep where it was found
        self._upsert("calibrations", "sha256", row, ("path", "camera", "created", "model", "params", "rms_px",
                                                      "layout", "has_rig_pose", "scale"), rep, "calibrations")
        return row["sha256"]

    def _upsert(self, table: str, key: str, row: dict, columns: tuple[str, ...], rep: AddReport, kind: str) -> None:
        """Insert ``row`` or update its changed ``columns``; call inside :meth:`_write` (which keeps the
        row as read here until the commit)."""
        old = self.db.execute(f"SELECT * FROM {table} WHERE {key} = ?", (row[key],)).fetchone()
        item = (kind, str(row[key]), str(row.get("path", "")))
        if old is None:
            cols = list(row) + ["added"]
            update = ", ".join(f"{c} = excluded.{c}" for c in columns)
            self.db.execute(f"INSERT INTO {table} ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))}) "
                            f"ON CONFLICT ({key}) DO UPDATE SET {update}", [row[c] for c in row] + [_now()])
            rep.added.append(item)
            return
        changed = [c for c in columns if old[c] != row[c]]
        if not changed:
            rep.unchanged.append(item)
            return
        self.db.execute(f"UPDATE {table} SET {', '.join(f'{c} = ?' for c in changed)} WHERE {key} = ?",
                        [row[c] for c in changed] + [row[key]])
        rep.updated.append(item)

    # ---- queries -----------------------------------------------------------------------------
    def list(self, kind: str = "sessions", *, camera: str | None = None, since: str | None = None) -> list[dict]:
        """Rows of ``kind`` (sessions, calibrations, outputs), newest first; ``camera`` keeps those of
        (or made with) that camera, ``since`` those created at or after that date."""
        if kind not in KINDS:
            raise CatalogError(f"unknown kind {kind!r} (expected {', '.join(KINDS)})")
        where, args = [], []
        if kind == "sessions":
            sql = "SELECT * FROM sessions s"
            if camera:
                where.append("EXISTS (SELECT 1 FROM json_each(s.cameras) WHERE value = ?)")
                args.append(camera)
            col = "s.created"
        elif kind == "calibrations":
            sql = "SELECT * FROM calibrations c"
            if camera:
                where.append("c.camera = ?")
                args.append(camera)
            col = "c.created"
        else:
            sql = "SELECT o.*, s.name AS session_name, s.cameras AS cameras FROM outputs o JOIN sessions s ON s.id = o.session_id"
            if camera:
                where.append("EXISTS (SELECT 1 FROM json_each(s.cameras) WHERE value = ?)")
                args.append(camera)
            col = "o.created"
        if since:
            where.append(f"{col} >= ?")
            args.append(parse_date(since))
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += f" ORDER BY {col} DESC"
        return [_row(r) for r in self.db.execute(sql, args)]

    def find(self, ident: str) -> tuple[str, dict]:
        """(kind, row) of the item with this id (or unique id prefix, or sha256 prefix) or path."""
        ident = ident.strip()
        hits: list[tuple[str, dict]] = []
        p = str(Path(ident).expanduser().absolute()) if ident else ""
        for kind, key in (("sessions", "id"), ("calibrations", "sha256"), ("outputs", "id")):
            rows = self.db.execute(f"SELECT * FROM {kind} WHERE {key} = ? OR path = ?", (ident, p)).fetchall()
            if not rows and len(ident) >= 4:
                rows = self.db.execute(f"SELECT * FROM {kind} WHERE {key} LIKE ? ESCAPE '\\'",
                                       (ident.replace("%", "\\%").replace("_", "\\_") + "%",)).fetchall()
            hits += [(kind, _row(r)) for r in rows]
        if not hits:
            raise CatalogError(f"{ident}: no session, calibration or output with this id or path in {self.path}")
        if len(hits) > 1:
            names = ", ".join(f"{k[:-1]} {r.get('id') or r.get('sha256')}" for k, r in hits[:5])
            raise CatalogError(f"{ident}: ambiguous, matches {names}; give more of the id")
        return hits[0]

    def show(self, ident: str) -> dict:
        """An item and what it is linked to."""
        kind, row = self.find(ident)
        out = {"kind": kind[:-1], **row}
        if kind == "sessions":
            out["calibrations"] = self._links("session_id = ?", row["id"])
            out["outputs"] = [_row(r) for r in self.db.execute(
                "SELECT * FROM outputs WHERE session_id = ? ORDER BY created", (row["id"],))]
        elif kind == "calibrations":
            out["sessions"] = [_row(r) for r in self.db.execute(
                "SELECT sc.role, sc.camera, sc.output_id, s.id, s.name, s.path, s.created FROM session_calibrations sc "
                "JOIN sessions s ON s.id = sc.session_id WHERE sc.calibration = ? ORDER BY s.created",
                (row["sha256"],))]
        else:
            out["session"] = _row(self.db.execute("SELECT * FROM sessions WHERE id = ?", (row["session_id"],)).fetchone())
            out["calibrations"] = self._links("output_id = ?", row["id"])
        return out

    def _links(self, cond: str, value: str) -> list[dict]:
        return [_row(r) for r in self.db.execute(
            "SELECT sc.role, sc.camera, sc.output_id, c.sha256, c.path, c.created, c.model, c.params, c.rms_px, c.scale "
            f"FROM session_calibrations sc JOIN calibrations c ON c.sha256 = sc.calibration WHERE sc.{cond} "
            "ORDER BY sc.role, sc.output_id, sc.camera", (value,))]

    def which_calibration(self, session: str) -> dict:
        """What calibration a session (path or id) was captured with, and what each of its outputs
        was processed with: ``{"session": row, "captured": [...], "processed": [{"output": row,
        "calibrations": [...]}, ...]}``."""
        try:
            kind, row = self.find(session)
        except CatalogError:
            p = Path(session).expanduser()
            if (p / "manifest.json").exists():
                raise CatalogError(f"{p}: session not in the catalogue {self.path}; `panocal catalog add {p}` "
                                   f"adds it") from None
            raise
        if kind != "sessions":
            raise CatalogError(f"{session}: a {kind[:-1]}, not a session")
        links = self._links("session_id = ?", row["id"])
        captured = [c for c in links if c["role"] == "captured"]
        processed = []
        for o in self.db.execute("SELECT * FROM outputs WHERE session_id = ? ORDER BY created", (row["id"],)):
            processed.append({"output": _row(o), "calibrations": [c for c in links if c["role"] == "processed"
                                                                  and c["output_id"] == o["id"]]})
        return {"session": row, "captured": captured, "processed": processed}


def _row(r) -> dict[str, Any]:
    if r is None:
        return {}
    d = dict(r)
    for k in ("cameras", "params", "options", "metadata"):
        if isinstance(d.get(k), str):
            try:
                d[k] = json.loads(d[k])
            except ValueError:
                pass
    return d


def _kind(p: Path) -> str | None:
    if p.is_dir():
        if (p / "manifest.json").is_file():
            return "session"
        if (p / "reprocess.json").is_file():
            return "output"
        return None
    if p.suffix.lower() == ".json" and p.is_file():
        try:
            head = p.read_bytes()[:4096]
        except OSError:
            return None
        if b"panocal.calibration" in head:
            return "calibration"
    return None
