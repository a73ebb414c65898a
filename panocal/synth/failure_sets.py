"""Named synthetic calibration sets that reproduce the ways real catadioptric cameras fail to calibrate.

Each set is a camera a user might bring, with its ground truth: the true model, the board, the
datasheet values the user would give (:class:`~panocal.calibration.fit.MirrorPrior`), the corner
noise, noisy corner detections (fast, for fit-level tests) and, on request, the rendered images
(for the whole pipeline, detection included). Everything is deterministic given the seed.

====================================== ======================================================================
name                                   what it reproduces
====================================== ======================================================================
``ideal``                              the benign case: hyperbolic mirror, lens at the focus, no distortion
``tilt``                               the same with the lens tilted by up to 0.5 degree against the axis
``paraboloid-telecentric``             a paraboloidal mirror seen by an orthographic (telecentric) lens
``offset-focus``                       hyperbolic, the pinhole 1.5-3 mm off the focus (non-central); the
                                       mirror's a and b known from its datasheet
``wide-angle``                         hyperbolic seen through a wide-angle lens: strong radial distortion
                                       (k1 -0.2..-0.3, k2) and some tangential distortion
``jpeg-lowcontrast-vignetting``        JPEG quality 60, contrast cut to 30 %, vignetting to 40 % at the rim,
                                       sensor noise (corner level: 0.5 px corner noise instead of 0.2)
``rim-cut``                            ChArUco boards half of which are cut by the mirror's rim (partial
                                       views; checkerboard detection needs the whole board)
====================================== ======================================================================

Use :func:`make_set`; :data:`FAILURE_SETS` maps each name to its builder. :func:`ray_error_mrad`
measures a fitted model against the truth (median angle between back-projected rays).

Frames and units as in :mod:`panocal.synth.boards`: mirror frame (origin at the focus, +z along the
axis away from the lens), metres, pixels with (0, 0) at the centre of the top-left pixel.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from panocal.calibration.boards import INK_ALBEDO, PAPER_ALBEDO, Board, CharucoBoard, Checkerboard
from panocal.calibration.fit import MirrorPrior
from panocal.calibration.result import Detection
from panocal.errors import ParameterError
from panocal.models.paraboloid import ParaboloidCamera
from panocal.synth.boards import (
    BoardView,
    board_points_px,
    board_shader,
    board_wholly_visible,
    environment,
    random_board_poses,
)
from panocal.synth.camera import default_camera
from panocal.synth.render import ImageEffects, render_mirror_image

__all__ = ["FAILURE_SETS", "FailureSet", "Look", "make_set", "ray_error_mrad", "true_rms_px"]

#: The board of the checkerboard sets: 9 x 6 inner corners, 6 cm squares (as in bench/calibrate.py).
CHECKERBOARD = Checkerboard(9, 6, 0.06)
#: The board of the rim-cut set: 8 x 6 squares of 6 cm (35 ChArUco corners), 4.5 cm markers.
CHARUCO = CharucoBoard(8, 6, 0.06, 0.045, "DICT_4X4_50")


@dataclass(frozen=True)
class Look:
    """How a set's images look, beyond the camera: the defects of the rendered images.

    Attributes
    ----------
    effects : what :func:`~panocal.synth.render.render_mirror_image` adds (blur, vignetting, noise).
    contrast : the print's contrast relative to a normal board (1: paper 0.85 and ink 0.04 as printed;
        0.3: their difference cut to 30 % about their mean, as under flat, dim light).
    jpeg_quality : None for lossless images, else the JPEG quality (1..100) they are compressed at.
    """

    effects: ImageEffects = ImageEffects()
    contrast: float = 1.0
    jpeg_quality: int | None = None


@dataclass(frozen=True, eq=False)
class FailureSet:
    """A synthetic calibration set with its ground truth.

    Attributes
    ----------
    name, description : the set's name (a key of :data:`FAILURE_SETS`) and what it reproduces.
    model : the true camera (mirror frame).
    board : the board.
    prior : the datasheet values a user would give (``MirrorPrior()`` for none).
    noise_px : standard deviation of the Gaussian noise on each corner coordinate of ``detections``, px.
    image_size : (width, height), px.
    poses : (V, 4, 4) ``T_mirror_board`` of the views, m.
    truth_px : per view, (N_v, 2) true pixels of the visible corners (``model.project``).
    detections : per view, the :class:`~panocal.calibration.result.Detection` of the visible corners
        with the noise added (``method="truth"``); ``ids`` index ``board.object_points()``.
    explicit : the family and terms of the true model, as keyword arguments of
        :class:`~panocal.calibration.fit.FitOptions` (the "best explicit model" a user who knew the
        camera would force), e.g. ``{"model": "hyperbolic", "tilt": True}``.
    alternatives : other explicit models worth forcing, as ``explicit`` (the generic unified model
        with the true distortion terms where the true family cannot be fitted without a datasheet
        value the user does not have, as the hyperbola's xi with free lens distortion).
    views : with ``render=True``, the rendered :class:`~panocal.synth.boards.BoardView` of each pose
        (images of ``look``; their ``corners_px`` are the exact truth, NaN where not visible).
    look : the defects of the rendered images.
    seed : the seed the set was made with.
    """

    name: str
    description: str
    model: object
    board: Board
    prior: MirrorPrior
    noise_px: float
    image_size: tuple[int, int]
    poses: NDArray
    truth_px: list[NDArray]
    detections: list[Detection]
    explicit: dict
    alternatives: tuple[dict, ...] = ()
    views: list[BoardView] | None = None
    look: Look = field(default_factory=Look)
    seed: int = 0

    @property
    def images(self) -> dict[str, NDArray] | None:
        """File name -> rendered image (uint8), in view order; None unless rendered."""
        if self.views is None:
            return None
        return {d.file: v.image for d, v in zip(self.detections, self.views)}

    @property
    def true_rms_px(self) -> float:
        """The noise floor: RMS (px) of the detections against the true model's pixels."""
        return true_rms_px(self.detections, self.truth_px)

    def write_images(self, folder: str | Path) -> list[Path]:
        """Write the rendered images as lossless PNG files ``<file>.png`` into ``folder`` (created).

        JPEG sets are written as the pixels the JPEG decoder gave, so the artefacts are kept.
        """
        if self.views is None:
            raise ParameterError(f"failure set {self.name}: made with render=False, it has no images to write")
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        paths = []
        for name, img in self.images.items():
            p = folder / f"{name}.png"
            if not cv2.imwrite(str(p), img):
                raise ParameterError(f"failure set {self.name}: cannot write {p}")
            paths.append(p)
        return paths


def true_rms_px(detections: list[Detection], truth_px: list[NDArray]) -> float:
    """RMS distance (px) between detected corners and the true pixels of the same corners.

    Parameters
    ----------
    detections : V detections; ``corners_px`` (N_v, 2).
    truth_px : V arrays (N_v, 2) of true pixels, in the detections' corner order.
    """
    r = np.concatenate([d.corners_px - t for d, t in zip(detections, truth_px)])
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1))))


