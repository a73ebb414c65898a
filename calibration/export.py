"""Export a calibrated catadioptric camera (any family: :class:`~panocal.models.HyperbolicCamera`,
:class:`~panocal.models.ParaboloidCamera`, :class:`~panocal.models.UnifiedCamera`) to OpenCV
(cv2.omnidir), COLMAP, OCamCalib and Kalibr.

Every family converts to Mei's unified model through its ``opencv_params()``, the common path of
every export here.

Both targets use Mei's unified model (docs/maths.md §2) in the *OpenCV frame*: a point goes in as
``p_cv = S_cv_mirror @ p_mirror`` with ``S_cv_mirror = diag(1, 1, -1)``, a reflection (the OpenCV
z axis points from the mirror focus towards the lens). Neither file can say so in its own terms, so
the OpenCV file carries the matrix and a note, and this docstring is the COLMAP file's note.

* :func:`export_opencv` writes a ``cv2.FileStorage`` YAML with ``K`` (3, 3), ``xi`` (1, 1), ``D`` (1, 4)
  (omnidir's k1, k2, p1, p2), ``image_width``, ``image_height``, ``S_cv_mirror`` (3, 3) and a ``frame``
  note; :func:`read_opencv` reads it back. Lens distortion is exported exactly (rescaled, see
  each model's ``opencv_params()``).
* :func:`export_colmap` writes a COLMAP text model (``cameras.txt`` plus the empty ``images.txt``,
  ``points3D.txt``, ``rigs.txt``, ``frames.txt``) holding one EUCM camera; :func:`read_colmap`
  reads the camera back. COLMAP puts pixel (0, 0) at the top-left *corner* of the image, so its
  principal point is panocal's plus 0.5 px (docs/conventions.md). EUCM has no lens distortion.

Neither format knows the mirror's rim or the lens' hole: the unified model images directions up to
elevation ``arcsin xi``, beyond what the mirror reflects (docs/maths.md §2), so apply the model's visibility
limits (``rim_image_radius``, ``hole_radius``) yourself. A misaligned (non-central) camera has no
equivalent in either and is refused with :class:`~panocal.errors.ParameterError`.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from panocal.errors import CalibrationFileError, ParameterError
from panocal.io.atomic import atomic_write_text
from panocal.models import MODELS, CameraModel, calibratable_families
from panocal.models.hyperbolic import S_cv_mirror

__all__ = ["OPENCV_FRAME_NOTE", "P_ocam_mirror", "export_colmap", "export_kalibr", "export_ocamcalib", "export_opencv",
           "fit_ocamcalib", "read_colmap", "read_opencv"]

#: The ``frame`` note written into every OpenCV file.
OPENCV_FRAME_NOTE = (
    "cv2.omnidir (Mei unified model). Points must be given in the OpenCV frame, p_cv = S_cv_mirror @ p_mirror, "
    "S_cv_mirror = diag(1, 1, -1): a reflection, not a rotation (the mirror image has odd parity); "
    "rays returned by omnidir map back as d_mirror = S_cv_mirror @ d_cv. The mirror frame has its origin at the "
    "mirror focus and +z along the mirror axis away from the lens. Pixel (0, 0) is the centre of the top-left "
    "pixel. The unified model also images directions the mirror does not reflect: use only pixels between "
    "hole_radius_px and rim_radius_px from (cx, cy). See panocal's opencv_params of the model."
)


#: The ``frame`` note of a cv2.fisheye file.
FISHEYE_FRAME_NOTE = (
    "cv2.fisheye (Kannala-Brandt, equidistant). Points must be given in the OpenCV frame, p_cv = S_cv_mirror @ "
    "p_mirror, S_cv_mirror = diag(1, 1, -1): panocal's frame has +z away from the lens and the image centre sees "
    "-z. Pixel (0, 0) is the centre of the top-left pixel. cv2.fisheye computes theta = atan(r) of x/z, so it "
    "agrees with panocal's model only for rays within 90 degrees of the axis (z_cv > 0)."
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


def _check_catadioptric(fn: str, model) -> None:
    """ParameterError unless ``model`` is of a family a calibration fits (every one converts to
    OpenCV's models: ``opencv_params``)."""
    if not (isinstance(model, CameraModel) and type(model).calibratable):
        known = ", ".join(m.name for m in calibratable_families(MODELS))
        raise ParameterError(f"{fn}: model must be a catadioptric camera model or a fisheye lens ({known}), got "
                             f"{type(model).__name__}")


def _term_values(model, term: str) -> list[float]:
    """The model's values of a term's entries (θ entries or extras), in the family's order."""
    values = model.fitted_values()
    return [values.get(n, 0.0) for n in model.fit_terms.get(term, ())]


def _check_model(fn: str, model) -> CameraModel:
    _check_catadioptric(fn, model)
    lost = [t for t in model.fitted_terms() if t in ("tilt", "offset")]
    if lost:
        values = [v for t in ("tilt", "offset") for v in _term_values(model, t)]
        raise ParameterError(f"{fn}: the model has a lens misalignment {tuple(values)} (rx, ry, tx, ty, tz), "
                             "which makes it non-central; the unified model has no equivalent. "
                             "Refit with the misalignment held at zero to export it.")
    return model


# ---------------------------------------------------------------------------------------------
# OpenCV
# ---------------------------------------------------------------------------------------------
def export_opencv(model: CameraModel, path: str | os.PathLike, image_size: tuple[int, int]) -> Path:
    """Write the model's cv2.omnidir parameters as an OpenCV FileStorage YAML file (atomically).

    Parameters
    ----------
    model : a central catadioptric model of any family (distortion allowed).
    path : output file; ``.yaml`` or ``.yml`` (``.xml`` and ``.json`` also work: FileStorage picks
        the format from the name).
    image_size : (width, height) of the mirror images, px.

    Returns
    -------
    The path written.

    Nodes: ``K`` (3, 3) px, ``xi`` (1, 1), ``D`` (1, 4) omnidir's (k1, k2, p1, p2), ``image_width``,
    ``image_height`` (px), ``S_cv_mirror`` (3, 3), ``frame`` (how to use them), and for reference
    ``model`` (the family's name), its own parameters (a mirror dimension as ``mirror_<name>`` in
    the model's length unit, e.g. ``mirror_a``, ``mirror_b``, ``mirror_h``; a camera one under its
    name, e.g. ``f``, ``magnification``, ``gamma``), ``rim_radius_px`` and ``hole_radius_px`` (the
    usable annulus, px; 0 when unknown / none).

    Raises
    ------
    ParameterError
        For a misaligned model, or a bad ``image_size``.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from panocal.models import HyperbolicCamera
    >>> cam = HyperbolicCamera(a=0.015, b=0.0125, f=900.0, cx=639.5, cy=639.5)
    >>> p = export_opencv(cam, pathlib.Path(tempfile.mkdtemp()) / "cam.yaml", (1280, 1280))
    >>> d = read_opencv(p)
    >>> round(float(d["xi"][0, 0]), 4), d["image_size"]
    (0.9082, (1280, 1280))
    """
    import cv2  # heavy: OpenCV, only for its FileStorage format

    model = _check_model("export_opencv", model)
    w, h = _check_size("export_opencv", image_size)
    path = Path(path)
    ocv = model.opencv_params()
    kind = ocv.get("model", "omnidir")
    fs = cv2.FileStorage(path.name, cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    if path.suffix.lower() in (".yaml", ".yml"):
        if kind == "fisheye":
            fs.writeComment(f"panocal: {model.name} camera as cv2.fisheye parameters (K, D).")
            fs.writeComment("Project with cv2.fisheye.projectPoints(S_cv_mirror @ p_mirror, rvec=0, tvec=0, K, D); "
                            "cv2.fisheye takes theta = atan(r), so only rays within 90 degrees of the axis agree.")
        else:
            fs.writeComment(f"panocal: {model.name} catadioptric camera as cv2.omnidir parameters (K, xi, D).")
            fs.writeComment("Project with cv2.omnidir.projectPoints(S_cv_mirror @ p_mirror, rvec=0, tvec=0, K, xi, D).")
    fs.write("model", model.name)
    fs.write("opencv_model", kind)
    fs.write("K", ocv["K"])
    if "xi" in ocv:
        fs.write("xi", ocv["xi"])
    fs.write("D", np.asarray(ocv["D"], dtype=float).reshape(1, -1))
    fs.write("image_width", w)
    fs.write("image_height", h)
    fs.write("S_cv_mirror", ocv["S_cv_mirror"])
    fs.write("frame", OPENCV_FRAME_NOTE if kind != "fisheye" else FISHEYE_FRAME_NOTE)
    for key, value in _reference_values(model).items():
        fs.write(key, value)
    fs.write("rim_radius_px", float(model.rim_image_radius) if model.rim_radius is not None else 0.0)
    fs.write("hole_radius_px", float(model.hole_radius or 0.0))
    text = fs.releaseAndGetString()
    return atomic_write_text(path, text)


def _reference_values(model) -> dict[str, float]:
    """The model's own fitted parameters for an OpenCV file: ``mirror_<name>`` for a mirror dimension,
    the name for a camera one (cx, cy and xi are in K and xi already)."""
    sections = {f.name: f.metadata["section"] for f in model.fields_info()}
    return {(f"mirror_{n}" if sections[n] == "mirror" else n): float(getattr(model, n))
            for n in model.param_names() if n not in ("cx", "cy", "xi")}


#: the reference values :func:`read_opencv` reads back when present
_REFERENCE_KEYS = ("mirror_a", "mirror_b", "mirror_h", "f", "magnification", "gamma", "rim_radius_px",
                   "hole_radius_px")


def read_opencv(path: str | os.PathLike) -> dict[str, Any]:
    """Read a file written by :func:`export_opencv` (or any FileStorage file with K, xi, D).

    Returns
    -------
    dict with ``opencv_model`` (``"omnidir"`` or ``"fisheye"``), ``K`` (3, 3), ``xi`` (1, 1; omnidir's
    only), ``D`` (1, 4) float arrays, ``image_size`` (width, height)
    or None, ``S_cv_mirror`` (3, 3) (diag(1, 1, -1) if the file has none), ``frame`` (str or None),
    and whichever of ``model``, ``mirror_a``, ``mirror_b``, ``mirror_h``, ``f``, ``magnification``,
    ``gamma``, ``rim_radius_px``, ``hole_radius_px`` the file holds.

    Raises
    ------
    CalibrationFileError
        With the file name, if it cannot be read or lacks K or D (or xi, for cv2.omnidir's).
    """
    import cv2  # heavy: OpenCV, only for its FileStorage format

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

        kind_node = fs.getNode("opencv_model")
        kind = kind_node.string() if not kind_node.empty() else None
        if kind is None:  # older files, and other tools': a xi node makes it cv2.omnidir's
            kind = "omnidir" if not fs.getNode("xi").empty() else "fisheye"
        out: dict[str, Any] = {"opencv_model": kind, "K": mat("K", (3, 3)), "D": mat("D", (1, 4))}
        if kind != "fisheye":
            out["xi"] = mat("xi", (1, 1))
        s = fs.getNode("S_cv_mirror")
        out["S_cv_mirror"] = mat("S_cv_mirror", (3, 3)) if not s.empty() else np.diag([1.0, 1.0, -1.0])
        wn, hn = fs.getNode("image_width"), fs.getNode("image_height")
        out["image_size"] = (int(wn.real()), int(hn.real())) if not (wn.empty() or hn.empty()) else None
        fr = fs.getNode("frame")
        out["frame"] = fr.string() if not fr.empty() else None
        mn = fs.getNode("model")
        if not mn.empty():
            out["model"] = mn.string()
        for key in _REFERENCE_KEYS:
            node = fs.getNode(key)
            if not node.empty():
                out[key] = float(node.real())
    finally:
        fs.release()
    return out


# ---------------------------------------------------------------------------------------------
# COLMAP
# ---------------------------------------------------------------------------------------------
def export_colmap(model: CameraModel, out_dir: str | os.PathLike, image_size: tuple[int, int], *,
                  camera_id: int = 1) -> list[Path]:
    """Write the model as a COLMAP text model holding one EUCM camera.

    Parameters
    ----------
    model : an ideal catadioptric model of any family (no distortion, no misalignment).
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
    >>> from panocal.models import HyperbolicCamera
    >>> cam = HyperbolicCamera(a=0.015, b=0.0125, f=900.0, cx=639.5, cy=639.5)
    >>> paths = export_colmap(cam, tempfile.mkdtemp(), (1280, 1280))
    >>> paths[0].name, read_colmap(paths[0].parent).model_name
    ('cameras.txt', 'EUCM')
    """
    import pycolmap  # optional: pycolmap, only for COLMAP

    model = _check_model("export_colmap", model)
    w, h = _check_size("export_colmap", image_size)
    if isinstance(camera_id, bool) or not isinstance(camera_id, (int, np.integer)) or camera_id < 1:
        raise ParameterError(f"export_colmap: camera_id must be an integer >= 1, got {camera_id!r}")
    try:
        cam = model.to_pycolmap(w, h)
    except ParameterError as exc:
        raise ParameterError(f"export_colmap: the model has lens distortion that COLMAP's camera model cannot hold "
                             f"({exc}); export it with export_opencv, or refit with the distortion held at zero") \
            from None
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
    import pycolmap  # optional: pycolmap, only for COLMAP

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


# ---------------------------------------------------------------------------------------------
# OCamCalib (Scaramuzza's toolbox, calib_results.txt)
# ---------------------------------------------------------------------------------------------
#: How panocal's mirror frame maps to OCamCalib's: ``p_ocam = P_ocam_mirror @ p_mirror``. OCamCalib's
#: x runs along image rows and y along columns (its centre is "row column"), z is the polynomial's
#: axis; the image centre sees -z in both frames.
P_ocam_mirror = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _check_radial(fn: str, model, what: str) -> CameraModel:
    """``model`` if it is a catadioptric model with no lens tilt or offset; else ParameterError naming what is lost."""
    _check_catadioptric(fn, model)
    terms = model.fitted_terms()
    if "tilt" in terms:
        rx, ry = _term_values(model, "tilt")
        raise ParameterError(f"{fn}: the model has a lens tilt (rx, ry) = ({rx:g}, {ry:g}) rad, which {what} "
                             "cannot hold (it would be lost); refit without --tilt to export it")
    if "offset" in terms:
        tx, ty, tz = _term_values(model, "offset")
        raise ParameterError(f"{fn}: the model has a lens offset (tx, ty, tz) = ({tx:g}, {ty:g}, {tz:g}) from the "
                             f"mirror focus (non-central), which {what} cannot hold (it would be lost); "
                             "refit without --offset to export it")
    return model


def _radial_range(model: CameraModel, w: int, h: int) -> tuple[float, float]:
    """Image radii (px) from (cx, cy) that see the mirror: from the hole to the rim, within the image."""
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    r_max = float(np.max(np.hypot(corners[:, 0] - model.cx, corners[:, 1] - model.cy)))
    r_rim = float(model.rim_image_radius)
    if math.isfinite(r_rim) and r_rim > 0:
        r_max = min(r_max, r_rim)
    r_min = float(model.hole_radius or 0.0)
    return r_min, r_max


def _elevation_profile(model: CameraModel, r: NDArray) -> NDArray:
    """Elevation (rad) of the ray seen at image radius ``r`` (n,) px: atan(z / |(x, y)|) of the mirror-frame
    direction, along +x from (cx, cy) (the model is rotationally symmetric once tilt and tangential
    distortion are excluded)."""
    q = np.stack([model.cx + r, np.full_like(r, model.cy)], axis=-1)
    d = model.rays(q)[1]
    return np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))


