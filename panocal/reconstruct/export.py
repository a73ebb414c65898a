"""Point-cloud files.

:func:`write_ply` writes a binary little-endian PLY (readable by MeshLab, CloudCompare, Open3D,
COLMAP's ``import_PLY``) with colour and each point's expected 3-D error; :func:`read_ply` reads it
back (only this layout: it is the format's own header that says so, nothing is evaluated).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import PanocalError, check_shape
from panocal.io.atomic import atomic_write_bytes

__all__ = ["write_ply", "read_ply", "PLY_DTYPE"]

PLY_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                      ("sigma", "<f4"), ("views", "u1")])
_TYPES = {"<f8": "double", "|u1": "uchar", "<f4": "float"}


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
    props = "".join(f"property {_TYPES[PLY_DTYPE[n].str]} {n}\n" for n in PLY_DTYPE.names)
    header = (f"ply\nformat binary_little_endian 1.0\ncomment panocal point cloud, rig frame, metres; sigma = "
              f"expected 3-D error (1-sigma, m)\nelement vertex {len(X)}\n{props}end_header\n")
    return atomic_write_bytes(path, header.encode("ascii") + rec.tobytes())


def read_ply(path) -> NDArray:
    """Read a PLY written by :func:`write_ply`: a structured array with :data:`PLY_DTYPE`'s fields."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise PanocalError(f"{path}: cannot read ({exc.strerror or exc})") from None
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise PanocalError(f"{path}: not a PLY file")
    head = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in head:
        raise PanocalError(f"{path}: not a binary little-endian PLY")
    n = next((int(h.split()[2]) for h in head if h.startswith("element vertex")), None)
    props = [h.split()[2] for h in head if h.startswith("property")]
    if n is None or props != list(PLY_DTYPE.names):
        raise PanocalError(f"{path}: not a panocal point cloud (properties {props})")
    body = data[end + len(b"end_header\n"):]
    if len(body) != n * PLY_DTYPE.itemsize:
        raise PanocalError(f"{path}: truncated: {len(body)} bytes for {n} points of {PLY_DTYPE.itemsize}")
    return np.frombuffer(body, PLY_DTYPE).copy()
