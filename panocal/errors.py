"""Errors raised by panocal, and the shape check used at every public entry point.

Every error panocal raises on purpose is a :class:`PanocalError`. The CLI prints such an error
as one line (``panocal: <message>``) and exits non-zero; ``--debug`` shows the traceback.
Messages name the item, what was expected and what came in, e.g.
``hyperbolic: params must be (5,) [a, b, f, cx, cy], got (4,)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "PanocalError",
    "ShapeError",
    "ParameterError",
    "CalibrationFileError",
    "RigLayoutError",
    "RigCheckError",
    "check_shape",
]


class PanocalError(Exception):
    """Base class of every error panocal raises on purpose."""


class ShapeError(PanocalError, ValueError):
    """An array argument has the wrong shape."""


class ParameterError(PanocalError, ValueError):
    """A model parameter is out of its valid range (e.g. a mirror semi-axis <= 0)."""


class CalibrationFileError(PanocalError):
    """A calibration file is missing, malformed, or of an unknown version.

    The message always starts with the file name.
    """


class RigLayoutError(PanocalError):
    """A rig layout file is missing, malformed or inconsistent.

    The message starts with the file name and names the key and the problem.
    """


class RigCheckError(PanocalError):
    """The rig check failed: a camera is tilted or displaced beyond the layout's tolerances (or a
    calibration is missing), and reconstruction refuses the rig unless forced."""


def check_shape(x: ArrayLike, spec: str, name: str, dtype=np.float64) -> NDArray:
    """Convert ``x`` to an array and check its shape against ``spec``.

    Parameters
    ----------
    x : array_like
        The argument.
    spec : str
        Comma-separated dimensions: an integer fixes a dimension, ``...`` allows any number of
        leading batch dimensions (only first), and a name (``N``) allows any size.
        ``"...,3"`` is a batch of 3-vectors; ``"N,2"`` a list of 2-vectors.
    name : str
        Name of the argument, used in the message.
    dtype : numpy dtype or None
        Convert to this dtype (default float64); ``None`` keeps the dtype.

    Returns
    -------
    ndarray
        ``x`` as an array.

    Raises
    ------
    ShapeError
        With a message such as ``p_mirror must be (...,3), got (4, 2)``.

    Examples
    --------
    >>> check_shape([[1, 2, 3]], "...,3", "p_cam").shape
    (1, 3)
    """
    arr = np.asarray(x) if dtype is None else np.asarray(x, dtype=dtype)
    dims = [d.strip() for d in spec.split(",")]
    batch = dims[0] == "..."
    fixed = dims[1:] if batch else dims
    ok = arr.ndim >= len(fixed) if batch else arr.ndim == len(fixed)
    if ok and fixed:
        tail = arr.shape[arr.ndim - len(fixed):]
        ok = all(not d.isdigit() or int(d) == s for d, s in zip(fixed, tail))
    if not ok:
        raise ShapeError(f"{name} must be ({spec}), got {tuple(arr.shape)}")
    return arr