def _fit_poly(x: NDArray, y: NDArray, degree: int, skip_linear: bool = False) -> NDArray:
    """Least-squares polynomial coefficients ``c[0] + c[1] x + ...`` (lowest first), fitted on x scaled to
    [-1, 1] for conditioning; ``skip_linear`` holds c[1] = 0 (OCamCalib's direct polynomial)."""
    s = float(np.max(np.abs(x))) or 1.0
    powers = [k for k in range(degree + 1) if not (skip_linear and k == 1)]
    A = (x[:, None] / s) ** np.array(powers)[None, :]
    sol, *_ = np.linalg.lstsq(A, y, rcond=None)
    c = np.zeros(degree + 1)
    c[powers] = sol / s ** np.array(powers, dtype=float)
    return c


def fit_ocamcalib(model: CameraModel, image_size: tuple[int, int], *, max_error_px: float = 0.1,
                  n_samples: int = 2000) -> dict[str, Any]:
    """Fit OCamCalib's direct polynomial ``ss`` and inverse polynomial ``invpol`` to ``model``.

    The direct polynomial gives the ray ``(x, y, ss(rho))`` of an image point at distance ``rho`` (px)
    from the centre (``ss[1] = 0`` as in the toolbox); the inverse gives ``rho = invpol(theta)`` for a ray
    of elevation ``theta = atan(z / |(x, y)|)`` (rad). Both are least-squares fits over the image radii
    that see the mirror (hole to rim, within the image), of the smallest degree that reaches 0.01 px
    (``ss`` up to degree 10, ``invpol`` up to 20).

    Returns
    -------
    dict: ``ss`` (n,), ``invpol`` (m,) coefficients lowest power first; ``xc``, ``yc`` the centre (row,
    column) px; ``c, d, e`` the affine part (1, 0, 0); ``height``, ``width``; ``error_px``, the largest
    pixel error of either polynomial against the model over the fitted radii (for ``ss``: the model's
    projection of the polynomial's ray against the pixel it came from).

    Raises
    ------
    ParameterError
        For a model with lens tilt, lens offset or tangential distortion (OCamCalib's model is
        rotationally symmetric: they would be lost), a bad ``image_size``, or a fit error above
        ``max_error_px``.
    """
    fn = "export_ocamcalib"
    model = _check_radial(fn, model, "OCamCalib's polynomial model")
    w, h = _check_size(fn, image_size)
    if "tangential" in model.fitted_terms():
        p1, p2 = _term_values(model, "tangential")
        raise ParameterError(f"{fn}: the model has tangential lens distortion (p1, p2) = ({p1:g}, {p2:g}), which "
                             "OCamCalib's rotationally symmetric polynomial cannot hold (it would be lost); "
                             "refit without --tangential to export it")
    if not (math.isfinite(max_error_px) and max_error_px > 0):
        raise ParameterError(f"{fn}: max_error_px must be a positive number, got {max_error_px!r}")
    r0, r1 = _radial_range(model, w, h)
    r = np.linspace(r0 + 1e-6 * max(r1, 1.0), r1, n_samples)
    theta = _elevation_profile(model, r)
    ok = np.isfinite(theta)
    r, theta = r[ok], theta[ok]
    if len(r) < 50:
        raise ParameterError(f"{fn}: the model sees too little of the mirror within the {w}x{h} image to fit")
    z = r * np.tan(theta)  # the ray (rho, 0, z) has elevation theta
    c = np.array([model.cx, model.cy])

    def pixels(dirs_mirror):
        return model.project(dirs_mirror, check=False)

    def direct_error(ss):
        zp = np.polyval(ss[::-1], r)
        d = np.stack([r, np.zeros_like(r), zp], axis=-1)  # the ray along +x in the mirror frame
        q = pixels(d)
        return float(np.nanmax(np.abs(q - (c + np.stack([r, np.zeros_like(r)], axis=-1))))) if np.all(
            np.isfinite(q)) else math.inf

    def inverse_error(inv):
        return float(np.max(np.abs(np.polyval(inv[::-1], theta) - r)))

    best = None
    for deg in range(2, 11):
        ss = _fit_poly(r, z, deg, skip_linear=True)
        err = direct_error(ss)
        if best is None or err < best[1]:
            best = (ss, err)
        if err < 0.01:
            break
    ss, err_ss = best
    best = None
    for deg in range(1, 21):
        inv = _fit_poly(theta, r, deg)
        err = inverse_error(inv)
        if best is None or err < best[1]:
            best = (inv, err)
        if err < 0.01:
            break
    invpol, err_inv = best
    error = max(err_ss, err_inv)
    if not error <= max_error_px:
        raise ParameterError(f"{fn}: OCamCalib's polynomials fit this model to {error:.3g} px at worst, above the "
                             f"{max_error_px:g} px allowed; the export would not image like the calibration")
    return {"ss": ss, "invpol": invpol, "xc": float(model.cy), "yc": float(model.cx), "c": 1.0, "d": 0.0,
            "e": 0.0, "height": h, "width": w, "error_px": error, "error_ss_px": err_ss, "error_invpol_px": err_inv}


