"""Commands apart from the library (issue 16, item 1): the commands live in the ``panocal.cli``
package, one module per command, and no library module imports from it."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
#: source folder -> package it is installed as (pyproject's package-dir)
LIBRARY = {"panocal": "panocal", "calibration": "panocal.calibration", "rigs": "panocal.rigs",
           "capture": "panocal.capture"}


def _library_files() -> list[tuple[Path, str]]:
    """(file, its module's dotted name) of every .py file of the library: panocal/ apart from
    panocal/cli/ and ``panocal/__main__.py`` (``python -m panocal``, the command line's other door),
    and calibration/, rigs/, capture/."""
    out = []
    for folder, package in LIBRARY.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder)
            if folder == "panocal" and (rel.parts[0] == "cli" or rel.parts == ("__main__.py",)):
                continue
            parts = [*rel.parts[:-1]] + ([] if rel.stem == "__init__" else [rel.stem])
            out.append((path, ".".join([package, *parts])))
    return out


def _imported(tree: ast.AST, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``tree``, relative ones resolved, and
    ``from a import b`` giving both ``a`` and ``a.b`` (b may be a module)."""
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((node.lineno, name))
            found += [(node.lineno, f"{name}.{a.name}") for a in node.names]
    return found


def _is_command_module(name: str) -> bool:
    return name == "panocal.cli" or name.startswith("panocal.cli.") or name.rpartition(".")[2].endswith("_cli")


def test_the_walk_sees_the_whole_library():
    names = {m for _, m in _library_files()}
    assert {"panocal.io.images", "panocal.calibration.fit", "panocal.rigs.check", "panocal.capture.preflight"} <= names
    assert not any(_is_command_module(m) for m in names)


def test_the_check_resolves_relative_imports():
    tree = ast.parse("from ..cli import main\nfrom . import rig_cli\nimport panocal.cli.unwarp\nfrom .. import io\n")
    bad = [n for _, n in _imported(tree, "panocal.reprocess.runner", False) if _is_command_module(n)]
    assert bad == ["panocal.cli", "panocal.cli.main", "panocal.reprocess.rig_cli", "panocal.cli.unwarp"]


def test_no_library_module_imports_a_command():
    """Dependencies point one way, library -> cli: a library module never imports ``panocal.cli``
    (or a ``*_cli`` module), neither at module level nor inside a function."""
    bad = []
    for path, module in _library_files():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for line, name in _imported(tree, module, path.name == "__init__.py"):
            if _is_command_module(name):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert not bad, "\n".join(bad)


def test_the_commands_are_one_module_each_in_panocal_cli():
    assert not sorted(p.name for p in (ROOT / "panocal").glob("*_cli.py")), "command modules outside panocal/cli/"
    assert not (ROOT / "panocal" / "unwarp.py").exists() and not (ROOT / "panocal" / "cli.py").exists()
    from panocal.cli import COMMANDS

    for name, module in COMMANDS.items():
        assert module == f"panocal.cli.{name}", (name, module)
        assert (ROOT / "panocal" / "cli" / f"{name}.py").is_file(), name


def test_commands_share_helpers_only_through_common():
    """A command imports another command's helpers only through ``panocal.cli._common``."""
    commands = sorted((ROOT / "panocal" / "cli").glob("*.py"))
    assert commands, "no panocal/cli/ package"
    bad = []
    for path in commands:
        module = f"panocal.cli.{path.stem}" if path.stem != "__init__" else "panocal.cli"
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for line, imp in _imported(tree, module, path.stem == "__init__"):
            if imp.startswith("panocal.cli.") and imp.split(".")[2] not in ("_common", path.stem) \
                    and imp.count(".") == 2 and path.stem not in ("__init__", "__main__"):
                bad.append(f"{path.name}:{line} imports {imp}")
    assert not bad, "\n".join(bad)
    from panocal.cli._common import add_mirror_arguments

    assert callable(add_mirror_arguments)
