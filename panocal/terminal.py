"""What panocal prints to the terminal: a rich Console that shows text as it is.

Paths and names come from files and users: ``flip1:a:.png`` is an emoji code to rich, and
``[bold]x.png`` markup. Every console of panocal is a :class:`Console` (rich's, with emoji codes
off) and every path or name in a markup string goes through :func:`shown` (rich's markup escape),
so both are printed verbatim.

When its output is not a terminal (``panocal rig check ... | cat``, a file, a CI log) and no width
was asked for (``width=`` or ``$COLUMNS``), a :class:`Console` does not wrap at rich's 80 columns:
lines are as long as their text (soft wrap) and tables as wide as their cells (no ellipsis, no
folded words), up to :data:`PIPE_WIDTH` characters.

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

__all__ = ["Console", "shown", "PIPE_WIDTH"]

#: width (characters) of a console whose output is not a terminal: wide enough for any table's
#: natural width, so nothing is wrapped or cut; text lines are not wrapped at all (soft wrap).
PIPE_WIDTH = 10_000


class Console(_RichConsole):
    """rich's Console with emoji codes (``:a:``) off unless asked for: text is printed as written.

    Not on a terminal, and with no ``width`` given (argument or ``$COLUMNS``): no wrapping (see the
    module docstring)."""

    def __init__(self, *args, emoji: bool = False, **kwargs):
        super().__init__(*args, emoji=emoji, **kwargs)
        if (kwargs.get("width") is None and not self.is_terminal and not self.is_jupyter
                and not os.environ.get("COLUMNS", "").strip().isdigit()):
            self.width = PIPE_WIDTH
            if "soft_wrap" not in kwargs:
                self.soft_wrap = True


def shown(value: object) -> str:
    """``value`` (a path, a name, a message holding them) as rich markup that prints it verbatim."""
    return escape(os.fspath(value) if isinstance(value, os.PathLike) else str(value))
