"""The checks every value read from a session file passes: integers in range, names through
:func:`panocal.io.names.check_name`, relative paths inside their folder, JSON without non-finite
numbers (:class:`_Bad` names the value)."""

from __future__ import annotations

import json
import math
from panocal.io.names import UnsafeNameError, check_name

_I64 = (1 << 63) - 1
_MAX_CHUNK = 1 << 31  # the largest chunk (uncompressed) a reader accepts: an image of 2 GiB


class _Bad(ValueError):
    """A value read from a session file that is not what the format allows (the message names it)."""


def _shown(v) -> str:
    s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def _int(v, what: str, lo: int = 0, hi: int = _I64) -> int:
    """``v`` if it is an integer (not a bool) in [lo, hi], else :class:`_Bad`."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise _Bad(f"{what} must be an integer, got {_shown(v)}")
    if not lo <= v <= hi:
        raise _Bad(f"{what} must be in [{lo}, {hi}], got {_shown(v)}")
    return v


def _name(v, what: str) -> str:

    try:
        return check_name(v, what)
    except UnsafeNameError as exc:
        raise _Bad(str(exc)) from None


def _names(v, what: str) -> list[str]:
    if not isinstance(v, list):
        raise _Bad(f"{what} must be a list of names, got {_shown(v)}")
    return [_name(x, f"{what} name") for x in v]


def _rel(v, what: str, folder: str | None) -> str:
    """A path inside the session: ``name`` (folder None) or ``folder/name``, each part a safe name."""
    parts = v.split("/") if isinstance(v, str) else None
    if parts is None or len(parts) != (1 if folder is None else 2) or (folder is not None and parts[0] != folder):
        want = "a file name" if folder is None else f"'{folder}/<name>'"
        raise _Bad(f"{what} must be {want}, got {_shown(v)}")
    _name(parts[-1], what)
    return v


def _reject_constant(c: str):
    raise _Bad(f"{c} is not a number this format allows")


def _finite_float(s: str) -> float:
    x = float(s)
    if not math.isfinite(x):
        raise _Bad(f"{s[:20]} is not a finite number")
    return x


def _json(data, what: str):
    """Parse JSON, refusing NaN, Infinity, numbers that overflow and nesting that exhausts the stack
    (:class:`_Bad` with one line)."""
    try:
        return json.loads(data, parse_constant=_reject_constant, parse_float=_finite_float)
    except _Bad:
        raise
    except RecursionError:
        raise _Bad(f"{what} is nested too deeply") from None
    except ValueError as exc:
        if isinstance(exc, json.JSONDecodeError):
            raise _Bad(f"{exc.msg} at line {exc.lineno}") from None
        raise _Bad(str(exc).split(";")[0].split(":")[0]) from None


