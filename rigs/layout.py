"""Rig layout files: where every camera of a rotation-free rig sits, and the tolerances.

A layout is a TOML file (``format = "panocal.rig-layout"``, ``version = 1``)::

    name = "vertical-square"
    description = "..."                 # optional

    [dimensions]                        # optional named lengths, metres, all > 0
    tx = 0.3
    tz = 0.3

    [tolerances]                        # optional; these are the defaults
    tilt_deg = 0.5                      # largest axis tilt from the rig axis
    offset_mm = 5.0                     # largest distance of a centre from its layout place
    max_derotation_deg = 2.0            # largest tilt the unwarp may derotate

    [[cameras]]                         # two or more
    name = "a"                          # unique; letters, digits, '_', '-', '.'
    position = ["tx", "ty", "tz"]       # rig frame, m: numbers, or a dimension with an optional
                                        # sign and factor ("-tz", "2*tx", "0.5*ty")
    tilt_deg = 0.3                      # optional per-camera tolerances
    offset_mm = 2.0

Every camera of a layout is rotation-free: its mirror axis is the rig's z axis (docs/maths.md §0). The
rig frame's origin and azimuth are whatever the positions say. Nothing in the file is evaluated:
a position entry is a number or the text ``[sign][factor*]name``, parsed, never ``eval``'d.

Limits (one line naming the file and the key when broken): a layout file is at most
:data:`MAX_LAYOUT_BYTES`, has at most :data:`MAX_CAMERAS` cameras, each named by
:func:`panocal.io.names.check_name`'s rule (so never ``.``, ``..`` or a path); every length and
position is finite and within :data:`~panocal.io.limits.MAX_LENGTH_M` (1 km); angles are in
(0, :data:`MAX_ANGLE_DEG`] degrees and offsets in (0, :data:`MAX_OFFSET_MM`] mm.

Layouts for the paper's rigs ship with panocal (:func:`builtin_layouts`): ``vertical-square``,
``horizontal-square`` and ``box``; :func:`load_layout` takes their names as well as paths.
"""

from __future__ import annotations

import difflib
import os
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import tomli_w
from numpy.typing import NDArray

from panocal.errors import RigLayoutError
from panocal.io.limits import MAX_LENGTH_M, DocumentError, NumberError, check_number, read_limited, short
from panocal.io.names import UnsafeNameError, check_name

__all__ = ["FORMAT", "FORMAT_VERSION", "Tolerances", "CameraSpec", "RigLayout", "load_layout", "layout_from_dict",
           "layout_from_toml", "builtin_layouts", "LAYOUT_DIR"]

FORMAT = "panocal.rig-layout"
FORMAT_VERSION = 1
LAYOUT_DIR = Path(__file__).resolve().parent / "layouts"
#: Two centres closer than this are "coincident" (m).
MIN_SEPARATION_M = 1e-3
#: Largest layout file read (bytes); a 64-camera layout is a few kB.
MAX_LAYOUT_BYTES = 2**20
#: Most cameras a layout may have (the check compares every pair, the feasibility maps every triple).
MAX_CAMERAS = 64
#: Largest tilt tolerance or derotation bound, degrees.
MAX_ANGLE_DEG = 90.0
#: Largest offset tolerance, mm (1 km).
MAX_OFFSET_MM = 1e6
_EXPR_RE = re.compile(r"^\s*([+-])?\s*(?:(\d+(?:\.\d*)?|\.\d+)\s*\*\s*)?([A-Za-z_][A-Za-z0-9_]*)\s*$")
_TOP_KEYS = {"format", "version", "name", "description", "dimensions", "tolerances", "cameras"}
_CAMERA_KEYS = {"name", "position", "tilt_deg", "offset_mm"}


@dataclass(frozen=True)
class Tolerances:
    """What the rig check accepts.

    Attributes
    ----------
    tilt_deg : largest axis tilt from the rig axis, degrees.
    offset_mm : largest distance of a camera centre from its place in the layout, mm.
    max_derotation_deg : largest tilt the unwarp may derotate, degrees (>= tilt_deg).
    """

    tilt_deg: float = 0.5
    offset_mm: float = 5.0
    max_derotation_deg: float = 2.0


@dataclass(frozen=True, eq=False)
class CameraSpec:
    """One camera of a layout.

    Attributes
    ----------
    name : the camera's name (matches ``camera_name`` in its calibration file).
    position : (3,) its centre (the mirror focus) in the rig frame, m.
    expr : the position as written in the file (numbers or dimension expressions).
    tilt_deg, offset_mm : this camera's tolerances.
    """

    name: str
    position: NDArray
    expr: tuple
    tilt_deg: float
    offset_mm: float