def ray_error_mrad(model, truth, image_size: tuple[int, int] | None = None, *, step: int | None = None,
                   min_valid: float = 0.5) -> float:
    """Median angle (mrad) between the rays two models back-project from the same pixels.

    The pixels are a grid (every ``step`` px, default 1/80 of the shorter image side) over the part
    of the image where the *true* model sees the mirror; pixels where ``model`` sees no mirror are
    left out, unless they are more than ``1 - min_valid`` of them, which is an error of the fit
    (the result is then ``inf``). Only directions are compared (``rays(q)[1]``), in the mirror frame.

    Parameters
    ----------
    model : the fitted camera.
    truth : the true camera.
    image_size : (width, height) px; default ``(2 cx + 1, 2 cy + 1)`` of the truth.
    """
    if image_size is None:
        image_size = (round(2 * truth.cx + 1), round(2 * truth.cy + 1))
    w, h = image_size
    step = step or max(2, min(w, h) // 80)
    ys, xs = np.mgrid[step // 2:h:step, step // 2:w:step]
    q = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
    d_true = truth.rays(q)[1]
    seen = np.isfinite(d_true[:, 0])
    q, d_true = q[seen], d_true[seen]
    d_est = model.rays(q)[1]
    ok = np.isfinite(d_est).all(axis=1)
    if ok.mean() < min_valid:
        return math.inf
    c = np.clip(np.sum(d_est[ok] * d_true[ok], axis=1), -1.0, 1.0)
    return 1e3 * float(np.median(np.arccos(c)))


# ---------------------------------------------------------------------------------------------
# the cameras
# ---------------------------------------------------------------------------------------------
def _scale(width: int, height: int) -> float:
    return min(width, height) / 1280.0


def _ideal(width, height, rng):
    return default_camera(width, height), {"model": "hyperbolic"}, MirrorPrior()


def _tilt(width, height, rng):
    tilt = rng.uniform(-0.5, 0.5, 2)
    tilt *= 0.5 / max(np.abs(tilt).max(), 1e-9)  # the larger tilt is exactly 0.5 degree
    cam = default_camera(width, height, misalignment=(*np.radians(tilt), 0.0, 0.0, 0.0))
    return cam, {"model": "hyperbolic", "tilt": True}, MirrorPrior()


def _paraboloid(width, height, rng):
    """A paraboloidal mirror (h = 20 mm) seen through a telecentric lens; the rim (28.6 mm) at
    20 degrees above the horizon fills 96 % of the shorter image side, the lens' own reflection
    (the hole) covers the central 12 %."""

    s = _scale(width, height)
    h = 0.02
    rim_el = math.radians(20.0)
    u_rim = math.cos(rim_el) / (1.0 - math.sin(rim_el))  # |u| of the rim on the unified plane
    gamma = 0.96 * 640.0 * s / u_rim
    cx, cy = (width - 1) / 2.0 + rng.uniform(-3, 3) * s, (height - 1) / 2.0 + rng.uniform(-3, 3) * s
    cam = ParaboloidCamera(h=h, magnification=gamma / h, cx=cx, cy=cy, rim_radius=h * u_rim,
                           hole_radius=0.12 * 640.0 * s)
    return cam, {"model": "paraboloid"}, MirrorPrior()


def _offset(width, height, rng):
    """The lens 1.5-3 mm from the focus in a random direction (mostly along the axis, where a
    mis-set lens tube puts it); the user has the mirror's datasheet (a, b)."""
    d = rng.normal(size=3) * np.array([0.5, 0.5, 1.0])
    d /= np.linalg.norm(d)
    t = d * rng.uniform(1.5e-3, 3e-3)
    cam = default_camera(width, height, misalignment=(0.0, 0.0, *t))
    return cam, {"model": "hyperbolic", "offset": True}, MirrorPrior(a=cam.a, b=cam.b)


def _wide_angle(width, height, rng):
    """A wide-angle lens: k1 in -0.3..-0.24 and k2 0.02..0.05 on the pinhole's normalised plane
    (12 % barrel at the rim), p1, p2 of 1..3e-3; f is raised so that the distorted rim still fills
    96 % of the shorter side."""
    k1, k2 = rng.uniform(-0.3, -0.24), rng.uniform(0.02, 0.05)
    p1, p2 = rng.uniform(1e-3, 3e-3, 2) * rng.choice([-1.0, 1.0], 2)
    base = default_camera(width, height)
    r_u = base.rim_image_radius / base.f  # the rim on the normalised plane (independent of f)
    f = base.rim_image_radius / (r_u * (1.0 + k1 * r_u**2 + k2 * r_u**4))
    cam = default_camera(width, height, f=f, distortion=(k1, k2, p1, p2))
    return cam, {"model": "hyperbolic", "distortion": True, "tangential": True}, MirrorPrior()


#: per set, the explicit models other than the true family that a user who knew the lens could force
_ALTERNATIVES = {"wide-angle": ({"model": "unified", "distortion": True, "tangential": True},)}


def _jpeg(width, height, rng):
    return default_camera(width, height), {"model": "hyperbolic"}, MirrorPrior()


@dataclass(frozen=True)
class _Spec:
    description: str
    camera: Callable  # (width, height, rng) -> (model, explicit, prior)
    noise_px: float = 0.2
    board: Board = CHECKERBOARD
    look: Look = field(default_factory=Look)
    rim_cut: float = 0.0  # fraction of the views whose board the rim cuts
    n_views: int = 20


_SPECS: dict[str, _Spec] = {
    "ideal": _Spec("hyperbolic mirror, lens at the focus, no distortion", _ideal),
    "tilt": _Spec("hyperbolic mirror, lens tilted by up to 0.5 degree", _tilt),
    "paraboloid-telecentric": _Spec("paraboloidal mirror seen through a telecentric (orthographic) lens",
                                    _paraboloid),
    "offset-focus": _Spec("hyperbolic mirror, the pinhole 1.5-3 mm off the focus; a and b from the datasheet",
                          _offset),
    "wide-angle": _Spec("hyperbolic mirror through a wide-angle lens: strong radial, some tangential distortion",
                        _wide_angle),
    "jpeg-lowcontrast-vignetting": _Spec(
        "JPEG quality 60, contrast 30 %, vignetting to 40 % at the rim, sensor noise", _jpeg, noise_px=0.5,
        look=Look(effects=ImageEffects(blur_sigma_px=0.8, vignetting=0.6, read_noise=0.01, shot_noise=0.003),
                  contrast=0.3, jpeg_quality=60)),
    "rim-cut": _Spec("ChArUco boards, half of them cut by the mirror's rim", _ideal, board=CHARUCO, rim_cut=0.5),
}


# ---------------------------------------------------------------------------------------------
# poses, corners and images
# ---------------------------------------------------------------------------------------------
def _distance(s: float) -> tuple[float, float]:
    """Board distances (m): 0.3-0.8 m at 1280 px (bench/calibrate.py), nearer in smaller images so
    that the squares stay about 10 px or more."""
    return (0.3, 0.3 + 0.5 * min(1.0, max(s, 0.5) ** 1.5))


def _rim_cut_poses(model, board: Board, n: int, rng, width: int, height: int, distance) -> NDArray:
    """``n`` poses whose board the rim cuts: 30 to 85 % of the corners visible, the others above
    the rim (not in the hole, not behind the board)."""
    P = board.object_points()
    rim, hole = model.rim_elevation, model.hole_elevation
    kept = []
    for _ in range(200):
        T = random_board_poses(model, board, 64, rng=rng, distance=distance, tilt_deg=(0.0, 40.0),
                               wholly_visible=False, image_size=(width, height))
        q = board_points_px(model, P, T, width, height)  # (B, N, 2)
        vis = np.isfinite(q[..., 0]).mean(axis=1)
        p_m = np.einsum("bij,nj->bni", T[:, :3, :3], P) + T[:, None, :3, 3]
        elev = np.arcsin(p_m[..., 2] / np.linalg.norm(p_m, axis=-1))
        centre_el = elev.mean(axis=1)
        # the missing corners are those beyond the rim: the board straddles the rim's elevation
        ok = (vis >= 0.3) & (vis <= 0.85) & (centre_el > 0.5 * (rim + hole)) & (elev.max(axis=1) > rim)
        # and every visible corner faces the camera (no corner lost to the board's edge-on side)
        ok &= np.all(np.isfinite(q[..., 0]) | (elev > rim - 0.02), axis=1)
        kept.extend(T[ok])
        if len(kept) >= n:
            return np.stack(kept[:n])
    raise ParameterError(f"failure set rim-cut: found only {len(kept)} of {n} poses cut by the rim")


def _render(model, board: Board, T: NDArray, width: int, height: int, rng, env, look: Look) -> BoardView:
    """One view of ``look``: the print's contrast reduced, then :func:`render_mirror_image`'s
    defects, then JPEG compression."""
    shade = board_shader(board, T, env)
    if look.contrast != 1.0:
        ill = 0.9  # board_shader's illumination
        mid = 0.5 * ill * (PAPER_ALBEDO + INK_ALBEDO)
        c = look.contrast
        base = shade

        def shade(o, d, _base=base):  # the board and the background alike lose contrast
            return mid + c * (_base(o, d) - mid)

    img = render_mirror_image(model, width, height, shade, rng=rng, effects=look.effects, supersample=4)
    if look.jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(look.jpeg_quality)])
        if not ok:  # pragma: no cover - OpenCV always encodes a uint8 image
            raise ParameterError("failure set: JPEG encoding failed")
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    corners = board_points_px(model, board.object_points(), T, width, height)
    visible = np.all(np.isfinite(corners), axis=-1)
    wholly = bool(visible.all()) and bool(board_wholly_visible(model, board, T, width, height))
    return BoardView(image=img, corners_px=corners, corner_ids=board.corner_ids, visible=visible,
                     T_mirror_board=T, wholly_visible=wholly, board=board)


