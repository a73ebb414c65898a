"""Random plausible cameras and board sessions from a wide prior, deterministic per seed.

A *case* is one camera a user might bring and the board session they would take with it: the true
camera (mirror frame, docs/maths.md §0), the printed board and the ``--board`` specification they
type (wrong in a few percent of cases), the board poses, the image size and how the images look.
:func:`draw_case` draws one from the seed, :func:`render_case` ray-traces its images with the exact
pixel of every board corner, :func:`write_case` writes the image files and ``truth.json``
(:func:`read_truth` and :func:`truth_model` read them back). ``bench/calibrate_sweep.py`` runs many
cases through panocal and through OpenCV's pipeline; ``tests/calibration/test_sweep_ci.py`` runs 30
``setting="fast"`` ones.

The prior (every draw is independent and uniform unless said otherwise; U(a, b) uniform, {a..b}
integers)

========================= =============================================================================
what                      draw
========================= =============================================================================
family                    hyperbolic 0.30, hyperbolic-offset 0.10, paraboloid 0.15, unified 0.20,
                          fisheye 0.25
image width               full: 480 to 4000 px with density proportional to 1/width³ (half of them
                          below 690 px, 7.7 % above 1600 px, 2.6 % above 2400 px); fast: U(480, 800);
                          a multiple of 16
aspect (width:height)     4:3 0.45, 16:10 0.35, 1:1 0.20; the height rounded to even
image circle              its radius R (the rim's image, or the fisheye's circle) is ``fill`` times
                          half the shorter side: not cut by the frame 0.75 (fisheye 0.65):
                          fill U(0.80, 0.97); cut: fill U(1.03, 1.35); principal point
                          U(-2, 2) % of the shorter side off the image centre
hyperbolic mirror         a U(10, 30) mm, b/a U(0.6, 2.0) (xi 0.87 to 0.994), the rim seen at an elevation
                          U(2°, min(35°, atan(b/a) - 6°)) above the horizon; a pinhole at the second focus
                          whose f puts the (distorted) rim at R
lens (hyperbolic)         radial 0.55: k1 U(-0.35, 0.10) on the pinhole's normalised plane, with k2
                          U(-0.05, 0.08) in 0.35 of those; tangential 0.20: p1, p2 U(-1.5, 1.5) e-3; tilt
                          0.40: U(0.1°, 1.0°) in a random direction; radial terms (every family's) are halved
                          until the lens is one-to-one over the whole frame (``_one_to_one``)
hyperbolic-offset         the same, and the lens centre U(3, 12) % of a from the second focus (0.3 to
                          3.6 mm), mostly along the axis (direction ~ N(0, diag(0.25, 0.25, 1))):
                          non-central
paraboloid                h U(10, 30) mm, the rim U(5°, 35°) above the horizon, a telecentric lens;
                          radial 0.35: k1 U(-0.06, 0.04)/u_rim² on the unified plane (at most 6 % at the
                          rim, u_rim its radius there); tangential 0.10: p1, p2 U(-1, 1) e-3
unified (generic central) xi U(0, 1.6); the view's edge at an angle from the nadir of U(0.75, 1) times
                          60° + 55° min(xi, 1) (xi <= 1) or min(115° + 10° (xi - 1), acos(-1/xi) - 8°);
                          radial 0.40: k1 U(-0.1, 0.1)/u_rim², k2 U(-0.03, 0.03)/u_rim⁴ in 0.3 of those;
                          tangential 0.15: p1, p2 U(-1, 1) e-3
fisheye                   field of view U(150°, 200°); law equidistant f θ, equisolid 2 f sin(θ/2) or
                          stereographic 2 f tan(θ/2) (1/3 each), times (1 + d1 θ² + d2 θ⁴) in 0.6 of the
                          cases with d1 U(-0.04, 0.04), d2 U(-0.01, 0.01) (:class:`FisheyeLens`)
hole (lens' reflection)   0.9 of the mirrors (0.5 of the unified cameras with xi < 1.1, none otherwise):
                          radius U(0.05, 0.20) R
board                     checkerboard 0.6 (inner corners {4..9} x {6..12}, the two counts different,
                          either way round), ChArUco 0.4 (squares one more each way; a dictionary of
                          DICT_4X4_50/100/250, DICT_5X5_100/250, DICT_6X6_250 with room for its markers;
                          marker U(0.6, 0.8) square); squares of 15, 20, 25, 30, 40, 50, 60 or 80 mm
board distance            a square's median image size is log-uniform in 9 to 40 px for a
                          checkerboard, 14 to 45 px times (bits + 2)/6 for a ChArUco board of
                          bits x bits markers (at the camera's median resolution over the elevations
                          boards are put at), which sets the distance d for the square; boards at
                          U(d/1.4, 1.4 d) from the focus, d/1.4 at least 0.25 m (a bigger square from
                          the list where it would be nearer); a board whose shorter side spans more
                          than 0.9 of the view's elevation band is made to look smaller (farther)
views                     full: 8 + ⌊(V_max - 7) u²⌋, u U(0, 1) (a third of the way to V_max on
                          average), V_max = 6 MP / pixels within 8 to 40 (40 up to 0.15 MP, 8 from
                          0.75 MP); fast: {8..12}
partial views             ChArUco: U(0, 0.5) of the views; checkerboard: U(0.05, 0.2) of them in 0.25 of
                          the cases, else none; 30 to 85 % of the corners seen (cut by the rim, the
                          frame or the hole)
oblique views             U(0, 0.35) of the whole views are tilted U(45°, 70°) from facing the
                          camera, the others U(0°, 45°); in-plane rotation U(-180°, 180°)
image                     JPEG 0.6 with quality {50..95}, else PNG; blur U(0.3, 1.3) px; vignetting
                          U(0, 0.5); read noise U(0.002, 0.012), shot noise U(0, 0.004); housing U(0,
                          0.06); low contrast 0.15: the print's contrast U(0.3, 0.65) (failure_sets' Look)
wrong board               0.04: the spec given differs from the print: one count off by one (0.5), the
                          square U(0.6, 0.85) or U(1.2, 1.6) times (0.35), or (ChArUco) another
                          dictionary of the same size (0.15; a checkerboard gets a count off instead)
========================= =============================================================================

The cost, measured on this project's 2-core machine while other work ran on it (load 2 to 7): to
render, 0.8 to 1.8 µs a pixel a view (rays cached per case, :class:`_GridRays`; 4x supersampling at
edges, as :mod:`panocal.synth.failure_sets` renders; three room ripples instead of six); OpenCV's
pipeline about 0.05 µs a pixel a view where it finds the board, and 0.2 s at 0.5 MP to 10 s at
8 MP per image where ``findChessboardCorners`` fails; panocal's command 2 to 18 s on checkerboard
cases, and 5 to 9 s a view on ChArUco ones. The width's 1/w³ density and the views' cap (V_max)
keep a case's pixels times views at 7 MP on average (median 4.4, 90 % below 12.5; the biggest
images get 8 views), about 8 s of rendering and :func:`expected_cost_s` about 13 s a camera with
both tools on checkerboards; panocal's ChArUco detection is what the hour's budget cannot hold.

Frames and units as :mod:`panocal.synth.boards` (mirror frame, metres, pixels with (0, 0) at the
centre of the top-left pixel). Every image of the mirror frame has odd parity (docs/maths.md §2),
the fisheye's too: it is a fisheye's photograph flipped horizontally, so OpenCV reads ArUco markers
on the flipped image.
"""

