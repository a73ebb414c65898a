"""Hyperbolic catadioptric camera: a pinhole looking into a hyperboloidal mirror (docs/maths.md §1, §2).

Frame (the *mirror frame* M): origin at the mirror focus F, +z along the mirror axis pointing away
from the lens; the lens centre is C = (0, 0, -2e). The mirror is the upper sheet of

    (x² + y²)/a² - (z + e)²/b² = -1,   e = sqrt(a² + b²),

a the conjugate and b the transverse semi-axis. Image axes are parallel to the frame's x and y axes;
pixel (0, 0) is the centre of the top-left pixel. Only the ratio b/a (equivalently xi) and f, cx,
cy are observable from images; a, b, e carry whatever length unit the user gives them (metres when
a datasheet value is known, see docs/maths.md §2).

The maths lives in pure functions of a flat parameter vector ``(a, b, f, cx, cy)`` so an optimiser
can pass its state straight in; :class:`HyperbolicCamera` wraps them.

Beyond the ideal central model, :class:`HyperbolicCamera` optionally carries

* radial-tangential lens distortion ``(k1, k2, p1, p2)`` on the pinhole's normalised coordinates
  (OpenCV's convention); the camera stays central;
* a mirror-to-camera misalignment ``(rx, ry, tx, ty, tz)``: the lens is tilted by rx about x then
  ry about y and displaced by (tx, ty, tz) from the second focus. The camera is then *non-central*:
  :meth:`HyperbolicCamera.rays` traces pixels exactly and :meth:`HyperbolicCamera.project` solves
  for the reflection point by Gauss-Newton.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ParameterError, check_shape
from panocal.models.base import CameraModel, param
from panocal.models.chain import ChainProjection, _rot_xy, distortion_clause

__all__ = [
    "MAX_TILT",
    "XI_LIMIT",
    "HyperbolicCamera",
    "S_cv_mirror",
    "hyperbolic_project",
    "hyperbolic_unproject",
    "unified_from_hyperbolic",
    "hyperbolic_from_unified",
]

#: The reflection that maps mirror-frame points to OpenCV-omnidir / COLMAP camera points,
#: ``p_cv = S_cv_mirror @ p_mirror`` (and rays back with the same matrix). It is not a rotation:
#: the mirror image has the opposite parity of a perspective image (docs/maths.md §2).
S_cv_mirror = np.diag([1.0, 1.0, -1.0])
#: rad: the largest lens tilt a calibration considers (beyond, a tilt imitates some other defect)
MAX_TILT = math.radians(3.0)
#: a hyperbolic xi above this is a paraboloid in all but name: f and b/a describe no mirror (docs/maths.md §9)
XI_LIMIT = 1.0 - 1e-4
#: 1-sigma of the lens centre's distance from the mirror's second focus, along the axis, as a
#: fraction of the conjugate semi-axis a: the stated prior a hyperbola's f and b/a carry where no lens
#: offset is fitted (docs/maths.md §12, "an unseen lens offset"); 5 % of a is 1 mm on a 20 mm mirror
LENS_OFFSET_SIGMA = 0.05


# ---------------------------------------------------------------------------------------------
# pure functions on the flat parameter vector (a, b, f, cx, cy)
# ---------------------------------------------------------------------------------------------
def _split(params):
    a, b, f, cx, cy = (np.asarray(params, dtype=float)[..., i] for i in range(5))
    return a, b, f, cx, cy


def hyperbolic_project(p_mirror: ArrayLike, params: ArrayLike) -> NDArray:
    """Ideal projection, eq. (9) corrected, without visibility tests.

    Parameters
    ----------
    p_mirror : (..., 3) points in the mirror frame (any length unit).
    params : (5,) ``a, b, f, cx, cy`` (a, b in the points' unit; f, cx, cy in px).

    Returns
    -------
    (..., 2) pixels. Meaningful only where :func:`hyperbolic_visible` holds.
    """
    p = np.asarray(p_mirror, dtype=float)
    a, b, f, cx, cy = _split(params)
    e = np.sqrt(a * a + b * b)
    R = np.linalg.norm(p, axis=-1)
    D = 2.0 * b * e * R - (e * e + b * b) * p[..., 2]
    s = f * a * a / D
    return np.stack([cx + s * p[..., 0], cy + s * p[..., 1]], axis=-1)


def hyperbolic_visible(p_mirror: ArrayLike, params: ArrayLike, rim_radius=None, hole_radius=None) -> NDArray:
    """The four visibility conditions of docs/maths.md §1, (...,) bool.

    (i) the ray F->X meets the mirror (bR - eZ > 0); (ii) X is outside the mirror (lambda < 1);
    (iii) the mirror point is within the rim radius; (iv) the pixel is outside the hole radius (px).
    """
    p = np.asarray(p_mirror, dtype=float)
    a, b, f, cx, cy = _split(params)
    e = np.sqrt(a * a + b * b)
    R = np.linalg.norm(p, axis=-1)
    den = b * R - e * p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = (den > 0) & (R > 0)
        lam = np.where(ok, a * a / np.where(ok, den, 1.0), np.inf)
        ok &= lam < 1.0
        if rim_radius is not None:
            ok &= lam * np.linalg.norm(p[..., :2], axis=-1) <= rim_radius
        if hole_radius is not None:
            q = hyperbolic_project(p, params)
            ok &= np.linalg.norm(q - np.stack([cx, cy], -1), axis=-1) >= hole_radius
    return ok


def hyperbolic_unproject(q: ArrayLike, params: ArrayLike, rim_radius=None, hole_radius=None) -> NDArray:
    """Pixel -> unit ray from F in the mirror frame, eqs. (10) and (12); NaN where no mirror is seen.

    Parameters
    ----------
    q : (..., 2) pixels.
    params : (5,) ``a, b, f, cx, cy``.
    rim_radius : mirror rim radius (unit of a, b) or None.
    hole_radius : radius (px) of the central disc where the lens sees itself, or None.

    Returns
    -------
    (..., 3) unit rays in the mirror frame.
    """
    q = np.asarray(q, dtype=float)
    a, b, f, cx, cy = _split(params)
    e = np.sqrt(a * a + b * b)
    m = q - np.stack([cx, cy], axis=-1)
    rho = np.linalg.norm(m, axis=-1)
    N = np.sqrt(rho * rho + f * f)
    den = e * f - b * N
    ok = den > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = a * a / den
        x = np.concatenate([lam[..., None] * m, (lam * f - 2.0 * e)[..., None]], axis=-1)
        if rim_radius is not None:
            ok &= lam * rho <= rim_radius
        if hole_radius is not None:
            ok &= rho >= hole_radius
        d = x / np.linalg.norm(x, axis=-1, keepdims=True)
    return np.where(ok[..., None], d, np.nan)


def unified_from_hyperbolic(a, b, f):
    """(xi, gamma) of Mei's unified model (cv2.omnidir) for mirror (a, b) and focal length f (px)."""
    e = np.sqrt(a * a + b * b)
    c2 = e * e + b * b
    return 2.0 * b * e / c2, f * a * a / c2


def hyperbolic_from_unified(xi, gamma, *, a=None, b=None, e=None):
    """(a, b, f) from (xi, gamma) given one metric mirror dimension (a, b or e; default b = 1).

    docs/maths.md §2: eps = (1 + sqrt(1 - xi²))/xi, b/a = 1/sqrt(eps² - 1), f = gamma/sqrt(1 - xi²).
    """
    if not 0.0 < xi < 1.0:
        raise ParameterError(f"hyperbolic: xi must be in (0, 1) for a hyperbolic mirror, got {xi}")
    if sum(v is not None for v in (a, b, e)) > 1:
        raise ParameterError("hyperbolic: give at most one of a, b, e to fix the mirror's size")
    s = math.sqrt(1.0 - xi * xi)
    eps = (1.0 + s) / xi
    b_over_a = 1.0 / math.sqrt(eps * eps - 1.0)
    if a is not None:
        b = a * b_over_a
    elif e is not None:
        b = e / eps
    elif b is None:
        b = 1.0
    return b / b_over_a, b, gamma / s


# ---------------------------------------------------------------------------------------------
# distortion and misalignment helpers
# ---------------------------------------------------------------------------------------------
def _distort(xn: NDArray, k: NDArray) -> NDArray:
    """Radial-tangential distortion of normalised coordinates (..., 2) with k = (k1, k2, p1, p2)."""
    k1, k2, p1, p2 = k
    x, y = xn[..., 0], xn[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    return np.stack([x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                     y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], axis=-1)


def _undistort(xd: NDArray, k: NDArray, iters: int = 20) -> NDArray:
    """Invert :func:`_distort` by Newton's method (..., 2); stops once the steps are below 1e-15."""
    k1, k2, p1, p2 = k
    if not (k1 or k2 or p1 or p2):
        return np.array(xd, dtype=float, copy=True)
    xn = xd.copy()
    for _ in range(iters):
        x, y = xn[..., 0], xn[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + k1 * r2 + k2 * r2 * r2
        dr = 2 * k1 + 4 * k2 * r2  # 2 d(radial)/d(r2), so that d(radial)/dx = dr x
        J00 = radial + x * dr * x + 2 * p1 * y + 6 * p2 * x
        J01 = x * dr * y + 2 * p1 * x + 2 * p2 * y
        J10 = y * dr * x + 2 * p1 * x + 2 * p2 * y
        J11 = radial + y * dr * y + 6 * p1 * y + 2 * p2 * x
        r = _distort(xn, k) - xd
        det = J00 * J11 - J01 * J10
        step = np.stack([(J11 * r[..., 0] - J01 * r[..., 1]) / det, (-J10 * r[..., 0] + J00 * r[..., 1]) / det], axis=-1)
        xn = xn - step
        size = np.abs(step)
        if not size[np.isfinite(size)].max(initial=0.0) > 1e-15:  # converged (a NaN pixel's steps aside)
            break
    return xn


# ---------------------------------------------------------------------------------------------
# the model class
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HyperbolicCamera(ChainProjection, CameraModel):
    """A pinhole at the second focus of a hyperboloidal mirror.

    Parameters
    ----------
    a, b : mirror semi-axes (conjugate, transverse), in metres or any length unit.
    f : focal length of the pinhole, px.
    cx, cy : principal point, px ((0, 0) is the centre of the top-left pixel).
    rim_radius : radius of the mirror rim (unit of a, b); None for an unlimited mirror.
    hole_radius : radius in px of the central disc where the lens sees itself; None for none.
    distortion : (k1, k2, p1, p2) radial-tangential lens distortion, on the pinhole's normalised
        coordinates; zeros for none.
    misalignment : (rx, ry, tx, ty, tz): lens tilt (rad) about x then y, and offset of the lens
        centre from the second focus (unit of a, b); zeros for a perfectly mounted lens.

    Examples
    --------
    >>> cam = HyperbolicCamera(a=0.03, b=0.025, f=1500.0, cx=639.5, cy=639.5)
    >>> q = cam.project([1.0, 0.5, -0.3])
    >>> bool(np.allclose(cam.project(cam.unproject(q)), q))
    True
    """

    name: ClassVar[str] = "hyperbolic"
    #: Intrinsics a rig calibration refines: f, the principal point and the shape b/a (a held).
    rig_intrinsics: ClassVar[tuple[str, ...]] = ("f", "cx", "cy", "b")

    a: float = param("m", "mirror", doc="conjugate semi-axis")
    b: float = param("m", "mirror", doc="transverse semi-axis")
    f: float = param("px", "camera", doc="focal length of the lens")
    cx: float = param("px", "camera", doc="principal point x")
    cy: float = param("px", "camera", doc="principal point y")
    rim_radius: float | None = param("m", "mirror", fitted=False, default=None, doc="mirror rim radius")
    hole_radius: float | None = param("px", "camera", fitted=False, default=None,
                                      doc="image radius of the lens' own reflection")
    distortion: tuple[float, float, float, float] = param("1", "camera", fitted=False, default=(0.0, 0.0, 0.0, 0.0),
                                                          doc="k1, k2, p1, p2 on normalised pinhole coordinates")
    misalignment: tuple[float, float, float, float, float] = param(
        "rad,rad,m,m,m", "camera", fitted=False, default=(0.0, 0.0, 0.0, 0.0, 0.0),
        doc="lens tilt rx, ry and offset tx, ty, tz from the second focus")

    def check_params(self) -> None:
        if not (self.a > 0 and self.b > 0):
            raise ParameterError(f"hyperbolic: a and b must be > 0, got a={self.a}, b={self.b}")
        if not self.f > 0:
            raise ParameterError(f"hyperbolic: f must be > 0 px, got {self.f}")
        if self.rim_radius is not None and not self.rim_radius > 0:
            raise ParameterError(f"hyperbolic: rim_radius must be > 0, got {self.rim_radius}")
        if self.hole_radius is not None and not self.hole_radius >= 0:
            raise ParameterError(f"hyperbolic: hole_radius must be >= 0 px, got {self.hole_radius}")
        if len(self.distortion) != 4:
            raise ParameterError(f"hyperbolic: distortion must be (k1, k2, p1, p2), got {self.distortion}")
        if len(self.misalignment) != 5:
            raise ParameterError(f"hyperbolic: misalignment must be (rx, ry, tx, ty, tz), got {self.misalignment}")
        object.__setattr__(self, "distortion", tuple(float(v) for v in self.distortion))
        object.__setattr__(self, "misalignment", tuple(float(v) for v in self.misalignment))

    # ---- derived quantities -----------------------------------------------------------------
    @property
    def e(self) -> float:
        """Half the focal distance, sqrt(a² + b²)."""
        return math.hypot(self.a, self.b)

    @property
    def is_ideal(self) -> bool:
        """True when there is no lens distortion and no misalignment."""
        return not any(self.distortion) and not any(self.misalignment)

    @property
    def central(self) -> bool:  # type: ignore[override]
        """True unless the lens centre is offset from the second focus (a tilt alone keeps it central)."""
        return not any(self.misalignment[2:])

    def derived_values(self):
        return {"mirror": {"e": self.e}}

    @property
    def mirror_size(self) -> float:
        """A length of the mirror, in the model's length unit (e): what "far outside the mirror" is scaled by."""
        return self.e

    @property
    def asymptote_elevation(self) -> float:
        """Highest elevation (rad) any mirror point can show: arctan(b/a) (condition (i))."""
        return math.atan2(self.b, self.a)

    @property
    def rim_elevation(self) -> float:
        """Elevation (rad), seen from F, of the rim: the top of what the mirror sees."""
        if self.rim_radius is None:
            return self.asymptote_elevation
        r = self.rim_radius
        return math.atan2(-self.e + self.b * math.sqrt(1.0 + r * r / (self.a * self.a)), r)

    @property
    def hole_elevation(self) -> float:
        """Elevation (rad) at the hole radius: the bottom of what the mirror sees (-pi/2 if no hole)."""
        if not self.hole_radius:
            return -math.pi / 2
        # just outside the hole: cx + r - cx can round to below r
        d = self.unproject_ideal([self.cx + self.hole_radius * (1 + 1e-12) + 1e-9, self.cy])
        return math.atan2(d[2], math.hypot(d[0], d[1]))

    @property
    def rim_image_radius(self) -> float:
        """Radius (px) of the rim circle in the image (ideal model)."""
        eta = self.rim_elevation
        q = self.project_ideal([math.cos(eta), 0.0, math.sin(eta)], check=False)
        return float(q[0] - self.cx)

    def to_unified(self) -> tuple[float, float]:
        """``(xi, gamma)`` of Mei's unified model, as used by ``cv2.omnidir``.

        Use them with ``K = [[gamma, 0, cx], [0, gamma, cy], [0, 0, 1]]`` on points
        ``S_cv_mirror @ p_mirror``; :meth:`opencv_params` gives all of it.
        """
        xi, gamma = unified_from_hyperbolic(self.a, self.b, self.f)
        return float(xi), float(gamma)

    @classmethod
    def from_unified(cls, xi: float, gamma: float, cx: float, cy: float, *, a=None, b=None, e=None,
                     **options) -> "HyperbolicCamera":
        """Build from Mei's (xi, gamma); one of a, b, e fixes the mirror's size (default b = 1)."""
        a_, b_, f = hyperbolic_from_unified(xi, gamma, a=a, b=b, e=e)
        return cls(a=a_, b=b_, f=f, cx=cx, cy=cy, **options)

    #: the distortion and the tilt act on the pinhole's normalised plane (docs/maths.md §11)
    chain_pinhole: ClassVar[bool] = True

    # ---- the calibration family (panocal.models.family; docs/maths.md §2, §9-§11) --------------
    calibratable: ClassVar[bool] = True
    selection_rank: ClassVar[int] = 10
    phrase: ClassVar[str] = "a hyperbolic mirror seen by a pinhole lens at its second focus"
    has_size: ClassVar[bool] = True
    shows_lens_reflection: ClassVar[bool | None] = True
    # a pinhole at the focus makes the unified projection of xi < 1 (docs/maths.md §2), which a lens can
    # have as well (the Mei fisheye model): sweep cameras 19227, 19387 and 19397, fisheyes of 157-199
    # degrees called a hyperbola, Kannala-Brandt 24-55 % worse held out and not named
    lens_equivalent: ClassVar[str] = ("a fisheye lens of the unified projection (r = gamma sin(theta) / (xi + "
                                      "cos(theta)), the same projection)")
    base_theta: ClassVar[tuple[str, ...]] = ("xi", "gamma", "cx", "cy")
    #: radial distortion frees k1 alone with ξ free: k1 and k2 with ξ are degenerate (docs/maths.md §2);
    #: with ξ fixed by the datasheet both are fitted (:meth:`term_names`)
    fit_terms: ClassVar[dict[str, tuple[str, ...]]] = {
        "tilt": ("tilt_x", "tilt_y"), "radial": ("k1",), "tangential": ("p1", "p2"),
        "offset": ("offset_x", "offset_y", "offset_z")}
    metric_terms: ClassVar[tuple[str, ...]] = ("offset",)
    extra_names: ClassVar[tuple[str, ...]] = ("offset_x", "offset_y", "offset_z")
    theta_bounds: ClassVar[dict[str, tuple[float, float]]] = {
        "xi": (1e-3, 1.0 - 1e-6), "gamma": (1e-3, math.inf),
        "tilt_x": (-MAX_TILT, MAX_TILT), "tilt_y": (-MAX_TILT, MAX_TILT)}
    physical_names: ClassVar[tuple[str, ...]] = ("f", "b_over_a")
    physical_bounds: ClassVar[dict[str, tuple[float, float]]] = {"xi": (1e-3, XI_LIMIT)}
    degeneracy_note: ClassVar[str] = (
        "the mirror's shape (b/a, xi) and the lens' radial distortion change these images alike (docs/maths.md "
        "§2); the datasheet's b/a (--mirror-ratio) or views nearer the rim would determine them")
    relative_unit: ClassVar[str] = "relative (b = 1)"

    def theta_sigmas(self, sigma: dict[str, float]) -> dict[str, float]:
        out = super().theta_sigmas(sigma)
        if "gamma" not in out and "f" in sigma:  # a file that kept only f's: gamma = f sqrt(1 - xi²)
            out["gamma"] = float(sigma["f"]) * math.sqrt(max(1.0 - self.to_unified()[0] ** 2, 0.0))
        return out
    report_doc: ClassVar[dict[str, tuple[str, str]]] = {
        "xi": ("1", "unified-model mirror parameter (cv2.omnidir xi)"),
        "b_over_a": ("1", "mirror shape b/a (transverse over conjugate semi-axis)"),
        "f": ("px", "focal length of the lens"),
        "cx": ("px", "principal point x"),
        "cy": ("px", "principal point y"),
        "gamma": ("px", "unified-model focal length f sqrt(1 - xi^2)"),
        "a": ("m", "mirror conjugate semi-axis"),
        "b": ("m", "mirror transverse semi-axis"),
        "e": ("m", "mirror half focal distance sqrt(a^2 + b^2)"),
        "rim_radius": ("m", "mirror rim radius"),
        "rim_image_radius": ("px", "image radius of the rim"),
        "hole_radius": ("px", "image radius of the lens' own reflection"),
        "k1": ("1", "radial distortion (pinhole plane)"), "k2": ("1", "radial distortion (pinhole plane)"),
        "p1": ("1", "tangential distortion (pinhole plane)"), "p2": ("1", "tangential distortion (pinhole plane)"),
        "tilt_x": ("rad", "lens tilt about x"), "tilt_y": ("rad", "lens tilt about y"),
        "offset_x": ("m", "lens offset from the second focus, x"), "offset_y": ("m", "lens offset, y"),
        "offset_z": ("m", "lens offset, z"),
    }

    @classmethod
    def term_names(cls, term: str, fixed: set[str]) -> tuple[str, ...]:
        if term == "radial" and "xi" in fixed:  # the datasheet's b/a holds xi: k1 and k2 are determined
            return ("k1", "k2")
        return cls.fit_terms[term]

    @classmethod
    def prior_theta(cls, prior) -> dict[str, tuple[float, str]]:
        ratio = prior.implied_ratio()
        if ratio is None:
            return {}
        xi = float(unified_from_hyperbolic(1.0, ratio, 1.0)[0])
        return {"xi": (xi, f"from the datasheet b/a = {ratio:.6g} (xi = {xi:.6g})")}

    @classmethod
    def fit_template(cls, scale: float = 1.0) -> "HyperbolicCamera":
        return cls.from_unified(0.9, 500.0, 0.0, 0.0, b=scale)

    def with_extras(self, values: dict[str, float]) -> "HyperbolicCamera":
        off = tuple(float(values.get(n, v)) for n, v in zip(self.extra_names, self.misalignment[2:]))
        return dataclasses.replace(self, misalignment=(*self.misalignment[:2], *off))

    def extras(self) -> dict[str, float]:
        return dict(zip(self.extra_names, (float(v) for v in self.misalignment[2:])))

    def fitted_values(self) -> dict[str, float]:
        """θ's entries and the offsets; also for a non-central model, which has no chain (``theta``)."""
        xi, gamma = self.to_unified()
        return {"xi": xi, "gamma": gamma, "cx": float(self.cx), "cy": float(self.cy),
                **dict(zip(("k1", "k2", "p1", "p2"), (float(v) for v in self.distortion))),
                **dict(zip(("tilt_x", "tilt_y"), (float(v) for v in self.misalignment[:2]))), **self.extras()}

    def fitted_terms(self) -> tuple[str, ...]:
        k, mis = self.distortion, self.misalignment
        return tuple(t for t, on in (("tilt", any(mis[:2])), ("radial", any(k[:2])), ("tangential", any(k[2:])),
                                     ("offset", any(mis[2:]))) if on)

    @classmethod
    def has_prior_scale(cls, prior) -> bool:
        return bool(prior.has_scale)

    @property
    def scale_length(self) -> float:
        return float(self.b)

    def rim_mirror_radius(self, rim_px: float) -> float | None:
        """The rim's radius on the mirror (the model's length unit) from its image radius (px), or None."""
        d = self.unproject_ideal([self.cx + rim_px, self.cy])
        if not np.all(np.isfinite(d)):
            return None
        lam = self.a**2 / (self.b - self.e * d[2])
        r = float(lam * math.hypot(d[0], d[1]))
        return r if math.isfinite(r) and r > 0 else None

    def scale_from_prior(self, prior, rim_px: float | None) -> float | None:
        if prior.b is not None:
            return float(prior.b)
        if prior.a is not None:
            return float(prior.a * self.b / self.a)
        if prior.e is not None:
            return float(prior.e * self.b / self.e)
        if prior.rim_radius is not None:
            r_rel = self.rim_mirror_radius(rim_px) if rim_px else None
            return None if r_rel is None else float(prior.rim_radius / r_rel * self.b)
        return 1.0

    def at_scale(self, scale: float, rim_px: float | None, hole_px: float | None, *,
                 rescale_extras: bool = True) -> "HyperbolicCamera":
        k = scale / self.b
        mis = list(self.misalignment)
        if rescale_extras:
            mis[2:] = [v * k for v in mis[2:]]
        scaled = HyperbolicCamera(a=self.a * k, b=self.b * k, f=self.f, cx=self.cx, cy=self.cy,
                                  distortion=self.distortion, misalignment=tuple(mis))
        rim = scaled.rim_mirror_radius(rim_px) if rim_px else None
        return dataclasses.replace(scaled, rim_radius=rim, hole_radius=hole_px)

    def relative_note(self) -> str:
        return "a, b, e are given relative to b = 1"

    def derived_numbers(self, values: dict[str, float], scale: float, absolute: bool) -> dict[str, float]:
        a, bb, f = hyperbolic_from_unified(float(values["xi"]), float(values["gamma"]), b=scale)
        return {"f": f, "b_over_a": bb / a, "a": a, "b": bb, "e": math.hypot(a, bb)}

    assumption_note: ClassVar[str] = (
        f"f and b/a assume the lens' centre at the mirror's second focus, within {100 * LENS_OFFSET_SIGMA:.0f} % of a "
        "(1 sigma) along the axis: an offset there reads as another b/a in these images, and the datasheet's b/a "
        "(--mirror-ratio) would determine it")

    def assumed_covariance(self, values: dict[str, float], names: list[str], terms: tuple[str, ...]) -> NDArray | None:
        """The lens' unseen axial offset (:data:`LENS_OFFSET_SIGMA`) as a covariance of the fitted xi and
        gamma, where no offset is fitted and xi is free (docs/maths.md §12)."""
        if "offset" in terms or "xi" not in names or "gamma" not in names:
            return None
        d = offset_direction(float(values["xi"]), float(values["gamma"]))
        if d is None:
            return None
        v = np.zeros(len(names))
        v[names.index("xi")], v[names.index("gamma")] = d
        return LENS_OFFSET_SIGMA ** 2 * np.outer(v, v)

    def summary(self, sigma: dict[str, float]) -> str:
        sd = lambda n: sigma.get(n, float("nan"))  # noqa: E731
        dist = distortion_clause(self.distortion)
        xi, _ = self.to_unified()
        return (f"f = {self.f:.2f} ± {sd('f'):.2f} px, b/a = {self.b / self.a:.5f} ± {sd('b_over_a'):.5f} "
                f"(xi = {xi:.5f}), c = ({self.cx:.2f}, {self.cy:.2f}) px{dist}")

    def physical_problems(self) -> list[str]:
        xi, _ = self.to_unified()
        if xi > XI_LIMIT:
            return [f"xi = {xi:.6f} ran to its limit 1, where f and b/a go to infinity: these are not the numbers "
                    "of a hyperbolic mirror seen by a pinhole at its focus (the images look paraboloidal or "
                    "distorted); run without model flags to let the calibrator choose the model, or use "
                    "--model paraboloid or --model unified"]
        return []

    def datasheet_prior(self, relative: bool, fixed: dict[str, str]) -> dict[str, float]:
        ratio = self.b / self.a if str(fixed.get("xi", "")).startswith("from the datasheet") else None
        return {"b": None if relative else float(self.b), "b_over_a": ratio}

    def report_values(self) -> dict[str, float | None]:
        xi, gamma = self.to_unified()
        vals: dict[str, float | None] = {"xi": xi, "b_over_a": self.b / self.a, "f": self.f, "cx": self.cx,
                                         "cy": self.cy, "gamma": gamma, "a": self.a, "b": self.b, "e": self.e,
                                         "rim_radius": self.rim_radius}
        try:
            vals["rim_image_radius"] = float(self.rim_image_radius) if self.rim_radius is not None else None
        except (ArithmeticError, ValueError):  # a rim the model cannot image
            vals["rim_image_radius"] = None
        vals["hole_radius"] = self.hole_radius
        vals.update(zip(("k1", "k2", "p1", "p2"), self.distortion))
        vals.update(zip(("tilt_x", "tilt_y", "offset_x", "offset_y", "offset_z"), self.misalignment))
        return vals

    def report_status(self, name: str, sigma: float | None, relative: bool, rim_given: bool) -> str | None:
        if name in ("a", "b", "e") and not relative:  # one datasheet value sets the size
            return "given (datasheet)" if sigma == 0 else "derived"
        if name == "rim_radius":
            return "given (datasheet)" if rim_given else "measured (rim circle)"
        return None

    def scale_paragraph(self, note: str) -> str:
        return (f"Scale: {note}. Images determine only the mirror's shape b/a (equivalently xi), f, cx and cy; "
                "the absolute size of a, b and e comes from a datasheet value (docs/maths.md §2).")

    def _with_theta(self, xi, gamma, cx, cy, k, tilt) -> "HyperbolicCamera":
        """:meth:`~panocal.models.chain.ChainProjection.with_theta`: b (the size) and the offset kept."""
        a, b, f = hyperbolic_from_unified(xi, gamma, b=self.b)
        return dataclasses.replace(self, a=a, b=b, f=f, cx=cx, cy=cy, distortion=k,
                                   misalignment=(*tilt, *self.misalignment[2:]))

    def opencv_params(self) -> dict:
        """cv2.omnidir parameters: ``K`` (3,3), ``xi`` (1,1), ``D`` (1,4), and ``S_cv_mirror``.

        Points go in as ``p_cv = S_cv_mirror @ p_mirror``. The distortion coefficients are rescaled
        from the pinhole's normalised coordinates to omnidir's (k1 s², k2 s⁴, p1 s, p2 s with
        s = sqrt(1 - xi²)), which makes the two models identical.
        Misalignment has no omnidir equivalent and raises :class:`ParameterError`.
        """
        if any(self.misalignment):
            raise ParameterError("hyperbolic: a misaligned (non-central) camera has no cv2.omnidir equivalent")
        xi, gamma = self.to_unified()
        s = math.sqrt(1.0 - xi * xi)
        k1, k2, p1, p2 = self.distortion
        K = np.array([[gamma, 0.0, self.cx], [0.0, gamma, self.cy], [0.0, 0.0, 1.0]])
        D = np.array([[k1 * s**2, k2 * s**4, p1 * s, p2 * s]])
        return {"K": K, "xi": np.array([[xi]]), "D": D, "S_cv_mirror": S_cv_mirror.copy(), "model": "omnidir"}

    def to_pycolmap(self, width: int, height: int):
        """A ``pycolmap.Camera`` of model EUCM that images ``S_cv_mirror @ p_mirror`` as this camera does.

        EUCM with beta = 1 is the unified model: alpha = xi/(1+xi), fx = fy = gamma/(1+xi).
        COLMAP puts pixel (0, 0) at the top-left *corner*, so its principal point is (cx + 0.5, cy + 0.5).
        Distortion and misalignment have no EUCM equivalent and raise :class:`ParameterError`.
        """
        import pycolmap  # optional: pycolmap, only for COLMAP

        if not self.is_ideal:
            raise ParameterError("hyperbolic: only the ideal model (no distortion, no misalignment) maps to EUCM")
        xi, gamma = self.to_unified()
        fx = gamma / (1.0 + xi)
        return pycolmap.Camera(model="EUCM", width=int(width), height=int(height),
                               params=[fx, fx, self.cx + 0.5, self.cy + 0.5, xi / (1.0 + xi), 1.0])

    @classmethod
    def from_pycolmap(cls, camera, *, a=None, b=None, e=None, **options) -> "HyperbolicCamera":
        """Inverse of :meth:`to_pycolmap` (requires beta = 1 and fx = fy)."""
        fx, fy, cx, cy, alpha, beta = (float(v) for v in camera.params)
        if not (np.isclose(beta, 1.0) and np.isclose(fx, fy)):
            raise ParameterError(f"hyperbolic: EUCM camera must have beta = 1 and fx = fy, got {camera.params}")
        xi = alpha / (1.0 - alpha)
        return cls.from_unified(xi, fx * (1.0 + xi), cx - 0.5, cy - 0.5, a=a, b=b, e=e, **options)

    # ---- ideal central model ----------------------------------------------------------------
    def project_ideal(self, p_mirror: ArrayLike, check: bool = True) -> NDArray:
        """Ideal projection (no distortion, no misalignment), (...,3) -> (...,2), NaN where invisible."""
        p = check_shape(p_mirror, "...,3", "p_mirror")
        q = hyperbolic_project(p, self.params)
        if check:
            ok = hyperbolic_visible(p, self.params, self.rim_radius, self.hole_radius)
            q = np.where(ok[..., None], q, np.nan)
        return q

    def unproject_ideal(self, q: ArrayLike) -> NDArray:
        """Ideal inverse (no distortion, no misalignment), (...,2) -> (...,3) unit rays from F."""
        q = check_shape(q, "...,2", "q")
        return hyperbolic_unproject(q, self.params, self.rim_radius, self.hole_radius)

    # ---- full model -------------------------------------------------------------------------
    def project(self, p_mirror: ArrayLike, check: bool = True, q_init: ArrayLike | None = None) -> NDArray:
        """Pixels of points in the mirror frame.

        Parameters
        ----------
        p_mirror : (..., 3) points in the mirror frame (unit of a, b).
        check : apply the visibility tests. ``False`` gives the smooth projection formula
            everywhere it is defined (for optimisers, which need residuals even for points that
            wander out of view during a fit).
        q_init : (..., 2) a starting guess for the non-central solver (e.g. the previous pixels
            of the same points in an optimiser); ignored by central models.

        Returns
        -------
        (..., 2) pixels, NaN where the point is not visible: the ray from F misses the mirror,
        the point lies inside the mirror, the mirror point is beyond the rim, or the pixel falls in
        the hole (docs/maths.md §1).
        """
        p = check_shape(p_mirror, "...,3", "p_mirror")
        if self.is_ideal:
            return self.project_ideal(p, check=check)
        if not check and self.central:
            return self._lens_from_ideal(hyperbolic_project(p, self.params))
        if self.central:
            ok = hyperbolic_visible(p, self.params, self.rim_radius, None)
            q = self._lens_from_ideal(hyperbolic_project(p, self.params))
            ok &= np.isfinite(q[..., 0])
            if self.hole_radius is not None:
                ok &= np.linalg.norm(q - [self.cx, self.cy], axis=-1) >= self.hole_radius
            return np.where(ok[..., None], q, np.nan)
        return self._project_noncentral(p, check=check, q_init=q_init)

    def unproject(self, q: ArrayLike) -> NDArray:
        """Unit rays (..., 3) in the mirror frame of pixels ``q`` (..., 2); NaN where no mirror is seen.

        For a misaligned (non-central) camera these are the directions of :meth:`rays`, whose
        origins are not at F.
        """
        return self.rays(q)[1]

    def rays(self, q: ArrayLike) -> tuple[NDArray, NDArray]:
        """Origins (..., 3) and unit directions (..., 3) of the reflected rays seen by pixels (..., 2).

        Traced exactly: pixel -> lens ray (undistorted, tilted, offset) -> intersection with the
        mirror's upper sheet -> reflection about the surface normal. For the ideal model the
        origins are 0 (F) and the directions equal :meth:`unproject_ideal`.
        """
        q = check_shape(q, "...,2", "q")
        if self.is_ideal:
            d = self.unproject_ideal(q)
            return np.where(np.isnan(d), np.nan, 0.0), d
        if self.central:
            d = hyperbolic_unproject(self._ideal_from_lens(q), self.params, self.rim_radius, None)
            if self.hole_radius is not None:
                d = np.where((np.linalg.norm(q - [self.cx, self.cy], axis=-1) >= self.hole_radius)[..., None], d, np.nan)
            return np.where(np.isnan(d), np.nan, 0.0), d
        return self._trace(q)

    def _lens_from_ideal(self, q_ideal: NDArray) -> NDArray:
        """Pixels of the real lens (tilted, distorting) from those an ideal pinhole at the lens centre
        with axes parallel to the mirror frame would see (both (..., 2)); NaN behind the lens."""
        c = np.array([self.cx, self.cy])
        xn = (q_ideal - c) / self.f
        rx, ry = self.misalignment[:2]
        if rx or ry:
            v = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1) @ _rot_xy(rx, ry)  # R^T v
            with np.errstate(divide="ignore", invalid="ignore"):
                xn = np.where((v[..., 2] > 0)[..., None], v[..., :2] / v[..., 2:], np.nan)
        return c + self.f * _distort(xn, self.distortion)

    def _ideal_from_lens(self, q: NDArray) -> NDArray:
        """Inverse of :meth:`_lens_from_ideal`."""
        c = np.array([self.cx, self.cy])
        xn = _undistort((q - c) / self.f, self.distortion)
        rx, ry = self.misalignment[:2]
        if rx or ry:
            v = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1) @ _rot_xy(rx, ry).T  # R v
            with np.errstate(divide="ignore", invalid="ignore"):
                xn = np.where((v[..., 2] > 0)[..., None], v[..., :2] / v[..., 2:], np.nan)
        return c + self.f * xn

    def _trace(self, q: NDArray) -> tuple[NDArray, NDArray]:
        a, b, e = self.a, self.b, self.e
        rx, ry, tx, ty, tz = self.misalignment
        xn = _undistort((q - [self.cx, self.cy]) / self.f, self.distortion)
        d_cam = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1)
        d = d_cam @ _rot_xy(rx, ry).T
        o = np.array([tx, ty, tz - 2.0 * e])
        # (x²+y²)/a² - (z+e)²/b² + 1 = 0 along o + t d
        ia2, ib2 = 1.0 / (a * a), 1.0 / (b * b)
        oz = o[2] + e
        A = (d[..., 0] ** 2 + d[..., 1] ** 2) * ia2 - d[..., 2] ** 2 * ib2
        B = 2.0 * ((o[0] * d[..., 0] + o[1] * d[..., 1]) * ia2 - oz * d[..., 2] * ib2)
        Cc = (o[0] ** 2 + o[1] ** 2) * ia2 - oz * oz * ib2 + 1.0
        disc = B * B - 4.0 * A * Cc
        with np.errstate(invalid="ignore", divide="ignore"):
            sq = np.sqrt(disc)
            roots = np.stack([(-B - sq) / (2 * A), (-B + sq) / (2 * A)], axis=-1)
            x_all = o + roots[..., None] * d[..., None, :]
            upper = (x_all[..., 2] + e > 0) & (roots > 0)
            # the upper sheet is met once along a lens ray; take that root
            t = np.where(upper[..., 1], roots[..., 1], np.where(upper[..., 0], roots[..., 0], np.nan))
            x = o + t[..., None] * d
            n = np.stack([x[..., 0] * ia2, x[..., 1] * ia2, -(x[..., 2] + e) * ib2], axis=-1)
            n /= np.linalg.norm(n, axis=-1, keepdims=True)
            dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
            r = dn - 2.0 * np.sum(dn * n, axis=-1, keepdims=True) * n
        ok = np.isfinite(t) & (disc >= 0)
        if self.rim_radius is not None:
            ok &= np.linalg.norm(x[..., :2], axis=-1) <= self.rim_radius
        if self.hole_radius is not None:
            ok &= np.linalg.norm(q - [self.cx, self.cy], axis=-1) >= self.hole_radius
        return np.where(ok[..., None], x, np.nan), np.where(ok[..., None], r, np.nan)

    def _project_noncentral(self, p: NDArray, iters: int = 30, check: bool = True, q_init=None) -> NDArray:
        """Solve for the pixel whose traced ray passes through p (Gauss-Newton on two angles).

        The Jacobian (by finite differences of the tracer) is refreshed every few steps only: the
        start (the central projection, or ``q_init``) is within pixels of the answer, where it
        barely changes. Stops when every step is below 1e-10 px.
        """
        q = self._lens_from_ideal(hyperbolic_project(p, self.params)) if q_init is None else np.array(q_init, float)
        q = np.where(np.isfinite(q), q, [self.cx, self.cy])
        h = 1e-3

        def resid(qq):
            o, d = self._trace(qq)
            v = p - o
            v = v / np.linalg.norm(v, axis=-1, keepdims=True)
            # the ray's direction must be the target's: two angular residuals (of three components)
            return np.cross(d, v)

        J = None
        for it in range(iters):
            r0 = resid(q)
            if J is None or it % 4 == 0:
                Ju = (resid(q + [h, 0.0]) - r0) / h
                Jv = (resid(q + [0.0, h]) - r0) / h
                J = np.stack([Ju, Jv], axis=-1)  # (..., 3, 2)
                JtJ = np.einsum("...ki,...kj->...ij", J, J) + 1e-18 * np.eye(2)
            Jtr = np.einsum("...ki,...k->...i", J, r0)
            with np.errstate(invalid="ignore", divide="ignore"):
                step = np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
            step = np.where(np.isfinite(step), step, 0.0)
            q = q - step
            if np.abs(step).max(initial=0.0) < 1e-10:
                break
        o, d = self._trace(q)
        v = p - o
        dist = np.linalg.norm(np.cross(d, v), axis=-1)
        front = np.sum(d * v, axis=-1) > 0
        ok = np.isfinite(dist) & (dist <= 1e-9 * np.linalg.norm(v, axis=-1)) & front
        return np.where(ok[..., None], q, np.nan) if check else q


