"""Checks of output arguments before any work: a file to write, or a folder to write into.

``panocal calibrate -o calib.json`` writes a file, ``panocal reprocess -o OUT`` a folder. Given a
folder where a file is expected, a file where a folder is expected, or a place that cannot be
written (under a regular file, in a read-only or foreign folder), the command stops at once with
one line naming the argument, not after the work with an ``OSError``. Nothing is created here: a
missing folder is made later by the writer (:func:`panocal.io.atomic.atomic_write`), so only its
nearest existing ancestor must be a writable folder.
"""

from __future__ import annotations

import os
from pathlib import Path

from panocal.errors import PanocalError

__all__ = ["OutputPathError", "check_output_file", "check_output_dir"]


class OutputPathError(PanocalError, ValueError):
    """An output argument names a place that cannot be written as asked."""


def _fail(what: str, path: Path, msg: str) -> OutputPathError:
    return OutputPathError(f"{what} {path}: {msg}")


def _writable_ancestor(what: str, path: Path, start: Path) -> None:
    """The nearest existing ancestor of ``start`` (itself included) must be a writable folder."""
    p = start
    while not os.path.lexists(p):
        if p.parent == p:
            break
        p = p.parent
    if not p.is_dir():
        raise _fail(what, path, f"cannot be created: {p} is a file, not a folder")
    if not os.access(p, os.W_OK | os.X_OK):
        raise _fail(what, path, f"cannot be written: {p} is not writable (permission denied or read-only)")


def check_output_file(path: str | os.PathLike, what: str = "-o") -> Path:
    """``path`` as a Path if a file can be written there (an existing file is replaced atomically),
    else :class:`OutputPathError` naming ``what`` (the argument) and the problem."""
    p = Path(path)
    if p.is_dir():
        raise _fail(what, p, f"is a folder, but a file is written here (e.g. {p / 'calib.json'})")
    if os.path.lexists(p) and not p.is_file():
        raise _fail(what, p, "exists and is not a regular file")
    _writable_ancestor(what, p, p.parent)
    return p


def check_output_dir(path: str | os.PathLike, what: str = "-o") -> Path:
    """``path`` as a Path if it is, or can be made, a writable folder, else :class:`OutputPathError`."""
    p = Path(path)
    if os.path.lexists(p) and not p.is_dir():
        raise _fail(what, p, "is a file, but a folder is written here")
    _writable_ancestor(what, p, p)
    return p