from __future__ import annotations

import dataclasses
import json
import math
import zlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.calibration.boards import Board, CharucoBoard, Checkerboard, parse_board
from panocal.errors import ParameterError, check_shape
from panocal.models import HyperbolicCamera, ParaboloidCamera, UnifiedCamera, get_model
from panocal.synth.boards import Environment, board_points_px, environment, random_board_poses
from panocal.synth.failure_sets import Look, _render
from panocal.synth.render import ImageEffects

__all__ = [
    "FAMILIES", "LAWS", "SETTINGS", "Case", "FisheyeLens", "RenderedCase", "board_spec", "case_fingerprint",
    "draw_case", "expected_cost_s", "read_truth", "render_case", "truth_model", "write_case",
]

#: The families of the prior: the true camera's kind.
FAMILIES = ("hyperbolic", "hyperbolic-offset", "paraboloid", "unified", "fisheye")
_FAMILY_P = (0.30, 0.10, 0.15, 0.20, 0.25)
#: The fisheye's projection laws, r(θ) with θ from the optical axis.
LAWS = ("equidistant", "equisolid", "stereographic")
#: ``full``: the whole prior; ``fast``: 480-800 px wide, 8-12 views (about a second to render).
SETTINGS = ("full", "fast")
#: ``truth.json``'s format version; a cache made by another version is rendered again.
TRUTH_VERSION = 1

_SQUARES_M = (0.015, 0.02, 0.025, 0.03, 0.04, 0.05, 0.06, 0.08)
#: (name, markers it holds), the dictionaries a ChArUco board is printed from
_DICTS = (("DICT_4X4_50", 50), ("DICT_4X4_100", 100), ("DICT_5X5_100", 100), ("DICT_4X4_250", 250),
          ("DICT_5X5_250", 250), ("DICT_6X6_250", 250))
#: pixels times views a case is drawn to stay near (the views' cap above 0.5 MP images), px
_PIXEL_VIEWS = 6e6


