"""Mei's unified camera model with distortion, exactly as ``cv2.omnidir``: the generic central fallback.

Frame: the mirror frame of every catadioptric model in panocal (origin at the single viewpoint,
+z along the axis away from the lens), so that ``p_cv = S_cv_mirror @ p_mirror`` are the points
cv2.omnidir and COLMAP take. A point of direction ``d = p/|p|`` lands on the *unified plane* at

    u = d_xy / (xi - d_z),

is distorted there by radial-tangential ``(k1, k2, p1, p2)`` (OpenCV's convention) and imaged by
``K = [[gamma, 0, cx], [0, gamma, cy], [0, 0, 1]]``. xi = 0 is a pinhole looking down -z, xi = 1
a paraboloid with a telecentric lens, 0 < xi < 1 a hyperbolic mirror, and xi > 1 fits fisheye-like
systems (a point is then seen where d_z < 1/xi; the lift is defined within |u|² <= 1/(xi² - 1)).

The model claims no mirror: it has no metric size, only (xi, gamma, cx, cy) and image radii (px)
for the rim and the hole. Its maths lives in pure functions of the flat parameter vector
``(xi, gamma, cx, cy)``; :class:`UnifiedCamera` wraps them.

The machinery that every model with distortion on the unified plane shares (this one and the
paraboloid, :mod:`panocal.models.paraboloid`) is :class:`UnifiedPlaneCamera`: a family gives its
ideal projection, lift and visibility, and the distortion, the visibility of the real pixels, the
OpenCV and COLMAP conversions follow.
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
from panocal.models.chain import ChainProjection, distortion_clause
from panocal.models.hyperbolic import S_cv_mirror, _distort, _undistort

__all__ = [
    "UnifiedCamera",
    "UnifiedPlaneCamera",
    "unified_lift",
    "unified_project",
    "unified_unproject",
    "unified_visible",
]


# ---------------------------------------------------------------------------------------------
# pure functions on the flat parameter vector (xi, gamma, cx, cy)
# ---------------------------------------------------------------------------------------------
def _split(params):
    return tuple(np.asarray(params, dtype=float)[..., i] for i in range(4))


def _view_limit(xi):
    """The largest d_z (mirror frame) a unified camera of parameter ``xi`` sees: min(xi, 1/xi)."""
    xi = np.asarray(xi, dtype=float)
    with np.errstate(divide="ignore"):
        return np.where(xi > 1.0, 1.0 / np.where(xi > 1.0, xi, 1.0), xi)


def unified_project(p_mirror: ArrayLike, params: ArrayLike) -> NDArray:
    """Ideal unified projection (no distortion, no visibility tests).

    Parameters
    ----------
    p_mirror : (..., 3) points in the mirror frame (any length unit).
    params : (4,) ``xi, gamma, cx, cy`` (gamma, cx, cy in px).

    Returns
    -------
    (..., 2) pixels ``c + gamma * p_xy / (xi |p| - p_z)``; meaningful where :func:`unified_visible` holds.
    """
    p = np.asarray(p_mirror, dtype=float)
    xi, gamma, cx, cy = _split(params)
    D = xi * np.linalg.norm(p, axis=-1) - p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = gamma / D
        return np.stack([cx + s * p[..., 0], cy + s * p[..., 1]], axis=-1)


def unified_visible(p_mirror: ArrayLike, params: ArrayLike) -> NDArray:
    """(...,) bool: the point is in the unified model's field of view, d_z < min(xi, 1/xi)."""
    p = np.asarray(p_mirror, dtype=float)
    xi = _split(params)[0]
    R = np.linalg.norm(p, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (R > 0) & (p[..., 2] < _view_limit(xi) * R)


def unified_lift(u: ArrayLike, xi) -> NDArray:
    """Unit rays (..., 3) in the mirror frame of unified-plane points ``u`` (..., 2); NaN outside the lift's domain.

    The point of the unit sphere that projects to ``u`` (the root cv2.omnidir's ``undistortPoints``
    takes, the far one when xi > 1): ``k = (xi + sqrt(1 + (1 - xi²)|u|²)) / (1 + |u|²)``,
    ``d = (k u, xi - k)``.
    """
    u = np.asarray(u, dtype=float)
    r2 = np.sum(u * u, axis=-1)
    disc = 1.0 + (1.0 - xi * xi) * r2
    with np.errstate(invalid="ignore"):
        k = (xi + np.sqrt(disc)) / (1.0 + r2)
    d = np.concatenate([k[..., None] * u, (xi - k)[..., None]], axis=-1)
    return np.where((disc >= 0)[..., None], d, np.nan)


def unified_unproject(q: ArrayLike, params: ArrayLike, rim_radius=None, hole_radius=None) -> NDArray:
    """Pixel -> unit ray in the mirror frame (ideal model); NaN outside the rim, in the hole or the lift's domain.

    Parameters
    ----------
    q : (..., 2) pixels.
    params : (4,) ``xi, gamma, cx, cy``.
    rim_radius, hole_radius : image radii (px) about (cx, cy) of the rim and the hole, or None.

    Returns
    -------
    (..., 3) unit rays.
    """
    q = np.asarray(q, dtype=float)
    xi, gamma, cx, cy = _split(params)
    m = q - np.stack([cx, cy], axis=-1)
    d = unified_lift(m / np.asarray(gamma)[..., None], xi)
    rho = np.linalg.norm(m, axis=-1)
    ok = np.ones(rho.shape, bool)
    if rim_radius is not None:
        ok &= rho <= rim_radius
    if hole_radius is not None:
        ok &= rho >= hole_radius
    return np.where(ok[..., None], d, np.nan)


# ---------------------------------------------------------------------------------------------
# what every model with distortion on the unified plane shares
# ---------------------------------------------------------------------------------------------
class UnifiedPlaneCamera(ChainProjection):
    """Mixin of the central models whose lens distortion acts on the unified plane (cv2.omnidir's convention).

    A family provides ``to_unified() -> (xi, gamma)``, fields ``cx, cy, hole_radius, distortion``
    and the hooks :meth:`_mirror_visible` (the family's own physics: the field of view, a point
    inside the mirror, a metric rim), :meth:`_ray_ok` (the same on rays) and ``_rim_px`` (an image
    radius of the rim, or None), plus ``_with_theta`` (:class:`~panocal.models.chain.ChainProjection`:
    the projection with its gradients on the flat vector THETA, which the calibration's solver calls).
    """

    central: ClassVar[bool] = True
    _rim_px: float | None = None

    def fitted_terms(self) -> tuple[str, ...]:
        """The optional terms this model has: radial and tangential distortion."""
        k = self.distortion
        return tuple(t for t, on in (("radial", any(k[:2])), ("tangential", any(k[2:]))) if on)

    # ---- hooks -------------------------------------------------------------------------------
    def _unified_params(self) -> NDArray:
        xi, gamma = self.to_unified()
        return np.array([xi, gamma, self.cx, self.cy])

    def _mirror_visible(self, p: NDArray) -> NDArray:
        return unified_visible(p, self._unified_params())

    def _ray_ok(self, d: NDArray) -> NDArray:
        return np.isfinite(d[..., 0])

    def _pixel_ok(self, q: NDArray) -> NDArray:
        """(...,) bool: the pixel is outside the hole and inside the rim's image radius (if any)."""
        rho = np.linalg.norm(q - [self.cx, self.cy], axis=-1)
        ok = np.isfinite(rho)
        if self.hole_radius is not None:
            ok &= rho >= self.hole_radius
        if self._rim_px is not None:
            ok &= rho <= self._rim_px
        return ok

    # ---- derived quantities -----------------------------------------------------------------
    @property
    def is_ideal(self) -> bool:
        """True when there is no lens distortion."""
        return not any(self.distortion)

    def _elevation_at(self, r_px: float, highest: bool) -> float:
        """The highest (or lowest) elevation (rad) the camera sees on the image circle of radius ``r_px``
        about (cx, cy), real pixels (distortion included; 720 azimuths)."""
        t = np.linspace(-math.pi, math.pi, 720, endpoint=False)
        q = np.stack([self.cx + r_px * np.cos(t), self.cy + r_px * np.sin(t)], axis=-1)
        d = self.unproject(q)
        eta = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
        if not np.isfinite(eta).any():  # beyond the lift's domain (xi > 1): its edge
            return math.asin(float(_view_limit(self.to_unified()[0])))
        return float(np.nanmax(eta) if highest else np.nanmin(eta))

    @property
    def hole_elevation(self) -> float:
        """Lowest elevation (rad) seen just outside the hole: the bottom of the view (-pi/2 if no hole)."""
        if not self.hole_radius:
            return -math.pi / 2
        return self._elevation_at(self.hole_radius * (1 + 1e-12) + 1e-9, highest=False)

    def opencv_params(self) -> dict:
        """cv2.omnidir parameters: ``K`` (3,3), ``xi`` (1,1), ``D`` (1,4), and ``S_cv_mirror``.

        Points go in as ``p_cv = S_cv_mirror @ p_mirror``; the distortion is already omnidir's
        (on the unified plane), so it passes through unchanged.
        """
        xi, gamma = self.to_unified()
        K = np.array([[gamma, 0.0, self.cx], [0.0, gamma, self.cy], [0.0, 0.0, 1.0]])
        return {"K": K, "xi": np.array([[xi]]), "D": np.array([list(self.distortion)], dtype=float),
                "S_cv_mirror": S_cv_mirror.copy(), "model": "omnidir"}

    def to_pycolmap(self, width: int, height: int):
        """A ``pycolmap.Camera`` of model EUCM that images ``S_cv_mirror @ p_mirror`` as this camera does.

        EUCM with beta = 1 is the unified model: alpha = xi/(1+xi), fx = fy = gamma/(1+xi); COLMAP's
        principal point is (cx + 0.5, cy + 0.5) (its pixel (0, 0) is the top-left corner). Lens
        distortion has no EUCM equivalent and raises :class:`ParameterError`.
        """
        import pycolmap  # optional: pycolmap, only for COLMAP

        if not self.is_ideal:
            raise ParameterError(f"{self.name}: only the ideal model (no distortion) maps to EUCM")
        xi, gamma = self.to_unified()
        fx = gamma / (1.0 + xi)
        return pycolmap.Camera(model="EUCM", width=int(width), height=int(height),
                               params=[fx, fx, self.cx + 0.5, self.cy + 0.5, xi / (1.0 + xi), 1.0])

    @staticmethod
    def _unified_from_pycolmap(name: str, camera) -> tuple[float, float, float, float]:
        """(xi, gamma, cx, cy) of an EUCM ``pycolmap.Camera`` (beta = 1, fx = fy)."""
        fx, fy, cx, cy, alpha, beta = (float(v) for v in camera.params)
        if not (np.isclose(beta, 1.0) and np.isclose(fx, fy) and 0.0 <= alpha < 1.0):
            raise ParameterError(f"{name}: EUCM camera must have beta = 1, fx = fy and 0 <= alpha < 1, "
                                 f"got {list(camera.params)}")
        xi = alpha / (1.0 - alpha)
        return xi, fx * (1.0 + xi), cx - 0.5, cy - 0.5

    @property
    def fold_radius(self) -> float:
        """Unified-plane radius |u| where the radial distortion folds back (d r_d / d r = 0), inf if never.

        Beyond it two directions would share a pixel: :meth:`project` and :meth:`unproject` see
        nothing there, so that the model stays one-to-one.
        """
        k1, k2 = self.distortion[:2]
        # d/dr [r (1 + k1 r² + k2 r⁴)] = 1 + 3 k1 s + 5 k2 s², s = r²
        roots = np.roots([5.0 * k2, 3.0 * k1, 1.0]) if (k1 or k2) else np.array([])
        s = [float(r.real) for r in np.atleast_1d(roots) if abs(r.imag) < 1e-12 and r.real > 0]
        return math.sqrt(min(s)) if s else math.inf

    def _in_fold(self, u: NDArray) -> NDArray:
        r_fold = self.fold_radius
        if r_fold == math.inf:
            return np.ones(u.shape[:-1], bool)
        with np.errstate(invalid="ignore"):
            return np.sum(u * u, axis=-1) < r_fold * r_fold

    # ---- projection -------------------------------------------------------------------------
    def _lens(self, q_ideal: NDArray) -> NDArray:
        """Real (distorted) pixels of ideal ones (both (..., 2))."""
        if self.is_ideal:
            return q_ideal
        c = np.array([self.cx, self.cy])
        gamma = self.to_unified()[1]
        return c + gamma * _distort((q_ideal - c) / gamma, self.distortion)

    def _unlens(self, q: NDArray) -> NDArray:
        """Ideal pixels of real ones (inverse of :meth:`_lens`, by Newton's method)."""
        if self.is_ideal:
            return q
        c = np.array([self.cx, self.cy])
        gamma = self.to_unified()[1]
        return c + gamma * _undistort((q - c) / gamma, self.distortion)

    def project_ideal(self, p_mirror: ArrayLike, check: bool = True) -> NDArray:
        """Ideal projection (no distortion), (...,3) -> (...,2), NaN where invisible when ``check``."""
        p = check_shape(p_mirror, "...,3", "p_mirror")
        q = unified_project(p, self._unified_params())
        if check:
            ok = self._mirror_visible(p) & self._pixel_ok(q)
            q = np.where(ok[..., None], q, np.nan)
        return q

    def unproject_ideal(self, q: ArrayLike) -> NDArray:
        """Ideal inverse (no distortion), (...,2) -> (...,3) unit rays from the viewpoint; NaN where nothing is seen."""
        q = check_shape(q, "...,2", "q")
        xi, gamma = self.to_unified()
        d = unified_lift((q - [self.cx, self.cy]) / gamma, xi)
        ok = self._pixel_ok(q) & self._ray_ok(d)
        return np.where(ok[..., None], d, np.nan)

    def project(self, p_mirror: ArrayLike, check: bool = True, q_init: ArrayLike | None = None) -> NDArray:
        """Pixels (..., 2) of points (..., 3) in the mirror frame.

        ``check=False`` gives the smooth formula everywhere it is defined (for optimisers);
        otherwise NaN where the point is outside the field of view (or, for a mirror, inside it or
        beyond its rim) or its pixel falls in the hole or beyond the rim's image radius.
        ``q_init`` is accepted for the common interface and ignored (the model is central).
        """
        p = check_shape(p_mirror, "...,3", "p_mirror")
        qi = unified_project(p, self._unified_params())
        q = self._lens(qi)
        if not check:
            return q
        ok = self._mirror_visible(p) & self._pixel_ok(q)
        if not self.is_ideal:
            ok &= self._in_fold((qi - [self.cx, self.cy]) / self.to_unified()[1])
        return np.where(ok[..., None], q, np.nan)

    def unproject(self, q: ArrayLike) -> NDArray:
        """Unit rays (..., 3) in the mirror frame of pixels ``q`` (..., 2); NaN where nothing is seen."""
        q = check_shape(q, "...,2", "q")
        xi, gamma = self.to_unified()
        u = (self._unlens(q) - [self.cx, self.cy]) / gamma
        d = unified_lift(u, xi)
        ok = self._pixel_ok(q) & self._ray_ok(d)
        if not self.is_ideal:
            ok &= self._in_fold(u)
        return np.where(ok[..., None], d, np.nan)

    def rays(self, q: ArrayLike) -> tuple[NDArray, NDArray]:
        """Origins (..., 3) (zero: the model is central) and unit directions (..., 3) of pixels (..., 2)."""
        d = self.unproject(q)
        return np.where(np.isnan(d), np.nan, 0.0), d



def _check_common(model) -> None:
    name = model.name
    if model.hole_radius is not None and not model.hole_radius >= 0:
        raise ParameterError(f"{name}: hole_radius must be >= 0 px, got {model.hole_radius}")
    if model.rim_radius is not None and not model.rim_radius > 0:
        raise ParameterError(f"{name}: rim_radius must be > 0, got {model.rim_radius}")
    if len(model.distortion) != 4:
        raise ParameterError(f"{name}: distortion must be (k1, k2, p1, p2), got {model.distortion}")
    object.__setattr__(model, "distortion", tuple(float(v) for v in model.distortion))


# ---------------------------------------------------------------------------------------------
# the model class
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class UnifiedCamera(UnifiedPlaneCamera, CameraModel):
    """Mei's unified model with radial-tangential distortion on the unified plane (cv2.omnidir exactly).

    Parameters
    ----------
    xi : the unified model's mirror parameter, >= 0 (1 is a paraboloid; > 1 is allowed).
    gamma : generalised focal length, px.
    cx, cy : principal point, px ((0, 0) is the centre of the top-left pixel).
    rim_radius : image radius (px) about (cx, cy) beyond which nothing is seen; None for none.
    hole_radius : image radius (px) of the central disc where the lens sees itself; None for none.
    distortion : (k1, k2, p1, p2) on the unified plane (omnidir's convention); zeros for none.

    Examples
    --------
    >>> cam = UnifiedCamera(xi=1.4, gamma=700.0, cx=639.5, cy=479.5, distortion=(0.05, 0.0, 0.0, 0.0))
    >>> q = cam.project([1.0, 0.5, -0.3])
    >>> bool(np.allclose(cam.project(cam.unproject(q)), q))
    True
    """

    name: ClassVar[str] = "unified"
    #: Intrinsics a rig calibration refines (it has no metric mirror to rescale).
    rig_intrinsics: ClassVar[tuple[str, ...]] = ("gamma", "cx", "cy")

    # ---- the calibration family (panocal.models.family; docs/maths.md §9-§11) ----------------
    calibratable: ClassVar[bool] = True
    #: the generic model comes last: it nests the physical ones and is chosen only where the data contradict them
    selection_rank: ClassVar[int] = 90
    phrase: ClassVar[str] = ("a generic central model (Mei's unified model with distortion, as cv2.omnidir): "
                             "it maps rays to pixels and claims no mirror, so it has no mirror numbers")
    claims_device: ClassVar[bool] = False
    no_size_note: ClassVar[str] = "none: the unified model is a generic central camera, with no mirror to give a size"
    base_theta: ClassVar[tuple[str, ...]] = ("xi", "gamma", "cx", "cy")
    fit_terms: ClassVar[dict[str, tuple[str, ...]]] = {"radial": ("k1", "k2"), "tangential": ("p1", "p2")}
    base_terms: ClassVar[tuple[str, ...]] = ("radial",)
    #: no device's numbers, but the model's own shape and focal length, honest as a device's are
    physical_names: ClassVar[tuple[str, ...]] = ("xi", "gamma")
    degeneracy_note: ClassVar[str] = ("the unified model's xi and its radial distortion change these images alike; "
                                      "views nearer the rim would determine them")
    theta_bounds: ClassVar[dict[str, tuple[float, float]]] = {"xi": (1e-3, 5.0), "gamma": (1e-3, math.inf)}
    #: xi > 10 is no camera: its view would be a cap of less than 6 degrees
    file_ranges: ClassVar[dict[str, tuple[float, float, bool]]] = {
        "xi": (0.0, 10.0, False), "gamma": (0.0, 1e6, True), "rim_radius": (0.0, 1e6, True),
        "hole_radius": (0.0, 1e6, False)}
    report_doc: ClassVar[dict[str, tuple[str, str]]] = {
        "xi": ("1", "Mei's unified-model parameter (cv2.omnidir xi), not a mirror's shape"),
        "gamma": ("px", "unified-model focal length"),
        "cx": ("px", "principal point x"),
        "cy": ("px", "principal point y"),
        "rim_radius": ("px", "image radius of the edge of the field of view (the rim circle)"),
        "hole_radius": ("px", "image radius of the blind centre (the lens' own reflection)"),
        "k1": ("1", "radial distortion (cv2.omnidir's, unified plane)"),
        "k2": ("1", "radial distortion (cv2.omnidir's, unified plane)"),
        "p1": ("1", "tangential distortion (cv2.omnidir's, unified plane)"),
        "p2": ("1", "tangential distortion (cv2.omnidir's, unified plane)"),
    }

    @classmethod
    def fit_template(cls, scale: float = 1.0) -> "UnifiedCamera":
        return cls(xi=0.9, gamma=500.0, cx=0.0, cy=0.0)

    def at_scale(self, scale: float, rim_px: float | None, hole_px: float | None, *,
                 rescale_extras: bool = True) -> "UnifiedCamera":
        return dataclasses.replace(self, rim_radius=float(rim_px) if rim_px else None, hole_radius=hole_px)

    def summary(self, sigma: dict[str, float]) -> str:
        sd = lambda n: sigma.get(n, float("nan"))  # noqa: E731
        dist = distortion_clause(self.distortion)
        return (f"generic central (unified) model: xi = {self.xi:.5f} ± {sd('xi'):.5f}, gamma = {self.gamma:.2f} ± "
                f"{sd('gamma'):.2f} px, c = ({self.cx:.2f}, {self.cy:.2f}) px{dist} (no mirror numbers: the data fit "
                "no hyperbolic or paraboloidal mirror at its focus)")

    def report_values(self) -> dict[str, float | None]:
        vals: dict[str, float | None] = {"xi": self.xi, "cx": self.cx, "cy": self.cy, "gamma": self.gamma,
                                         "rim_radius": self.rim_radius, "hole_radius": self.hole_radius}
        vals.update(zip(("k1", "k2", "p1", "p2"), self.distortion))
        return vals

    def report_status(self, name: str, sigma: float | None, relative: bool, rim_given: bool) -> str | None:
        return "measured (rim circle)" if name == "rim_radius" else None

    def scale_paragraph(self, note: str) -> str:
        return ("A generic central model, not a mirror. The unified model (Mei's, exactly as cv2.omnidir: xi, gamma, "
                "cx, cy and its distortion) says where each ray lands in the image, which is what the panorama, the "
                "rigs and the reconstruction need. It claims no mirror: there are no mirror numbers (no size, shape "
                "or focal length of a mirror and lens), and xi and gamma are not those of any physical mirror. The "
                "rim and hole radii are image radii (px). The calibrator uses this model when neither a hyperbolic "
                "mirror with a pinhole nor a paraboloid with a telecentric lens fits the views.")

    xi: float = param("1", "camera", doc="unified-model parameter (distance of the projection centre)")
    gamma: float = param("px", "camera", doc="generalised focal length")
    cx: float = param("px", "camera", doc="principal point x")
    cy: float = param("px", "camera", doc="principal point y")
    rim_radius: float | None = param("px", "camera", fitted=False, default=None,
                                     doc="image radius of the rim (the view's edge)")
    hole_radius: float | None = param("px", "camera", fitted=False, default=None,
                                      doc="image radius of the lens' own reflection")
    distortion: tuple[float, float, float, float] = param("1", "camera", fitted=False, default=(0.0, 0.0, 0.0, 0.0),
                                                          doc="k1, k2, p1, p2 on the unified plane")

    def check_params(self) -> None:
        if not self.xi >= 0:
            raise ParameterError(f"unified: xi must be >= 0, got {self.xi}")
        if not self.gamma > 0:
            raise ParameterError(f"unified: gamma must be > 0 px, got {self.gamma}")
        _check_common(self)

    #: A length of the mirror: none (the model claims no mirror, every distance is outside it).
    mirror_size: ClassVar[None] = None

    @property
    def _rim_px(self) -> float | None:  # type: ignore[override]
        return self.rim_radius

    def to_unified(self) -> tuple[float, float]:
        """``(xi, gamma)``: the model's own parameters."""
        return float(self.xi), float(self.gamma)

    @classmethod
    def from_unified(cls, xi: float, gamma: float, cx: float, cy: float, **options) -> UnifiedCamera:
        """Build from Mei's (xi, gamma) and the principal point (options: rim_radius, hole_radius, distortion)."""
        return cls(xi=float(xi), gamma=float(gamma), cx=float(cx), cy=float(cy), **options)

    @classmethod
    def from_pycolmap(cls, camera, **options) -> UnifiedCamera:
        """Inverse of :meth:`to_pycolmap` (requires beta = 1 and fx = fy)."""
        return cls.from_unified(*cls._unified_from_pycolmap("unified", camera), **options)

    def _with_theta(self, xi, gamma, cx, cy, k, tilt) -> UnifiedCamera:
        """:meth:`~panocal.models.chain.ChainProjection.with_theta`."""
        return dataclasses.replace(self, xi=xi, gamma=gamma, cx=cx, cy=cy, distortion=k)

    @property
    def rim_elevation(self) -> float:
        """Highest elevation (rad) seen: on the rim's image circle (distortion included), else the field of view's edge."""
        if self.rim_radius is None:
            return math.asin(float(_view_limit(self.xi)))
        return self._elevation_at(self.rim_radius * (1 - 1e-12), highest=True)

    @property
    def rim_image_radius(self) -> float:
        """Radius (px) of the view's edge in the image: the rim radius, else the lift's edge (inf for xi <= 1)."""
        if self.rim_radius is not None:
            return float(self.rim_radius)
        if self.xi > 1.0:
            return float(self.gamma / math.sqrt(self.xi * self.xi - 1.0))
        return math.inf