def export_ocamcalib(model: CameraModel, path: str | os.PathLike, image_size: tuple[int, int], *,
                     max_error_px: float = 0.1) -> tuple[Path, float]:
    """Write the model as OCamCalib's ``calib_results.txt`` (atomically), polynomials fitted by
    :func:`fit_ocamcalib`.

    The file holds, in the toolbox's order and wording (read by its ``get_ocam_model``): the direct
    polynomial (``ocam_model.ss``: length then coefficients, lowest power first), the inverse
    polynomial (``ocam_model.invpol``), the centre "row column" (``xc yc``, pixel (0, 0) the centre of
    the top-left pixel, C convention), the affine parameters ``c d e`` (1 0 0) and the image size
    "height width". Rays are in OCamCalib's frame, ``p_ocam = P_ocam_mirror @ p_mirror`` (x along rows,
    y along columns, z the mirror axis); its ``world2cam`` returns (row, column).

    Returns
    -------
    (path written, the fit's largest error in px).

    Raises
    ------
    ParameterError
        As :func:`fit_ocamcalib` (nothing is written then).
    """
    fit = fit_ocamcalib(model, image_size, max_error_px=max_error_px)

    def row(coeffs):
        return f"{len(coeffs)} " + " ".join(f"{v:.17e}" for v in coeffs)

    text = (
        "#polynomial coefficients for the DIRECT mapping function (ocam_model.ss in MATLAB). "
        "These are used by cam2world\n\n"
        f"{row(fit['ss'])}\n\n"
        "#polynomial coefficients for the inverse mapping function (ocam_model.invpol in MATLAB). "
        "These are used by world2cam\n\n"
        f"{row(fit['invpol'])}\n\n"
        "#center: \"row\" and \"column\", starting from 0 (C convention)\n\n"
        f"{fit['xc']:.17g} {fit['yc']:.17g}\n\n"
        "#affine parameters \"c\", \"d\", \"e\"\n\n"
        f"{fit['c']:.17g} {fit['d']:.17g} {fit['e']:.17g}\n\n"
        "#image size: \"height\" and \"width\"\n\n"
        f"{fit['height']} {fit['width']}\n\n"
        f"#panocal: fitted to a {model.name} catadioptric calibration, largest error {fit['error_px']:.3g} px; "
        "rays p_ocam = (y, x, z) of panocal's mirror frame\n"
    )
    return atomic_write_text(Path(path), text), fit["error_px"]


