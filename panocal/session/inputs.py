"""Images from a recorded session or its export: what ``reconstruct``, ``calibrate`` and
``unwarp`` take as input when they are given a session (image files are
:mod:`panocal.io.images`'). It reads sessions, so it lives in the session package (it was
``panocal.io.inputs``, a utility below every layer that imported the session package upwards).

A *session* (``panocal capture``, a folder holding ``manifest.json`` and ``segments/*.mcap``) is
read directly with :class:`panocal.session.SessionReader` (which checks every name it
reads and every image's crc32), so a recording needs no export first:

* one set of a rig (``reconstruct``): :func:`session_set_images`, the set chosen by its number
  (``--set N``; a session of one set needs none);
* every set's image of one camera (``calibrate``, ``unwarp``): :func:`session_camera_images`
  (``--camera NAME``; a session of one camera needs none).

An *exported* session (``panocal session export``: ``<camera>/<set:06d>.png``) is read with
:func:`exported_set_files`. A segment file (``.mcap``) given where an image is expected is refused
by :func:`refuse_segment` with a hint to pass the session folder. Every image is checked against
``--max-pixels`` like a file's header is. Images are in OpenCV's channel order (BGR), as
:func:`panocal.io.images.read_image` gives them.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

from numpy.typing import NDArray

from panocal.errors import PanocalError
from panocal.io.images import DEFAULT_MAX_PIXELS
from panocal.io.names import check_name

__all__ = ["InputError", "is_session", "refuse_segment", "open_session", "set_position", "session_set_images",
           "session_camera_images", "session_camera_frames", "choose_camera",
           "exported_set_files", "is_export_layout", "SET_FILE"]

#: an exported set's file name: the set number, six digits (``panocal session export``)
SET_FILE = "{index:06d}"
_IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg")


class InputError(PanocalError):
    """An input (file, folder, session, --set, --camera) that cannot give the images asked for."""


def is_session(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a session folder (it holds ``manifest.json`` or a ``segments`` folder)."""
    p = Path(path)
    return p.is_dir() and ((p / "manifest.json").is_file() or (p / "segments").is_dir())


def refuse_segment(path: str | os.PathLike, flags: str = "") -> None:
    """InputError when ``path`` is a session's segment file (``.mcap``): one line naming the
    session folder to pass instead (with ``flags``, e.g. ``"--camera NAME"``)."""
    p = Path(path)
    if p.suffix.lower() != ".mcap":
        return
    root = p.parent.parent if p.parent.name == "segments" else p.parent
    where = f"the session folder {root}" if is_session(root) else "its session folder (the one holding manifest.json)"
    raise InputError(f"{p}: is a session segment, not an image: pass {where}" + (f" with {flags}" if flags else ""))


