"""Kannala-Brandt fisheye camera: ``cv2.fisheye``'s model and Kalibr's pinhole-equi (docs/maths.md §9).

Frame: panocal's camera ("mirror") frame, as for every family: +z points away from the lens and
the image centre sees the direction -z, so the optical axis is -z. A point ``p`` is seen at the
angle ``theta = atan2(|p_xy|, -p_z)`` from the axis, in [0, pi] (atan2, so that a fisheye of 180 to
200 degrees is one model), and imaged at

    theta_d = theta (1 + k1 theta² + k2 theta⁴ + k3 theta⁶ + k4 theta⁸),
    q = (cx + fx theta_d p_x / |p_xy|,  cy + fy theta_d p_y / |p_xy|),

the axis itself at (cx, cy). Pixel (0, 0) is the centre of the top-left pixel, as OpenCV's and
Kalibr's. ``p_cv = S_cv_mirror @ p_mirror`` are the points of OpenCV's camera frame (looking along
+z), in which this is exactly ``cv2.fisheye`` (and Kalibr's pinhole-equi, and COLMAP's
OPENCV_FISHEYE with the principal point + 0.5) for theta < 90 degrees; those libraries compute
theta = atan(r) of ``p_xy / p_z`` and cannot see behind the lens.

The model is one-to-one only while theta_d increases: beyond the first angle where
d theta_d / d theta = 0 (:func:`kb_fold_theta`) nothing is projected or unprojected, and the
optional ``max_theta`` narrows the field of view further. The maths lives in pure functions of the
flat parameter vector ``(fx, fy, cx, cy, k1, k2, k3, k4)``, which is also the vector the
calibration's solver fits (:attr:`KannalaBrandtCamera.theta`, with analytic gradients from
:func:`kb_project_with_gradients`); :class:`KannalaBrandtCamera` wraps them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ParameterError, check_shape
from panocal.models.base import CameraModel, param
from panocal.models.hyperbolic import S_cv_mirror

__all__ = [
    "KB_THETA",
    "MAX_K",
    "KannalaBrandtCamera",
    "kb_fold_theta",
    "kb_project",
    "kb_project_with_gradients",
    "kb_theta_d",
    "kb_theta_from_theta_d",
    "kb_unproject",
]

#: the flat parameter vector, in order (the fitted parameters and the solver's theta)
KB_THETA = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")
#: largest |k_i| accepted: real lenses have |k_i| well below 1 (at 100 degrees theta⁸ is already 88)
MAX_K = 10.0
#: Newton's method on theta_d stops once every step is below this (rad)
NEWTON_TOL = 1e-12


# ---------------------------------------------------------------------------------------------
# pure functions on the flat parameter vector (fx, fy, cx, cy, k1, k2, k3, k4)
# ---------------------------------------------------------------------------------------------
def _split(params):
    v = np.asarray(params, dtype=float)
    if v.shape != (8,):
        raise ParameterError(f"kannala_brandt: params must be (8,) [{', '.join(KB_THETA)}], got {v.shape}")
    return v[0], v[1], v[2], v[3], v[4:8]


def kb_theta_d(theta: ArrayLike, k: ArrayLike) -> NDArray:
    """The distorted angle ``theta (1 + k1 theta² + k2 theta⁴ + k3 theta⁶ + k4 theta⁸)`` (rad), any shape.

    >>> float(kb_theta_d(0.5, (0.0, 0.0, 0.0, 0.0)))
    0.5
    """
    t = np.asarray(theta, dtype=float)
    k1, k2, k3, k4 = (float(v) for v in k)
    s = t * t
    return t * (1.0 + s * (k1 + s * (k2 + s * (k3 + s * k4))))


def _dtheta_d(t: NDArray, k) -> NDArray:
    """d theta_d / d theta = 1 + 3 k1 theta² + 5 k2 theta⁴ + 7 k3 theta⁶ + 9 k4 theta⁸."""
    k1, k2, k3, k4 = (float(v) for v in k)
    s = t * t
    return 1.0 + s * (3.0 * k1 + s * (5.0 * k2 + s * (7.0 * k3 + s * 9.0 * k4)))


def kb_fold_theta(k: ArrayLike) -> float:
    """The first angle (rad) from the axis, in (0, pi], where d theta_d / d theta vanishes; inf if never.

    Beyond it theta_d falls again and two directions would share a pixel. The derivative is a
    quartic in s = theta², ``1 + 3 k1 s + 5 k2 s² + 7 k3 s³ + 9 k4 s⁴``; its smallest positive real
    root (a near-real pair counts: a double root touches zero) gives the fold.

    >>> kb_fold_theta((0.0, 0.0, 0.0, 0.0))
    inf
    >>> round(kb_fold_theta((-0.1, 0.0, 0.0, 0.0)), 12) == round(math.sqrt(1 / 0.3), 12)
    True
    """
    k1, k2, k3, k4 = (float(v) for v in k)
    coeffs = np.array([9.0 * k4, 7.0 * k3, 5.0 * k2, 3.0 * k1, 1.0])
    nz = np.flatnonzero(coeffs)
    roots = np.roots(coeffs[nz[0]:]) if nz[0] < 4 else np.array([])
    s = [float(r.real) for r in np.atleast_1d(roots)
         if r.real > 0 and abs(r.imag) <= 1e-6 * abs(r) and r.real <= math.pi ** 2]
    return math.sqrt(min(s)) if s else math.inf


def _angles(p: NDArray):
    """theta (rad, from -z), rho = |p_xy|, w = -p_z and |p| of points (..., 3)."""
    rho = np.hypot(p[..., 0], p[..., 1])
    w = -p[..., 2]
    return np.arctan2(rho, w), rho, w, np.sqrt(rho * rho + w * w)


def _over_rho(num: NDArray, rho: NDArray, w: NDArray) -> NDArray:
    """``num / rho`` for num = theta or theta_d (both ~ rho / w near the axis): 1/w on the axis,
    NaN at the origin and along +z (where no limit exists)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(rho > 0, num / np.where(rho > 0, rho, 1.0), np.where(w > 0, 1.0 / w, np.nan))


