"""The SQLite catalogue: idempotent adds, queries by camera and date, which calibration a session was
captured and processed with, and the one-line errors of a bad database path."""

import json
import sqlite3

import pytest

from panocal.catalog import Catalog, CatalogError, default_db_path
from panocal.cli import main
from panocal.io import load_calibration
from panocal.reprocess.synthetic import synthetic_session

from tests.catalog.catalog_world import catalog_items


@pytest.fixture(scope="module")
def items(tmp_path_factory):
    """A session (2 sets, 200 px), a recalibration of its camera b, and an output processed with it."""
    root = tmp_path_factory.mktemp("catalog")
    meta = {"created": "2031-02-03T10:00:00Z", "note": "recalibrated after transport"}
    for session, recal, output in catalog_items(root, 200, meta):
        yield {"root": root, "session": session, "recal": recal, "output": output}


def _counts(db):
    with sqlite3.connect(db) as c:
        return {t: c.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
                for t in ("sessions", "calibrations", "outputs", "session_calibrations")}


def test_add_is_idempotent_and_the_database_is_wal(items, tmp_path):
    db = tmp_path / "cat.sqlite"
    with Catalog(db) as cat:
        rep = cat.add([items["session"], items["recal"], items["output"]])
        kinds = sorted({k for k, _, _ in rep.added})
        assert kinds == ["calibrations", "outputs", "sessions"] and not rep.updated
        # 1 session, 4 captured calibrations + the recalibration of b, 1 output with its 4 calibrations
        assert _counts(db) == {"sessions": 1, "calibrations": 5, "outputs": 1, "session_calibrations": 8}
        again = cat.add([items["session"], items["recal"], items["output"], items["root"] / "out"])
        assert not again.added and not again.updated and len(again.unchanged) == 7
        assert cat.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert _counts(db) == {"sessions": 1, "calibrations": 5, "outputs": 1, "session_calibrations": 8}
    # the output alone (session added from the folder the record names) gives the same catalogue
    db2 = tmp_path / "cat2.sqlite"
    with Catalog(db2) as cat:
        cat.add([items["output"]])
    assert _counts(db2)["sessions"] == 1 and _counts(db2)["outputs"] == 1