@dataclass(frozen=True, eq=False)
class RigLayout:
    """A rotation-free rig: named cameras at known places, with tolerances.

    Attributes
    ----------
    name, description : from the file.
    cameras : the cameras, in file order.
    dimensions : named lengths, m.
    tolerances : the rig-wide tolerances (cameras may tighten or loosen theirs).
    source : the file it came from (for messages).

    Examples
    --------
    >>> rig = load_layout("vertical-square")
    >>> rig.names, rig.centres[1].tolist()
    (('a', 'b', 'c', 'd'), [0.3, 0.3, -0.3])
    >>> load_layout("vertical-square", dimensions={"tz": 0.5}).centres[0].tolist()
    [0.3, 0.3, 0.5]
    """

    name: str
    cameras: tuple[CameraSpec, ...]
    dimensions: dict[str, float] = field(default_factory=dict)
    tolerances: Tolerances = Tolerances()
    description: str = ""
    source: str = "<layout>"

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    @property
    def centres(self) -> NDArray:
        """(N, 3) camera centres in the rig frame, m."""
        return np.array([c.position for c in self.cameras], dtype=np.float64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.cameras)

    def index(self, name: str) -> int:
        for i, c in enumerate(self.cameras):
            if c.name == name:
                return i
        raise RigLayoutError(f"{self.source}: no camera {name!r} in the layout (cameras: {', '.join(self.names)})")

    def camera(self, name: str) -> CameraSpec:
        return self.cameras[self.index(name)]

    def pairs(self) -> list[tuple[int, int]]:
        """Every pair (i, j), i < j, of camera indices: the rig's baselines."""
        n = len(self.cameras)
        return [(i, j) for i in range(n) for j in range(i + 1, n)]

    def with_dimensions(self, **dims: float) -> "RigLayout":
        """A copy with some dimensions changed (m); positions are re-evaluated and re-checked."""
        return layout_from_dict(self.to_dict() | {"dimensions": self.dimensions | dims}, self.source)

    def to_dict(self) -> dict[str, Any]:
        """The layout as the file's document (positions as written)."""
        t = self.tolerances
        cams = []
        for c in self.cameras:
            d: dict[str, Any] = {"name": c.name, "position": list(c.expr)}
            if c.tilt_deg != t.tilt_deg:
                d["tilt_deg"] = c.tilt_deg
            if c.offset_mm != t.offset_mm:
                d["offset_mm"] = c.offset_mm
            cams.append(d)
        out: dict[str, Any] = {"format": FORMAT, "version": FORMAT_VERSION, "name": self.name}
        if self.description:
            out["description"] = self.description
        if self.dimensions:
            out["dimensions"] = dict(self.dimensions)
        out["tolerances"] = {"tilt_deg": t.tilt_deg, "offset_mm": t.offset_mm,
                             "max_derotation_deg": t.max_derotation_deg}
        out["cameras"] = cams
        return out

    def to_toml(self) -> str:
        """The layout as TOML text that :func:`layout_from_toml` reads back (written by tomli-w, which
        escapes what a string needs: newlines, quotes, backslashes, control characters)."""
        return tomli_w.dumps(_plain(self.to_dict()))