# ---------------------------------------------------------------------------------------------
# Kalibr (camchain YAML, omni camera model, radtan distortion)
# ---------------------------------------------------------------------------------------------
def _yaml_float(v: float) -> str:
    """A float YAML 1.1 readers (Kalibr's PyYAML) read back as one: an exponent needs a dot in its
    mantissa there, so ``2e-05`` would come back a string; ``2.0e-05`` is a float."""
    text = repr(float(v))
    mantissa, e, exponent = text.partition("e")
    if e and "." not in mantissa:
        text = f"{mantissa}.0e{exponent}"
    return text


def _yaml_list(values) -> str:
    return "[" + ", ".join(_yaml_float(v) for v in values) + "]"


def export_kalibr(models, path: str | os.PathLike, image_sizes, *, poses=None, rostopics=None) -> Path:
    """Write a Kalibr camchain YAML (atomically): each catadioptric camera as ``camera_model: omni``
    with ``distortion_model: radtan``, each fisheye lens as ``camera_model: pinhole`` with
    ``distortion_model: equidistant`` (the model's ``kalibr_intrinsics``).

    Parameters
    ----------
    models : a catadioptric model of any family, or a list of them (a rig; cam0, cam1, ...).
    path : output ``.yaml`` file.
    image_sizes : (width, height) px, or a list of them, one per camera.
    poses : for a rig, a list of (4, 4) ``T_mirror_i_from_rig`` (rig points to camera i's mirror frame);
        each camera after the first gets ``T_cn_cnm1``, the transform from camera n-1's frame to camera
        n's, in Kalibr's (OpenCV) camera frames ``p_cv = S_cv_mirror @ p_mirror`` (same unit as the poses).
    rostopics : one ROS topic per camera (default ``/camN/image_raw``).

    The unified model is exact: ``intrinsics: [xi, fu, fv, pu, pv]`` = (xi, gamma, gamma, cx, cy) and
    ``distortion_coeffs: [k1, k2, r1, r2]`` are omnidir's (see
    each family's ``opencv_params()``); Kalibr's pixel (0, 0) is the centre of the
    top-left pixel, like panocal's. ``cam_overlaps`` lists every other camera (the mirrors see all
    round). Points go in as ``S_cv_mirror @ p_mirror``.

    Raises
    ------
    ParameterError
        For a model with lens tilt or offset (the omni model cannot hold them), bad sizes or poses.
    """
    fn = "export_kalibr"
    single = isinstance(models, CameraModel)
    models = [models] if single else list(models)
    sizes = [image_sizes] if single else list(image_sizes)
    if not models or len(sizes) != len(models):
        raise ParameterError(f"{fn}: give one image size per camera ({len(models)} cameras, {len(sizes)} sizes)")
    if poses is not None and len(poses) != len(models):
        raise ParameterError(f"{fn}: give one pose per camera ({len(models)} cameras, {len(poses)} poses)")
    if rostopics is not None and len(rostopics) != len(models):
        raise ParameterError(f"{fn}: give one rostopic per camera ({len(models)} cameras, {len(rostopics)} topics)")
    if len(models) > 1 and poses is None:
        raise ParameterError(f"{fn}: a rig of {len(models)} cameras needs their poses for T_cn_cnm1")
    T_cv = []
    if poses is not None:
        S4 = np.eye(4)
        S4[:3, :3] = S_cv_mirror
        for i, T in enumerate(poses):
            T = np.asarray(T, dtype=float)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]) or \
                    not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9) or np.linalg.det(T[:3, :3]) < 0:
                raise ParameterError(f"{fn}: pose {i} must be a finite 4x4 rigid transform [R t; 0 0 0 1]")
            T_cv.append(S4 @ T)  # rig -> camera i's OpenCV frame
    lines = [("# panocal: Kalibr camchain (catadioptric cameras as omni + radtan, fisheye lenses as pinhole + "
              "equidistant); points go in as S_cv_mirror @ p_mirror, S_cv_mirror = diag(1, 1, -1)")]
    for i, (model, size) in enumerate(zip(models, sizes)):
        model = _check_radial(fn, model, "Kalibr's camera models")
        w, h = _check_size(fn, size)
        kal = model.kalibr_intrinsics()
        topic = f"/cam{i}/image_raw" if rostopics is None else str(rostopics[i])
        if not topic or any(ch in topic for ch in "\n\r\"'#:[]{},") or topic != topic.strip():
            raise ParameterError(f"{fn}: rostopic {topic!r} must be a plain ROS topic name")
        lines.append(f"cam{i}:")
        if i > 0:
            T = T_cv[i] @ np.linalg.inv(T_cv[i - 1])
            lines.append("  T_cn_cnm1:")
            lines.extend(f"  - {_yaml_list(r)}" for r in T)
        others = [j for j in range(len(models)) if j != i]
        lines.append(f"  cam_overlaps: [{', '.join(str(j) for j in others)}]")
        lines.append(f"  camera_model: {kal['camera_model']}")
        lines.append(f"  distortion_coeffs: {_yaml_list(kal['distortion_coeffs'])}")
        lines.append(f"  distortion_model: {kal['distortion_model']}")
        lines.append(f"  intrinsics: {_yaml_list(kal['intrinsics'])}")
        lines.append(f"  resolution: [{w}, {h}]")
        lines.append(f"  rostopic: {topic}")
    return atomic_write_text(Path(path), "\n".join(lines) + "\n")
