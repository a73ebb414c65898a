"""Progress bars for the CLI: one bar per stage of a long job (rich)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from panocal.terminal import Console  # the CLI's consoles: emoji codes off

__all__ = ["stage_progress"]


@contextmanager
def stage_progress(console: Console) -> Iterator[tuple[Progress, Callable[[str, int, int], None]]]:
    """A transient rich Progress and a ``progress(stage, done, total)`` callback that opens a bar
    per stage the first time it is named, as the library's long functions call it."""
    columns = (TextColumn("{task.description:<10}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=True) as bar:
        tasks: dict[str, int] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=total)
            bar.update(tasks[stage], completed=done, total=total)

        yield bar, progress
