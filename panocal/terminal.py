"""What panocal prints to the terminal: a rich Console that shows text as it is.

Paths and names come from files and users: ``flip1:a:.png`` is an emoji code to rich, and
``[bold]x.png`` markup. Every console of panocal is a :class:`Console` (rich's, with emoji codes
off) and every path or name in a markup string goes through :func:`shown` (rich's markup escape),
so both are printed verbatim.

>>> from io import StringIO
>>> buf = StringIO()
>>> Console(file=buf, width=80).print(f"[bold]wrote[/bold] {shown('flip1:a:/[red]x.json')}")
>>> buf.getvalue()
'wrote flip1:a:/[red]x.json\\n'
"""

from __future__ import annotations

import os

from rich.console import Console as _RichConsole
from rich.markup import escape

__all__ = ["Console", "shown"]


class Console(_RichConsole):
    """rich's Console with emoji codes (``:a:``) off unless asked for: text is printed as written."""

    def __init__(self, *args, emoji: bool = False, **kwargs):
        super().__init__(*args, emoji=emoji, **kwargs)


def shown(value: object) -> str:
    """``value`` (a path, a name, a message holding them) as rich markup that prints it verbatim."""
    return escape(os.fspath(value) if isinstance(value, os.PathLike) else str(value))