def open_session(path: str | os.PathLike):
    """A :class:`~panocal.session.SessionReader` of ``path``; InputError (one line) when it is
    not a session folder, SessionError when its manifest is damaged."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such session folder")
    refuse_segment(p)
    if not is_session(p):
        raise InputError(f"{p}: not a session folder (no manifest.json)")
    from panocal.session.reader import SessionReader  # MCAP: imported only where a session is read

    return SessionReader(p)


def _ranges(xs: Sequence[int]) -> str:
    from panocal.session.verify import number_ranges  # with the reader: not for a path check

    return number_ranges(xs) or "none"


def set_position(reader, index: int | None, flag: str = "--set") -> int:
    """The position in ``reader`` of the set numbered ``index`` (its own number, as ``session
    info`` and the export's file names show it); the only set when ``index`` is None and there is
    one. InputError naming the sets the session holds otherwise."""
    indices = [int(reader.set_info(i)["index"]) for i in range(len(reader))]
    if not indices:
        raise InputError(f"{reader.path}: the session holds no sets")
    if index is None:
        if len(indices) == 1:
            return 0
        raise InputError(f"{reader.path}: holds {len(indices)} sets ({_ranges(indices)}); choose one with {flag} N")
    if index not in indices:
        raise InputError(f"{flag} {index}: {reader.path} has no set {index} (it holds {_ranges(indices)})")
    return indices.index(index)


def _check_pixels(img: NDArray, where: str, max_pixels: int) -> NDArray:
    if img.shape[0] * img.shape[1] > max_pixels:
        raise InputError(f"{where}: {img.shape[1]}x{img.shape[0]} px is over the limit of {max_pixels / 1e6:g} "
                         "megapixels (--max-pixels)")
    return img


def session_set_images(path: str | os.PathLike, index: int | None, cameras: Iterable[str] | None = None, *,
                       max_pixels: int = DEFAULT_MAX_PIXELS) -> tuple[int, dict[str, NDArray]]:
    """``(set number, camera -> image)`` of one set of the session at ``path`` (only ``cameras``
    when given; a camera missing from the set is left out). See :func:`set_position`."""
    with open_session(path) as r:
        pos = set_position(r, index)
        cs = r.read_set(pos)
        want = set(r.cameras if cameras is None else cameras)
        return int(cs.index), {c: _check_pixels(f.image, f"{r.path}: set {cs.index} camera {c}", max_pixels)
                               for c, f in cs.frames.items() if c in want}


def choose_camera(reader, camera: str | None, flag: str = "--camera") -> str:
    """``camera`` checked against the session's cameras, or its only camera when None."""
    cams = list(reader.cameras)
    if camera is None:
        if len(cams) == 1:
            return cams[0]
        raise InputError(f"{reader.path}: a session of cameras {', '.join(cams)}; choose one with {flag} NAME")
    check_name(camera, "camera name", flag)
    if camera not in cams:
        raise InputError(f"{flag} {camera}: not a camera of {reader.path} (it has {', '.join(cams)})")
    return camera


def session_camera_frames(path: str | os.PathLike, camera: str | None, *, max_pixels: int = DEFAULT_MAX_PIXELS,
                          warn=lambda msg: None):
    """``(camera, iterator of (set number, image))``: every set's image of one camera of the session
    at ``path`` (see :func:`choose_camera`), read one at a time. A set without that camera is passed
    over; an image that cannot be read (checksum, damage) is reported through ``warn`` (one line)
    and skipped, as unreadable files are. The camera is checked before the iterator is returned."""
    reader = open_session(path)
    try:
        cam = choose_camera(reader, camera)
    except BaseException:
        reader.close()
        raise

    from panocal.session.format import SessionError  # MCAP's records: only where a session is read

    def frames():
        with reader as r:
            for i in range(len(r)):
                index = int(r.set_info(i)["index"])
                try:
                    k, scan, loc = r._locate(i)
                    fr = loc.record["frames"].get(cam)
                    if fr is None:
                        continue
                    img = r._read_frame(k, scan, loc, cam, fr).image
                    yield index, _check_pixels(img, f"{r.path}: set {index} camera {cam}", max_pixels)
                except (SessionError, InputError) as exc:
                    warn(f"skipped {exc}")

    return cam, frames()


def session_camera_images(path: str | os.PathLike, camera: str | None, *, max_pixels: int = DEFAULT_MAX_PIXELS,
                          warn=lambda msg: None) -> tuple[str, dict[str, NDArray]]:
    """``(camera, label -> image)`` of :func:`session_camera_frames`, labelled ``<session>/set <N>/<camera>``."""
    cam, frames = session_camera_frames(path, camera, max_pixels=max_pixels, warn=warn)
    name = Path(path).name
    return cam, {f"{name}/set {index}/{cam}": img for index, img in frames}


def is_export_layout(folder: str | os.PathLike, names: Iterable[str]) -> bool:
    """Whether ``folder`` holds a ``<camera>/`` folder for any of ``names`` (``session export``)."""
    p = Path(folder)
    return p.is_dir() and any((p / n).is_dir() for n in names)


def exported_set_files(folder: str | os.PathLike, index: int | None, names: Iterable[str]) -> dict[str, Path]:
    """camera -> ``folder/<camera>/<index:06d>.<ext>`` of one set of an exported session, for the
    cameras of ``names`` that have one. Without ``index``: the only set the export holds, else
    InputError listing them (``--set N``)."""
    root = Path(folder)
    names = [n for n in names if (root / n).is_dir()]
    sets: dict[int, dict[str, Path]] = {}
    for n in names:
        for f in (root / n).iterdir():
            if f.is_file() and f.suffix.lower() in _IMAGE_SUFFIXES and re.fullmatch(r"\d{1,9}", f.stem):
                sets.setdefault(int(f.stem), {}).setdefault(n, f)
    if not sets:
        raise InputError(f"{root}: no exported set images (<camera>/<set>.png) for {', '.join(names) or 'its cameras'}")
    if index is None:
        if len(sets) == 1:
            return next(iter(sets.values()))
        raise InputError(f"{root}: an exported session of {len(sets)} sets ({_ranges(list(sets))}); choose one with "
                         "--set N")
    if index not in sets:
        raise InputError(f"--set {index}: {root} has no set {index} (it holds {_ranges(list(sets))})")
    return sets[index]
