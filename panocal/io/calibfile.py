"""Versioned JSON calibration files.

A file holds one camera model with its parameter names and units, plus what a calibration says
about it. Version 1 looks like this (sections other than ``format``/``version``/``model`` come from
the model's parameter declarations, see :func:`panocal.models.param`)::

    {
      "format": "panocal.calibration",
      "version": 1,
      "model": "hyperbolic",
      "camera_name": "cam_a",                       # optional
      "image_size": [1280, 1280],                   # optional, px (width, height)
      "mirror": {"a": 0.03, "b": 0.025, "e": 0.0390512, "rim_radius": 0.04},
      "camera": {"f": 1500.0, "cx": 639.5, "cy": 639.5, "hole_radius": 90.0, ...},
      "units":  {"a": "m", "b": "m", "f": "px", ...},
      "sigma":  {"f": 0.8, ...},                    # optional 1-sigma uncertainties, same units
      "rms_px": 0.21,                               # optional
      "views":  [{"file": "img01.png", "used": true, "rms_px": 0.2}, ...],   # optional
      "T_rig_cam": [[1, 0, 0, 0.3], ..., [0, 0, 0, 1]],  # optional: pose in the rig (4x4, m),
                                                    # mirror frame -> rig frame (panocal rig calibrate)
      "rig": {"layout": "vertical-square", "reference": "a",   # optional, with T_rig_cam
              "sigma_rotation_deg": [0.004, 0.003, 0.002], "sigma_position_mm": [0.08, 0.06, 0.08]},
      "scale": "absolute",                          # or "relative" (optional, see below)
      "metadata": {...}                             # optional, free-form
    }

``scale`` says what the lengths (``a``, ``b``, ``e``, ``rim_radius``, the lens offsets) are in:
``"absolute"``, metres (a datasheet value fixed the size), or ``"relative"``, units of the mirror's
``b`` (``b = 1``; images alone fix only the mirror's shape). Files written before the field existed
are read as today's calibrations imply: relative when their ``metadata.scale`` note (what
``panocal calibrate`` writes) says so, absolute otherwise (:func:`scale_from_note`).

Derived values (the mirror's ``e``) are written for convenience and checked on load. Files are
written atomically (a temporary file renamed over the target), so a crash never leaves half a file.
Reading never evaluates anything from the file.

Every value is checked on load (:mod:`panocal.io.limits`): a file is at most
:data:`MAX_CALIBRATION_BYTES`; every number is finite and within a sane range for its unit
(:data:`PARAM_LIMITS`: a length within 1 km, a pixel quantity within 10^6 px, an angle within
2 pi rad), and a family's own parameters within their physical range (the family's ``file_ranges``,
:class:`~panocal.models.family.CalibrationFamily`: a paraboloid's h and magnification and the unified
model's gamma positive, its xi in [0, 10], a fisheye lens's focal lengths positive),
``image_size`` is two integers from 1 to 100000 px, 1-sigmas and RMS errors are
non-negative and below :data:`OTHER_LIMIT` (a 1-sigma that is not finite or not below it, a number
the views do not determine at all, is written as null: unknown), ``T_rig_cam`` is a rigid motion
within 1 km, and ``camera_name`` (and the rig's ``reference``) is a safe name
(:func:`panocal.io.names.check_name`). A bad value gets one line naming the file and the key.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panocal.errors import CalibrationFileError, PanocalError
from panocal.io.atomic import atomic_write_text
from panocal.io.limits import (MAX_IMAGE_SIDE, MAX_LENGTH_M, MAX_PIXELS, DocumentError, NumberError, check_int,
                               check_number, load_json_text, read_limited, short)
from panocal.io.names import UnsafeNameError, check_name
from panocal.models import MODELS, CameraModel

__all__ = ["FORMAT", "FORMAT_VERSION", "Calibration", "load_calibration", "save_calibration",
           "load_calibrations_by_camera", "SCALES", "RELATIVE_UNIT", "scale_from_note", "length_unit"]

FORMAT = "panocal.calibration"
FORMAT_VERSION = 1
#: largest calibration file read (bytes); real ones are a few kB (plus one line per view).
MAX_CALIBRATION_BYTES = 16 * 2**20
#: unit -> bound on the absolute value of a model parameter in that unit (exclusive).
PARAM_LIMITS = {"m": MAX_LENGTH_M, "px": MAX_PIXELS, "px/rad": MAX_PIXELS, "rad": 2 * math.pi, "1": 1e3,
                "px/m": MAX_PIXELS * 1e3}  # a magnification: 10^6 px over 1 mm of mirror
#: bound on any other unit, on a 1-sigma and on an RMS error (px).
OTHER_LIMIT = 1e6
#: what a file's ``scale`` may be: lengths in metres, or relative to the mirror's b
SCALES = ("absolute", "relative")
#: the unit printed for a length of a relative calibration
RELATIVE_UNIT = "relative (b = 1)"


def scale_from_note(note: object) -> str:
    """``"relative"`` or ``"absolute"`` from a calibration's scale note (``CalibResult.scale``,
    the ``metadata.scale`` of files older than the ``scale`` field).

    >>> scale_from_note("relative: a, b, e are given relative to b = 1 (no datasheet value was given)")
    'relative'
    >>> scale_from_note("absolute, from the datasheet (b = 0.025 m)"), scale_from_note(None)
    ('absolute', 'absolute')
    """
    return "relative" if isinstance(note, str) and note.strip().lower().startswith("relative") else "absolute"


def length_unit(unit: str, scale: str) -> str:
    """``unit`` as printed for a calibration of ``scale``: metres become :data:`RELATIVE_UNIT` when
    the scale is relative (element by element for a list's ``"rad,rad,m,m,m"``).

    >>> length_unit("m", "relative"), length_unit("m", "absolute"), length_unit("px", "relative")
    ('relative (b = 1)', 'm', 'px')
    >>> length_unit("rad,rad,m,m,m", "relative")
    'rad,rad,b,b,b: relative (b = 1)'
    """
    if scale != "relative" or "m" not in unit.split(","):
        return unit
    if unit == "m":
        return RELATIVE_UNIT
    return ",".join("b" if u == "m" else u for u in unit.split(",")) + ": " + RELATIVE_UNIT


@dataclass
class Calibration:
    """A camera model and what its calibration says about it.

    Attributes
    ----------
    model : the camera model.
    camera_name : name of the camera in its rig, or None.
    image_size : (width, height) in px, or None.
    sigma : 1-sigma uncertainty of fitted parameters, by name, in the parameters' units.
    rms_px : RMS reprojection error of the fit, px.
    views : per-view records (``file``, ``used``, ``rms_px`` or ``reason``).
    metadata : free-form JSON-serialisable information (tool version, date, board, ...).
    T_rig_cam : (4, 4) the camera's pose in its rig (mirror frame -> rig frame, m), or None.
    rig : what the rig calibration says about that pose (layout, reference camera, 1-sigma).
    scale : ``"absolute"`` (lengths in m) or ``"relative"`` (in units of b); None (the default) is
        resolved on construction from ``metadata["scale"]`` (:func:`scale_from_note`), as for files
        older than the field.
    """

    model: CameraModel
    camera_name: str | None = None
    image_size: tuple[int, int] | None = None
    sigma: dict[str, float] = field(default_factory=dict)
    rms_px: float | None = None
    views: list[dict[str, Any]] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)
    T_rig_cam: Any = None
    rig: dict[str, Any] = field(default_factory=dict)
    scale: str | None = None

    def __post_init__(self):
        if self.scale is None:  # as for a file older than the field
            self.scale = scale_from_note((self.metadata or {}).get("scale"))
        elif self.scale not in SCALES:
            raise ValueError(f"Calibration.scale must be one of {SCALES}, got {self.scale!r}")

    @property
    def scale_kind(self) -> str:
        """``"absolute"`` or ``"relative"``: :attr:`scale`, else what ``metadata["scale"]`` implies."""
        return self.scale if self.scale in SCALES else scale_from_note((self.metadata or {}).get("scale"))

    @property
    def relative(self) -> bool:
        """Whether the lengths are relative to the mirror's b (b = 1) rather than in metres."""
        return self.scale_kind == "relative"

    def to_json_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"format": FORMAT, "version": FORMAT_VERSION}
        d.update(self.model.to_dict())
        if self.camera_name is not None:
            d["camera_name"] = self.camera_name
        if self.image_size is not None:
            d["image_size"] = [int(self.image_size[0]), int(self.image_size[1])]
        if self.sigma:
            # a 1-sigma the reader would refuse (sweep camera 19404: f = 81367 ± 6.7e6 px, a file its
            # own reader rejected) is unknown: null; the calibration's undetermined ranges say how far
            d["sigma"] = {k: (None if v is None or not (math.isfinite(v) and v < OTHER_LIMIT) else float(v))
                          for k, v in self.sigma.items()}
        if self.rms_px is not None:
            d["rms_px"] = float(self.rms_px)
        if self.views:
            d["views"] = self.views
        if self.T_rig_cam is not None:
            d["T_rig_cam"] = [[float(v) for v in row] for row in self.T_rig_cam]
        if self.rig:
            d["rig"] = self.rig
        d["scale"] = self.scale_kind
        if self.metadata:
            d["metadata"] = self.metadata
        return d