# ---------------------------------------------------------------------------------------------
# the fisheye truth: its own small class (it shares no code with any model panocal fits)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class FisheyeLens:
    """A central fisheye lens, ``r(θ) = f g(θ) (1 + d1 θ² + d2 θ⁴)``, in the mirror frame.

    The lens looks along -z (the image centre sees the nadir, as every camera of the mirror frame):
    a point p is at ``θ = atan2(|p_xy|, -p_z)`` from the axis and images at
    ``c + r(θ) p_xy / |p_xy|``; ``g`` is the law, each with g'(0) = 1 so that ``f = dr/dθ`` at the axis:
    ``equidistant`` θ, ``equisolid`` 2 sin(θ/2), ``stereographic`` 2 tan(θ/2).

    Parameters
    ----------
    f : focal length at the axis, px.
    cx, cy : the axis' pixel, px.
    law : one of :data:`LAWS`.
    fov_deg : the full field of view, degrees: θ up to fov/2, the image circle's edge.
    poly : (d1, d2), the polynomial distortion of the law (rad⁻², rad⁻⁴).

    Examples
    --------
    >>> lens = FisheyeLens(f=300.0, cx=320.0, cy=240.0, law="equidistant", fov_deg=180.0)
    >>> q = lens.project([[1.0, 0.0, 0.0]])  # on the horizon: θ = 90°, r = f π/2
    >>> round(float(q[0, 0] - 320.0), 3), round(300.0 * math.pi / 2, 3)
    (471.239, 471.239)
    >>> bool(np.allclose(lens.rays(q)[1], [[1.0, 0.0, 0.0]]))
    True
    """

    f: float
    cx: float
    cy: float
    law: str
    fov_deg: float
    poly: tuple[float, float] = (0.0, 0.0)

    name: ClassVar[str] = "fisheye-truth"
    central: ClassVar[bool] = True
    hole_radius: ClassVar[None] = None
    #: table of θ for inverting r(θ) (then refined by Newton's method)
    _TABLE: ClassVar[int] = 2049

    def __post_init__(self):
        if self.law not in LAWS:
            raise ParameterError(f"FisheyeLens: law must be one of {', '.join(LAWS)}, got {self.law!r}")
        if not (self.f > 0 and 0.0 < self.fov_deg < 360.0):
            raise ParameterError(f"FisheyeLens: f must be > 0 px and fov_deg in (0, 360), got f={self.f}, "
                                 f"fov_deg={self.fov_deg}")
        if self.law == "stereographic" and not self.fov_deg < 300.0:
            raise ParameterError(f"FisheyeLens: a stereographic lens sees less than 300 degrees, got {self.fov_deg}")
        object.__setattr__(self, "poly", tuple(float(v) for v in self.poly))
        th = np.linspace(0.0, self.theta_max, self._TABLE)
        if not np.all(self.dradius(th) > 0):
            raise ParameterError(f"FisheyeLens: r(theta) must grow up to fov/2, got poly={self.poly} for {self.law}")
        object.__setattr__(self, "_theta", th)
        object.__setattr__(self, "_r", self.radius(th))

    # ---- the law ------------------------------------------------------------------------------
    @property
    def theta_max(self) -> float:
        """Largest angle from the axis seen, rad (half the field of view)."""
        return math.radians(self.fov_deg) / 2.0

    def radius(self, theta: ArrayLike) -> NDArray:
        """r(θ), px, of angles θ (rad) from the axis."""
        t = np.asarray(theta, dtype=float)
        g = {"equidistant": lambda: t, "equisolid": lambda: 2.0 * np.sin(t / 2.0),
             "stereographic": lambda: 2.0 * np.tan(t / 2.0)}[self.law]()
        d1, d2 = self.poly
        return self.f * g * (1.0 + d1 * t**2 + d2 * t**4)

    def dradius(self, theta: ArrayLike) -> NDArray:
        """dr/dθ, px per rad."""
        t = np.asarray(theta, dtype=float)
        g, dg = {"equidistant": lambda: (t, np.ones_like(t)),
                 "equisolid": lambda: (2.0 * np.sin(t / 2.0), np.cos(t / 2.0)),
                 "stereographic": lambda: (2.0 * np.tan(t / 2.0), 1.0 / np.cos(t / 2.0) ** 2)}[self.law]()
        d1, d2 = self.poly
        return self.f * (dg * (1.0 + d1 * t**2 + d2 * t**4) + g * (2.0 * d1 * t + 4.0 * d2 * t**3))

    def theta_of_radius(self, r: ArrayLike) -> NDArray:
        """The inverse of :meth:`radius`: θ (rad) of image radii r (px); NaN beyond the image circle."""
        r = np.asarray(r, dtype=float)
        t = np.interp(r, self._r, self._theta)
        for _ in range(4):
            t = t - (self.radius(t) - r) / self.dradius(t)
        ok = (r >= 0) & (r <= self._r[-1] * (1.0 + 1e-12))
        return np.where(ok, np.clip(t, 0.0, self.theta_max), np.nan)

    # ---- what the renderer and the pose sampler ask ---------------------------------------------
    @property
    def rim_image_radius(self) -> float:
        """Radius (px) of the image circle, r(fov/2)."""
        return float(self._r[-1])

    @property
    def rim_radius(self) -> float:
        """The image circle's radius, px (the view's edge is an image radius, as :class:`UnifiedCamera`'s)."""
        return self.rim_image_radius

    @property
    def rim_elevation(self) -> float:
        """Highest elevation seen, rad: fov/2 - 90°."""
        return self.theta_max - math.pi / 2.0

    @property
    def hole_elevation(self) -> float:
        """Lowest elevation seen, rad: the nadir (no hole)."""
        return -math.pi / 2.0

    def project(self, p_mirror: ArrayLike) -> NDArray:
        """Pixels (..., 2) of points (..., 3) in the mirror frame; NaN beyond the field of view."""
        p = check_shape(p_mirror, "...,3", "p_mirror")
        rho = np.hypot(p[..., 0], p[..., 1])
        theta = np.arctan2(rho, -p[..., 2])
        r = self.radius(theta)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(rho > 0, r / np.where(rho > 0, rho, 1.0), 0.0)
        q = np.stack([self.cx + s * p[..., 0], self.cy + s * p[..., 1]], axis=-1)
        ok = (theta <= self.theta_max) & (np.linalg.norm(p, axis=-1) > 0)
        return np.where(ok[..., None], q, np.nan)

    def unproject(self, q: ArrayLike) -> NDArray:
        """Unit rays (..., 3) of pixels (..., 2); NaN outside the image circle."""
        q = check_shape(q, "...,2", "q")
        m = q - np.array([self.cx, self.cy])
        r = np.hypot(m[..., 0], m[..., 1])
        theta = self.theta_of_radius(r)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = np.where(r[..., None] > 0, m / np.where(r > 0, r, 1.0)[..., None], 0.0)
        return np.concatenate([np.sin(theta)[..., None] * u, -np.cos(theta)[..., None]], axis=-1)

    def rays(self, q: ArrayLike) -> tuple[NDArray, NDArray]:
        """Origins (..., 3) (zero: the lens is central) and unit directions (..., 3) of pixels (..., 2)."""
        d = self.unproject(q)
        return np.where(np.isnan(d), np.nan, 0.0), d


# ---------------------------------------------------------------------------------------------
# cases
# ---------------------------------------------------------------------------------------------
def board_spec(board: Board) -> str:
    """The ``--board`` specification of a board (:func:`~panocal.calibration.boards.parse_board`'s inverse).

    >>> board_spec(Checkerboard(9, 6, 0.04)), board_spec(CharucoBoard(6, 8, 0.04, 0.03, "DICT_5X5_100"))
    ('checkerboard:9x6:0.04', 'charuco:6x8:0.04:0.03:DICT_5X5_100')
    """
    if isinstance(board, CharucoBoard):
        return f"charuco:{board.squares_x}x{board.squares_y}:{board.square:.6g}:{board.marker:.6g}:{board.dictionary}"
    return f"checkerboard:{board.cols}x{board.rows}:{board.square:.6g}"


