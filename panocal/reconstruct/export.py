"""Point-cloud files.

:func:`write_ply` writes a binary little-endian PLY (readable by MeshLab, CloudCompare, Open3D,
COLMAP's ``import_PLY``) with colour and each point's expected 3-D error; :func:`read_ply` reads it
back. Both go through `plyfile <https://github.com/dranjan/python-plyfile>`_, which parses the
format's header and body (nothing is evaluated).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement, PlyElementParseError, PlyHeaderParseError
from numpy.typing import ArrayLike, NDArray

from panocal.errors import PanocalError, check_shape
from panocal.io.atomic import atomic_write_bytes

__all__ = ["write_ply", "read_ply", "PLY_DTYPE"]

PLY_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                      ("sigma", "<f4"), ("views", "u1")])
_COMMENT = "panocal point cloud, rig frame, metres; sigma = expected 3-D error (1-sigma, m)"


def write_ply(path, X: ArrayLike, colour: ArrayLike, sigma_m: ArrayLike, n_views: ArrayLike | None = None) -> Path:
    """Write points (P, 3) m, colours (P, 3) uint8 RGB, 1-sigma errors (P,) m and views (P,)."""
    X = check_shape(X, "N,3", "X")
    col = np.asarray(colour).reshape(-1, 3)
    sig = np.asarray(sigma_m, float).reshape(-1)
    views = np.zeros(len(X), int) if n_views is None else np.asarray(n_views).reshape(-1)
    if not (len(col) == len(sig) == len(views) == len(X)):
        raise PanocalError("write_ply: X, colour, sigma_m and n_views must have one row per point")
    rec = np.zeros(len(X), PLY_DTYPE)
    rec["x"], rec["y"], rec["z"] = X.T
    rec["red"], rec["green"], rec["blue"] = np.clip(col, 0, 255).astype(np.uint8).T
    rec["sigma"] = np.where(np.isfinite(sig), sig, np.inf)
    rec["views"] = np.clip(views, 0, 255)
    ply = PlyData([PlyElement.describe(rec, "vertex")], text=False, byte_order="<", comments=[_COMMENT])
    buf = io.BytesIO()
    ply.write(buf)
    return atomic_write_bytes(path, buf.getvalue())


def read_ply(path) -> NDArray:
    """Read a point cloud: a structured array (P,) with :data:`PLY_DTYPE`'s fields.

    Any PLY whose ``vertex`` element has exactly these properties (in any numeric type, binary or
    ASCII, as another tool may save it again) is read; plyfile parses it, nothing is evaluated.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            if not f.read(3) == b"ply":
                raise PanocalError(f"{path}: not a PLY file")
            f.seek(0)
            try:  # a binary body is memory-mapped (its size checked against the header's counts first)
                ply = PlyData.read(f, mmap="c")
                v = ply["vertex"].data.copy() if "vertex" in ply else None
            except PlyHeaderParseError as exc:
                raise PanocalError(f"{path}: not a PLY file ({_one_line(exc)})") from None
            except PlyElementParseError as exc:
                if "end-of-file" in str(exc):
                    raise PanocalError(f"{path}: truncated: the file ends before its {_count(exc)} points") from None
                raise PanocalError(f"{path}: not a panocal point cloud ({_one_line(exc)})") from None
            except (ValueError, TypeError, UnicodeDecodeError, MemoryError, OverflowError) as exc:
                raise PanocalError(f"{path}: not a PLY file ({_one_line(exc)})") from None
    except OSError as exc:
        raise PanocalError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if v is None:
        raise PanocalError(f"{path}: not a panocal point cloud (no vertex element)")
    props = list(v.dtype.names or ())
    if props != list(PLY_DTYPE.names) or any(v.dtype[n].kind not in "fiub" for n in props):
        raise PanocalError(f"{path}: not a panocal point cloud (properties {props})")
    return v.astype(PLY_DTYPE)


def _one_line(exc: Exception) -> str:
    return " ".join(str(exc).split())[:200]


def _count(exc: PlyElementParseError) -> str:
    n = getattr(getattr(exc, "element", None), "count", None)
    return str(n) if n is not None else "header's"