def save_calibration(path: str | os.PathLike, calib: Calibration | CameraModel) -> Path:
    """Write ``calib`` (a :class:`Calibration` or a bare model) to ``path`` atomically."""
    if isinstance(calib, CameraModel):
        calib = Calibration(model=calib)
    text = json.dumps(calib.to_json_dict(), indent=2, allow_nan=False) + "\n"
    return atomic_write_text(path, text)


def _fail(path, msg) -> CalibrationFileError:
    return CalibrationFileError(f"{path}: {msg}")


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Read a calibration file.

    Raises
    ------
    CalibrationFileError
        With the file name and the problem: unreadable, not JSON, not a panocal calibration,
        an unknown format version, an unknown model, or a missing / mistyped / inconsistent key.
    """
    path = Path(path)
    try:
        text = read_limited(path, MAX_CALIBRATION_BYTES, "calibration file").decode("utf-8")
    except OSError as exc:
        raise _fail(path, f"cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise _fail(path, "not a text file (expected a JSON calibration)") from None
    except DocumentError as exc:
        raise _fail(path, str(exc)) from None
    try:
        d = load_json_text(text)
    except DocumentError as exc:
        raise _fail(path, str(exc)) from None
    return calibration_from_dict(d, source=str(path))


def load_calibrations_by_camera(paths, cameras, of: str) -> dict[str, tuple[Path, Calibration]]:
    """Camera name -> (file, calibration) for calibration files of ``cameras``, matched by the
    files' ``camera_name`` (else their stem). ``of`` names what the cameras belong to, for the
    error a file of another camera gets, e.g. ``"the layout box"``."""

    out = {}
    for p in paths:
        cal = load_calibration(p)
        name = cal.camera_name or Path(p).stem
        if name not in cameras:
            raise PanocalError(f"{p}: camera {name!r} is not in {of} (cameras: {', '.join(cameras)}); "
                               f"set camera_name in the file")
        out[name] = (Path(p), cal)
    return out


def calibration_from_dict(d: Any, source: str = "<dict>") -> Calibration:
    """Validate and convert a parsed calibration document (see the module docstring)."""
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise _fail(source, f"not a panocal calibration file (expected \"format\": \"{FORMAT}\")")
    version = d.get("version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise _fail(source, f"'version' must be an integer, got {version!r}")
    if version != FORMAT_VERSION:
        newer = "newer than" if version > FORMAT_VERSION else "not supported by"
        raise _fail(source, f"calibration format version {version} is {newer} this panocal "
                            f"(it reads version {FORMAT_VERSION})")
    name = d.get("model")
    if not isinstance(name, str) or name not in MODELS:
        raise _fail(source, f"unknown camera model {short(name)} (known: {', '.join(sorted(MODELS))})")
    _check_param_ranges(MODELS[name], d, source)
    try:
        model = MODELS[name].from_dict(d)
    except KeyError as exc:
        raise _fail(source, exc.args[0]) from None
    except (TypeError, ValueError, PanocalError) as exc:
        raise _fail(source, str(exc)) from None

    size = d.get("image_size")
    if size is not None:
        if not (isinstance(size, list) and len(size) == 2):
            raise _fail(source, f"'image_size' must be [width, height] in px, got {short(size)}")
        try:
            size = tuple(check_int(v, low=1, high=MAX_IMAGE_SIDE, unit="px") for v in size)
        except NumberError as exc:
            raise _fail(source, f"'image_size' must be [width, height] in px: {exc} (in {short(size)})") from None
    sigma = d.get("sigma", {})
    if not isinstance(sigma, dict):
        raise _fail(source, "'sigma' must map parameter names to numbers")
    for k, v in sigma.items():
        if v is not None:
            _checked(source, f"sigma.{k}", v, low=0.0, high=OTHER_LIMIT, high_open=True)
    rms = d.get("rms_px")
    if rms is not None:
        _checked(source, "rms_px", rms, low=0.0, high=OTHER_LIMIT, high_open=True, unit="px")
    views = d.get("views", [])
    if not isinstance(views, list) or not all(isinstance(v, dict) for v in views):
        raise _fail(source, "'views' must be a list of objects")
    for i, v in enumerate(views):
        if v.get("rms_px") is not None:
            _checked(source, f"views[{i}].rms_px", v["rms_px"], low=0.0, high=OTHER_LIMIT, high_open=True, unit="px")
        if "file" in v and not isinstance(v["file"], str):
            raise _fail(source, f"'views[{i}].file' must be a string, got {short(v['file'])}")
    meta = d.get("metadata", {})
    if not isinstance(meta, dict):
        raise _fail(source, "'metadata' must be an object")
    cam_name = d.get("camera_name")
    if cam_name is not None:
        _name(source, "'camera_name'", cam_name)
    T = d.get("T_rig_cam")
    if T is not None:
        ok = (isinstance(T, list) and len(T) == 4 and all(isinstance(r, list) and len(r) == 4 for r in T)
              and all(isinstance(v, (int, float)) and not isinstance(v, bool) for r in T for v in r))
        if not ok:
            raise _fail(source, "'T_rig_cam' must be a 4x4 array of numbers (the camera's pose in the rig, m)")
        for i, r in enumerate(T):
            for j, v in enumerate(r):
                _checked(source, f"T_rig_cam[{i}][{j}]", v, low=-MAX_LENGTH_M, high=MAX_LENGTH_M, unit="m")
        T = np.array(T, dtype=float)
        R = T[:3, :3]
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
                and np.allclose(T[3], [0, 0, 0, 1])):
            raise _fail(source, "'T_rig_cam' is not a rigid motion (its 3x3 block must be a rotation, its last row "
                                "0 0 0 1)")
    rig = d.get("rig", {})
    if not isinstance(rig, dict):
        raise _fail(source, "'rig' must be an object")
    if rig.get("reference") is not None:
        _name(source, "'rig.reference'", rig["reference"])
    if rig.get("layout") is not None and not isinstance(rig["layout"], str):
        raise _fail(source, f"'rig.layout' must be a string, got {short(rig['layout'])}")
    for key, unit in (("sigma_rotation_deg", "degrees"), ("sigma_position_mm", "mm")):
        s = rig.get(key)
        if s is None:
            continue
        if not (isinstance(s, list) and len(s) == 3):
            raise _fail(source, f"'rig.{key}' must be 3 numbers ({unit}), got {short(s)}")
        for i, v in enumerate(s):
            if v is not None:
                _checked(source, f"rig.{key}[{i}]", v, low=0.0, high=OTHER_LIMIT, high_open=True, unit=unit)
    scale = d.get("scale")
    if scale is None:
        scale = scale_from_note(meta.get("scale"))  # a file older than the field
    elif scale not in SCALES:
        raise _fail(source, f"'scale' must be \"absolute\" (lengths in m) or \"relative\" (b = 1), got {short(scale)}")
    return Calibration(model=model, camera_name=cam_name, image_size=size,
                       sigma={k: (float("nan") if v is None else float(v)) for k, v in sigma.items()},
                       rms_px=None if rms is None else float(rms), views=views, metadata=meta, T_rig_cam=T, rig=rig,
                       scale=scale)


def _checked(source, key: str, value, **limits) -> float:
    """``value`` checked by :func:`~panocal.io.limits.check_number`, else the file's one line."""
    try:
        return check_number(value, **limits)
    except NumberError as exc:
        raise _fail(source, f"'{key}' {exc}") from None


