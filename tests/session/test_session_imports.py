"""The session format is a package of its own: reading, writing, verifying, repairing and exporting
a session imports no capture driver (``panocal.capture``), and the catalogue and the reprocess
runner share the session's id and the output record's name through it instead of importing each
other (issue 16, items 2 and 4)."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import panocal

PKG = Path(panocal.__file__).resolve().parent

SCRIPT = textwrap.dedent("""
    import json, pkgutil, sys, importlib
    from pathlib import Path
    import numpy as np
    import panocal.session as S
    for m in pkgutil.iter_modules(S.__path__):
        importlib.import_module(f"panocal.session.{m.name}")
    root = Path(sys.argv[1])
    cams = ("a", "b")

    def a_set(i):
        img = np.full((8, 12), i, np.uint8)
        return S.CaptureSet.from_frames(i, {c: S.Frame(img, c, 1000 + i, i, {}) for c in cams}, cams)

    class Lost(Exception):
        session_status = "device-lost"

    try:
        with S.SessionWriter(root / "s", cameras=cams, segment_sets=2) as w:
            for i in range(3):
                w.write_set(a_set(i))
            raise Lost("gone")
    except Lost:
        pass
    r = S.SessionReader(root / "s")
    assert [cs.index for cs in r] == [0, 1, 2] and r.status == "device-lost", r.status
    r.close()
    assert S.verify_session(root / "s").ok
    S.repair_session(root / "s")
    S.export_session(root / "s", root / "out")
    print(json.dumps(sorted(m for m in sys.modules if m.startswith("panocal."))))
""")


def test_the_session_package_imports_no_capture_module(tmp_path):
    """Every module of ``panocal.session``, and a session written (ended by a driver's error),
    read, verified, repaired and exported, leave no ``panocal.capture`` module in sys.modules."""
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    mods = json.loads(out.stdout.splitlines()[-1])
    assert "panocal.session.writer" in mods and "panocal.session.repair" in mods
    assert [m for m in mods if m == "panocal.capture" or m.startswith("panocal.capture.")] == []


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, at module level or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
    return found


def test_the_session_sources_name_no_capture_module():
    """Not even a lazy import inside a function reaches into the driver package."""
    bad = {p.name: sorted(m for m in _imports(p) if m.startswith("panocal.capture"))
           for p in sorted((PKG / "session").glob("*.py"))}
    assert {k: v for k, v in bad.items() if v} == {}


def test_catalog_and_reprocess_do_not_import_each_other_both_ways():
    """The catalogue reads sessions and outputs through the session package; only the reprocess
    runner (an app that registers its runs) imports the catalogue, never the other way round."""
    catalog = _imports(PKG / "catalog.py")
    assert sorted(m for m in catalog if m.startswith("panocal.reprocess")) == []
    assert {"panocal.session"} <= catalog
    runner = _imports(PKG / "reprocess" / "runner.py")
    assert "panocal.catalog" in runner and "panocal.session" in runner
