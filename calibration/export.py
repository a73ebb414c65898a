"""Export a calibrated :class:`~panocal.models.HyperbolicCamera` to OpenCV (cv2.omnidir) and COLMAP.

Both targets use Mei's unified model (SPEC §2) in the *OpenCV frame*: a point goes in as
``p_cv = S_cv_mirror @ p_mirror`` with ``S_cv_mirror = diag(1, 1, -1)``, a reflection (the OpenCV
z axis points from the mirror focus towards the lens). Neither file can say so in its own terms, so
the OpenCV file carries the matrix and a note, and this docstring is the COLMAP file's note.

* :func:`export_opencv` writes a ``cv2.FileStorage`` YAML with ``K`` (3, 3), ``xi`` (1, 1), ``D`` (1, 4)
  (omnidir's k1, k2, p1, p2), ``image_width``, ``image_height``, ``S_cv_mirror`` (3, 3) and a ``frame``
  note; :func:`read_opencv` reads it back. Lens distortion is exported exactly (rescaled, see
  :meth:`~panocal.models.HyperbolicCamera.opencv_params`).
* :func:`export_colmap` writes a COLMAP text model (``cameras.txt`` plus the empty ``images.txt``,
  ``points3D.txt``, ``rigs.txt``, ``frames.txt``) holding one EUCM camera; :func:`read_colmap`
  reads the camera back. COLMAP puts pixel (0, 0) at the top-left *corner* of the image, so its
  principal point is panocal's plus 0.5 px (docs/conventions.md). EUCM has no lens distortion.

Neither format knows the mirror's rim or the lens' hole: the unified model images directions up to
elevation ``arcsin xi``, beyond what the mirror reflects (SPEC §2), so apply the model's visibility
limits (``rim_image_radius``, ``hole_radius``) yourself. A misaligned (non-central) camera has no
equivalent in either and is refused with :class:`~panocal.errors.ParameterError`.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from panocal.errors import CalibrationFileError, ParameterError
from panocal.io.atomic import atomic_write_text
from panocal.models import HyperbolicCamera

__all__ = ["OPENCV_FRAME_NOTE", "export_colmap", "export_opencv", "read_colmap", "read_opencv"]

#: The ``frame`` note written into every OpenCV file.
OPENCV_FRAME_NOTE = (
    "cv2.omnidir (Mei unified model). Points must be given in the OpenCV frame, p_cv = S_cv_mirror @ p_mirror, "
    "S_cv_mirror = diag(1, 1, -1): a reflection, not a rotation (the mirror image has odd parity); "
    "rays returned by omnidir map back as d_mirror = S_cv_mirror @ d_cv. The mirror frame has its origin at the "
    "mirror focus and +z along the mirror axis away from the lens. Pixel (0, 0) is the centre of the top-left "
    "pixel. The unified model also images directions the mirror does not reflect: use only pixels between "
    "hole_radius_px and rim_radius_px from (cx, cy). See panocal HyperbolicCamera.opencv_params."
)


def _check_size(fn: str, image_size) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in image_size)
        ok = (w, h) == tuple(image_size) and w > 0 and h > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ParameterError(f"{fn}: image_size must be (width, height) in px, two positive integers, "
                             f"got {image_size!r}")
    return w, h


def _check_model(fn: str, model) -> HyperbolicCamera:
    if not isinstance(model, HyperbolicCamera):
        raise ParameterError(f"{fn}: model must be a HyperbolicCamera, got {type(model).__name__}")
    if any(model.misalignment):
        raise ParameterError(f"{fn}: the model has a lens misalignment {model.misalignment} (rx, ry, tx, ty, tz), "
                             "which makes it non-central; the unified model has no equivalent. "
                             "Refit with the misalignment held at zero to export it.")
    return model


# ---------------------------------------------------------------------------------------------
# OpenCV
# ---------------------------------------------------------------------------------------------
def export_opencv(model: HyperbolicCamera, path: str | os.PathLike, image_size: tuple[int, int]) -> Path:
    """Write the model's cv2.omnidir parameters as an OpenCV FileStorage YAML file (atomically).

    Parameters
    ----------
    model : a central :class:`~panocal.models.HyperbolicCamera` (distortion allowed).
    path : output file; ``.yaml`` or ``.yml`` (``.xml`` and ``.json`` also work: FileStorage picks
        the format from the name).
    image_size : (width, height) of the mirror images, px.

    Returns
    -------
    The path written.

    Nodes: ``K`` (3, 3) px, ``xi`` (1, 1), ``D`` (1, 4) omnidir's (k1, k2, p1, p2), ``image_width``,
    ``image_height`` (px), ``S_cv_mirror`` (3, 3), ``frame`` (how to use them), and for reference
    ``model`` (``"hyperbolic"``), ``mirror_a``, ``mirror_b`` (the model's length unit), ``f`` (px),
    ``rim_radius_px`` and ``hole_radius_px`` (the usable annulus, px; 0 when unknown / none).

    Raises
    ------
    ParameterError
        For a misaligned model, or a bad ``image_size``.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> cam = HyperbolicCamera(a=0.015, b=0.0125, f=900.0, cx=639.5, cy=639.5)
    >>> p = export_opencv(cam, pathlib.Path(tempfile.mkdtemp()) / "cam.yaml", (1280, 1280))
    >>> d = read_opencv(p)
    >>> round(float(d["xi"][0, 0]), 4), d["image_size"]
    (0.9082, (1280, 1280))
    """
    import cv2

    model = _check_model("export_opencv", model)
    w, h = _check_size("export_opencv", image_size)
    path = Path(path)
    ocv = model.opencv_params()
    fs = cv2.FileStorage(path.name, cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    if path.suffix.lower() in (".yaml", ".yml"):
        fs.writeComment("panocal: hyperbolic catadioptric camera as cv2.omnidir parameters (K, xi, D).")
        fs.writeComment("Project with cv2.omnidir.projectPoints(S_cv_mirror @ p_mirror, rvec=0, tvec=0, K, xi, D).")
    fs.write("model", "hyperbolic")
    fs.write("K", ocv["K"])
    fs.write("xi", ocv["xi"])
    fs.write("D", ocv["D"])
    fs.write("image_width", w)
    fs.write("image_height", h)
    fs.write("S_cv_mirror", ocv["S_cv_mirror"])
    fs.write("frame", OPENCV_FRAME_NOTE)
    fs.write("mirror_a", float(model.a))
    fs.write("mirror_b", float(model.b))
    fs.write("f", float(model.f))
    fs.write("rim_radius_px", float(model.rim_image_radius) if model.rim_radius is not None else 0.0)
    fs.write("hole_radius_px", float(model.hole_radius or 0.0))
    text = fs.releaseAndGetString()
    return atomic_write_text(path, text)


def read_opencv(path: str | os.PathLike) -> dict[str, Any]:
    """Read a file written by :func:`export_opencv` (or any FileStorage file with K, xi, D).

    Returns
    -------
    dict with ``K`` (3, 3), ``xi`` (1, 1), ``D`` (1, 4) float arrays, ``image_size`` (width, height)
    or None, ``S_cv_mirror`` (3, 3) (diag(1, 1, -1) if the file has none), ``frame`` (str or None),
    and whichever of ``model``, ``mirror_a``, ``mirror_b``, ``f``, ``rim_radius_px``,
    ``hole_radius_px`` the file holds.

    Raises
    ------
    CalibrationFileError
        With the file name, if it cannot be read or lacks K, xi or D.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise CalibrationFileError(f"{path}: no such file")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # a parse error surfaces as SystemError in cv2 5.1
        lines = str(exc.__cause__ or exc).strip().splitlines()
        detail = next((ln.split("error: ", 1)[-1] for ln in lines if "error: " in ln), lines[-1] if lines else "")
        raise CalibrationFileError(f"{path}: not an OpenCV FileStorage file ({detail})") from None
    try:
        if not fs.isOpened():
            raise CalibrationFileError(f"{path}: cannot open as an OpenCV FileStorage file")

        def mat(name, shape):
            node = fs.getNode(name)
            if node.empty() or node.isNone():
                raise CalibrationFileError(f"{path}: missing node {name!r} (expected a {shape[0]}x{shape[1]} matrix)")
            m = node.mat() if node.isMap() else np.array([[node.real()]])
            if m is None:
                raise CalibrationFileError(f"{path}: node {name!r} is not a matrix")
            m = np.asarray(m, dtype=np.float64).reshape(-1)
            if m.size != shape[0] * shape[1]:
                raise CalibrationFileError(f"{path}: node {name!r} must have {shape[0] * shape[1]} values, "
                                           f"got {m.size}")
            return m.reshape(shape)

        out: dict[str, Any] = {"K": mat("K", (3, 3)), "xi": mat("xi", (1, 1)), "D": mat("D", (1, 4))}
        s = fs.getNode("S_cv_mirror")
        out["S_cv_mirror"] = mat("S_cv_mirror", (3, 3)) if not s.empty() else np.diag([1.0, 1.0, -1.0])
        wn, hn = fs.getNode("image_width"), fs.getNode("image_height")
        out["image_size"] = (int(wn.real()), int(hn.real())) if not (wn.empty() or hn.empty()) else None
        fr = fs.getNode("frame")
        out["frame"] = fr.string() if not fr.empty() else None
        mn = fs.getNode("model")
        if not mn.empty():
            out["model"] = mn.string()
        for key in ("mirror_a", "mirror_b", "f", "rim_radius_px", "hole_radius_px"):
            node = fs.getNode(key)
            if not node.empty():
                out[key] = float(node.real())
    finally:
        fs.release()
    return out


# ---------------------------------------------------------------------------------------------
# COLMAP
# ---------------------------------------------------------------------------------------------
def export_colmap(model: HyperbolicCamera, out_dir: str | os.PathLike, image_size: tuple[int, int], *,
                  camera_id: int = 1) -> list[Path]:
    """Write the model as a COLMAP text model holding one EUCM camera.

    Parameters
    ----------
    model : an ideal :class:`~panocal.models.HyperbolicCamera` (no distortion, no misalignment).
    out_dir : folder for the text model (created if needed); existing files of the same names are
        replaced, each atomically.
    image_size : (width, height) of the mirror images, px.
    camera_id : COLMAP camera id.

    Returns
    -------
    list of Path: ``cameras.txt`` first, then the other (empty) files COLMAP writes with it.

    EUCM parameters are ``fx, fy, cx, cy, alpha, beta`` with beta = 1, alpha = xi / (1 + xi),
    fx = fy = gamma / (1 + xi) and the principal point shifted by +0.5 px to COLMAP's pixel
    convention (:meth:`~panocal.models.HyperbolicCamera.to_pycolmap`). Points go in as
    ``S_cv_mirror @ p_mirror``; points above the mirror horizon then have z < 0, so call
    ``Camera.img_from_cam(..., check_cheirality=False)`` for them.

    Raises
    ------
    ParameterError
        For a model with lens distortion or misalignment (EUCM has neither; use
        :func:`export_opencv` for a distorted model), or a bad ``image_size``.

    Examples
    --------
    >>> import tempfile
    >>> cam = HyperbolicCamera(a=0.015, b=0.0125, f=900.0, cx=639.5, cy=639.5)
    >>> paths = export_colmap(cam, tempfile.mkdtemp(), (1280, 1280))
    >>> paths[0].name, read_colmap(paths[0].parent).model_name
    ('cameras.txt', 'EUCM')
    """
    import pycolmap

    model = _check_model("export_colmap", model)
    if not model.is_ideal:
        raise ParameterError(f"export_colmap: the model has lens distortion {model.distortion} (k1, k2, p1, p2), "
                             "which COLMAP's EUCM camera cannot hold; export it with export_opencv, "
                             "or refit with the distortion held at zero")
    w, h = _check_size("export_colmap", image_size)
    if isinstance(camera_id, bool) or not isinstance(camera_id, (int, np.integer)) or camera_id < 1:
        raise ParameterError(f"export_colmap: camera_id must be an integer >= 1, got {camera_id!r}")
    cam = model.to_pycolmap(w, h)
    cam.camera_id = int(camera_id)
    rec = pycolmap.Reconstruction()
    rec.add_camera(cam)

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".colmap.", suffix=".part", dir=out_dir))
    try:
        rec.write_text(str(tmp))
        names = sorted(p.name for p in tmp.iterdir())
        names.sort(key=lambda n: n != "cameras.txt")
        written = []
        for name in names:
            os.replace(tmp / name, out_dir / name)
            written.append(out_dir / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return written


def read_colmap(path: str | os.PathLike, camera_id: int | None = None):
    """The ``pycolmap.Camera`` in a COLMAP model folder (text or binary).

    Parameters
    ----------
    path : the folder (or its ``cameras.txt`` / ``cameras.bin``).
    camera_id : which camera; None for the only one.

    Convert it back with :meth:`~panocal.models.HyperbolicCamera.from_pycolmap` (one metric mirror
    dimension fixes the scale; the default is b = 1).

    Raises
    ------
    CalibrationFileError
        With the folder name, if it holds no COLMAP model, no such camera, or several cameras and
        no ``camera_id``.
    """
    import pycolmap

    path = Path(path)
    folder = path.parent if path.is_file() else path
    if not ((folder / "cameras.txt").is_file() or (folder / "cameras.bin").is_file()):
        raise CalibrationFileError(f"{folder}: no COLMAP model (cameras.txt or cameras.bin) found")
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as exc:  # pycolmap raises plain RuntimeError / ValueError
        raise CalibrationFileError(f"{folder}: cannot read the COLMAP model ({exc})") from None
    cams = rec.cameras
    if camera_id is None:
        if len(cams) != 1:
            raise CalibrationFileError(f"{folder}: holds {len(cams)} cameras (ids {sorted(cams.keys())}); "
                                       "give camera_id")
        camera_id = next(iter(cams.keys()))
    if camera_id not in cams:
        raise CalibrationFileError(f"{folder}: no camera with id {camera_id} (ids {sorted(cams.keys())})")
    return cams[camera_id]
