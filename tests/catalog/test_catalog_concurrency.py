"""Concurrent ``panocal catalog add``: several processes adding the same items to one catalogue at
once (a fresh database each round, so they also race to create it) never fail, and the catalogue
holds each item once."""

import multiprocessing
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from panocal.catalog import SCHEMA_VERSION, Catalog

from tests.catalog.catalog_world import catalog_items

PANOCAL = str(Path(sys.executable).parent / "panocal")
EXPECTED = {"sessions": 1, "calibrations": 5, "outputs": 1, "session_calibrations": 8}


@pytest.fixture(scope="module")
def items(tmp_path_factory):
    """A session (2 sets, 160 px), a recalibration of its camera b, and an output processed with it."""
    root = tmp_path_factory.mktemp("catalog_conc")
    for session, recal, output in catalog_items(root, 160, {"created": "2031-02-03T10:00:00Z"}):
        yield [str(session), str(recal), str(output)]


def _counts(db):
    with sqlite3.connect(db) as c:
        return {t: c.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] for t in EXPECTED}


def _adder(dbs, paths, barrier, per, out):
    """Worker: for each database in turn, wait for the others at the barrier, then add the items
    ``per`` times, each time with a fresh connection (as separate CLI runs do); put 'ok' or the
    errors on ``out``."""
    errors = []
    for db in dbs:
        barrier.wait(timeout=120)
        for _ in range(per):
            try:
                with Catalog(db) as cat:
                    cat.add(paths)
            except Exception as exc:  # noqa: BLE001 -- the test reports whatever it was
                errors.append(f"{type(exc).__name__}: {exc}")
    out.put(errors)


def _race(n: int, job) -> list[str]:
    """Run ``n`` spawned processes at once, each ``target(*args)`` with ``(target, args) =
    job(barrier, queue)`` (a barrier of ``n``, a queue each puts its list of errors on): every error."""
    ctx = multiprocessing.get_context("spawn")
    q, barrier = ctx.Queue(), ctx.Barrier(n)
    target, args = job(barrier, q)
    ps = [ctx.Process(target=target, args=args) for _ in range(n)]
    for p in ps:
        p.start()
    failures = [e for _ in ps for e in q.get(timeout=300)]
    for p in ps:
        p.join(30)
    return failures


def test_four_processes_adding_the_same_items_at_once_never_fail(items, tmp_path):
    """Before the fix: 'UNIQUE constraint failed: sessions.id' and 'not a panocal catalogue' (a
    reader between the creator's statements) in some of these rounds."""
    rounds, procs, per = 20, 4, 2
    dbs = [str(tmp_path / f"cat{k}.sqlite") for k in range(rounds)]  # fresh each round: they race to create it
    failures = _race(procs, lambda barrier, q: (_adder, (dbs, items, barrier, per, q)))
    assert failures == [], f"{len(failures)} of {rounds * procs * per} adds failed: {failures[:3]}"
    for db in dbs:
        assert _counts(db) == EXPECTED, db
        with Catalog(db) as cat:
            assert cat.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
            rep = cat.add(items)
            assert not rep.added and not rep.updated and len(rep.unchanged) == 7


def test_concurrent_cli_adds_exit_0_with_no_error(items, tmp_path):
    for k in range(2):
        db = tmp_path / f"cli{k}.sqlite"
        ps = [subprocess.Popen([PANOCAL, "catalog", "add", "--db", str(db), *items], cwd=tmp_path,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(4)]
        outs = [p.communicate(timeout=120) for p in ps]
        for p, (out, err) in zip(ps, outs):
            assert p.returncode == 0 and err == "", err
            assert out.strip().splitlines()[-1].endswith(("added, 0 updated, 0 unchanged",
                                                          "updated, 7 unchanged", "unchanged")), out
        assert _counts(db) == EXPECTED


def _opener(dbs, barrier, out):
    errors = []
    for db in dbs:
        barrier.wait(timeout=120)
        try:
            Catalog(db).close()
        except Exception as exc:  # noqa: BLE001
            errors.append(f"{type(exc).__name__}: {exc}")
    out.put(errors)


def test_four_processes_creating_one_catalogue_at_once_never_fail(tmp_path):
    """The race to create a catalogue (switch it to WAL, create the schema): before the fix about 3
    in 100 opens failed with 'not a panocal catalogue (database is locked)' or '... (tables: ...)'."""
    dbs = [str(tmp_path / f"c{k}.sqlite") for k in range(100)]
    failures = _race(4, lambda barrier, q: (_opener, (dbs, barrier, q)))
    assert failures == [], f"{len(failures)} of {4 * len(dbs)} opens failed: {failures[:3]}"
    for db in dbs[::10]:
        with sqlite3.connect(db) as c:
            assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
            assert c.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
