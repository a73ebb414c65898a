"""The documents hold together: every ``docs/maths.md §N`` the code cites exists, and every relative
link of README.md and docs/*.md points at a file of the checkout.

A citation is ``docs/maths.md`` followed by one or more section numbers: ``docs/maths.md §10``,
``docs/maths.md §2, §9``, ``docs/maths.md §4-§6`` (a range: every section in it must exist). The
sections of docs/maths.md are its headings ``## N. Title``, numbered 0, 1, 2, ... without gaps.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CITATION = re.compile(r"docs/maths\.md((?:\s*(?:,|and|or|-|–|to)?\s*§\s*\d+)+)")
SECTION_HEADING = re.compile(r"^## (\d+)\.\s+\S", re.M)
LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE = re.compile(r"^\s*\[[^\]\n]+\]:\s*<?(\S+?)>?(?:\s+\"[^\"]*\")?\s*$", re.M)
FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.M | re.S)
SOURCE_FOLDERS = ("panocal", "calibration", "capture", "rigs", "tests", "bench", "docs", "fixtures")


def tracked_python_files(root: Path) -> list[Path]:
    """The .py files git tracks under ``root``; without git (an unpacked archive), every .py file of the
    source folders."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--", "*.py"], cwd=root, capture_output=True, check=True,
                             timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        out = b""
    files = [root / p for p in out.decode("utf-8", "surrogateescape").split("\0") if p]
    if not files:
        files = [p for d in SOURCE_FOLDERS for p in sorted((root / d).rglob("*.py")) if ".venv" not in p.parts]
    return [p for p in files if p.is_file()]


def maths_sections(root: Path) -> list[int]:
    """The section numbers of docs/maths.md's ``## N.`` headings, in order."""
    return [int(n) for n in SECTION_HEADING.findall((root / "docs" / "maths.md").read_text(encoding="utf-8"))]


def cited_sections(text: str) -> list[tuple[int, str]]:
    """``(section, the citation as written)`` for every section a text cites, ranges expanded."""
    out = []
    for m in CITATION.finditer(text):
        numbers = [int(n) for n in re.findall(r"§\s*(\d+)", m.group(1))]
        spans = re.split(r"\s*(?:,|and|or)\s*", m.group(1).strip())
        for span in spans:
            ends = [int(n) for n in re.findall(r"§\s*(\d+)", span)]
            if len(ends) == 2:  # a range §a-§b
                numbers += list(range(min(ends), max(ends) + 1))
        out += [(n, m.group(0)) for n in sorted(set(numbers))]
    return out


def dangling_citations(root: Path) -> list[str]:
    """``"path:line: cites docs/maths.md §N, which has no such section"`` for every dangling citation."""
    sections = set(maths_sections(root))
    bad = []
    for path in tracked_python_files(root):
        text = path.read_text(encoding="utf-8", errors="replace")
        for lineno, line in enumerate(text.splitlines(), 1):
            for n, cite in cited_sections(line):
                if n not in sections:
                    bad.append(f"{path.relative_to(root)}:{lineno}: cites {cite!r}: docs/maths.md has no §{n}")
    return bad


def document_files(root: Path) -> list[Path]:
    return [root / "README.md"] + sorted((root / "docs").glob("*.md"))


def relative_targets(text: str) -> list[str]:
    """The targets of a Markdown text's links and images that are paths in the checkout (no scheme, not
    an anchor of the same page), with any ``#anchor`` removed; fenced code is not read."""
    text = FENCE.sub("", text)
    out = []
    for target in LINK.findall(text) + REFERENCE.findall(text):
        if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith(("#", "//")):
            continue
        path = target.split("#", 1)[0].split("?", 1)[0]
        if path:
            out.append(path)
    return out


def dangling_links(root: Path) -> list[str]:
    """``"doc: link -> target does not exist"`` for every relative link to a missing file."""
    bad = []
    for doc in document_files(root):
        if not doc.is_file():
            continue
        for target in relative_targets(doc.read_text(encoding="utf-8")):
            resolved = (doc.parent / target).resolve()
            if not resolved.exists() or not resolved.is_relative_to(root.resolve()):
                bad.append(f"{doc.relative_to(root)}: link to {target!r}: no such file in the checkout")
    return bad


def test_maths_sections_are_numbered_from_0_without_gaps():
    sections = maths_sections(ROOT)
    assert sections == list(range(len(sections))), sections
    assert len(sections) >= 9  # §0-§8 follow the paper's sections, as the code's citations do


def test_every_maths_citation_in_the_code_names_a_section():
    assert dangling_citations(ROOT) == []


def test_maths_cross_references_name_sections():
    text = (ROOT / "docs" / "maths.md").read_text(encoding="utf-8")
    sections = set(maths_sections(ROOT))
    # "§N" of the document itself (the paper's own sections are written "the paper's §N" or in the errata table)
    own = [int(n) for n in re.findall(r"(?<![\w'])§(\d+)", FENCE.sub("", text))]
    assert own and set(own) <= sections, sorted(set(own) - sections)


def test_every_relative_link_of_the_documents_exists():
    assert dangling_links(ROOT) == []


def test_the_checks_find_a_dangling_citation_and_a_dangling_link(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "panocal").mkdir()
    (tmp_path / "docs" / "maths.md").write_text("# m\n\n## 0. Units\n\n## 1. Camera\n\n## 2. More\n", encoding="utf-8")
    (tmp_path / "docs" / "conventions.md").write_text("[maths](maths.md#1-camera) [web](https://example.org)\n")
    (tmp_path / "README.md").write_text("See [the map](docs/architecture.md) and ![x](docs/maths.md).\n"
                                        "```\n[not a link](nowhere.md)\n```\n", encoding="utf-8")
    (tmp_path / "panocal" / "ok.py").write_text('"""docs/maths.md §1, §2 and docs/maths.md §0-§2."""\n')
    assert dangling_citations(tmp_path) == []
    (tmp_path / "panocal" / "bad.py").write_text('x = 1  # see docs/maths.md §1, §7\ny = 2  # docs/maths.md §1–§3\n')
    bad = dangling_citations(tmp_path)
    assert len(bad) == 2 and "bad.py:1:" in bad[0] and "§7" in bad[0] and "bad.py:2:" in bad[1] and "§3" in bad[1]
    links = dangling_links(tmp_path)
    assert links == ["README.md: link to 'docs/architecture.md': no such file in the checkout"]


def test_no_file_cites_the_reference_outside_the_repository():
    """The corrected reference the code was first written against is not in the repository: every
    citation goes to docs/maths.md, whose sections keep its numbers."""
    files = tracked_python_files(ROOT) + document_files(ROOT) + sorted((ROOT / "rigs" / "layouts").glob("*.toml"))
    cites = [f"{p.relative_to(ROOT)}:{i}" for p in files
             for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if "SPEC" + " §" in line]
    assert not cites, cites