def _plain(v):
    """The document with numpy scalars as Python numbers (what tomli-w writes)."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


# ---------------------------------------------------------------------------------------------
# loading and validation
# ---------------------------------------------------------------------------------------------
def builtin_layouts() -> dict[str, Path]:
    """The layouts shipped with panocal: name -> file."""
    return {p.stem: p for p in sorted(LAYOUT_DIR.glob("*.toml"))}


def layout_file(path_or_name: str | os.PathLike) -> Path:
    """The file of a layout: ``path_or_name`` itself, or the built-in layout of that name when
    there is no such file (it is not read or checked here)."""
    p = Path(path_or_name)
    builtin = builtin_layouts()
    return builtin[str(path_or_name)] if not p.exists() and str(path_or_name) in builtin else p


def load_layout(path_or_name: str | os.PathLike, *, dimensions: Mapping[str, float] | None = None) -> RigLayout:
    """Read a layout file, or a built-in layout by name (see :func:`builtin_layouts`).

    ``dimensions`` overrides the file's (m), e.g. ``{"tz": 0.5}``.

    Raises
    ------
    RigLayoutError
        With the file, the key and the problem: unreadable, not TOML, not a layout, an unknown
        version or key, a missing or mistyped value, a non-positive size or tolerance, fewer
        than two cameras, a duplicate name, an unknown dimension, or coincident centres.
    """
    p = layout_file(path_or_name)
    try:
        text = read_limited(p, MAX_LAYOUT_BYTES, "layout file").decode("utf-8")
    except FileNotFoundError:
        known = ", ".join(builtin_layouts())
        raise RigLayoutError(f"{p}: no such layout file (built-in layouts: {known})") from None
    except DocumentError as exc:
        raise RigLayoutError(f"{p}: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RigLayoutError(f"{p}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    layout = layout_from_toml(text, str(p))
    return layout.with_dimensions(**dimensions) if dimensions else layout


def layout_from_toml(text: str, source: str = "<layout>") -> RigLayout:
    """Parse and validate layout TOML text (at most :data:`MAX_LAYOUT_BYTES` characters)."""
    if len(text) > MAX_LAYOUT_BYTES:
        raise RigLayoutError(f"{source}: larger than the {MAX_LAYOUT_BYTES // 2**10} kiB a layout file may be")
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigLayoutError(f"{source}: not valid TOML ({exc})") from None
    except ValueError as exc:  # Python's limit on integer digits
        raise RigLayoutError(f"{source}: not valid TOML ({short(str(exc), 100)})") from None
    except RecursionError:
        raise RigLayoutError(f"{source}: not valid TOML (arrays or tables nested too deeply)") from None
    return layout_from_dict(d, source)


def _fail(source: str, key: str, msg: str) -> RigLayoutError:
    return RigLayoutError(f"{source}: {key}: {msg}" if key else f"{source}: {msg}")


def _unknown(source: str, where: str, keys, known) -> None:
    for k in keys:
        if k not in known:
            near = difflib.get_close_matches(k, sorted(known), n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else f" (known: {', '.join(sorted(known))})"
            raise _fail(source, f"{where}{k}", "unknown key" + hint)


#: unit -> the largest value of a tolerance or size in it
_LIMITS = {"m": MAX_LENGTH_M, "degrees": MAX_ANGLE_DEG, "mm": MAX_OFFSET_MM, "": MAX_LENGTH_M}


def _number(source: str, key: str, v, *, positive: bool = True, unit: str = "") -> float:
    """A finite number within the unit's limit (> 0 if ``positive``, else within +- the limit)."""
    high = _LIMITS.get(unit, MAX_LENGTH_M)
    try:
        if positive:
            return check_number(v, low=0.0, low_open=True, high=high, unit=unit)
        return check_number(v, low=-high, high=high, unit=unit)
    except NumberError as exc:
        raise _fail(source, key, str(exc)) from None


def _coordinate(source: str, key: str, v, dims: Mapping[str, float]) -> float:
    if isinstance(v, bool):
        raise _fail(source, key, f"must be a number or a dimension name, got {v!r}")
    if isinstance(v, (int, float)):
        return _number(source, key, v, positive=False, unit="m")
    if isinstance(v, str):
        m = _EXPR_RE.match(v)
        if not m:
            raise _fail(source, key, f"{short(v)} is not a number or [sign][factor*]dimension such as '-tz' or '2*tx'")
        sign, factor, name = m.groups()
        if name not in dims:
            known = ", ".join(sorted(dims)) or "none defined"
            raise _fail(source, key, f"unknown dimension {name!r} (dimensions: {known})")
        value = (-1.0 if sign == "-" else 1.0) * (float(factor) if factor else 1.0) * dims[name]
        return _number(source, f"{key} ({v})", value, positive=False, unit="m")
    raise _fail(source, key, f"must be a number or a dimension name, got {short(v)}")