@dataclass(frozen=True, eq=False)
class Case:
    """One random camera and its board session (:func:`draw_case`).

    Attributes
    ----------
    seed, setting : what it was drawn from.
    family : one of :data:`FAMILIES`.
    model : the true camera (mirror frame): a panocal model, or a :class:`FisheyeLens`.
    truth : the physical numbers a calibration of the family reports: hyperbolic (and -offset):
        ``f`` (px), ``b_over_a``; paraboloid: ``gamma`` = magnification · h (px); unified: ``xi``,
        ``gamma``; fisheye: ``f`` = dr/dθ at the axis (px), ``law``, ``fov_deg``. Mirrors also
        carry their unified ``xi`` and ``gamma``.
    lens : the lens terms, for tables: ``k1, k2, p1, p2`` (on the family's plane: the pinhole's for a
        hyperbola, the unified one's otherwise, the law's polynomial d1, d2 as k1, k2 for a fisheye),
        ``tilt_deg``, ``offset_mm`` (the lens centre's distance from the second focus, mm), ``fill``
        (the image circle's radius over half the shorter side).
    width, height : image size, px.
    board : the printed board; ``spec`` the ``--board`` string given (``wrong_board``: it is not
        the printed board's).
    poses : (V, 4, 4) ``T_mirror_board``, m.
    partial, oblique : (V,) bool, the view was drawn cut (by the rim, the frame or the hole) or
        tilted 45-70 degrees.
    look : the images' defects and JPEG quality; ``environment`` the room behind the boards.
    rim_cut : the image circle is cut by the frame.
    """

    seed: int
    setting: str
    family: str
    model: object
    truth: dict
    lens: dict
    width: int
    height: int
    board: Board
    spec: str
    wrong_board: bool
    poses: NDArray
    partial: NDArray
    oblique: NDArray
    look: Look
    environment: Environment
    rim_cut: bool

    @property
    def n_views(self) -> int:
        return int(self.poses.shape[0])

    @property
    def image_format(self) -> str:
        """``"jpg"`` or ``"png"``."""
        return "png" if self.look.jpeg_quality is None else "jpg"

    @property
    def files(self) -> list[str]:
        """The image files' names, in view order."""
        return [f"view_{i:02d}.{self.image_format}" for i in range(self.n_views)]

    @property
    def shape_value(self) -> str:
        """The family's shape number for tables: b/a, xi, the law and field of view, or gamma."""
        t = self.truth
        if self.family.startswith("hyperbolic"):
            return f"b/a {t['b_over_a']:.2f}"
        if self.family == "unified":
            return f"xi {t['xi']:.2f}"
        if self.family == "fisheye":
            return f"{t['law']} {t['fov_deg']:.0f}deg"
        return "xi 1"

    def describe(self) -> str:
        """One line: family, shape, f, lens, size, board, views, JPEG."""
        t, k = self.truth, self.lens
        f = t.get("f", t.get("gamma"))
        jpeg = "PNG" if self.look.jpeg_quality is None else f"JPEG {self.look.jpeg_quality}"
        return (f"{self.family} {self.shape_value} f {f:.0f} px k1 {k['k1']:+.3f} tilt {k['tilt_deg']:.2f}deg, "
                f"{self.width}x{self.height}{' rim cut' if self.rim_cut else ''}, {self.spec}"
                f"{' (WRONG: printed ' + board_spec(self.board) + ')' if self.wrong_board else ''}, "
                f"{self.n_views} views ({int(self.partial.sum())} partial, {int(self.oblique.sum())} oblique), {jpeg}")


@dataclass(frozen=True, eq=False)
class RenderedCase:
    """A case's images (:func:`render_case`).

    Attributes
    ----------
    case : the case.
    images : per view, the (H, W) uint8 image as a decoder reads its file back.
    encoded : per view, the file's bytes (PNG or JPEG).
    corners_px : per view, (N, 2) true pixels of the printed board's corners, NaN where not seen.
    corner_ids : (N,) the corners' ids (OpenCV's ChArUco ids; the index for a checkerboard).
    """

    case: Case
    images: list[NDArray]
    encoded: list[bytes]
    corners_px: list[NDArray]
    corner_ids: NDArray


def _stream(seed: int, what: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(what.encode())]))


def _choice(rng: np.random.Generator, options, p=None):
    return options[int(rng.choice(len(options), p=p))]


def _draw_size(rng: np.random.Generator, setting: str) -> tuple[int, int]:
    if setting == "fast":
        w = rng.uniform(480.0, 800.0)
    else:  # density ∝ 1/w³ on [480, 4000]: uniform in 1/w²
        w = rng.uniform(4000.0**-2, 480.0**-2) ** -0.5
    w = int(16 * round(w / 16))
    aspect = _choice(rng, (4 / 3, 16 / 10, 1.0), p=(0.45, 0.35, 0.20))
    return w, int(2 * round(w / aspect / 2))


def _centre(rng, w, h) -> tuple[float, float]:
    s = min(w, h)
    return (w - 1) / 2.0 + rng.uniform(-0.02, 0.02) * s, (h - 1) / 2.0 + rng.uniform(-0.02, 0.02) * s


def _one_to_one(k1: float, k2: float, r: float, reach: float) -> tuple[float, float]:
    """Radial terms, halved until ``r_d(x) = x (1 + k1 x² + k2 x⁴)`` grows with a slope above 0.3 from
    the axis to where it has gone ``reach`` times ``r_d(r)`` (``r`` the rim's radius on the lens'
    plane, ``reach`` the farthest image corner over the rim's image radius, with 5 % to spare): the lens is
    one-to-one over the whole image, also beyond the rim, where a folding lens would show the
    mirror again."""
    x = np.linspace(0.0, 6.0 * r, 600)
    while True:
        rd = x * (1.0 + k1 * x**2 + k2 * x**4)
        slope = 1.0 + 3.0 * k1 * x**2 + 5.0 * k2 * x**4
        target = 1.05 * reach * r * (1.0 + k1 * r**2 + k2 * r**4)
        far = np.flatnonzero(rd >= target)
        if far.size and np.all(slope[:far[0] + 1] > 0.3):
            return k1, k2
        k1, k2 = k1 / 2.0, k2 / 2.0


def _reach(R: float, w: int, h: int) -> float:
    """The farthest image corner from the image centre over the image circle's radius R."""
    return max(math.hypot(w, h) / 2.0 / R, 1.0)


def _hole(rng, R: float, p: float = 0.9) -> float | None:
    return float(rng.uniform(0.05, 0.20) * R) if rng.random() < p else None