def _builder(name: str) -> Callable[..., FailureSet]:
    spec = _SPECS[name]

    def build(*, seed: int = 0, n_views: int | None = None, width: int = 1280, height: int = 1280,
              render: bool = False) -> FailureSet:
        return _make(name, spec, seed=seed, n_views=spec.n_views if n_views is None else n_views,
                     width=width, height=height, render=render)

    build.__name__ = f"make_{name.replace('-', '_')}"
    build.__doc__ = f"The {name!r} failure set: {spec.description} (see :func:`make_set`)."
    return build


def _make(name: str, spec: _Spec, *, seed: int, n_views: int, width: int, height: int, render: bool) -> FailureSet:
    for what, v, lo in (("n_views", n_views, 1), ("width", width, 160), ("height", height, 160)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= 8192:
            raise ParameterError(f"failure set {name}: {what} must be an integer from {lo} to 8192, got {v!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParameterError(f"failure set {name}: seed must be an integer >= 0, got {seed!r}")
    # one stream per (set, seed): the sets do not share random numbers
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(name.encode())]))
    model, explicit, prior = spec.camera(width, height, rng)
    board = spec.board
    dist = _distance(_scale(width, height))
    n_cut = round(spec.rim_cut * n_views)
    poses = random_board_poses(model, board, n_views - n_cut, rng=rng, distance=dist, image_size=(width, height))
    if n_cut:
        cut = _rim_cut_poses(model, board, n_cut, rng, width, height, dist)
        poses = np.concatenate([poses, cut])[rng.permutation(n_views)]
    P = board.object_points()
    q_all = board_points_px(model, P, poses, width, height)  # (V, N, 2)
    truth, dets = [], []
    for i in range(n_views):
        vis = np.isfinite(q_all[i, :, 0])
        q = q_all[i, vis]
        ids = np.asarray(board.corner_ids)[vis]
        truth.append(q)
        noisy = q + rng.normal(scale=spec.noise_px, size=q.shape)
        dets.append(Detection(file=f"{name}-{i:02d}", found=True, corners_px=noisy, ids=ids, method="truth"))
    views = None
    if render:
        env = environment(rng)
        views = [_render(model, board, T, width, height, rng, env, spec.look) for T in poses]
    return FailureSet(name=name, description=spec.description, model=model, board=board, prior=prior,
                      noise_px=spec.noise_px, image_size=(int(width), int(height)), poses=poses, truth_px=truth,
                      detections=dets, explicit=explicit, alternatives=_ALTERNATIVES.get(name, ()), views=views,
                      look=spec.look, seed=int(seed))


