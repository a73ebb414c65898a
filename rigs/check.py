"""The rig check: are the camera axes parallel and the centres where the layout says?

The paper's multi-view geometry (docs/maths.md §4-§6) holds only for a rotation-free rig. The check takes
every camera's measured pose (from a rig calibration) and the layout:

1. The measured poses are put into the layout's frame by the rigid motion that best fits the
   centres to the layout's centres (:func:`align_to_layout`; a closed-form weighted Kabsch, the
   axes only settling what the centres leave open). A camera that does not fit the others is left
   out of the alignment, so that one bumped camera does not pull the frame for the rest.
2. Per camera: the axis tilt from the rig axis (degrees) and the centre's offset from its place
   (millimetres), against the layout's tolerances.
3. Every camera within its tilt tolerance gets its derotation ``R_rig_cam``: the unwarp applies it
   (:class:`panocal.panorama.PanoramaSpec` ``R_rig_cam``) so that its panorama is parallel-axis
   again. A tilt above the tolerance but within ``max_derotation_deg`` is flagged; it passes only
   with ``accept_derotation``. Beyond ``max_derotation_deg``, the rig is refused.

Statuses: ``ok``, ``tilted`` (derotatable, above tolerance), ``refused`` (beyond the derotation
bound), ``displaced`` (centre offset above tolerance), ``missing`` (no calibration).
Reconstruction calls :meth:`RigCheck.require`, which raises :class:`~panocal.errors.RigCheckError`
on failure unless forced.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from panocal.errors import RigCheckError, RigLayoutError
from panocal.geometry.poses import T_from_R_t, kabsch_rotation
from panocal.io import load_calibration
from panocal.io.limits import MAX_LENGTH_M
from panocal.rigs.layout import RigLayout, Tolerances, load_layout

__all__ = ["CameraCheck", "RigCheck", "align_to_layout", "axis_tilt_deg", "check_rig", "check_rig_files", "checked_rig",
           "fit_layout_frame", "STATUSES"]

STATUSES = ("ok", "tilted", "refused", "displaced", "missing")
#: Weight of the camera axes against the centres in :func:`align_to_layout` (per tolerance).
AXIS_WEIGHT = 1e-4


@dataclass(frozen=True, eq=False)
class CameraCheck:
    """The check of one camera.

    Attributes
    ----------
    name : the camera.
    status : one of :data:`STATUSES`.
    tilt_deg : angle between its axis and the rig axis, degrees (NaN if missing).
    offset_mm : (3,) its centre minus its layout place, rig frame, mm.
    tilt_tol_deg, offset_tol_mm : its tolerances.
    R_rig_cam : (3, 3) the derotation the unwarp applies (mirror frame -> rig frame), or None.
    T_rig_cam : (4, 4) its pose in the layout's frame, m, or None.
    sigma_tilt_deg, sigma_offset_mm : the calibration's 1-sigma on them, if known.
    note : why it failed, for the user.
    """

    name: str
    status: str
    tilt_deg: float
    offset_mm: NDArray
    tilt_tol_deg: float
    offset_tol_mm: float
    R_rig_cam: NDArray | None = None
    T_rig_cam: NDArray | None = None
    sigma_tilt_deg: float = float("nan")
    sigma_offset_mm: float = float("nan")
    note: str = ""

    @property
    def offset_norm_mm(self) -> float:
        return float(np.linalg.norm(self.offset_mm))

    @property
    def passed(self) -> bool:
        return self.status == "ok"


@dataclass(eq=False)
class RigCheck:
    """The result of :func:`check_rig`.

    Attributes
    ----------
    layout : the layout checked against.
    cameras : one :class:`CameraCheck` per layout camera, in layout order.
    T_layout_calib : (4, 4) the alignment from the calibration's frame to the layout's.
    accept_derotation : whether tilts within the derotation bound were accepted.
    """

    layout: RigLayout
    cameras: list[CameraCheck]
    T_layout_calib: NDArray
    accept_derotation: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(c.status == "ok" or (self.accept_derotation and c.status == "tilted") for c in self.cameras)

    def __bool__(self) -> bool:
        return self.ok

    def camera(self, name: str) -> CameraCheck:
        for c in self.cameras:
            if c.name == name:
                return c
        raise RigLayoutError(f"{self.layout.source}: no camera {name!r} in the layout")

    def derotations(self) -> dict[str, NDArray]:
        """Camera name -> (3, 3) ``R_rig_cam`` for every camera the unwarp may derotate."""
        return {c.name: c.R_rig_cam for c in self.cameras if c.R_rig_cam is not None}

    def poses(self, calibrations: Mapping[str, object]) -> dict[str, NDArray]:
        """Camera name -> (4, 4) pose to reconstruct with, for the cameras of ``calibrations``: the
        check's, in the layout's frame, where it placed the camera, else the calibration's
        ``T_rig_cam``."""
        out = {}
        for name, cal in calibrations.items():
            c = self.camera(name)
            out[name] = c.T_rig_cam if c.T_rig_cam is not None else np.asarray(cal.T_rig_cam)
        return out

    def failures(self) -> list[CameraCheck]:
        return [c for c in self.cameras if not (c.status == "ok" or (self.accept_derotation and c.status == "tilted"))]

    def summary(self) -> str:
        """One line: passed, or which cameras failed and why."""
        bad = self.failures()
        if not bad:
            n_tilted = sum(c.status == "tilted" for c in self.cameras)
            extra = f" ({n_tilted} tilted camera(s) accepted for derotation)" if n_tilted else ""
            return f"rig check passed: {len(self.cameras)} cameras within the tolerances of {self.layout.name}{extra}"
        return (f"rig check FAILED for {self.layout.name}: " + self.counts()
                + "; ".join(f"{c.name} {c.status}: {c.note}" for c in bad if c.status != "missing"))

    def counts(self) -> str:
        """``"the layout box has 8 cameras, 4 calibrations were given (none for e, f, g, h); "`` when
        some camera has none, else ``""``."""
        missing = [c.name for c in self.cameras if c.status == "missing"]
        if not missing:
            return ""
        given = len(self.cameras) - len(missing)
        return (f"the layout {self.layout.name} has {len(self.cameras)} cameras, {given} calibration"
                f"{'' if given == 1 else 's'} {'was' if given == 1 else 'were'} given (none for {', '.join(missing)})"
                + ("; " if len(missing) < len(self.failures()) else ""))

    def rows(self) -> list[dict]:
        """The table's rows (JSON-friendly)."""
        out = []
        for c in self.cameras:
            out.append({"camera": c.name, "status": c.status, "tilt_deg": _f(c.tilt_deg),
                        "tilt_tol_deg": c.tilt_tol_deg, "offset_mm": _f(c.offset_norm_mm),
                        "offset_xyz_mm": [_f(v) for v in np.asarray(c.offset_mm, float)],
                        "offset_tol_mm": c.offset_tol_mm, "sigma_tilt_deg": _f(c.sigma_tilt_deg),
                        "sigma_offset_mm": _f(c.sigma_offset_mm), "note": c.note,
                        "R_rig_cam": None if c.R_rig_cam is None else np.asarray(c.R_rig_cam).tolist()})
        return out

    def to_json_dict(self) -> dict:
        return {"format": "panocal.rig-check", "version": 1, "layout": self.layout.name, "ok": self.ok,
                "summary": self.summary(), "accept_derotation": self.accept_derotation,
                "T_layout_calib": self.T_layout_calib.tolist(), "cameras": self.rows(), "notes": self.notes}

    def table(self) -> str:
        """A plain-text table."""
        head = f"{'camera':10s} {'status':9s} {'tilt deg':>9s} {'tol':>5s} {'offset mm':>10s} {'tol':>6s}  note"
        lines = [head, "-" * len(head)]
        for c in self.cameras:
            lines.append(f"{c.name:10s} {c.status:9s} {_fmt(c.tilt_deg, 3):>9s} {c.tilt_tol_deg:5.2f} "
                         f"{_fmt(c.offset_norm_mm, 2):>10s} {c.offset_tol_mm:6.1f}  {c.note}")
        return "\n".join(lines)

    def require(self, force: bool = False) -> "RigCheck":
        """Raise :class:`RigCheckError` unless the check passed (or ``force``)."""
        if not self.ok and not force:
            statuses = {c.status for c in self.failures()}
            advice = []
            if "missing" in statuses:
                advice.append("pass the rig calibration file of every camera of the layout with --calib "
                              "(panocal rig calibrate writes them)")
            if statuses - {"missing"}:
                advice.append("re-level or re-mount the camera and re-run the rig calibration")
            raise RigCheckError(self.summary() + " (" + "; ".join(advice) + "; --force reconstructs anyway, with "
                                "the paper's parallel-axis geometry broken)")
        return self