def _hyperbolic(rng, R, w, h, offset: bool):
    a = rng.uniform(0.010, 0.030)
    ratio = rng.uniform(0.6, 2.0)
    b = a * ratio
    e = math.hypot(a, b)
    eta = math.radians(rng.uniform(2.0, min(35.0, math.degrees(math.atan(ratio)) - 6.0)))
    rim = a * a / (b - e * math.sin(eta)) * math.cos(eta)  # the mirror point's radius at that elevation
    k1 = rng.uniform(-0.35, 0.10) if rng.random() < 0.55 else 0.0
    k2 = rng.uniform(-0.05, 0.08) if k1 and rng.random() < 0.35 else 0.0
    p1, p2 = rng.uniform(-1.5e-3, 1.5e-3, 2) if rng.random() < 0.20 else (0.0, 0.0)
    tilt = 0.0
    rx = ry = 0.0
    if rng.random() < 0.40:
        tilt, phi = math.radians(rng.uniform(0.1, 1.0)), rng.uniform(0.0, 2.0 * math.pi)
        rx, ry = tilt * math.cos(phi), tilt * math.sin(phi)
    t = np.zeros(3)
    if offset:
        d = rng.normal(size=3) * np.array([0.5, 0.5, 1.0])
        t = d / np.linalg.norm(d) * rng.uniform(0.03, 0.12) * a
    r_u = HyperbolicCamera(a=a, b=b, f=1.0, cx=0.0, cy=0.0, rim_radius=rim).rim_image_radius  # normalised plane
    k1, k2 = _one_to_one(k1, k2, r_u, _reach(R, w, h))
    f = R / (r_u * (1.0 + k1 * r_u**2 + k2 * r_u**4))
    cx, cy = _centre(rng, w, h)
    cam = HyperbolicCamera(a=a, b=b, f=f, cx=cx, cy=cy, rim_radius=rim, hole_radius=_hole(rng, R),
                           distortion=(k1, k2, float(p1), float(p2)), misalignment=(rx, ry, *t))
    xi, gamma = cam.to_unified()
    truth = {"f": f, "b_over_a": ratio, "xi": xi, "gamma": gamma}
    lens = {"k1": k1, "k2": k2, "p1": float(p1), "p2": float(p2), "tilt_deg": math.degrees(tilt),
            "offset_mm": 1e3 * float(np.linalg.norm(t))}
    return cam, truth, lens


def _paraboloid(rng, R, w, h):
    hh = rng.uniform(0.010, 0.030)
    eta = math.radians(rng.uniform(5.0, 35.0))
    u_rim = math.cos(eta) / (1.0 - math.sin(eta))
    k1 = rng.uniform(-0.06, 0.04) / u_rim**2 if rng.random() < 0.35 else 0.0
    p1, p2 = rng.uniform(-1e-3, 1e-3, 2) if rng.random() < 0.10 else (0.0, 0.0)
    k1, _ = _one_to_one(k1, 0.0, u_rim, _reach(R, w, h))
    gamma = R / (u_rim * (1.0 + k1 * u_rim**2))
    cx, cy = _centre(rng, w, h)
    cam = ParaboloidCamera(h=hh, magnification=gamma / hh, cx=cx, cy=cy, rim_radius=hh * u_rim,
                           hole_radius=_hole(rng, R), distortion=(k1, 0.0, float(p1), float(p2)))
    return cam, {"gamma": gamma, "xi": 1.0}, {"k1": k1, "k2": 0.0, "p1": float(p1), "p2": float(p2),
                                                "tilt_deg": 0.0, "offset_mm": 0.0}


def _unified(rng, R, w, h):
    xi = rng.uniform(0.0, 1.6)
    if xi <= 1.0:
        top = 60.0 + 55.0 * xi
    else:
        top = min(115.0 + 10.0 * (xi - 1.0), math.degrees(math.acos(-1.0 / xi)) - 8.0)
    theta = math.radians(rng.uniform(0.75, 1.0) * top)  # the view's edge, from the nadir
    u_rim = math.sin(theta) / (xi + math.cos(theta))
    k1 = k2 = 0.0
    if rng.random() < 0.40:
        k1 = rng.uniform(-0.1, 0.1) / u_rim**2
        k2 = rng.uniform(-0.03, 0.03) / u_rim**4 if rng.random() < 0.3 else 0.0
    p1, p2 = rng.uniform(-1e-3, 1e-3, 2) if rng.random() < 0.15 else (0.0, 0.0)
    k1, k2 = _one_to_one(k1, k2, u_rim, _reach(R, w, h))
    gamma = R / (u_rim * (1.0 + k1 * u_rim**2 + k2 * u_rim**4))
    cx, cy = _centre(rng, w, h)
    hole = _hole(rng, R, p=0.5) if xi < 1.1 else None
    cam = UnifiedCamera(xi=xi, gamma=gamma, cx=cx, cy=cy, rim_radius=R, hole_radius=hole,
                        distortion=(k1, k2, float(p1), float(p2)))
    return cam, {"xi": xi, "gamma": gamma}, {"k1": k1, "k2": k2, "p1": float(p1), "p2": float(p2),
                                              "tilt_deg": 0.0, "offset_mm": 0.0}


def _fisheye(rng, R, w, h):
    fov = rng.uniform(150.0, 200.0)
    law = _choice(rng, LAWS)
    d1 = d2 = 0.0
    if rng.random() < 0.6:
        d1, d2 = rng.uniform(-0.04, 0.04), rng.uniform(-0.01, 0.01)
    cx, cy = _centre(rng, w, h)
    for _ in range(8):
        try:
            probe = FisheyeLens(f=1.0, cx=0.0, cy=0.0, law=law, fov_deg=fov, poly=(d1, d2))
            break
        except ParameterError:  # not one-to-one: a smaller polynomial
            d1, d2 = d1 / 2.0, d2 / 2.0
    f = R / probe.rim_image_radius
    cam = FisheyeLens(f=f, cx=cx, cy=cy, law=law, fov_deg=fov, poly=(d1, d2))
    return cam, {"f": f, "law": law, "fov_deg": fov}, {"k1": d1, "k2": d2, "p1": 0.0, "p2": 0.0,
                                                        "tilt_deg": 0.0, "offset_mm": 0.0}