def kb_project(p_mirror: ArrayLike, params: ArrayLike) -> NDArray:
    """The Kannala-Brandt projection, without visibility tests.

    Parameters
    ----------
    p_mirror : (..., 3) points in the camera frame (+z away from the lens; any length unit).
    params : (8,) ``fx, fy, cx, cy`` (px), ``k1, k2, k3, k4``.

    Returns
    -------
    (..., 2) pixels ``c + f theta_d p_xy / |p_xy|`` (c on the axis); NaN at the origin and along +z.
    """
    p = np.asarray(p_mirror, dtype=float)
    fx, fy, cx, cy, k = _split(params)
    theta, rho, w, _ = _angles(p)
    g = _over_rho(kb_theta_d(theta, k), rho, w)
    return np.stack([cx + fx * g * p[..., 0], cy + fy * g * p[..., 1]], axis=-1)


def _x_minus_sin(x: NDArray) -> NDArray:
    """x - sin(x) without cancellation for small x (its series below 1, where it loses digits)."""
    x = np.asarray(x, dtype=float)
    x2 = x * x
    series = x * x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0 * (1.0 - x2 / 72.0 * (1.0 - x2 / 110.0 * (
        1.0 - x2 / 156.0 * (1.0 - x2 / 210.0))))))
    return np.where(np.abs(x) < 1.0, series, x - np.sin(x))