def _f(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _fmt(v, nd):
    return "-" if not math.isfinite(float(v)) else f"{float(v):.{nd}f}"


# ---------------------------------------------------------------------------------------------
def _weighted_alignment(C_cal: NDArray, z_cal: NDArray, C_lay: NDArray, w_pos: NDArray, w_ax: NDArray) -> NDArray:
    """(4, 4) T minimising sum w_pos |R c + t - L|^2 + sum w_ax |R z - e_z|^2 (closed form)."""
    wp = w_pos / w_pos.sum()
    c_bar = wp @ C_cal
    l_bar = wp @ C_lay
    H = ((C_cal - c_bar) * w_pos[:, None]).T @ (C_lay - l_bar)
    H += (z_cal * w_ax[:, None]).T @ np.tile([0.0, 0.0, 1.0], (len(z_cal), 1))
    R = kabsch_rotation(H)
    return T_from_R_t(R, l_bar - R @ c_bar)


def align_to_layout(layout: RigLayout, T_rig_cam: Mapping[str, NDArray], *, exclude: Sequence[str] = ()) -> NDArray:
    """(4, 4) ``T_layout_calib``: the rigid motion that puts measured poses into the layout's frame.

    The centres define the frame: the layout's geometry (its baselines, which the epipolar
    geometry and the vertical pairs' shared azimuths rest on) is that of the centres, and the
    cameras' axes are derotated into the frame afterwards. Minimises, over the cameras given (less
    ``exclude``), each centre's squared distance to its layout place over its offset tolerance,
    plus each axis' squared angle to +z over its tilt tolerance times :data:`AXIS_WEIGHT` (small:
    the axes only settle what the centres leave open, e.g. the tilt of a rig whose centres are
    collinear).

    Parameters
    ----------
    layout : the layout.
    T_rig_cam : camera name -> (4, 4) measured pose in the calibration's frame, m.
    exclude : cameras to leave out (e.g. those that failed a first check).
    """
    names = [n for n in layout.names if n in T_rig_cam and n not in exclude and np.isfinite(T_rig_cam[n]).all()]
    if not names:
        raise RigCheckError("rig check: no calibrated camera of the layout to align")
    T = np.array([T_rig_cam[n] for n in names])
    cams = [layout.camera(n) for n in names]
    w_pos = np.array([1.0 / (1e-3 * c.offset_mm) ** 2 for c in cams])
    w_ax = np.array([AXIS_WEIGHT / math.radians(c.tilt_deg) ** 2 for c in cams])
    C_lay = np.array([c.position for c in cams])
    return _weighted_alignment(T[:, :3, 3], T[:, :3, 2], C_lay, w_pos, w_ax)


def _evaluate(layout, T_rig_cam, T_align, sigmas, accept_derotation) -> list[CameraCheck]:
    tol = layout.tolerances
    out = []
    for spec in layout.cameras:
        T = T_rig_cam.get(spec.name)
        if T is None or not np.isfinite(T).all():
            out.append(CameraCheck(spec.name, "missing", float("nan"), np.full(3, np.nan), spec.tilt_deg,
                                   spec.offset_mm, note=f"no calibration was given for {spec.name}"))
            continue
        Tl = T_align @ T
        tilt = axis_tilt_deg(Tl)
        off = 1e3 * (Tl[:3, 3] - spec.position)
        s_rot, s_pos = sigmas.get(spec.name, (float("nan"), float("nan")))
        notes = []
        status = "ok"
        if np.linalg.norm(off) > spec.offset_mm:
            status = "displaced"
            notes.append(f"centre {np.linalg.norm(off):.1f} mm from its place (tolerance {spec.offset_mm:g} mm)")
        if tilt > tol.max_derotation_deg:
            status = "refused"
            notes.append(f"axis tilted {tilt:.2f} degrees, beyond the {tol.max_derotation_deg:g} degrees the unwarp may "
                         "derotate")
        elif tilt > spec.tilt_deg:
            if status == "ok":
                status = "tilted"
            notes.append(f"axis tilted {tilt:.2f} degrees (tolerance {spec.tilt_deg:g}); derotatable"
                         + (", accepted" if accept_derotation else ": pass --accept-derotation to use it"))
        R = Tl[:3, :3].copy() if tilt <= tol.max_derotation_deg else None
        out.append(CameraCheck(spec.name, status, tilt, off, spec.tilt_deg, spec.offset_mm, R, Tl, s_rot, s_pos,
                               "; ".join(notes)))
    return out


def axis_tilt_deg(T: NDArray) -> float:
    """Angle between a camera's axis (the z column of its pose or rotation) and +z, degrees
    (atan2: exact near 0)."""
    z = T[:3, 2]
    return math.degrees(math.atan2(float(np.hypot(z[0], z[1])), float(z[2])))


def derotation(calib, source: str = "calibration") -> NDArray | None:
    """(3, 3) ``R_rig_cam`` to unwarp a camera's images with: the rotation of its calibration's rig
    pose (``calib.T_rig_cam``, written by ``panocal rig calibrate``), or None when it has none.

    Raises RigCheckError (one line naming ``source``) when the camera's axis is tilted beyond the
    derotation bound (``Tolerances().max_derotation_deg``)."""
    if calib.T_rig_cam is None:
        return None
    R = np.asarray(calib.T_rig_cam, float)[:3, :3]
    tilt = axis_tilt_deg(R)
    bound = Tolerances().max_derotation_deg
    if tilt > bound:
        raise RigCheckError(f"{source}: the camera's axis is tilted {tilt:.2f} degrees in its rig, beyond the "
                            f"{bound:g} degrees the unwarp derotates; re-level it and re-run panocal rig calibrate, "
                            "or pass --no-derotate")
    return R


def _misfit(layout, T_rig_cam, T_align) -> dict[str, float]:
    """Per camera: the larger of tilt / tilt tolerance and offset / offset tolerance."""
    out = {}
    for spec in layout.cameras:
        T = T_rig_cam.get(spec.name)
        if T is None or not np.isfinite(T).all():
            continue
        Tl = T_align @ T
        tilt = axis_tilt_deg(Tl)
        off = 1e3 * float(np.linalg.norm(Tl[:3, 3] - spec.position))
        out[spec.name] = max(tilt / spec.tilt_deg, off / spec.offset_mm)
    return out


def fit_layout_frame(layout, T_rig_cam) -> tuple[NDArray, list[str]]:
    """:func:`align_to_layout` that leaves out, one by one, the cameras that do not fit the rest
    (least squares would spread one bumped camera's error over all of them, and could hide it):
    a camera is left out when, aligned on the others, it is out of tolerance and they are all
    within it; the worst such camera goes first."""
    excluded: list[str] = []
    while True:
        T = align_to_layout(layout, T_rig_cam, exclude=excluded)
        mis = _misfit(layout, T_rig_cam, T)
        rest = [n for n in mis if n not in excluded]
        if len(rest) <= 2:
            return T, excluded
        cand = []
        for k in rest:
            others = [layout.camera(n).position for n in rest if n != k]
            if np.linalg.matrix_rank(np.array(others) - np.mean(others, axis=0), tol=1e-6) < 2:
                continue  # collinear centres leave the rotation about their line open
            mk = _misfit(layout, T_rig_cam, align_to_layout(layout, T_rig_cam, exclude=excluded + [k]))
            if mk[k] > 1.0 and max(mk[n] for n in rest if n != k) <= 1.0:
                cand.append((mk[k], k))
        if not cand:
            return T, excluded
        excluded.append(max(cand)[1])


def check_rig(layout: RigLayout, T_rig_cam: Mapping[str, NDArray], *, sigmas: Mapping[str, tuple] | None = None,
              accept_derotation: bool = False, align: bool = True) -> RigCheck:
    """Check measured camera poses against a layout.

    Parameters
    ----------
    layout : the layout.
    T_rig_cam : camera name -> (4, 4) measured pose (mirror frame -> calibration's rig frame), m.
    sigmas : camera name -> (sigma of the tilt, degrees; sigma of the centre, mm), for the table.
    accept_derotation : let tilts above the tolerance but within ``max_derotation_deg`` pass.
    align : put the poses into the layout's frame first (:func:`align_to_layout`); False when they
        are in it already.

    Raises
    ------
    RigLayoutError
        When a pose names a camera that the layout does not have.
    RigCheckError
        When a pose is not a finite (4, 4) rigid motion within 1 km (it would overflow the alignment).
    """
    extra = sorted(set(T_rig_cam) - set(layout.names))
    if extra:
        none = [n for n in layout.names if n not in T_rig_cam]
        raise RigLayoutError(f"{layout.source}: calibration for camera(s) {', '.join(extra)} not in the layout "
                             f"{layout.name} (cameras: {', '.join(layout.names)})"
                             + (f"; no calibration was given for {', '.join(none)}" if none else "")
                             + " (the rig check matches calibration files to cameras by their camera_name)")
    T_rig_cam = {n: _checked_pose(n, T) for n, T in T_rig_cam.items()}
    sigmas = dict(sigmas or {})
    notes = []
    if align:
        T_align, excluded = fit_layout_frame(layout, T_rig_cam)
        if excluded:
            notes.append(f"aligned to the layout without {', '.join(excluded)}: out of tolerance where the others fit")
    else:
        T_align = np.eye(4)
    cams = _evaluate(layout, T_rig_cam, T_align, sigmas, accept_derotation)
    return RigCheck(layout, cams, T_align, accept_derotation, notes)


def _checked_pose(name: str, T) -> NDArray:
    """``T`` as a (4, 4) float array, or :class:`RigCheckError` unless it is finite with its centre
    within :data:`~panocal.io.limits.MAX_LENGTH_M` of the origin."""

    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.all(np.abs(T[:3, 3]) <= MAX_LENGTH_M):
        raise RigCheckError(f"{name}: its pose T_rig_cam must be a finite 4x4 rigid motion with its centre within "
                            f"{MAX_LENGTH_M:g} m, got {np.array2string(T.ravel()[:16], precision=3)}")
    return T


def check_rig_calibrations(layout: RigLayout, calibrations: Mapping[str, object], *, accept_derotation: bool = False,
                           sources: Mapping[str, str] | None = None) -> RigCheck:
    """:func:`check_rig` on calibrations (camera name -> :class:`~panocal.io.Calibration`, each
    with its ``T_rig_cam``; the 1-sigma of the rig calibration is taken from its ``rig`` record).
    ``sources`` names where each came from, for the messages."""
    _same_layout(layout, calibrations)
    poses, sigmas = {}, {}
    for name, cal in calibrations.items():
        if cal.T_rig_cam is None:
            src = (sources or {}).get(name, f"calibration of camera {name}")
            raise RigCheckError(f"{src}: no T_rig_cam: this is a single-camera calibration; run panocal rig calibrate "
                                "to place the camera in the rig")
        poses[name] = np.asarray(cal.T_rig_cam, float)
        rig = cal.rig or {}
        s_rot, s_pos = rig.get("sigma_rotation_deg"), rig.get("sigma_position_mm")
        sigmas[name] = (float(np.hypot(*s_rot[:2])) if s_rot else float("nan"),
                        float(np.linalg.norm(s_pos)) if s_pos else float("nan"))
    return check_rig(layout, poses, sigmas=sigmas, accept_derotation=accept_derotation)


def _same_layout(layout: RigLayout, calibrations: Mapping[str, object]) -> None:
    """:class:`RigCheckError` when the calibrations say (in their ``rig.layout``) that they were made
    for another layout: checked against this one, their poses would only give absurd tilts."""
    made_for = sorted({str((cal.rig or {}).get("layout")) for cal in calibrations.values()
                       if (cal.rig or {}).get("layout") not in (None, layout.name)})
    if not made_for:
        return
    given = list(calibrations)
    none = [n for n in layout.names if n not in calibrations]
    other = " or ".join(made_for)
    raise RigCheckError(f"the layout {layout.name} has {len(layout)} cameras, {len(given)} calibration"
                        f"{'' if len(given) == 1 else 's'} {'was' if len(given) == 1 else 'were'} given "
                        f"({', '.join(given)}), made for the layout {other}"
                        + (f"; none for {', '.join(none)}" if none else "")
                        + f": check them with --rig {made_for[0]}, or pass the rig calibration files of "
                          f"{layout.name}")


def check_rig_files(layout: RigLayout, calib_paths: Sequence, *, accept_derotation: bool = False) -> RigCheck:
    """:func:`check_rig` on calibration files (each with ``camera_name`` and ``T_rig_cam``)."""

    calibs, sources = {}, {}
    for p in calib_paths:
        cal = load_calibration(p)
        if cal.camera_name is None:
            raise RigCheckError(f"{p}: no camera_name: the rig check matches calibrations to the layout's cameras "
                                "by name (panocal rig calibrate writes it)")
        if cal.camera_name in calibs:
            raise RigCheckError(f"{p}: a second calibration for camera {cal.camera_name!r}")
        calibs[cal.camera_name], sources[cal.camera_name] = cal, str(p)
    return check_rig_calibrations(layout, calibs, accept_derotation=accept_derotation, sources=sources)


def checked_rig(layout, calib_paths: Sequence, *, force: bool = False, accept_derotation: bool = False,
                warn=lambda msg: None) -> RigCheck:
    """The gate every reconstruction entry point goes through: check the rig calibration files
    against the layout (a :class:`RigLayout`, a file or a built-in name) and stop on failure.

    Raises
    ------
    RigCheckError
        When the check fails and ``force`` is not set; with ``force``, ``warn`` gets the summary
        and the check is returned.
    """

    if not isinstance(layout, RigLayout):
        layout = load_layout(layout)
    check = check_rig_files(layout, calib_paths, accept_derotation=accept_derotation)
    if not check.ok and force:
        warn(check.summary() + " -- going on (--force)")
    return check.require(force=force)