def _draw_board(rng) -> Board:
    n1, n2 = int(rng.integers(4, 10)), int(rng.integers(6, 13))
    if n1 == n2:
        n2 += 1
    cols, rows = (n1, n2) if rng.random() < 0.5 else (n2, n1)
    square = _choice(rng, _SQUARES_M)
    if rng.random() < 0.6:
        return Checkerboard(cols, rows, square)
    sx, sy = cols + 1, rows + 1
    dicts = [d for d, cap in _DICTS if cap >= sx * sy // 2 + 1]
    marker = round(square * rng.uniform(0.6, 0.8), 4)
    return CharucoBoard(sx, sy, square, marker, _choice(rng, dicts))


def _wrong_spec(rng, board: Board) -> str:
    """A ``--board`` spec that is not the printed board's: a count one off (0.5), the square scaled
    (0.35), or (ChArUco) another dictionary, of the same marker size where one has room (0.15; else a count)."""
    u = rng.random()
    charuco = isinstance(board, CharucoBoard)
    if u < 0.5 or (u >= 0.85 and not charuco):
        names = ("squares_x", "squares_y") if charuco else ("cols", "rows")
        n = [getattr(board, names[0]), getattr(board, names[1])]
        i = int(rng.integers(2))
        n[i] += -1 if n[i] > 3 and rng.random() < 0.5 else 1
        if not charuco and n == [board.rows, board.cols]:  # the same checkerboard turned: not wrong
            n[i] += 1
        wrong = replace(board, **dict(zip(names, n)))
    elif u < 0.85:
        k = rng.uniform(0.6, 0.85) if rng.random() < 0.5 else rng.uniform(1.2, 1.6)
        wrong = replace(board, square=round(board.square * k, 4),
                        **({"marker": round(board.marker * k, 4)} if charuco else {}))
    else:
        room = [d for d, cap in _DICTS if d != board.dictionary and cap > board.squares_x * board.squares_y // 2]
        other = [d for d in room if d[5:8] == board.dictionary[5:8]] or room
        wrong = replace(board, dictionary=_choice(rng, other))
    spec = board_spec(wrong)
    parse_board(spec)  # well formed
    return spec


def _resolution_px_per_rad(model, w: int, h: int) -> float:
    """The median over elevations (uniform between the hole's and the rim's) of the pixel size of a
    small facing square of one radian: sqrt(azimuthal px/rad times radial px/rad)."""
    lo, hi = float(model.hole_elevation), float(model.rim_elevation)
    eta = np.linspace(lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo), 41)
    res = []
    for phi in np.linspace(0.0, 2.0 * math.pi, 8, endpoint=False):
        d = np.stack([np.cos(eta) * math.cos(phi), np.cos(eta) * math.sin(phi), np.sin(eta)], axis=-1)
        q = model.project(d * 10.0)
        rho = np.hypot(q[:, 0] - model.cx, q[:, 1] - model.cy)
        drho = np.abs(np.gradient(rho, eta))
        res.append(np.sqrt(rho / np.cos(eta) * drho))
    res = np.concatenate(res)
    return float(np.median(res[np.isfinite(res)]))


def _partial_poses(model, board: Board, n: int, rng, size, distance) -> NDArray:
    """``n`` poses of which 30 to 85 % of the corners are seen: the board cut by the rim, the frame
    or the hole (not seen edge-on: tilt within 45 degrees)."""
    P = board.object_points()
    kept: list[NDArray] = []
    for _ in range(200):
        T = random_board_poses(model, board, 64, rng=rng, distance=distance, tilt_deg=(0.0, 45.0),
                               wholly_visible=False, image_size=size)
        vis = np.isfinite(board_points_px(model, P, T, *size)[..., 0]).mean(axis=1)
        kept.extend(T[(vis >= 0.30) & (vis <= 0.85)])
        if len(kept) >= n:
            return np.stack(kept[:n])
    raise ParameterError(f"random camera: found only {len(kept)} of {n} partial board poses")


def _poses(model, board, n_views, p_partial, p_oblique, rng, size, distance):
    n_part = int(round(p_partial * n_views))
    n_obl = int(round(p_oblique * (n_views - n_part)))
    n_whole = n_views - n_part - n_obl
    for _ in range(8):
        try:
            parts = [random_board_poses(model, board, n_whole, rng=rng, distance=distance, tilt_deg=(0.0, 45.0),
                                        image_size=size),
                     random_board_poses(model, board, n_obl, rng=rng, distance=distance, tilt_deg=(45.0, 70.0),
                                        image_size=size),
                     _partial_poses(model, board, n_part, rng, size, distance) if n_part else np.zeros((0, 4, 4))]
            break
        except ParameterError:  # the board does not fit: farther
            distance = (distance[0] * 1.25, distance[1] * 1.25)
    else:
        raise ParameterError(f"random camera: no board poses for {board} even at {distance[0]:.2f} m")
    flags = np.repeat([0, 1, 2], [n_whole, n_obl, n_part])
    order = rng.permutation(n_views)
    return np.concatenate(parts)[order], flags[order] == 2, flags[order] == 1


def _rim_cut(model, w: int, h: int) -> bool:
    """The image circle crosses the frame (seen just inside the rim's elevation, 360 azimuths)."""
    eta = float(model.rim_elevation) - 1e-3
    phi = np.linspace(0.0, 2.0 * math.pi, 360, endpoint=False)
    d = np.stack([np.cos(eta) * np.cos(phi), np.cos(eta) * np.sin(phi), np.full_like(phi, math.sin(eta))], axis=-1)
    q = model.project(d * 10.0)
    q = q[np.isfinite(q[:, 0])]
    return bool(len(q) == 0 or (q[:, 0] < 0).any() or (q[:, 0] > w - 1).any() or (q[:, 1] < 0).any()
                or (q[:, 1] > h - 1).any())


def draw_case(seed: int, setting: str = "full") -> Case:
    """The random case of ``seed`` (an integer >= 0) from the prior of this module's docstring.

    Parameters
    ----------
    seed : the seed; the same seed and setting give the same case.
    setting : ``"full"`` (the whole prior) or ``"fast"`` (480-800 px wide, 8-12 views).

    Examples
    --------
    >>> c = draw_case(3, "fast")
    >>> c.family in FAMILIES, 480 <= c.width <= 800, 8 <= c.n_views <= 12
    (True, True, True)
    >>> draw_case(3, "fast").poses.tolist() == c.poses.tolist()
    True
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParameterError(f"random camera: seed must be an integer >= 0, got {seed!r}")
    if setting not in SETTINGS:
        raise ParameterError(f"random camera: setting must be one of {', '.join(SETTINGS)}, got {setting!r}")
    rng = _stream(seed, f"random-cameras/{setting}")
    family = _choice(rng, FAMILIES, p=_FAMILY_P)
    w, h = _draw_size(rng, setting)
    cut = rng.random() < (0.35 if family == "fisheye" else 0.25)
    fill = rng.uniform(1.03, 1.35) if cut else rng.uniform(0.80, 0.97)
    R = fill * min(w, h) / 2.0
    if family.startswith("hyperbolic"):
        model, truth, lens = _hyperbolic(rng, R, w, h, offset=family == "hyperbolic-offset")
    elif family == "paraboloid":
        model, truth, lens = _paraboloid(rng, R, w, h)
    elif family == "unified":
        model, truth, lens = _unified(rng, R, w, h)
    else:
        model, truth, lens = _fisheye(rng, R, w, h)
    lens["fill"] = fill
    # the board, and its distance from the camera's resolution
    board = _draw_board(rng)
    res = _resolution_px_per_rad(model, w, h)
    if isinstance(board, CharucoBoard):  # a marker's bits need 2 px or so: bigger squares
        bits = int(board.dictionary[5]) + 2
        px = math.exp(rng.uniform(math.log(14.0), math.log(45.0))) * bits / 6.0
    else:
        px = math.exp(rng.uniform(math.log(9.0), math.log(40.0)))
    sigma = px / res  # a square's angle, rad
    band = float(model.rim_elevation - model.hole_elevation)
    x0, x1, y0, y1 = board.extent()
    sigma = min(sigma, 0.9 * band * board.square / min(x1 - x0, y1 - y0))  # its shorter side in the band
    if board.square / sigma < 0.35:  # nearer than 0.25 m: a bigger print of the same board
        square = next((q for q in _SQUARES_M if q / sigma >= 0.35), math.ceil(350.0 * sigma) / 1e3)
        k = square / board.square
        board = replace(board, square=square, **({"marker": round(board.marker * k, 4)}
                                                 if isinstance(board, CharucoBoard) else {}))
    d = max(board.square / sigma, 0.35)
    distance = (d / 1.4, d * 1.4)
    # the views
    if setting == "fast":
        n_views = int(rng.integers(8, 13))
    else:
        v_max = int(np.clip(_PIXEL_VIEWS / (w * h), 8, 40))
        n_views = 8 + int((v_max - 7) * rng.random() ** 2)  # a third of the way to v_max on average
    if isinstance(board, CharucoBoard):
        p_partial = rng.uniform(0.0, 0.5)
    else:
        p_partial = rng.uniform(0.05, 0.2) if rng.random() < 0.25 else 0.0
    p_oblique = rng.uniform(0.0, 0.35)
    poses, partial, oblique = _poses(model, board, n_views, p_partial, p_oblique, rng, (w, h), distance)
    # the look
    effects = ImageEffects(blur_sigma_px=rng.uniform(0.3, 1.3), vignetting=rng.uniform(0.0, 0.5),
                           read_noise=rng.uniform(0.002, 0.012), shot_noise=rng.uniform(0.0, 0.004),
                           housing=rng.uniform(0.0, 0.06))
    contrast = rng.uniform(0.3, 0.65) if rng.random() < 0.15 else 1.0
    jpeg = int(rng.integers(50, 96)) if rng.random() < 0.6 else None
    look = Look(effects=effects, contrast=float(contrast), jpeg_quality=jpeg)
    env = environment(rng, n_terms=3)  # three ripples: half the cost of the default six a pixel
    wrong = rng.random() < 0.04
    spec = _wrong_spec(rng, board) if wrong else board_spec(board)
    return Case(seed=int(seed), setting=setting, family=family, model=model, truth=truth, lens=lens, width=w,
                height=h, board=board, spec=spec, wrong_board=wrong, poses=poses, partial=partial, oblique=oblique,
                look=look, environment=env, rim_cut=_rim_cut(model, w, h))


def expected_cost_s(width: int, height: int, n_views: int) -> float:
    """The expected wall time (s) of one checkerboard camera of the sweep on 2 cores: rendering,
    panocal's command and OpenCV's pipeline, from the costs in this module's docstring (a fifth of
    the views failing OpenCV's checkerboard search)."""
    P = width * height
    render = 1.2e-6 * P * n_views
    panocal = 2.0 + 0.3e-6 * P * n_views
    opencv = 0.5 + n_views * (0.8 * 0.05e-6 * P + 0.2 * 0.64 * (P / 1.23e6) ** 1.4)
    return render + panocal + opencv


# ---------------------------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------------------------
class _GridRays:
    """A camera whose rays on the whole pixel grid of one image size are traced once.

    :func:`~panocal.synth.render.render_mirror_image` asks ``rays`` for every pixel of every view
    (the same grid each time; lens distortion and a non-central trace make it the dearest part of a
    view), then for the sub-samples at edges. The grid's rays are kept; a sub-sample's are the
    bilinear interpolation of its four grid neighbours (origins and directions, renormalised), which
    is within 1e-6 rad of the trace for these smooth cameras (tested), or traced where a neighbour
    sees nothing (at the rim, the hole and the frame). Everything else is the camera's.
    """

    def __init__(self, model, width: int, height: int):
        self._model, self._w, self._h = model, int(width), int(height)
        ys, xs = np.mgrid[0:height, 0:width]
        self._o, self._d = model.rays(np.stack([xs.ravel(), ys.ravel()], axis=-1).astype(float))
        self._central = bool(getattr(model, "central", True))

    def __getattr__(self, name):
        return getattr(self._model, name)

    def _is_grid(self, q: NDArray) -> bool:
        w, h = self._w, self._h
        return (q.shape == (w * h, 2) and q[0, 0] == 0 and q[0, 1] == 0 and q[-1, 0] == w - 1
                and q[-1, 1] == h - 1 and (w < 2 or q[1, 0] == 1) and (h < 2 or q[w, 1] == 1))

    def rays(self, q: ArrayLike) -> tuple[NDArray, NDArray]:
        q = np.asarray(q, dtype=float)
        if self._is_grid(q):
            return self._o, self._d
        flat = q.reshape(-1, 2)
        o, d = np.full((len(flat), 3), np.nan), np.full((len(flat), 3), np.nan)
        step = 1 << 20
        for s in range(0, len(flat), step):
            o[s:s + step], d[s:s + step] = self._interpolate(flat[s:s + step])
        return o.reshape(q.shape[:-1] + (3,)), d.reshape(q.shape[:-1] + (3,))

    def _interpolate(self, q: NDArray) -> tuple[NDArray, NDArray]:
        w, h = self._w, self._h
        x0, y0 = np.floor(q[:, 0]), np.floor(q[:, 1])
        inside = (x0 >= 0) & (y0 >= 0) & (x0 <= w - 2) & (y0 <= h - 2)
        i = (np.where(inside, y0, 0) * w + np.where(inside, x0, 0)).astype(np.int64)
        fx, fy = (q[:, 0] - x0)[:, None], (q[:, 1] - y0)[:, None]
        wts = ((1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy)
        idx = (i, i + 1, i + w, i + w + 1)
        d = sum(wt * self._d[j] for wt, j in zip(wts, idx))
        o = np.zeros_like(d) if self._central else sum(wt * self._o[j] for wt, j in zip(wts, idx))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        exact = ~(inside & np.isfinite(d[:, 0]))
        if self._central:
            o = np.where(np.isfinite(d[:, :1]), o, np.nan)
        if exact.any():
            o[exact], d[exact] = self._model.rays(q[exact])
        return o, d


def render_case(case: Case) -> RenderedCase:
    """Ray-trace every view of a case (:func:`panocal.synth.failure_sets`' rendering: the print's
    contrast, then :func:`~panocal.synth.render.render_mirror_image`'s defects), then encode each
    as its file (JPEG at the look's quality, or PNG) and decode it back.

    The noise is drawn from a stream of its own (the seed's), so a case renders the same every time.
    """
    rng = _stream(case.seed, f"random-cameras/{case.setting}/render")
    cam = _GridRays(case.model, case.width, case.height)
    raw_look = replace(case.look, jpeg_quality=None)
    images, encoded, corners = [], [], []
    for T in case.poses:
        view = _render(cam, case.board, T, case.width, case.height, rng, case.environment, raw_look)
        if case.look.jpeg_quality is None:
            ok, buf = cv2.imencode(".png", view.image)
        else:
            ok, buf = cv2.imencode(".jpg", view.image, [cv2.IMWRITE_JPEG_QUALITY, int(case.look.jpeg_quality)])
        if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
            raise ParameterError(f"random camera {case.seed}: image encoding failed")
        images.append(view.image if case.look.jpeg_quality is None else cv2.imdecode(buf, cv2.IMREAD_UNCHANGED))
        encoded.append(buf.tobytes())
        corners.append(view.corners_px)
    return RenderedCase(case=case, images=images, encoded=encoded, corners_px=corners,
                        corner_ids=np.asarray(case.board.corner_ids))


# ---------------------------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------------------------
def _model_json(model) -> dict:
    """A true camera as ``{"model": name, "params": {field: number or list}}`` (its dataclass fields)."""
    params = {}
    for f in dataclasses.fields(model):
        v = getattr(model, f.name)
        params[f.name] = [float(x) for x in v] if isinstance(v, tuple) else v if v is None or isinstance(v, str) \
            else float(v)
    return {"model": model.name, "params": params}


def truth_model(truth: dict):
    """The true camera of a ``truth.json`` (:func:`read_truth`): a panocal model or a :class:`FisheyeLens`."""
    d = truth["model"]
    cls = FisheyeLens if d["model"] == FisheyeLens.name else get_model(d["model"])
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d["params"].items()})