#: Every failure set by name -> its builder ``build(*, seed, n_views, width, height, render) -> FailureSet``.
FAILURE_SETS: dict[str, Callable[..., FailureSet]] = {name: _builder(name) for name in _SPECS}


def make_set(name: str, *, seed: int = 0, n_views: int | None = None, width: int = 1280, height: int = 1280,
             render: bool = False) -> FailureSet:
    """Make the failure set ``name`` (a key of :data:`FAILURE_SETS`).

    Parameters
    ----------
    name : the set.
    seed : random seed (>= 0); the same seed gives the same set.
    n_views : number of board views (default 20).
    width, height : image size, px; the camera scales with the shorter side (as
        :func:`~panocal.synth.camera.default_camera`), and the boards come nearer in small images.
    render : also ray-trace the images (slow: about 0.3 s a view at 640 px, 1 s at 1280 px).

    Returns
    -------
    :class:`FailureSet`.

    Examples
    --------
    >>> s = make_set("tilt", seed=1, n_views=4, width=320, height=320)
    >>> len(s.detections), s.explicit
    (4, {'model': 'hyperbolic', 'tilt': True})
    """
    try:
        build = FAILURE_SETS[name]
    except (KeyError, TypeError):
        raise ParameterError(f"unknown failure set {name!r}; known sets: {', '.join(FAILURE_SETS)}") from None
    return build(seed=seed, n_views=n_views, width=width, height=height, render=render)
