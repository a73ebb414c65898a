"""What a number, a file or a document read by panocal may be: finite, within sane ranges, small.

Every reader of a file format (calibrations, rig layouts) and every numeric command-line argument
checks its values here, so that a crafted or damaged input gets one line naming the file or
argument and the key instead of an overflow, a hang in a solver or the kernel's OOM killer.

The limits are documented constants, far beyond any real rig: a length within
:data:`MAX_LENGTH_M` (1 km), a pixel quantity within :data:`MAX_PIXELS` (10^6 px), an image side
within :data:`MAX_IMAGE_SIDE` (100000 px), an integer with at most :data:`MAX_INT_DIGITS` digits.

:func:`load_json_text` parses JSON with those limits (no 5000-digit integers, no nesting deeper
than Python's recursion limit), and :func:`read_limited` reads a file of at most a given size (never
more, so a FIFO or ``/dev/zero`` cannot fill the memory).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["MAX_LENGTH_M", "MAX_PIXELS", "MAX_IMAGE_SIDE", "MAX_INT_DIGITS", "NumberError",
           "check_number", "check_int", "short", "load_json_text", "read_limited", "DocumentError"]

#: largest length (m) any file or argument may give: a rig, a board, a mirror, a baseline.
MAX_LENGTH_M = 1e3
#: largest pixel quantity (px): a focal length, a principal point, a radius in the image.
MAX_PIXELS = 1e6
#: largest image side (px) a file may declare.
MAX_IMAGE_SIDE = 100_000
#: an integer in a file has at most this many digits (Python refuses > 4300 with a ValueError).
MAX_INT_DIGITS = 20


class NumberError(ValueError):
    """A value is not a number, not finite, or out of its range. The message has no source: the
    caller prefixes the file (or argument) and the key."""


class DocumentError(ValueError):
    """A JSON document is beyond the limits (too deep, an integer too long) or not JSON."""


def short(value: Any, n: int = 60) -> str:
    """``repr(value)``, cut to about ``n`` characters (a crafted value can be megabytes)."""
    r = repr(value)
    return r if len(r) <= n else f"{r[:n - 15]}...({len(r)} characters)"


def check_number(value: Any, *, low: float = -math.inf, high: float = math.inf, low_open: bool = False,
                 high_open: bool = False, unit: str = "") -> float:
    """``value`` as a float, or :class:`NumberError` unless it is a real number (not a bool), finite,
    and within ``[low, high]`` (an end excluded with ``low_open`` / ``high_open``).

    >>> check_number(0.5, low=0, low_open=True)
    0.5
    >>> check_number(1e308, high=1e3, unit="m")
    Traceback (most recent call last):
    ...
    panocal.io.limits.NumberError: must be <= 1000 m, got 1e+308
    """
    u = f" {unit}" if unit else ""
    if isinstance(value, bool) or not isinstance(value, (int, float)) and not _is_np_number(value):
        raise NumberError(f"must be a number{f' ({unit})' if unit else ''}, got {short(value)}")
    try:
        x = float(value)
    except OverflowError:
        raise NumberError(f"must be a finite number{u}, got an integer of {len(str(abs(int(value))))} digits") \
            from None
    if not math.isfinite(x):
        raise NumberError(f"must be finite{u}, got {x!r}")
    if x < low or (low_open and x == low):
        raise NumberError(f"must be {'>' if low_open else '>='} {low:g}{u}, got {x:g}")
    if x > high or (high_open and x == high):
        raise NumberError(f"must be {'<' if high_open else '<='} {high:g}{u}, got {x:g}")
    return x


def check_int(value: Any, *, low: int, high: int, unit: str = "") -> int:
    """``value`` as an int, or :class:`NumberError` unless it is an integer (not a bool, not a
    float) within ``[low, high]``."""
    if isinstance(value, bool) or not (isinstance(value, int) or _is_np_integer(value)):
        raise NumberError(f"must be an integer{f' ({unit})' if unit else ''}, got {short(value)}")
    v = int(value)
    if not low <= v <= high:
        shown = f"{v}" if abs(v) < 10 ** MAX_INT_DIGITS else f"an integer of {len(str(abs(v)))} digits"
        raise NumberError(f"must be an integer from {low} to {high}{f' {unit}' if unit else ''}, got {shown}")
    return v


def _is_np_number(v) -> bool:
    return isinstance(v, (np.integer, np.floating))


def _is_np_integer(v) -> bool:
    return isinstance(v, np.integer)


def _parse_int(s: str) -> int:
    digits = len(s.lstrip("-"))
    if digits > MAX_INT_DIGITS:
        raise DocumentError(f"an integer of {digits} digits (at most {MAX_INT_DIGITS} are read)")
    return int(s)


def load_json_text(text: str) -> Any:
    """Parse JSON text within panocal's limits.

    Raises :class:`DocumentError` (one line, no source) for text that is not JSON, nests deeper
    than Python's recursion limit (~1000 levels), or holds an integer of more than
    :data:`MAX_INT_DIGITS` digits. ``NaN`` and ``Infinity`` parse (as floats); the reader's range
    checks name the key that holds them.
    """
    try:
        return json.loads(text, parse_int=_parse_int)
    except json.JSONDecodeError as exc:
        raise DocumentError(f"not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except RecursionError:
        raise DocumentError("nested too deeply (arrays or objects inside each other beyond Python's "
                            "recursion limit)") from None


def read_limited(path: str | os.PathLike, limit: int, what: str) -> bytes:
    """The bytes of ``path``, or :class:`DocumentError` if it holds more than ``limit`` bytes
    (never reads more than ``limit + 1``). ``OSError`` passes through for the caller's message."""
    p = Path(path)
    with open(p, "rb") as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise DocumentError(f"larger than the {_size(limit)} a {what} may be")
    return data


def _size(n: int) -> str:
    return f"{n / 2**20:g} MiB" if n >= 2**20 else f"{n / 2**10:g} kiB"