def case_fingerprint(case: Case) -> str:
    """A hash of everything a case's images depend on (the camera, size, board, poses, look and room):
    a cache of rendered cases is stale when its ``truth.json``'s ``fingerprint`` differs."""
    look = case.look
    env = case.environment
    parts = [json.dumps(_model_json(case.model), sort_keys=True), case.spec, board_spec(case.board),
             repr((case.width, case.height, look.contrast, look.jpeg_quality, look.effects)),
             np.round(case.poses, 12).tobytes(), repr((env.floor, env.sky, env.horizon_width)),
             np.round(np.concatenate([env.omega.ravel(), env.phase, env.amp]), 12).tobytes()]
    h = 0
    for part in parts:
        h = zlib.crc32(part if isinstance(part, bytes) else part.encode(), h)
    return f"{TRUTH_VERSION}-{h:08x}"


def _truth_json(r: RenderedCase) -> dict:
    c = r.case
    look = c.look
    views = []
    for name, T, part, obl, q in zip(c.files, c.poses, c.partial, c.oblique, r.corners_px):
        views.append({"file": name, "T_mirror_board": np.asarray(T).tolist(), "partial": bool(part),
                      "oblique": bool(obl), "visible": int(np.isfinite(q[:, 0]).sum()),
                      "corners_px": [[float(x), float(y)] if np.isfinite(x) else None for x, y in q]})
    return {"format": "panocal.synth.random_cameras", "version": TRUTH_VERSION, "fingerprint": case_fingerprint(c),
            "seed": c.seed,
            "setting": c.setting, "family": c.family, "truth": c.truth, "lens": c.lens,
            "model": _model_json(c.model), "image_size": [c.width, c.height], "board": c.spec,
            "printed_board": board_spec(c.board), "wrong_board": bool(c.wrong_board), "rim_cut": bool(c.rim_cut),
            "look": {"jpeg_quality": look.jpeg_quality, "contrast": look.contrast,
                     "blur_sigma_px": look.effects.blur_sigma_px, "vignetting": look.effects.vignetting,
                     "read_noise": look.effects.read_noise, "shot_noise": look.effects.shot_noise,
                     "housing": look.effects.housing},
            "image_format": c.image_format, "corner_ids": [int(i) for i in r.corner_ids],
            "describe": c.describe(), "views": views}