def test_queries_by_camera_and_date(items, tmp_path, capsys):
    db = tmp_path / "cat.sqlite"
    assert main(["catalog", "--db", str(db), "add", str(items["session"]), str(items["output"]),
                 str(items["recal"])]) == 0
    assert "added session" in capsys.readouterr().out

    def listed(*args):
        assert main(["catalog", "list", *args, "--json", "--db", str(db)]) == 0
        return json.loads(capsys.readouterr().out)

    sessions = listed("sessions")
    assert [s["name"] for s in sessions] == ["take7"] and sessions[0]["cameras"] == ["a", "b", "c", "d"]
    assert sessions[0]["sets"] == 2 and sessions[0]["status"] == "complete" and sessions[0]["size_bytes"] > 0
    assert sessions[0]["rig_layout"] == "vertical-square"
    assert listed("sessions", "--camera", "c")[0]["id"] == sessions[0]["id"]
    assert listed("sessions", "--camera", "zz") == []
    cal_b = listed("calibrations", "--camera", "b")
    assert len(cal_b) == 2 and cal_b[0]["created"] == "2031-02-03T10:00:00Z"  # newest first
    assert cal_b[0]["params"]["f"] > 0 and cal_b[0]["has_rig_pose"] == 1
    assert [c["sha256"] for c in listed("calibrations", "--since", "2031-01-01")] == [cal_b[0]["sha256"]]
    assert listed("sessions", "--since", "2999-01-01") == []
    assert len(listed("outputs", "--camera", "a")) == 1
    assert main(["catalog", "list", "--since", "yesterday", "--db", str(db)]) == 1
    assert capsys.readouterr().err.strip() == ("panocal: --since: expected a date such as 2026-05-01 or "
                                               "2026-05-01T14:30, got 'yesterday'")
    # show: by a unique prefix of an id, or by path
    sid = sessions[0]["id"]
    assert main(["catalog", "show", sid[:6], "--json", "--db", str(db)]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["kind"] == "session" and len(shown["outputs"]) == 1 and len(shown["calibrations"]) == 8
    assert main(["catalog", "show", str(items["recal"]), "--db", str(db)]) == 0
    assert "kind: calibration" in capsys.readouterr().out
    assert main(["catalog", "show", "0000000000", "--db", str(db)]) == 1
    assert "no session, calibration or output with this id or path" in capsys.readouterr().err


def test_which_calibration_tells_captured_from_processed(items, tmp_path, capsys):
    db = tmp_path / "cat.sqlite"
    with Catalog(db) as cat:
        cat.add([items["session"], items["output"]])
        w = cat.which_calibration(str(items["session"]))
        captured = {c["camera"]: c["sha256"] for c in w["captured"]}
        (proc,) = w["processed"]
        processed = {c["camera"]: c for c in proc["calibrations"]}
        assert sorted(captured) == sorted(processed) == ["a", "b", "c", "d"]
        assert [c for c in captured if captured[c] != processed[c]["sha256"]] == ["b"]  # the recalibration
        assert processed["b"]["path"] == str(items["recal"]) and processed["a"]["path"].endswith("take7/calib/a.json")
    assert main(["catalog", "which-calibration", str(items["session"]), "--db", str(db)]) == 0
    text = capsys.readouterr().out
    assert "captured with:" in text and f"processed with ({items['output']}" in text and str(items["recal"]) in text
    # a session folder that is not in the catalogue: the hint to add it
    other = synthetic_session(tmp_path / "take8", sets=1, size=200, seed=3)
    assert main(["catalog", "which-calibration", str(other), "--db", str(db)]) == 1
    err = capsys.readouterr().err.strip()
    assert err == f"panocal: {other}: session not in the catalogue {db}; `panocal catalog add {other}` adds it"


def test_bad_database_paths_are_one_line_errors(tmp_path, capsys, monkeypatch):
    (tmp_path / "folder").mkdir()
    assert main(["catalog", "--db", str(tmp_path / "folder"), "list"]) == 1
    assert capsys.readouterr().err.strip() == (f"panocal: {tmp_path / 'folder'}: is a folder; the catalogue is a file "
                                               f"(e.g. {tmp_path / 'folder' / 'catalog.sqlite'})")
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"this is not a database" * 100)
    assert main(["catalog", "--db", str(junk), "add", str(tmp_path)]) == 1
    assert capsys.readouterr().err.strip().startswith(f"panocal: {junk}: not a panocal catalogue (")
    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as c:
        c.execute("CREATE TABLE photos (x)")
    with pytest.raises(CatalogError, match="an SQLite database but not a panocal catalogue \\(tables: photos\\)"):
        Catalog(other)
    (tmp_path / "file").write_text("x")
    assert main(["catalog", "--db", str(tmp_path / "file" / "cat.sqlite"), "add", str(tmp_path)]) == 1
    assert "cannot create the catalogue's folder" in capsys.readouterr().err
    assert main(["catalog", "--db", str(tmp_path / "none.sqlite"), "list"]) == 1
    assert "no catalogue there yet; `panocal catalog add PATH...` creates it" in capsys.readouterr().err
    assert not (tmp_path / "none.sqlite").exists()
    monkeypatch.setenv("PANOCAL_CATALOG", str(tmp_path / "env.sqlite"))
    assert default_db_path() == tmp_path / "env.sqlite"
    monkeypatch.delenv("PANOCAL_CATALOG")
    assert default_db_path().parts[-4:] == (".local", "share", "panocal", "catalog.sqlite")
    assert main(["catalog", "--db", str(tmp_path / "c.sqlite"), "add", str(tmp_path / "nothing")]) == 1
    assert capsys.readouterr().err.strip() == f"panocal: {tmp_path / 'nothing'}: no such file or folder"


def test_calibration_lines_say_their_scale_and_a_version_1_catalogue_gains_it(items, tmp_path, capsys):
    """`which-calibration` prints each calibration's lengths as relative (b = 1) or in m; a catalogue
    made by schema version 1 (no scale column) is migrated when opened and learns the scale of a
    calibration added again."""
    db = tmp_path / "v1.sqlite"
    with Catalog(db) as cat:
        cat.add([items["session"]])
    con = sqlite3.connect(db)  # back to what schema version 1 had
    con.execute("ALTER TABLE calibrations DROP COLUMN scale")
    con.execute("PRAGMA user_version = 1")
    con.commit()
    con.close()
    with Catalog(db) as cat:
        assert cat.db.execute("PRAGMA user_version").fetchone()[0] == 2
        assert {r[0] for r in cat.db.execute("SELECT scale FROM calibrations")} == {None}
        cat.add([items["session"]])
        assert {r[0] for r in cat.db.execute("SELECT scale FROM calibrations")} == {"absolute"}
    assert load_calibration(items["session"] / "calib" / "a.json").scale_kind == "absolute"  # synthetic: known b
    assert main(["catalog", "which-calibration", str(items["session"]), "--db", str(db)]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("  ")]
    assert len(lines) == 4 and all(ln.endswith("; lengths in m)") for ln in lines), lines
    from panocal.cli.catalog import _calib_line

    row = {"camera": "a", "sha256": "0" * 64, "path": "a.json", "created": None, "model": "hyperbolic",
           "params": {"a": 0.7, "b": 1.0}, "scale": "relative"}
    assert _calib_line(row).endswith("a=0.7, b=1; lengths relative (b = 1))")
    assert _calib_line(row | {"scale": None}).endswith("a=0.7, b=1)")  # added by schema version 1
