"""Paraboloidal catadioptric camera: an orthographic (telecentric) lens looking into a paraboloidal mirror.

Frame (the *mirror frame* M, as for every catadioptric model): origin at the mirror's focus F, +z
along the axis pointing away from the lens. The mirror is the paraboloid

    z = (x² + y²)/(2h) - h/2,

vertex at z = -h/2, h the mirror's radius at the focus's height (metres, or 1 for a relative
size). The telecentric lens below it images the mirror orthographically along +z with
``magnification`` px per metre, so the mirror point ``x`` is seen at ``c + magnification * x_xy``.
Every ray aimed at F reflects into a ray parallel to the axis, so the camera is central (single
viewpoint F). In polar form the mirror point along the unit direction d from F is ``h / (1 - d_z) * d``
and the ideal projection is Mei's unified model with xi = 1 and gamma = magnification * h:

    q = c + gamma * d_xy / (1 - d_z),     u = (q - c)/gamma,  d = (2u, |u|² - 1) / (|u|² + 1).

Only gamma is observable from images; h fixes the metric size. Lens distortion (k1, k2, p1, p2)
acts on the unified plane u (cv2.omnidir's convention), so :meth:`ParaboloidCamera.opencv_params`
is ``K = [[gamma, 0, cx], [0, gamma, cy], [0, 0, 1]]``, ``xi = 1`` and the distortion unchanged.
The maths lives in pure functions of the flat parameter vector ``(h, magnification, cx, cy)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ParameterError
from panocal.models.base import CameraModel, param
from panocal.models.chain import distortion_clause
from panocal.models.unified import (
    UnifiedPlaneCamera,
    _check_common,
    unified_lift,
    unified_project,
)

__all__ = [
    "ParaboloidCamera",
    "paraboloid_project",
    "paraboloid_unproject",
    "paraboloid_visible",
]


def _split(params):
    return tuple(np.asarray(params, dtype=float)[..., i] for i in range(4))


def paraboloid_project(p_mirror: ArrayLike, params: ArrayLike) -> NDArray:
    """Ideal projection ``c + magnification * h * p_xy / (|p| - p_z)``, without visibility tests.

    Parameters
    ----------
    p_mirror : (..., 3) points in the mirror frame (unit of h).
    params : (4,) ``h, magnification, cx, cy`` (h in the points' unit, magnification px per that unit, cx, cy px).

    Returns
    -------
    (..., 2) pixels; meaningful where :func:`paraboloid_visible` holds.
    """
    h, mag, cx, cy = _split(params)
    return unified_project(p_mirror, np.stack(np.broadcast_arrays(1.0, mag * h, cx, cy), axis=-1))


def paraboloid_visible(p_mirror: ArrayLike, params: ArrayLike, rim_radius=None, hole_radius=None) -> NDArray:
    """(...,) bool: the ray from F meets the mirror (d_z < 1), the point is outside the mirror
    (|p| - p_z > h), the mirror point is within the rim radius (unit of h) and the pixel is outside
    the hole radius (px)."""
    p = np.asarray(p_mirror, dtype=float)
    h, _, cx, cy = _split(params)
    R = np.linalg.norm(p, axis=-1)
    D = R - p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = (R > 0) & (D > h)
        if rim_radius is not None:
            ok &= h * np.linalg.norm(p[..., :2], axis=-1) <= rim_radius * D
        if hole_radius is not None:
            q = paraboloid_project(p, params)
            ok &= np.linalg.norm(q - np.stack([cx, cy], -1), axis=-1) >= hole_radius
    return ok


def paraboloid_unproject(q: ArrayLike, params: ArrayLike, rim_radius=None, hole_radius=None) -> NDArray:
    """Pixel -> unit ray from F in the mirror frame; NaN beyond the rim (unit of h) or in the hole (px).

    Parameters
    ----------
    q : (..., 2) pixels.
    params : (4,) ``h, magnification, cx, cy``.

    Returns
    -------
    (..., 3) unit rays ``(2u, |u|² - 1)/(|u|² + 1)``, u = (q - c)/(magnification h).
    """
    q = np.asarray(q, dtype=float)
    h, mag, cx, cy = _split(params)
    m = q - np.stack([cx, cy], axis=-1)
    d = unified_lift(m / np.asarray(mag * h)[..., None], 1.0)
    rho = np.linalg.norm(m, axis=-1)
    ok = np.ones(rho.shape, bool)
    if rim_radius is not None:
        ok &= rho <= mag * rim_radius  # the mirror point is imaged orthographically
    if hole_radius is not None:
        ok &= rho >= hole_radius
    return np.where(ok[..., None], d, np.nan)


@dataclass(frozen=True)
class ParaboloidCamera(UnifiedPlaneCamera, CameraModel):
    """A telecentric lens looking along the axis of a paraboloidal mirror.

    Parameters
    ----------
    h : the mirror's radius at the focus's height (twice the focal length of the parabola), m.
    magnification : the telecentric lens' magnification, px per metre of the mirror.
    cx, cy : principal point (the axis' image), px ((0, 0) is the centre of the top-left pixel).
    rim_radius : radius of the mirror rim, m; None for an unlimited mirror.
    hole_radius : radius in px of the central disc where the lens sees itself; None for none.
    distortion : (k1, k2, p1, p2) on the unified plane u = (q_ideal - c)/gamma (omnidir's convention).

    Examples
    --------
    >>> cam = ParaboloidCamera(h=0.02, magnification=25000.0, cx=639.5, cy=639.5, rim_radius=0.03)
    >>> q = cam.project([1.0, 0.5, -0.3])
    >>> bool(np.allclose(cam.project(cam.unproject(q)), q))
    True
    """

    name: ClassVar[str] = "paraboloid"
    #: Intrinsics a rig calibration refines: h and magnification enter the images only as their
    #: product gamma, so the magnification stands for both (h keeps the metric size).
    rig_intrinsics: ClassVar[tuple[str, ...]] = ("magnification", "cx", "cy")

    # ---- the calibration family (panocal.models.family; docs/maths.md §9-§11) ----------------
    calibratable: ClassVar[bool] = True
    selection_rank: ClassVar[int] = 20
    phrase: ClassVar[str] = "a paraboloidal mirror seen by a telecentric (orthographic) lens"
    has_size: ClassVar[bool] = True
    shows_lens_reflection: ClassVar[bool | None] = True
    lens_equivalent: ClassVar[str] = "a stereographic fisheye lens (r = 2 f tan(theta/2), the same projection)"
    base_theta: ClassVar[tuple[str, ...]] = ("gamma", "cx", "cy")
    fixed_theta: ClassVar[dict[str, float]] = {"xi": 1.0}
    fit_terms: ClassVar[dict[str, tuple[str, ...]]] = {"radial": ("k1", "k2"), "tangential": ("p1", "p2")}
    theta_bounds: ClassVar[dict[str, tuple[float, float]]] = {"gamma": (1e-3, math.inf)}
    physical_names: ClassVar[tuple[str, ...]] = ("magnification",)
    degeneracy_note: ClassVar[str] = ("the telecentric lens' magnification and its radial distortion change these "
                                      "images alike; views nearer the rim would determine them")
    relative_unit: ClassVar[str] = "relative (h = 1)"

    def theta_sigmas(self, sigma: dict[str, float]) -> dict[str, float]:
        out = super().theta_sigmas(sigma)
        if "gamma" not in out and "magnification" in sigma:  # a file that kept only the magnification's
            out["gamma"] = float(sigma["magnification"]) * float(self.h)
        return out
    file_ranges: ClassVar[dict[str, tuple[float, float, bool]]] = {
        "h": (0.0, 1e3, True), "magnification": (0.0, 1e9, True), "rim_radius": (0.0, 1e3, True),
        "hole_radius": (0.0, 1e6, False)}
    report_doc: ClassVar[dict[str, tuple[str, str]]] = {
        "h": ("m", ("mirror parameter: its radius at the focus's height, "
                   "z = (x\N{SUPERSCRIPT TWO} + y\N{SUPERSCRIPT TWO}) / 2h - h/2")),
        "magnification": ("px/m", "magnification of the telecentric (orthographic) lens"),
        "gamma": ("px", "unified-model focal length, magnification x h"),
        "xi": ("1", "unified-model mirror parameter (cv2.omnidir xi): 1 for every paraboloid"),
        "cx": ("px", "principal point x"),
        "cy": ("px", "principal point y"),
        "rim_radius": ("m", "mirror rim radius"),
        "rim_image_radius": ("px", "image radius of the rim"),
        "hole_radius": ("px", "image radius of the lens' own reflection"),
        "k1": ("1", "radial distortion (unified plane)"), "k2": ("1", "radial distortion (unified plane)"),
        "p1": ("1", "tangential distortion (unified plane)"), "p2": ("1", "tangential distortion (unified plane)"),
    }

    @classmethod
    def check_prior(cls, prior) -> None:
        if prior.implied_ratio() is not None or any(getattr(prior, n) is not None for n in ("a", "b", "e")):
            raise ParameterError("a paraboloidal mirror has no a, b, e or b/a (those describe a hyperbola); give its "
                                 "size with --rim-radius")

    @classmethod
    def fit_template(cls, scale: float = 1.0) -> "ParaboloidCamera":
        return cls.from_unified(500.0, 0.0, 0.0, h=scale)

    @classmethod
    def has_prior_scale(cls, prior) -> bool:
        return prior.rim_radius is not None

    @property
    def scale_length(self) -> float:
        return float(self.h)

    def rim_mirror_radius(self, rim_px: float) -> float | None:
        """The rim's radius on the mirror (unit of h) from its image radius (px), or None."""
        d = self.unproject([self.cx + rim_px, self.cy])
        if not (np.all(np.isfinite(d)) and d[2] < 1.0):
            return None
        r = float(self.h * math.hypot(d[0], d[1]) / (1.0 - d[2]))  # the mirror point is h u, |u| = |d_xy|/(1-d_z)
        return r if math.isfinite(r) and r > 0 else None

    def scale_from_prior(self, prior, rim_px: float | None) -> float | None:
        if prior.rim_radius is None:
            return 1.0
        r_rel = self.rim_mirror_radius(rim_px) if rim_px else None
        return None if r_rel is None else float(prior.rim_radius / r_rel * self.h)

    def at_scale(self, scale: float, rim_px: float | None, hole_px: float | None, *,
                 rescale_extras: bool = True) -> "ParaboloidCamera":
        scaled = ParaboloidCamera.from_unified(self.gamma, self.cx, self.cy, h=scale, distortion=self.distortion)
        rim = scaled.rim_mirror_radius(rim_px) if rim_px else None
        return dataclasses.replace(scaled, rim_radius=rim, hole_radius=hole_px)

    def relative_note(self) -> str:
        return "h is given relative to h = 1 (and the magnification in px per unit of h)"

    def derived_numbers(self, values: dict[str, float], scale: float, absolute: bool) -> dict[str, float]:
        gamma = float(values["gamma"])
        if absolute:  # the rim fixes h = R gamma / (its image radius): h carries gamma's uncertainty
            return {"h": scale * gamma / self.gamma, "magnification": self.magnification}
        return {"h": scale, "magnification": gamma / scale}

    def summary(self, sigma: dict[str, float]) -> str:
        sd = lambda n: sigma.get(n, float("nan"))  # noqa: E731
        dist = distortion_clause(self.distortion)
        return (f"paraboloid mirror h = {self.h:.6g} ± {sd('h'):.2g}, telecentric lens magnification "
                f"{self.magnification:.6g} ± {sd('magnification'):.2g} px per unit of h "
                f"(gamma = {self.gamma:.2f} px), c = ({self.cx:.2f}, {self.cy:.2f}) px{dist}")

    def datasheet_prior(self, relative: bool, fixed: dict[str, str]) -> dict[str, float]:
        return {}

    def report_values(self) -> dict[str, float | None]:
        vals: dict[str, float | None] = {"xi": 1.0, "cx": self.cx, "cy": self.cy, "gamma": self.gamma, "h": self.h,
                                         "magnification": self.magnification, "rim_radius": self.rim_radius}
        vals["rim_image_radius"] = float(self.rim_image_radius) if self.rim_radius is not None else None
        vals["hole_radius"] = self.hole_radius
        vals.update(zip(("k1", "k2", "p1", "p2"), self.distortion))
        return vals

    def report_unit(self, name: str, unit: str, relative: bool) -> str:
        if relative and unit == "m":
            return self.relative_unit
        if relative and unit == "px/m":
            return "px per h: " + self.relative_unit
        return unit

    def report_status(self, name: str, sigma: float | None, relative: bool, rim_given: bool) -> str | None:
        if name == "h":
            if relative:
                return "set to 1 (relative scale, no datasheet value)"
            return "given (datasheet)" if sigma == 0 else "derived (datasheet scale)"
        if name == "magnification":
            return "derived (gamma / h)"
        if name == "xi":
            return "1 by the family (a paraboloid)"
        if name == "gamma":
            return "fitted"
        if name == "rim_radius":
            return "given (datasheet)" if rim_given else "measured (rim circle)"
        return None

    def scale_paragraph(self, note: str) -> str:
        return (f"Scale: {note}. A paraboloidal mirror seen by a telecentric lens is central with xi = 1: images "
                "determine gamma = magnification \N{MULTIPLICATION SIGN} h, cx and cy, not h and the magnification "
                "apart; the absolute h comes from a datasheet value (the rim radius), and without one h = 1 and the "
                "magnification is in px per h.")

    h: float = param("m", "mirror", doc="mirror radius at the focus's height")
    magnification: float = param("px/m", "camera", doc="telecentric lens magnification")
    cx: float = param("px", "camera", doc="principal point x")
    cy: float = param("px", "camera", doc="principal point y")
    rim_radius: float | None = param("m", "mirror", fitted=False, default=None, doc="mirror rim radius")
    hole_radius: float | None = param("px", "camera", fitted=False, default=None,
                                      doc="image radius of the lens' own reflection")
    distortion: tuple[float, float, float, float] = param("1", "camera", fitted=False, default=(0.0, 0.0, 0.0, 0.0),
                                                          doc="k1, k2, p1, p2 on the unified plane")

    def check_params(self) -> None:
        if not self.h > 0:
            raise ParameterError(f"paraboloid: h must be > 0, got {self.h}")
        if not self.magnification > 0:
            raise ParameterError(f"paraboloid: magnification must be > 0 px/m, got {self.magnification}")
        _check_common(self)

    # ---- hooks of UnifiedPlaneCamera ----------------------------------------------------------
    def _mirror_visible(self, p: NDArray) -> NDArray:
        return paraboloid_visible(p, self.params, self.rim_radius, None)

    def _ray_ok(self, d: NDArray) -> NDArray:
        ok = np.isfinite(d[..., 0])
        if self.rim_radius is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                ok &= self.h * np.linalg.norm(d[..., :2], axis=-1) <= self.rim_radius * (1.0 - d[..., 2])
        return ok

    def _with_theta(self, xi, gamma, cx, cy, k, tilt) -> ParaboloidCamera:
        """:meth:`~panocal.models.chain.ChainProjection.with_theta` (xi must be 1; h, the size, kept)."""
        if xi != 1.0:
            raise ParameterError(f"paraboloid: theta's xi must be 1 (a paraboloid), got {xi}")
        return dataclasses.replace(self, magnification=gamma / self.h, cx=cx, cy=cy, distortion=k)

    # ---- derived quantities -----------------------------------------------------------------
    @property
    def mirror_size(self) -> float:
        """A length of the mirror, in the model's length unit (h): what "far outside the mirror" is scaled by."""
        return float(self.h)

    @property
    def gamma(self) -> float:
        """Generalised focal length of the equivalent unified model, magnification * h, px."""
        return float(self.magnification * self.h)

    def to_unified(self) -> tuple[float, float]:
        """``(xi, gamma) = (1, magnification * h)`` of Mei's unified model (cv2.omnidir)."""
        return 1.0, self.gamma

    @classmethod
    def from_unified(cls, gamma: float, cx: float, cy: float, *, h: float | None = None,
                     **options) -> ParaboloidCamera:
        """Build from the unified model's gamma (xi = 1); h fixes the mirror's size (default 1, relative)."""
        h = 1.0 if h is None else float(h)
        return cls(h=h, magnification=float(gamma) / h, cx=float(cx), cy=float(cy), **options)

    @classmethod
    def from_pycolmap(cls, camera, *, h: float | None = None, **options) -> ParaboloidCamera:
        """Inverse of :meth:`to_pycolmap` (requires EUCM with alpha = 0.5, beta = 1, fx = fy)."""
        xi, gamma, cx, cy = cls._unified_from_pycolmap("paraboloid", camera)
        if not np.isclose(xi, 1.0, rtol=0, atol=1e-9):
            raise ParameterError(f"paraboloid: EUCM camera must have alpha = 0.5 (xi = 1), got alpha = "
                                 f"{float(camera.params[4])}")
        return cls.from_unified(gamma, cx, cy, h=h, **options)

    @property
    def rim_elevation(self) -> float:
        """Elevation (rad), seen from F, of the rim: the top of what the mirror sees (pi/2 if unlimited)."""
        if self.rim_radius is None:
            return math.pi / 2
        r = self.rim_radius
        return math.atan2(r * r / (2.0 * self.h) - self.h / 2.0, r)

    @property
    def rim_image_radius(self) -> float:
        """Radius (px) of the rim circle in the image (ideal model): magnification * rim_radius (inf if unlimited)."""
        return math.inf if self.rim_radius is None else float(self.magnification * self.rim_radius)