def kb_project_with_gradients(p_mirror: ArrayLike, params: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
    """The projection of :func:`kb_project` with its analytic gradients (no visibility tests).

    With ``g = theta_d / rho`` (rho = |p_xy|, w = -p_z, R = |p|, theta = atan2(rho, w)),
    ``q = c + diag(fx, fy) g p_xy`` and

        d g / d p = (h p_x, h p_y, theta_d' / R²),
        h = (theta_d' sin(theta) cos(theta) - theta_d) / (R³ sin³(theta)),

    whose limit on the axis is ``h = (2 k1 - 2/3) / R³`` (docs/maths.md §9); the cancellation in h
    near the axis is avoided by the series of ``2 theta - sin(2 theta)``.

    Parameters
    ----------
    p_mirror : (..., 3) points in the camera frame (any length unit).
    params : (8,) ``fx, fy, cx, cy, k1, k2, k3, k4`` (:data:`KB_THETA`).

    Returns
    -------
    q : (..., 2) px; dq_dp : (..., 2, 3) px per unit length; dq_dtheta : (..., 2, 8) in
    :data:`KB_THETA`'s order.

    Examples
    --------
    >>> q, dq_dp, dq_dt = kb_project_with_gradients([0.0, 0.0, -2.0], [300, 310, 320, 240, 0.1, 0, 0, 0])
    >>> q.tolist(), dq_dp.round(6).tolist()
    ([320.0, 240.0], [[150.0, 0.0, 0.0], [0.0, 155.0, 0.0]])
    """
    p = np.asarray(p_mirror, dtype=float)
    fx, fy, cx, cy, k = _split(params)
    theta, rho, w, R = _angles(p)
    td = kb_theta_d(theta, k)
    dtd = _dtheta_d(theta, k)
    g = _over_rho(td, rho, w)
    t_over_rho = _over_rho(theta, rho, w)
    x, y = p[..., 0], p[..., 1]
    # N = theta_d' s c - theta_d = sum_i a_i theta^(2i) ((2i + 1) s c - theta), a = (1, k1, .., k4);
    # the i = 0 term is -(2 theta - sin 2 theta)/2, by its series near the axis
    with np.errstate(divide="ignore", invalid="ignore"):
        s, c = rho / R, w / R
        N = -0.5 * _x_minus_sin(2.0 * theta)
        t2 = theta * theta
        power = np.ones_like(theta)
        for i, ki in enumerate(k, start=1):
            power = power * t2
            N = N + float(ki) * power * ((2 * i + 1) * s * c - theta)
        small = theta < 1e-6
        F = np.where(small, 2.0 * float(k[0]) - 2.0 / 3.0, N / np.where(small, 1.0, s) ** 3)
        h = F / R**3
        dg = np.stack([h * x, h * y, dtd / (R * R)], axis=-1)
    lead = p.shape[:-1]
    q = np.stack([cx + fx * g * x, cy + fy * g * y], axis=-1)
    dq_dp = np.zeros(lead + (2, 3))
    dq_dp[..., 0, 0] = fx * g
    dq_dp[..., 1, 1] = fy * g
    dq_dp[..., 0, :] += fx * x[..., None] * dg
    dq_dp[..., 1, :] += fy * y[..., None] * dg
    dq_dtheta = np.zeros(lead + (2, 8))
    dq_dtheta[..., 0, 0] = g * x
    dq_dtheta[..., 1, 1] = g * y
    dq_dtheta[..., 0, 2] = 1.0
    dq_dtheta[..., 1, 3] = 1.0
    power = t_over_rho
    for i in range(4):  # d theta_d / d k_i = theta^(2i + 3), over rho
        power = power * theta * theta
        dq_dtheta[..., 0, 4 + i] = fx * power * x
        dq_dtheta[..., 1, 4 + i] = fy * power * y
    return q, dq_dp, dq_dtheta


def kb_theta_from_theta_d(theta_d: ArrayLike, k: ArrayLike, theta_max: float, iters: int = 100) -> NDArray:
    """The angle theta in [0, theta_max] whose distorted angle is ``theta_d`` (any shape, rad).

    theta_d(theta) must increase on [0, theta_max] (``theta_max`` at most the fold,
    :func:`kb_fold_theta`, and at most pi). Newton's method, kept inside a bracket that shrinks with
    every step (a step leaving it bisects instead), element by element, until the step is below
    :data:`NEWTON_TOL`; an element stops on its own, so a batch gives the values a loop gives. NaN
    where ``theta_d`` is negative or beyond ``theta_d(theta_max)`` (at theta_max = pi: not below it).

    >>> float(kb_theta_from_theta_d(kb_theta_d(1.2, (-0.02, 0.001, 0, 0)), (-0.02, 0.001, 0, 0), math.pi))
    1.2
    """
    r = np.asarray(theta_d, dtype=float)
    top = float(kb_theta_d(theta_max, k))
    with np.errstate(invalid="ignore"):
        ok = (r >= 0) & ((r < top) if theta_max >= math.pi else (r <= top))
    rr = np.where(ok, r, 0.0)
    t = np.minimum(rr, theta_max)
    lo = np.zeros_like(t)
    hi = np.full_like(t, float(theta_max))
    active = ok.copy()
    for _ in range(iters):
        if not active.any():
            break
        f = kb_theta_d(t, k) - rr
        lo = np.where(active & (f <= 0), t, lo)
        hi = np.where(active & (f >= 0), t, hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            tn = t - f / _dtheta_d(t, k)
        bisect = ~((tn >= lo) & (tn <= hi))  # outside the bracket, or no step (theta_d' = 0 at a fold)
        tn = np.where(bisect, 0.5 * (lo + hi), tn)
        step = np.abs(tn - t)
        t = np.where(active, tn, t)
        active &= step > NEWTON_TOL
    return np.where(ok, t, np.nan)


def kb_unproject(q: ArrayLike, params: ArrayLike, theta_max: float) -> NDArray:
    """Pixels -> unit rays in the camera frame (no pixel limits); NaN beyond ``theta_max``.

    Parameters
    ----------
    q : (..., 2) pixels.
    params : (8,) ``fx, fy, cx, cy, k1, k2, k3, k4``.
    theta_max : the field of view's half-angle (rad), at most the fold and pi.

    Returns
    -------
    (..., 3) unit rays ``(sin(theta) m / |m|, -cos(theta))``, m = ((q - c) / f), theta from
    :func:`kb_theta_from_theta_d` of |m|; (0, 0, -1) at c.
    """
    q = np.asarray(q, dtype=float)
    fx, fy, cx, cy, k = _split(params)
    m = np.stack([(q[..., 0] - cx) / fx, (q[..., 1] - cy) / fy], axis=-1)
    r = np.hypot(m[..., 0], m[..., 1])
    theta = kb_theta_from_theta_d(r, k, theta_max)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where((r > 0)[..., None], m / np.where(r > 0, r, 1.0)[..., None], 0.0)
    d = np.concatenate([np.sin(theta)[..., None] * u, -np.cos(theta)[..., None]], axis=-1)
    return np.where(np.isfinite(theta)[..., None], d, np.nan)


# ---------------------------------------------------------------------------------------------
# the model class
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KannalaBrandtCamera(CameraModel):
    """The Kannala-Brandt (equidistant) fisheye, as ``cv2.fisheye`` and Kalibr's pinhole-equi.

    Parameters
    ----------
    fx, fy : focal lengths, px per rad of theta_d.
    cx, cy : principal point (the image of the axis -z), px ((0, 0) is the centre of the top-left pixel).
    k1, k2, k3, k4 : the distortion of the angle, ``theta_d = theta (1 + k1 theta² + ... + k4 theta⁸)``.
    rim_radius : image radius (px) about (cx, cy) beyond which nothing is seen (the image circle's
        edge); None for none.
    hole_radius : image radius (px) of a central disc that sees nothing; None for none (a lens has
        no hole: kept for the common interface).
    max_theta : the field of view's half-angle (rad, from the axis, in (0, pi]); None for the fold
        limit (:attr:`fold_theta`, or pi).

    Examples
    --------
    >>> cam = KannalaBrandtCamera(fx=300.0, fy=300.0, cx=639.5, cy=479.5, k1=-0.01, k2=0.002, k3=0.0, k4=0.0)
    >>> p = [1.0, 0.5, 0.2]  # 100.1 degrees from the axis: behind the lens' plane
    >>> q = cam.project(p)
    >>> bool(np.allclose(cam.project(cam.unproject(q)), q))
    True
    >>> round(math.degrees(math.acos(-cam.unproject(q)[2])), 3)
    100.142
    """

    name: ClassVar[str] = "kannala_brandt"
    #: The solver's flat vector (the fitted parameters, in order).
    theta_names: ClassVar[tuple[str, ...]] = KB_THETA
    #: Intrinsics a rig calibration refines.
    rig_intrinsics: ClassVar[tuple[str, ...]] = ("fx", "fy", "cx", "cy")
    #: A length of the mirror: none (a lens has no mirror, every distance is outside it).
    mirror_size: ClassVar[None] = None

    # ---- the calibration family (panocal.models.family; docs/maths.md §9-§11) ----------------
    calibratable: ClassVar[bool] = True
    selection_rank: ClassVar[int] = 30
    phrase: ClassVar[str] = "a fisheye lens (Kannala-Brandt, as cv2.fisheye and Kalibr's pinhole-equi)"
    no_size_note: ClassVar[str] = "none: a fisheye lens has no mirror to give a size"
    shows_lens_reflection: ClassVar[bool | None] = False
    base_theta: ClassVar[tuple[str, ...]] = KB_THETA
    theta_bounds: ClassVar[dict[str, tuple[float, float]]] = {
        "fx": (1e-3, math.inf), "fy": (1e-3, math.inf), **{n: (-MAX_K, MAX_K) for n in KB_THETA[4:]}}
    physical_names: ClassVar[tuple[str, ...]] = ("fx", "fy")
    degeneracy_note: ClassVar[str] = ("the focal length and the angle polynomial trade off over the angles these "
                                      "views cover; views nearer the image circle's edge would determine them")

    @classmethod
    def implausible_with(cls, circle) -> str | None:
        hole = getattr(circle, "hole_radius_px", None) if circle is not None and getattr(circle, "ok", False) else None
        if hole:
            return (f"the images show a dark disc of {hole:.0f} px at the centre (the lens' own reflection in a "
                    "mirror), which a fisheye lens has not")
        return None
    file_ranges: ClassVar[dict[str, tuple[float, float, bool]]] = {
        "fx": (0.0, 1e6, True), "fy": (0.0, 1e6, True), "rim_radius": (0.0, 1e6, True),
        "hole_radius": (0.0, 1e6, False), "max_theta": (0.0, math.pi, True),
        **{n: (-MAX_K, MAX_K, False) for n in KB_THETA[4:]}}
    report_doc: ClassVar[dict[str, tuple[str, str]]] = {
        "fx": ("px", "focal length x (px per rad of the distorted angle)"),
        "fy": ("px", "focal length y (px per rad of the distorted angle)"),
        "cx": ("px", "principal point x"), "cy": ("px", "principal point y"),
        "k1": ("1", "angle distortion, theta^3 coefficient"), "k2": ("1", "angle distortion, theta^5 coefficient"),
        "k3": ("1", "angle distortion, theta^7 coefficient"), "k4": ("1", "angle distortion, theta^9 coefficient"),
        "rim_radius": ("px", "image radius of the image circle's edge"),
        "hole_radius": ("px", "image radius of a central disc that sees nothing"),
    }

    @classmethod
    def check_prior(cls, prior) -> None:
        given = prior.describe() if hasattr(prior, "describe") else ""
        if given:
            raise ParameterError(f"a fisheye lens has no mirror: the datasheet values ({given}) describe a mirror")

    @classmethod
    def fit_template(cls, scale: float = 1.0) -> "KannalaBrandtCamera":
        return cls(fx=300.0, fy=300.0, cx=0.0, cy=0.0, k1=0.0, k2=0.0, k3=0.0, k4=0.0)

    @classmethod
    def start_thetas(cls, c0, gamma0, rim_px, xi_starts) -> list[dict[str, float]]:
        """Equidistant starts (k = 0): f from the line-image gamma at xi = 1 (a unified camera at xi = 1
        images an angle theta from the axis at gamma tan(theta/2), so f is about 0.55 gamma over a
        fisheye's angles) and from the image circle (theta about 90 degrees at its edge)."""
        fs = [0.55 * float(gamma0)] + ([float(rim_px) / (0.5 * math.pi)] if rim_px else [])
        return [{"fx": f, "fy": f, "cx": float(c0[0]), "cy": float(c0[1]), "k1": 0.0, "k2": 0.0, "k3": 0.0,
                 "k4": 0.0} for f in fs]

    @classmethod
    def theta_from_unified(cls, u: dict[str, float]) -> dict[str, float] | None:
        """Kannala-Brandt's θ whose angle law is the least-squares fit of a unified model's
        (rotationally symmetric part, ``u``) over the angles it sees up to 100 degrees from the axis."""
        xi, gamma = float(u["xi"]), float(u["gamma"])
        k1, k2 = float(u.get("k1", 0.0)), float(u.get("k2", 0.0))
        t = np.linspace(0.02, math.radians(100.0), 60)
        with np.errstate(divide="ignore", invalid="ignore"):
            den = xi + np.cos(t)  # the direction at angle t from -z on the unified plane: sin t / (xi + cos t)
            r = np.sin(t) / den
            r = gamma * r * (1.0 + k1 * r * r + k2 * r**4)
        ok = (den > 0) & np.isfinite(r)
        ok &= np.concatenate([[True], np.diff(np.where(ok, r, -np.inf)) > 0])  # up to where the law folds
        if ok.sum() < 8:
            return None
        tt, rr = t[ok], r[ok]
        A = np.stack([tt, tt**3, tt**5, tt**7, tt**9], axis=1)
        c = np.linalg.lstsq(A, rr, rcond=None)[0]
        if not c[0] > 0:
            return None
        k = np.clip(c[1:] / c[0], -MAX_K, MAX_K)
        return {"fx": float(c[0]), "fy": float(c[0]), "cx": float(u["cx"]), "cy": float(u["cy"]),
                **{n: float(v) for n, v in zip(KB_THETA[4:], k)}}

    def at_scale(self, scale: float, rim_px: float | None, hole_px: float | None, *,
                 rescale_extras: bool = True) -> "KannalaBrandtCamera":
        return dataclasses.replace(self, rim_radius=float(rim_px) if rim_px else None, hole_radius=hole_px)

    def summary(self, sigma: dict[str, float]) -> str:
        sd = lambda n: sigma.get(n, float("nan"))  # noqa: E731
        return (f"fisheye lens (Kannala-Brandt): fx = {self.fx:.2f} ± {sd('fx'):.2f} px, fy = {self.fy:.2f} ± "
                f"{sd('fy'):.2f} px, c = ({self.cx:.2f}, {self.cy:.2f}) px, k = ({', '.join(f'{v:.4g}' for v in self.k)})"
                + (f", field of view {math.degrees(2 * self.rim_elevation + math.pi):.0f} degrees (to the image circle)"
                   if self.rim_radius is not None else ""))

    def report_values(self) -> dict[str, float | None]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "k1": self.k1, "k2": self.k2,
                "k3": self.k3, "k4": self.k4, "rim_radius": self.rim_radius, "hole_radius": self.hole_radius}

    def report_status(self, name: str, sigma: float | None, relative: bool, rim_given: bool) -> str | None:
        return "measured (image circle)" if name == "rim_radius" else None

    def scale_paragraph(self, note: str) -> str:
        return ("A fisheye lens, not a mirror. The Kannala-Brandt model (cv2.fisheye's and Kalibr's pinhole-equi) maps "
                "the angle theta of a ray from the lens' axis to the image radius f theta (1 + k1 theta^2 + ... + k4 "
                "theta^8); it has no mirror numbers and no size. Views nearer the image circle's edge determine the "
                "higher coefficients.")

    fx: float = param("px", "camera", doc="focal length x (px per rad of theta_d)")
    fy: float = param("px", "camera", doc="focal length y (px per rad of theta_d)")
    cx: float = param("px", "camera", doc="principal point x")
    cy: float = param("px", "camera", doc="principal point y")
    k1: float = param("1", "camera", doc="theta^3 coefficient of theta_d")
    k2: float = param("1", "camera", doc="theta^5 coefficient of theta_d")
    k3: float = param("1", "camera", doc="theta^7 coefficient of theta_d")
    k4: float = param("1", "camera", doc="theta^9 coefficient of theta_d")
    rim_radius: float | None = param("px", "camera", fitted=False, default=None,
                                     doc="image radius of the image circle's edge")
    hole_radius: float | None = param("px", "camera", fitted=False, default=None,
                                      doc="image radius of a central disc that sees nothing")
    max_theta: float | None = param("rad", "camera", fitted=False, default=None,
                                    doc="half-angle of the field of view (default: the fold)")

    def check_params(self) -> None:
        for n in ("fx", "fy"):
            if not getattr(self, n) > 0:
                raise ParameterError(f"kannala_brandt: {n} must be > 0 px, got {getattr(self, n)}")
        for n in ("k1", "k2", "k3", "k4"):
            if not abs(getattr(self, n)) <= MAX_K:
                raise ParameterError(f"kannala_brandt: {n} must be within +-{MAX_K:g}, got {getattr(self, n)}")
        if self.rim_radius is not None and not self.rim_radius > 0:
            raise ParameterError(f"kannala_brandt: rim_radius must be > 0 px, got {self.rim_radius}")
        if self.hole_radius is not None and not self.hole_radius >= 0:
            raise ParameterError(f"kannala_brandt: hole_radius must be >= 0 px, got {self.hole_radius}")
        if self.rim_radius is not None and self.hole_radius is not None and not self.hole_radius < self.rim_radius:
            raise ParameterError(f"kannala_brandt: hole_radius must be below rim_radius (nothing would be seen), "
                                 f"got hole_radius={self.hole_radius}, rim_radius={self.rim_radius}")
        if self.max_theta is not None and not 0.0 < self.max_theta <= math.pi:
            raise ParameterError(f"kannala_brandt: max_theta must be in (0, pi] rad, got {self.max_theta}")

    # ---- the flat vector and the solver's interface -----------------------------------------
    @property
    def k(self) -> tuple[float, float, float, float]:
        """(k1, k2, k3, k4)."""
        return float(self.k1), float(self.k2), float(self.k3), float(self.k4)

    @property
    def theta(self) -> NDArray:
        """(8,) the solver's flat vector, in :attr:`theta_names`' order (the same as :attr:`params`)."""
        return np.array([float(getattr(self, n)) for n in KB_THETA])

    def with_theta(self, theta: ArrayLike) -> KannalaBrandtCamera:
        """The model with its flat vector replaced by ``theta`` (8,), the options (rim, hole, max_theta) kept."""
        t = np.asarray(theta, dtype=float)
        if t.shape != (len(KB_THETA),) or not np.all(np.isfinite(t)):
            raise ParameterError(f"kannala_brandt: theta must be ({len(KB_THETA)},) finite [{', '.join(KB_THETA)}], "
                                 f"got {t.shape if t.shape != (len(KB_THETA),) else t.tolist()}")
        return dataclasses.replace(self, **{n: float(v) for n, v in zip(KB_THETA, t)})

    def project_with_gradients(self, p_mirror: ArrayLike, check: bool = True) -> tuple[NDArray, NDArray, NDArray]:
        """The model's pixels with their analytic gradients (:func:`kb_project_with_gradients`).

        Parameters
        ----------
        p_mirror : (..., 3) points in the camera frame (any length unit).
        check : NaN pixels where the model sees nothing (as :meth:`project`); else the formula's
            values everywhere it is defined (the solver's choice). The gradients are never masked.

        Returns
        -------
        q : (..., 2) px; dq_dp : (..., 2, 3) px per unit length; dq_dtheta : (..., 2, 8) d q / d
        :attr:`theta`, in :attr:`theta_names`' order.
        """
        p = check_shape(p_mirror, "...,3", "p_mirror")
        q, dq_dp, dq_dtheta = kb_project_with_gradients(p, self.theta)
        if check:
            q = np.where(self._visible(p, q)[..., None], q, np.nan)
        return q, dq_dp, dq_dtheta

    # ---- the field of view ------------------------------------------------------------------
    @property
    def is_ideal(self) -> bool:
        """True when there is no distortion (k = 0: the equidistant fisheye, r = f theta)."""
        return not any(self.k)

    @property
    def fold_theta(self) -> float:
        """The angle (rad) from the axis where theta_d stops increasing (:func:`kb_fold_theta`); inf if never."""
        return kb_fold_theta(self.k)

    @property
    def theta_limit(self) -> float:
        """The half-angle (rad) of the field of view: ``max_theta``, the fold and pi, whichever is least."""
        lim = min(self.fold_theta, math.pi)
        return lim if self.max_theta is None else min(lim, float(self.max_theta))

    def _theta_at_radius(self, r_d: float) -> float:
        """theta (rad) of a distorted angle r_d, the field's edge beyond it."""
        lim = self.theta_limit
        t = float(kb_theta_from_theta_d(r_d, self.k, lim))
        return t if math.isfinite(t) else lim

    @property
    def rim_elevation(self) -> float:
        """Highest elevation (rad) seen, theta - pi/2: the field's edge, or the rim circle's (its
        largest theta, along the smaller focal length) when that is nearer."""
        theta = self.theta_limit
        if self.rim_radius is not None:
            theta = min(theta, self._theta_at_radius(self.rim_radius / min(self.fx, self.fy)))
        return theta - math.pi / 2

    @property
    def hole_elevation(self) -> float:
        """Lowest elevation (rad) seen just outside the hole (its smallest theta, along the larger
        focal length) - pi/2; -pi/2 (the axis) if there is no hole."""
        if not self.hole_radius:
            return -math.pi / 2
        return self._theta_at_radius(self.hole_radius / max(self.fx, self.fy)) - math.pi / 2

    @property
    def rim_image_radius(self) -> float:
        """Radius (px) of the view's edge in the image: the field's edge along the larger focal
        length, ``max(fx, fy) theta_d(theta_limit)``, or the rim radius when that is smaller."""
        edge = max(self.fx, self.fy) * float(kb_theta_d(self.theta_limit, self.k))
        return edge if self.rim_radius is None else min(edge, float(self.rim_radius))

    def _pixel_ok(self, q: NDArray) -> NDArray:
        """(...,) bool: the pixel is finite, outside the hole and inside the rim (if any)."""
        rho = np.hypot(q[..., 0] - self.cx, q[..., 1] - self.cy)
        ok = np.isfinite(rho)
        with np.errstate(invalid="ignore"):
            if self.hole_radius is not None:
                ok &= rho >= self.hole_radius
            if self.rim_radius is not None:
                ok &= rho <= self.rim_radius
        return ok

    def _visible(self, p: NDArray, q: NDArray) -> NDArray:
        """(...,) bool: point p (..., 3) is within the field of view and its pixel q (..., 2) is seen."""
        theta, _, _, R = _angles(p)
        lim = self.theta_limit
        with np.errstate(invalid="ignore"):
            ok = (R > 0) & (theta <= lim) & (theta < math.pi)
        return ok & self._pixel_ok(q)

    # ---- projection -------------------------------------------------------------------------
    def project(self, p_mirror: ArrayLike, check: bool = True, q_init: ArrayLike | None = None) -> NDArray:
        """Pixels (..., 2) of points ``p_mirror`` (..., 3) in the camera frame (any length unit).

        ``check=False`` gives the smooth formula everywhere it is defined (for optimisers: NaN only
        at the origin and along +z); otherwise NaN where theta exceeds :attr:`theta_limit` or the
        pixel falls in the hole or beyond the rim. ``q_init`` is accepted for the common interface
        and ignored (the model is central).
        """
        p = check_shape(p_mirror, "...,3", "p_mirror")
        q = kb_project(p, self.theta)
        if not check:
            return q
        return np.where(self._visible(p, q)[..., None], q, np.nan)

    def unproject(self, q: ArrayLike) -> NDArray:
        """Unit rays (..., 3) in the camera frame of pixels ``q`` (..., 2); NaN where nothing is seen
        (beyond :attr:`theta_limit`, in the hole, beyond the rim)."""
        q = check_shape(q, "...,2", "q")
        d = kb_unproject(q, self.theta, self.theta_limit)
        return np.where(self._pixel_ok(q)[..., None], d, np.nan)

    def rays(self, q: ArrayLike) -> tuple[NDArray, NDArray]:
        """Origins (..., 3) (zero: the model is central; NaN where nothing is seen) and unit
        directions (..., 3) of pixels ``q`` (..., 2)."""
        d = self.unproject(q)
        return np.where(np.isnan(d), np.nan, 0.0), d

    # ---- conversions ------------------------------------------------------------------------
    def opencv_params(self) -> dict:
        """``cv2.fisheye`` parameters: ``K`` (3,3), ``D`` (4,1), ``S_cv_mirror`` (3,3), ``model`` "fisheye".

        ``cv2.fisheye.projectPoints(S_cv_mirror @ p_mirror, 0, 0, K, D)`` is :meth:`project` for
        theta < 90 degrees (cv2 takes theta = atan(r) of the normalised point, so it cannot image
        points behind the lens); rays come back as ``d_mirror = S_cv_mirror @ d_cv``.
        """
        K = np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])
        return {"K": K, "D": np.array(self.k, dtype=float).reshape(4, 1), "S_cv_mirror": S_cv_mirror.copy(),
                "model": "fisheye"}

    @classmethod
    def from_opencv(cls, K: ArrayLike, D: ArrayLike, **options) -> KannalaBrandtCamera:
        """The model of a ``cv2.fisheye`` calibration: ``K`` (3,3) without skew, ``D`` 4 coefficients
        ((4,), (4,1) or (1,4)); options: rim_radius, hole_radius, max_theta."""
        K = np.asarray(K, dtype=float)
        D = np.asarray(D, dtype=float)
        if K.shape != (3, 3) or not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
            raise ParameterError(f"kannala_brandt: K must be (3,3) [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "
                                 f"got {K.tolist() if K.size <= 9 else K.shape}")
        if K[0, 1] != 0.0:
            raise ParameterError(f"kannala_brandt: K has skew {K[0, 1]} (cv2.fisheye's alpha); the model has none")
        if D.size != 4:
            raise ParameterError(f"kannala_brandt: D must hold 4 coefficients (k1, k2, k3, k4), got shape {D.shape}")
        k1, k2, k3, k4 = (float(v) for v in D.ravel())
        return cls(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
                   k1=k1, k2=k2, k3=k3, k4=k4, **options)

    def kalibr_intrinsics(self) -> dict:
        """The camera's Kalibr entries: pinhole camera, equidistant distortion (pinhole-equi).

        Kalibr projects points ``S_cv_mirror @ p_mirror`` (its camera looks along +z) and its pixel
        (0, 0) is the centre of the top-left pixel, so the numbers pass through unchanged.
        """
        return {"camera_model": "pinhole", "distortion_model": "equidistant",
                "intrinsics": [float(self.fx), float(self.fy), float(self.cx), float(self.cy)],
                "distortion_coeffs": list(self.k)}

    def to_pycolmap(self, width: int, height: int):
        """A ``pycolmap.Camera`` of model OPENCV_FISHEYE that images ``S_cv_mirror @ p_mirror`` as this
        camera does (for theta < 90 degrees); COLMAP's principal point is (cx + 0.5, cy + 0.5), its
        pixel (0, 0) being the top-left corner."""
        import pycolmap  # optional: pycolmap, only for COLMAP

        return pycolmap.Camera(model="OPENCV_FISHEYE", width=int(width), height=int(height),
                               params=[self.fx, self.fy, self.cx + 0.5, self.cy + 0.5, *self.k])

    @classmethod
    def from_pycolmap(cls, camera, **options) -> KannalaBrandtCamera:
        """Inverse of :meth:`to_pycolmap` (options: rim_radius, hole_radius, max_theta)."""
        name = str(getattr(camera, "model_name", ""))
        if name != "OPENCV_FISHEYE":
            raise ParameterError(f"kannala_brandt: the pycolmap camera must be OPENCV_FISHEYE, got {name!r}")
        fx, fy, cx, cy, k1, k2, k3, k4 = (float(v) for v in camera.params)
        return cls(fx=fx, fy=fy, cx=cx - 0.5, cy=cy - 0.5, k1=k1, k2=k2, k3=k3, k4=k4, **options)