def layout_from_dict(d: Any, source: str = "<layout>") -> RigLayout:
    """Validate and convert a parsed layout document (see the module docstring)."""
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise _fail(source, "format", f"not a panocal rig layout (expected format = \"{FORMAT}\")")
    version = d.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise _fail(source, "version", f"must be an integer, got {version!r}")
    if version != FORMAT_VERSION:
        raise _fail(source, "version", f"layout version {version} is not supported (this panocal reads "
                                       f"version {FORMAT_VERSION})")
    _unknown(source, "", d, _TOP_KEYS)
    name = d.get("name")
    if not isinstance(name, str) or not name.strip() or len(name) > 200 or not name.isprintable():
        raise _fail(source, "name", f"must be a non-empty line of at most 200 printable characters, got {short(name)}")
    desc = d.get("description", "")
    if not isinstance(desc, str) or len(desc) > 10_000:
        raise _fail(source, "description", f"must be a string of at most 10000 characters, got {short(desc)}")

    dims_in = d.get("dimensions", {})
    if not isinstance(dims_in, dict):
        raise _fail(source, "dimensions", "must be a table of lengths in metres")
    dims = {}
    for k, v in dims_in.items():
        if not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", k):
            raise _fail(source, f"dimensions.{k}", "a dimension name is letters, digits and '_'")
        dims[k] = _number(source, f"dimensions.{k}", v, unit="m")

    tol_in = d.get("tolerances", {})
    if not isinstance(tol_in, dict):
        raise _fail(source, "tolerances", "must be a table")
    _unknown(source, "tolerances.", tol_in, {"tilt_deg", "offset_mm", "max_derotation_deg"})
    units = {"tilt_deg": "degrees", "offset_mm": "mm", "max_derotation_deg": "degrees"}
    tol = Tolerances(**{k: _number(source, f"tolerances.{k}", v, unit=units[k]) for k, v in tol_in.items()})
    if tol.max_derotation_deg < tol.tilt_deg:
        raise _fail(source, "tolerances.max_derotation_deg", f"{tol.max_derotation_deg:g} degrees is below "
                                                              f"tilt_deg ({tol.tilt_deg:g}): every accepted tilt "
                                                              "must be derotatable")

    cams_in = d.get("cameras")
    if cams_in is None:
        raise _fail(source, "cameras", "missing: a layout needs two or more [[cameras]] entries")
    if not isinstance(cams_in, list) or not all(isinstance(c, dict) for c in cams_in):
        raise _fail(source, "cameras", "must be an array of tables ([[cameras]])")
    if len(cams_in) < 2:
        raise _fail(source, "cameras", f"a rig needs two or more cameras, the layout has {len(cams_in)}")
    if len(cams_in) > MAX_CAMERAS:
        raise _fail(source, "cameras", f"a layout has at most {MAX_CAMERAS} cameras, this one {len(cams_in)}")
    cams: list[CameraSpec] = []
    for i, c in enumerate(cams_in):
        where = f"cameras[{i}]"
        _unknown(source, where + ".", c, _CAMERA_KEYS)
        cname = c.get("name")
        if cname is None:
            raise _fail(source, f"{where}.name", "missing: every camera needs a name")
        try:
            check_name(cname, "camera name")
        except UnsafeNameError as exc:
            raise _fail(source, f"{where}.name", str(exc)) from None
        where = f"cameras[{i}] ({cname})"
        if any(cc.name == cname for cc in cams):
            first = next(j for j, cc in enumerate(cams) if cc.name == cname)
            raise _fail(source, f"{where}.name", f"duplicate camera name {cname!r} (also cameras[{first}])")
        pos = c.get("position")
        if pos is None:
            raise _fail(source, f"{where}.position", "missing: [x, y, z] in metres")
        if not isinstance(pos, list) or len(pos) != 3:
            raise _fail(source, f"{where}.position", f"must be [x, y, z] (3 entries), got {short(pos)}")
        xyz = np.array([_coordinate(source, f"{where}.position[{k}]", v, dims) for k, v in enumerate(pos)])
        tilt = _number(source, f"{where}.tilt_deg", c["tilt_deg"], unit="degrees") if "tilt_deg" in c \
            else tol.tilt_deg
        if tilt > tol.max_derotation_deg:
            raise _fail(source, f"{where}.tilt_deg", f"{tilt:g} degrees is above tolerances.max_derotation_deg "
                                                     f"({tol.max_derotation_deg:g})")
        off = _number(source, f"{where}.offset_mm", c["offset_mm"], unit="mm") if "offset_mm" in c \
            else tol.offset_mm
        xyz.setflags(write=False)
        cams.append(CameraSpec(cname, xyz, tuple(pos), tilt, off))
    C = np.array([c.position for c in cams])
    dist = np.linalg.norm(C[:, None] - C[None], axis=-1) + np.diag(np.full(len(C), np.inf))
    i, j = np.unravel_index(np.argmin(dist), dist.shape)
    if dist[i, j] < MIN_SEPARATION_M:
        i, j = sorted((int(i), int(j)))
        raise _fail(source, f"cameras[{j}] ({cams[j].name}).position",
                    f"coincides with cameras[{i}] ({cams[i].name}) at {C[i].round(6).tolist()} m "
                    f"({1e3 * dist[i, j]:.3g} mm apart; centres must be at least {1e3 * MIN_SEPARATION_M:g} mm apart)")
    return RigLayout(name=name.strip(), cameras=tuple(cams), dimensions=dims, tolerances=tol, description=desc,
                     source=source)


def replace_tolerances(layout: RigLayout, **kw) -> RigLayout:
    """A copy of ``layout`` with rig-wide tolerances changed (cameras without their own follow)."""
    old = layout.tolerances
    new = replace(old, **kw)
    cams = tuple(replace(c, tilt_deg=new.tilt_deg if c.tilt_deg == old.tilt_deg else c.tilt_deg,
                         offset_mm=new.offset_mm if c.offset_mm == old.offset_mm else c.offset_mm)
                 for c in layout.cameras)
    return replace(layout, tolerances=new, cameras=cams)
