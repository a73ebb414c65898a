"""Names read from files, and output paths: the one check every reader and writer uses.

A camera, set or file name that comes from a file (a session manifest, a rig layout, a calibration,
a URL of the wizard) becomes part of a path only after :func:`check_name` accepted it, and every
output path is built with :func:`output_path`, which refuses anything that would leave the output
folder. Both raise :class:`~panocal.errors.PanocalError` subclasses with one line naming the source.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from panocal.errors import PanocalError

__all__ = ["UnsafeNameError", "check_name", "output_path", "NAME_RULE"]

#: a name is 1 to 64 letters, digits, ``_``, ``-`` and ``.``, starting with a letter, digit or ``_``
#: (so never ``.``, ``..``, a hidden file, an absolute path or one with a separator)
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
NAME_RULE = "1 to 64 letters, digits, '_', '-' or '.', not starting with '.' or '-'"


class UnsafeNameError(PanocalError, ValueError):
    """A name read from a file or an argument cannot be used as a file name, or an output path
    would leave its output folder."""


def check_name(name: object, what: str = "name", source: str | os.PathLike | None = None) -> str:
    """Return ``name`` if it is a safe file-name component, else raise :class:`UnsafeNameError`.

    Parameters
    ----------
    name : object
        The value read (anything: a non-string is refused too).
    what : str
        What it names, for the message (``"camera name"``).
    source : str or path, optional
        The file (or argument) it was read from; the message starts with it.

    Examples
    --------
    >>> check_name("cam_a", "camera name")
    'cam_a'
    >>> check_name("../../x", "camera name", "manifest.json")
    Traceback (most recent call last):
    ...
    panocal.io.names.UnsafeNameError: manifest.json: camera name '../../x' is not allowed (1 to 64 letters, digits, '_', '-' or '.', not starting with '.' or '-')
    """
    if not isinstance(name, str) or not _NAME.match(name):
        prefix = f"{source}: " if source is not None else ""
        shown = repr(name) if isinstance(name, str) else f"{name!r} ({type(name).__name__}, not a string)"
        raise UnsafeNameError(f"{prefix}{what} {shown} is not allowed ({NAME_RULE})")
    return name


def output_path(root: str | os.PathLike, *parts: str) -> Path:
    """``root / parts...``, refused (:class:`UnsafeNameError`) unless it stays inside ``root``.

    Each part may hold ``/`` separators between components; every component must pass
    :func:`check_name`. Symbolic links already inside ``root`` are resolved before the check.

    >>> str(output_path("/out", "a", "000001.png"))
    '/out/a/000001.png'
    """
    root_p = Path(root)
    comps: list[str] = []
    for part in parts:
        for c in str(part).split("/"):
            comps.append(check_name(c, "output name", root_p))
    path = root_p.joinpath(*comps)
    real_root = os.path.realpath(root_p)
    real = os.path.realpath(path)
    if os.path.commonpath([real_root, real]) != real_root:
        raise UnsafeNameError(f"{root_p}: output {'/'.join(comps)} would leave the output folder")
    return path
