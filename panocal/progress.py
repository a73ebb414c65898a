"""Progress for the CLI, one setup for every command: bars on a terminal, plain lines elsewhere.

:func:`progress_bar` gives what a command shows its progress with:

* on a terminal, a rich :class:`~rich.progress.Progress` (one bar per task) whose bars end where
  their work ends: when the ``with`` block finishes without an error every bar is set complete
  (a job whose last callback came a few bytes short of its total, such as a verify reading the
  last records of a segment, does not leave a bar stopped short);
* elsewhere (stderr piped to a file or a CI log, ``2>&1 | cat``), a :class:`LineProgress`: the same
  ``add_task`` / ``update`` / ``advance`` calls print plain lines, ``stage: done/total (pct %)``,
  every :data:`LINE_INTERVAL_S` seconds while a task runs, and a last one when it ends (no control
  codes, nothing overwritten). A task done within the first interval prints nothing, so a quick
  command (or one that fails at once) prints only its result or its one-line error.
  ``$PANOCAL_PROGRESS_S`` sets the interval (seconds; 0: a line for every step).

:func:`stage_progress` wraps it with a ``progress(stage, done, total)`` callback (the library's long
functions call one) that opens a task per stage the first time it is named.

>>> from io import StringIO
>>> from panocal.terminal import Console
>>> buf = StringIO()
>>> clock = iter(range(0, 100, 3)).__next__      # a clock that moves 3 s per reading
>>> with LineProgress(Console(file=buf), interval_s=5, clock=clock) as bar:
...     task = bar.add_task("verify", total=10)
...     for _ in range(9):
...         bar.advance(task)
>>> print(buf.getvalue().strip())
verify: 2/10 (20 %)
verify: 4/10 (40 %)
verify: 6/10 (60 %)
verify: 8/10 (80 %)
verify: 10/10 (100 %) done in 30.0 s
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.markup import escape
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                           TimeRemainingColumn)

from panocal.terminal import Console  # the CLI's consoles: emoji codes off

__all__ = ["stage_progress", "progress_bar", "bar_columns", "LineProgress", "Bars", "LINE_INTERVAL_S",
           "line_interval_s"]

#: seconds between two plain progress lines of one task (when not on a terminal; $PANOCAL_PROGRESS_S)
LINE_INTERVAL_S = 5.0


def line_interval_s() -> float:
    """Seconds between two plain progress lines: ``$PANOCAL_PROGRESS_S``, else :data:`LINE_INTERVAL_S`."""
    try:
        v = float(os.environ.get("PANOCAL_PROGRESS_S", LINE_INTERVAL_S))
    except ValueError:
        return LINE_INTERVAL_S
    return v if 0 <= v < 1e6 else LINE_INTERVAL_S


class Bars(Progress):
    """rich's Progress whose bars are all completed when its ``with`` block ends without an error."""

    def __exit__(self, exc_type, exc_val, exc_tb):
        if exc_type is None:
            for task in self.tasks:
                if task.total is not None and task.completed != task.total:
                    self.update(task.id, completed=task.total)
        return super().__exit__(exc_type, exc_val, exc_tb)


class LineProgress:
    """The part of rich's Progress that panocal uses (``add_task``, ``update``, ``advance``,
    ``console``, a context manager), printing plain lines to ``console`` instead of bars."""

    def __init__(self, console: Console, interval_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.console = console
        self.interval_s = line_interval_s() if interval_s is None else interval_s
        self._clock = clock
        self._tasks: dict[int, dict] = {}

    def __enter__(self) -> "LineProgress":
        return self

    def __exit__(self, exc_type, exc_val, exc_tb) -> None:
        for tid, t in self._tasks.items():
            if t["ended"] or t["last"] is None:  # ended, or quick: nothing was printed, nothing to close
                continue
            if exc_type is None:
                if t["total"] is not None:
                    t["completed"] = t["total"]
                self._line(tid, "done")
            else:
                self._line(tid, "stopped")

    def add_task(self, description: str, total: float | None = 100.0, completed: float = 0, start: bool = True,
                 **fields) -> int:
        tid = len(self._tasks)
        self._tasks[tid] = {"description": str(description), "total": total, "completed": completed,
                            "last": None, "ended": False, "t0": self._clock()}
        return tid

    def update(self, task_id: int, *, total: float | None = None, completed: float | None = None,
               advance: float | None = None, description: str | None = None, **fields) -> None:
        t = self._tasks[task_id]
        if t["ended"]:
            return
        if total is not None:
            t["total"] = total
        if description is not None:
            t["description"] = str(description)
        if completed is not None:
            t["completed"] = completed
        if advance is not None:
            t["completed"] += advance
        now = self._clock()
        finished = t["total"] is not None and t["completed"] >= t["total"] and t["total"] > 0
        since = now - (t["t0"] if t["last"] is None else t["last"])
        if finished and (t["last"] is not None or since >= self.interval_s):
            self._line(task_id, "done", now)
        elif not finished and since >= self.interval_s:
            self._line(task_id, "", now)

    def advance(self, task_id: int, advance: float = 1) -> None:
        self.update(task_id, advance=advance)

    def _line(self, task_id: int, end: str = "", now: float | None = None) -> None:
        t = self._tasks[task_id]
        t["last"] = self._clock() if now is None else now
        done, total = t["completed"], t["total"]
        text = f"{t['description'].strip()}: {_n(done)}"
        if total is not None:
            text += f"/{_n(total)}" + (f" ({100 * done / total:.0f} %)" if total else "")
        if end:
            t["ended"] = True
            text += f" {end}"
            if end == "done" and t["last"] - t["t0"] >= 1.0:
                text += f" in {t['last'] - t['t0']:.1f} s"
        self.console.print(escape(text), soft_wrap=True, highlight=False)


def _n(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:.1f}"


def bar_columns(label: str = "{task.description:<10}", *, remaining: bool = False, field: str | None = None) -> tuple:
    """The columns of every panocal bar: ``label`` (a rich format of the task), the bar, done/total,
    the time elapsed (or, with ``remaining``, the time left) and, with ``field``, that task field."""
    cols = (TextColumn(label), BarColumn(), MofNCompleteColumn(),
            TimeRemainingColumn() if remaining else TimeElapsedColumn())
    return cols + ((TextColumn("{task.fields[%s]}" % field),) if field else ())


def progress_bar(console: Console, *columns, transient: bool = False) -> Bars | LineProgress:
    """Bars (rich ``columns``, :func:`bar_columns` if none) on a terminal, else plain lines; see the
    module docstring."""
    columns = columns or bar_columns()
    if console.is_terminal:
        return Bars(*columns, console=console, transient=transient)
    return LineProgress(console)


@contextmanager
def stage_progress(console: Console) -> Iterator[tuple[Bars | LineProgress, Callable[[str, int, int], None]]]:
    """A transient bar display (or plain lines, :func:`progress_bar`) and a ``progress(stage, done,
    total)`` callback that opens a task per stage the first time it is named, as the library's long
    functions call it. Print other lines through ``bar.console``."""
    with progress_bar(console, *bar_columns(), transient=True) as bar:
        tasks: dict[str, int] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=total)
            bar.update(tasks[stage], completed=done, total=total)

        yield bar, progress