def write_case(case_or_rendered: Case | RenderedCase, folder: str | Path) -> list[Path]:
    """Write a case's image files (``view_NN.png`` or ``.jpg``) and ``truth.json`` into ``folder`` (created).

    A :class:`Case` is rendered first. Returns the image files' paths, in view order. ``truth.json``
    holds the case's numbers (:func:`read_truth`): family, truth, lens, the true model's
    fields (``model``: ``{"model": name, "params": {...}}``), the image size, the ``--board`` spec given and the printed
    board's, the look, and per view the pose and the true corner pixels (null where not seen).
    """
    r = render_case(case_or_rendered) if isinstance(case_or_rendered, Case) else case_or_rendered
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, buf in zip(r.case.files, r.encoded):
        p = folder / name
        p.write_bytes(buf)
        paths.append(p)
    (folder / "truth.json").write_text(json.dumps(_truth_json(r), indent=1))
    return paths


def read_truth(folder: str | Path) -> dict:
    """``truth.json`` of a written case, with ``model_object`` (:func:`truth_model`) added."""
    truth = json.loads((Path(folder) / "truth.json").read_text())
    if truth.get("format") != "panocal.synth.random_cameras":
        raise ParameterError(f"{folder}: truth.json is not a random camera's")
    truth["model_object"] = truth_model(truth)
    return truth
