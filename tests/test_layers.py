"""Layers by imports (issue 16, item 4): every library module belongs to one layer, and imports
point one way, down the order below; no library module takes part in an import cycle; no library
file is over 1,000 lines.

The layers, bottom to top (a module may import its own layer and every layer below it):

0. **utilities**: ``panocal`` (the package itself: ``__version__``), ``panocal.errors`` (every
   user-facing error's base), ``panocal.terminal``, ``panocal.progress`` (the one progress setup),
   ``panocal.report`` (the report pages' templates and figures), ``panocal.testing`` (where tests and
   benchmarks find their data), and the file helpers of ``panocal.io``: ``atomic``, ``names``,
   ``limits``, ``images``, ``outputs``.
1. **models**: ``panocal.models`` (the camera models and the ``MODELS`` registry), and the
   calibration file format ``panocal.io.calibfile`` with the ``panocal.io`` package that re-exports it
   (a model's parameters on disk: it reads them through ``MODELS``).
2. **geometry, panorama**: ``panocal.geometry``, ``panocal.panorama``.
3. **calibration, rigs**: ``panocal.calibration`` (``calibration/``), ``panocal.rigs`` (``rigs/``).
4. **reconstruct**: ``panocal.reconstruct``.
5. **synth**: ``panocal.synth``, the ray-traced synthetic world (boards, rooms, rigs with ground
   truth), built on the models, calibration boards and fits; a test-and-demo world that only the
   synthetic driver, the apps and the tests use.
6. **session, capture**: ``panocal.session`` (the session file format; it imports no driver, which
   ``tests/session/test_session_imports.py`` checks) and ``panocal.capture`` (``capture/``: the
   drivers, the synthetic one rendering through ``panocal.synth``).
7. **apps**: ``panocal.reprocess``, ``panocal.catalog``, ``panocal.wizard``, ``panocal.demo``.
8. **cli**: ``panocal.cli`` (the ``panocal/cli/`` package) and any ``panocal/*_cli.py`` command
   module; ``panocal/__main__.py``. These are not library code: nothing below imports them.

Imports are read with :mod:`ast`, at module level and inside functions alike (a lazy import is
still a dependency). ``docs/architecture.md`` has the same table.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: source folder -> the package it is installed as (pyproject's package-dir)
ROOTS = {"panocal": "panocal", "calibration": "panocal.calibration", "rigs": "panocal.rigs",
         "capture": "panocal.capture"}

#: (rank, layer name, module prefixes); a module's layer is that of its longest matching prefix
LAYERS: list[tuple[int, str, tuple[str, ...]]] = [
    (0, "utilities", ("panocal", "panocal.errors", "panocal.terminal", "panocal.progress", "panocal.report",
                      "panocal.testing", "panocal.io.atomic", "panocal.io.names", "panocal.io.limits",
                      "panocal.io.images", "panocal.io.outputs")),
    (1, "models", ("panocal.models", "panocal.io", "panocal.io.calibfile")),
    (2, "geometry/panorama", ("panocal.geometry", "panocal.panorama")),
    (3, "calibration/rigs", ("panocal.calibration", "panocal.rigs")),
    (4, "reconstruct", ("panocal.reconstruct",)),
    (5, "synth", ("panocal.synth",)),
    (6, "session/capture", ("panocal.session", "panocal.capture")),
    (7, "apps", ("panocal.reprocess", "panocal.catalog", "panocal.wizard", "panocal.demo")),
    (8, "cli", ("panocal.cli", "panocal.__main__")),
]

MAX_LINES = 1000


def module_name(path: Path) -> str:
    """``panocal.calibration.detect`` for ``calibration/detect.py`` (relative to the repository)."""
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    parts = ROOTS[parts[0]].split(".") + parts[1:]
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def is_cli(module: str) -> bool:
    """A command module: the ``panocal.cli`` package, a flat ``panocal/*_cli.py``, ``__main__``."""
    return layer_of(module)[1] == "cli" or module.endswith("_cli")


def layer_of(module: str) -> tuple[int, str]:
    best = None
    for rank, name, prefixes in LAYERS:
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and (best is None or len(p) > len(best[0])):
                best = (p, rank, name)
    if best is None:
        raise AssertionError(f"{module}: in no layer (add it to LAYERS in tests/test_layers.py and to "
                             "docs/architecture.md)")
    if module.endswith("_cli"):
        return LAYERS[-1][0], LAYERS[-1][1]
    return best[1], best[2]


def source_files() -> list[Path]:
    return sorted(p for d in ROOTS for p in (REPO / d).rglob("*.py") if "__pycache__" not in p.parts)


MODULES = {module_name(p): p for p in source_files()}
LIBRARY = {m: p for m, p in MODULES.items() if not is_cli(m)}


def imports(module: str, path: Path) -> list[tuple[int, str, bool]]:
    """``(line, imported panocal module, inside a function)`` of every import of a panocal module in
    ``path``; ``from a.b import c`` names ``a.b.c`` when that is a module, else ``a.b``."""
    tree = ast.parse(path.read_text(), str(path))
    out = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                out.extend((child.lineno, a.name, in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
                    base = base[:len(base) - (child.level - 1)]
                    mod = ".".join(base + ([child.module] if child.module else []))
                else:
                    mod = child.module or ""
                for a in child.names:
                    sub = f"{mod}.{a.name}"
                    out.append((child.lineno, sub if sub in MODULES else mod, in_function))
            visit(child, inner)

    visit(tree, False)
    return [(line, m, f) for line, m, f in out if m == "panocal" or m.startswith("panocal.")]


def test_every_module_has_a_layer():
    missing = []
    for m in MODULES:
        try:
            layer_of(m)
        except AssertionError as e:
            missing.append(str(e))
    assert not missing, "\n".join(missing)


def test_imports_point_down_the_layers():
    """No library module imports a module of a layer above its own (and none imports a command)."""
    bad = []
    for m, path in LIBRARY.items():
        rank, name = layer_of(m)
        for line, target, in_function in imports(m, path):
            t_rank, t_name = layer_of(target)
            if t_rank > rank:
                where = "inside a function" if in_function else "at module level"
                bad.append(f"{path.relative_to(REPO)}:{line}: {m} ({name}) imports {target} ({t_name}) {where}")
    assert not bad, "upward imports:\n" + "\n".join(bad)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def _package_of(module: str, target: str) -> bool:
    """``target`` is a package that contains ``module`` (importing a submodule runs its package's
    ``__init__``, so ``from panocal.synth.render import x`` inside ``panocal.synth`` is no cycle
    worth reporting: only its edge from the package down to its own submodule is kept)."""
    return module.startswith(target + ".")


def test_no_import_cycles_between_library_modules():
    """No cycle among library modules, counting imports inside functions too; a module importing its
    own package (``panocal.io.images`` -> ``panocal.io``'s name) is left out of the graph."""
    graph: dict[str, set[str]] = {m: set() for m in LIBRARY}
    where: dict[tuple[str, str], str] = {}
    for m, path in LIBRARY.items():
        for line, target, _ in imports(m, path):
            if target in LIBRARY and target != m and not _package_of(m, target):
                graph[m].add(target)
                where.setdefault((m, target), f"{path.relative_to(REPO)}:{line}")
    msgs = []
    for comp in _cycles(graph):
        edges = [f"{where[a, b]}: {a} -> {b}" for a in comp for b in sorted(graph[a]) if b in comp]
        msgs.append("cycle " + " / ".join(comp) + ":\n  " + "\n  ".join(edges))
    assert not msgs, "\n".join(msgs)


def test_the_layer_checks_see_an_upward_import_and_a_cycle():
    """The checks themselves: a calibration module importing the session package is upward, and two
    modules importing each other are a cycle."""
    assert layer_of("panocal.session.reader")[0] > layer_of("panocal.calibration.fit")[0]
    assert layer_of("panocal.io.names")[1] == "utilities" and layer_of("panocal.io")[1] == "models"
    assert is_cli("panocal.cli.calibrate") and is_cli("panocal.calibrate_cli") and not is_cli("panocal.catalog")
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def _lazy_imports(path: Path) -> list[tuple[int, int, str]]:
    """``(first line, last line, module)`` of every import inside a function of ``path``."""
    out = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if in_function and isinstance(child, (ast.Import, ast.ImportFrom)):
                mod = child.names[0].name if isinstance(child, ast.Import) else "." * child.level + (child.module or "")
                out.append((child.lineno, child.end_lineno or child.lineno, mod))
            visit(child, in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(ast.parse(path.read_text(), str(path)), False)
    return out


def test_library_code_imports_at_module_level_or_says_why():
    """An import inside a function of library code hides a dependency; the ones that stay are the
    heavy or optional dependencies (matplotlib, scipy where ``panocal calibrate`` must not load it,
    OpenCV, pycolmap, Dask, a driver's library, the synthetic world), each with a comment, on the
    import or the line above its group of imports, saying why."""
    bad = []
    for m, path in LIBRARY.items():
        lines = path.read_text().splitlines()
        found = _lazy_imports(path)
        ends = {last: first for first, last, _ in found}
        for first, last, mod in found:
            top = first
            while top - 1 in ends:  # the group of imports this one ends
                top = ends[top - 1]
            if not any("#" in lines[i - 1] for i in range(max(top - 1, 1), last + 1)):
                bad.append(f"{path.relative_to(REPO)}:{first}: {m} imports {mod} inside a function, without a "
                           "comment saying why (import it at module level)")
    assert not bad, "\n".join(bad)


def test_no_library_file_is_over_1000_lines():
    long = [f"{p.relative_to(REPO)}: {n} lines" for p in LIBRARY.values()
            if (n := len(p.read_text().splitlines())) > MAX_LINES]
    assert not long, f"over {MAX_LINES} lines (split them along their sections):\n" + "\n".join(long)