def _name(source, key: str, value) -> str:
    try:
        return check_name(value, key)
    except UnsafeNameError as exc:
        raise _fail(source, str(exc)) from None


def _check_param_ranges(cls, d: dict, source) -> None:
    """Every model parameter present in ``d`` is finite and within :data:`PARAM_LIMITS` for its unit
    (a list, such as the distortion, element by element; ``"rad,rad,m,m,m"`` gives one unit per
    element). Missing keys and wrong types are left to the model's ``from_dict``."""
    for f in cls.fields_info():
        sec = f.metadata["section"]
        section = d.get(sec)
        if not isinstance(section, dict) or section.get(f.name) is None:
            continue
        v = section[f.name]
        units = f.metadata["unit"].split(",")
        values = v if isinstance(v, list) else [v]
        for i, x in enumerate(values):
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                continue  # the model's own check names the type
            unit = units[min(i, len(units) - 1)]
            bound = PARAM_LIMITS.get(unit, OTHER_LIMIT)
            key = f"{sec}.{f.name}" + (f"[{i}]" if isinstance(v, list) else "")
            _checked(source, key, x, low=-bound, high=bound, low_open=True, high_open=True, unit=unit)
            lim = cls.file_ranges.get(f.name)
            if lim is not None:
                _checked(source, key, x, low=lim[0], high=lim[1], low_open=lim[2], unit=unit if unit != "1" else "")