def offset_direction(xi: float, gamma: float, step: float = 0.03) -> tuple[float, float] | None:
    """How the central camera that best fits a hyperbolic camera moves as its lens leaves the second
    focus along the axis: (d xi, d gamma) per unit of the offset over a (docs/maths.md §12).

    The mirror of unified ``(xi, gamma)`` (gamma in px) is traced with its lens ``±step`` a off the
    focus, for pixels from the image centre to the rim (elevation up to arctan(b/a) - 5 degrees, at
    most 45), and the ideal central model refitted to those rays by least squares in pixels; the
    central differences give the direction (d gamma scales with gamma: computed once per xi). None
    where the trace or the fit fails (xi at its limits).
    """
    if not (1e-3 < xi < XI_LIMIT and gamma > 0):
        return None
    d = _offset_direction_unit(float(xi), float(step))
    return None if d is None else (d[0], d[1] * float(gamma))


@functools.lru_cache(maxsize=256)
def _offset_direction_unit(xi: float, step: float) -> tuple[float, float] | None:
    """:func:`offset_direction` at gamma = 1."""
    base = HyperbolicCamera.from_unified(xi, 1.0, 0.0, 0.0, b=1.0)
    top = min(base.asymptote_elevation - math.radians(5.0), math.radians(45.0))
    r_rim = float(base.project_ideal([math.cos(top), 0.0, math.sin(top)], check=False)[0])
    q = np.stack([np.linspace(0.1, 1.0, 16) * r_rim, np.zeros(16)], axis=-1)
    out = []
    for s in (step, -step):
        cam = dataclasses.replace(base, misalignment=(0.0, 0.0, 0.0, 0.0, s * base.a))
        d = cam.rays(q)[1]
        ok = np.isfinite(d).all(axis=1)
        if ok.sum() < 8:
            return None
        # the ideal mirror's image radius is Mei's r = gamma rho / (xi - z): Gauss-Newton on (xi, gamma)
        # from the focused lens' values (scipy's solver would cost its 0.5 s import in every calibration)
        rho, z, r = np.hypot(d[ok, 0], d[ok, 1]), d[ok, 2], q[ok, 0]
        x = np.array([xi, 1.0])
        for _ in range(50):
            den = x[0] - z
            if np.any(den <= 0):
                return None
            g = rho / den
            J = np.stack([-x[1] * g / den, g], axis=-1)
            dx = np.linalg.lstsq(J, r - x[1] * g, rcond=None)[0]
            x = x + dx
            if abs(dx[0]) < 1e-13 and abs(dx[1]) < 1e-13 * abs(x[1]):
                break
        else:
            return None
        if not (0.0 < x[0] < 1.0 and x[1] > 0):
            return None
        out.append(x)
    dx = (out[0] - out[1]) / (2.0 * step)
    return (float(dx[0]), float(dx[1])) if np.all(np.isfinite(dx)) else None
