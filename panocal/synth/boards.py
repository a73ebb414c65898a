"""Calibration boards seen through a catadioptric camera, with exact ground truth.

A *board* is a flat printed target: :class:`Checkerboard` (inner corners only) or
:class:`CharucoBoard` (OpenCV's ChArUco, drawn with ``cv2.aruco``). :func:`render_board_view`
ray-traces what a camera model sees of a board at a known pose, in front of a smooth synthetic
room (:func:`environment`), and returns the image with the pixel of every board corner
(``model.project`` of the corner, NaN where the corner is not visible).

Board frame (``board``): see :mod:`panocal.calibration.boards`, where the boards are defined
    (OpenCV's convention: the print is on the -z face, so a board facing a camera has +z pointing
    away from it).

Mirror frame (``mirror``)
    As in :mod:`panocal.models.hyperbolic`: origin at the mirror focus F, +z away from the lens.
    Poses are ``T_mirror_board`` (4, 4): ``p_mirror = transform(T_mirror_board, p_board)``.

Parity
    A mirror image has odd parity (docs/maths.md §2): the print appears mirror-reversed. OpenCV's ArUco and
    ChArUco detectors therefore find markers only on the horizontally flipped image
    ``image[:, ::-1]``, whose pixel x maps back to ``width - 1 - x``. Checkerboards have no
    handedness, so ``cv2.findChessboardCorners`` works on either.

Everything random is drawn from the ``rng`` passed in, so every result is deterministic given
``np.random.default_rng(seed)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.calibration.boards import (  # noqa: F401  (re-exported: the boards this module renders)
    INK_ALBEDO, PAPER_ALBEDO, Board, CharucoBoard, Checkerboard, _check_count,
)
from panocal.errors import ParameterError, check_shape
from panocal.geometry.poses import T_from_R_t, skew, transform
from panocal.synth.render import ImageEffects, Shader, render_mirror_image

__all__ = [
    "Board",
    "BoardView",
    "CharucoBoard",
    "Checkerboard",
    "Environment",
    "board_points_px",
    "board_shader",
    "board_wholly_visible",
    "environment",
    "random_board_poses",
    "render_board_set",
    "render_board_view",
]

def _check_range(name: str, value, lo: float, hi: float) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ParameterError(f"random_board_poses: {name} must be a (min, max) pair, got {value!r}") from None
    if not (lo <= a <= b <= hi):
        raise ParameterError(f"random_board_poses: {name} must satisfy {lo} <= min <= max <= {hi}, got {value!r}")
    return a, b


# ---------------------------------------------------------------------------------------------
# environment and shader
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Environment:
    """A smooth, low-contrast room: radiance as a function of direction only.

    ``radiance(d) = floor + (sky - floor) · sigmoid(elevation / horizon_width) + Σ_k amp_k cos(ω_k·d + φ_k)``,
    clipped to [0, 1]. Build it with :func:`environment`.

    Attributes
    ----------
    floor, sky : radiance well below and well above the horizon, in [0, 1].
    horizon_width : softness of the horizon, rad.
    omega : (K, 3) spatial frequencies of the ripples, rad per unit direction.
    phase : (K,) rad.
    amp : (K,) radiance.
    """

    floor: float
    sky: float
    horizon_width: float
    omega: NDArray
    phase: NDArray
    amp: NDArray

    def __call__(self, d: ArrayLike) -> NDArray:
        """Radiance (N,) in [0, 1] along unit directions ``d`` (N, 3), mirror frame."""
        d = check_shape(d, "N,3", "d")
        elev = np.arcsin(np.clip(d[:, 2], -1.0, 1.0))
        val = self.floor + (self.sky - self.floor) / (1.0 + np.exp(-elev / self.horizon_width))
        val = val + np.cos(d @ self.omega.T + self.phase) @ self.amp
        return np.clip(val, 0.0, 1.0)


def environment(rng: np.random.Generator, *, n_terms: int = 6, ripple: float = 0.04) -> Environment:
    """A random :class:`Environment`: a darker floor, a brighter sky and a few gentle ripples.

    Parameters
    ----------
    rng : random generator (consumed deterministically).
    n_terms : number of low-frequency ripples.
    ripple : largest amplitude of one ripple (radiance).

    Examples
    --------
    >>> env = environment(np.random.default_rng(0))
    >>> env(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])).shape
    (2,)
    """
    floor = rng.uniform(0.22, 0.32)
    sky = rng.uniform(0.55, 0.68)
    width = rng.uniform(0.08, 0.15)
    dirs = rng.standard_normal((n_terms, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    omega = dirs * rng.uniform(0.5, 3.0, (n_terms, 1))
    phase = rng.uniform(0.0, 2.0 * np.pi, n_terms)
    amp = ripple * rng.uniform(0.3, 1.0, n_terms)
    return Environment(float(floor), float(sky), float(width), omega, phase, amp)


def board_shader(board: Board, T_mirror_board: ArrayLike,
                 background: Callable[[NDArray], NDArray] | float, *,
                 illumination: float = 0.9, back: float = 0.3) -> Shader:
    """A shader for :func:`~panocal.synth.render.render_mirror_image`: a board in front of a background.

    Parameters
    ----------
    board : the board.
    T_mirror_board : (4, 4) pose of the board in the mirror frame (m).
    background : radiance along directions, ``background(d (N, 3)) -> (N,)`` in [0, 1]
        (e.g. an :class:`Environment`), or a constant radiance.
    illumination : irradiance on the print; the printed face's radiance is ``illumination * albedo``.
    back : radiance of the board's unprinted back (a ray hitting the board from +z).

    Returns
    -------
    ``shade(o, d) -> (N,)``: radiance along rays with origins ``o`` (N, 3) (m) and unit directions
    ``d`` (N, 3), mirror frame.
    """
    T = check_shape(T_mirror_board, "4,4", "T_mirror_board")
    R = T[:3, :3].copy()
    t = T[:3, 3].copy()
    x0, x1, y0, y1 = board.extent()

    def shade(o: NDArray, d: NDArray) -> NDArray:
        o_b = (o - t) @ R  # R^T (o - t): board frame
        d_b = d @ R
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -o_b[:, 2] / d_b[:, 2]
        xy = o_b[:, :2] + s[:, None] * d_b[:, :2]
        hit = np.isfinite(s) & (s > 0)
        hit &= (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
        out = np.empty(d.shape[0])
        miss = ~hit
        if callable(background):
            out[miss] = background(d[miss])
        else:
            out[miss] = float(background)
        front = hit & (d_b[:, 2] > 0)  # travelling towards +z: the ray meets the printed -z face
        out[front] = illumination * board.albedo(xy[front])
        out[hit & ~front] = back
        return out

    return shade


# ---------------------------------------------------------------------------------------------
# ground truth
# ---------------------------------------------------------------------------------------------
def board_points_px(model, p_board: ArrayLike, T_mirror_board: ArrayLike, width: int, height: int) -> NDArray:
    """Pixels of points on the printed face of a board, NaN where they cannot be seen.

    A point is seen when ``model.project`` finds it (docs/maths.md §1 visibility: mirror, rim, hole), the
    pixel lies in the image (0 <= x <= width-1, 0 <= y <= height-1), and the printed face looks
    towards the reflection point the point is seen from (F for a central model, the origin of
    ``model.rays`` otherwise); a board seen edge-on or from behind shows no points.

    Parameters
    ----------
    model : camera model with ``project`` (and ``rays`` if not central), mirror frame.
    p_board : (..., 3) points in the board frame, m.
    T_mirror_board : (4, 4) board pose, m; or (B, 4, 4) poses, each applied to every point.
    width, height : image size, px.

    Returns
    -------
    (..., 2) pixels (x, y), NaN where not visible; (B, ..., 2) for B poses.
    """
    p_b = check_shape(p_board, "...,3", "p_board")
    T = check_shape(T_mirror_board, "...,4,4", "T_mirror_board")
    p_m = transform(T[..., None, :, :] if T.ndim > 2 and p_b.ndim > 1 else T, p_b)
    q = model.project(p_m)
    ok = np.all(np.isfinite(q), axis=-1)
    ok &= (q[..., 0] >= 0) & (q[..., 0] <= width - 1) & (q[..., 1] >= 0) & (q[..., 1] <= height - 1)
    if getattr(model, "central", True):
        o = np.zeros_like(p_m)
    else:
        o = model.rays(np.where(ok[..., None], q, 0.0))[0]
    n_print = -T[..., :3, 2]  # outward normal of the printed face, mirror frame
    if T.ndim > 2 and p_b.ndim > 1:
        n_print = n_print[..., None, :]
    with np.errstate(invalid="ignore"):
        ok &= np.sum((o - p_m) * n_print, axis=-1) > 0
    return np.where(ok[..., None], q, np.nan)


def board_wholly_visible(model, board: Board, T_mirror_board: ArrayLike, width: int, height: int, *,
                         n_per_side: int = 32, n_grid: int = 9) -> NDArray | bool:
    """Whether all of a board is seen: every corner, the whole outline of the sheet and its interior.

    The outline (``n_per_side`` points per edge) and an ``n_grid`` x ``n_grid`` interior grid must
    all project into the image (:func:`board_points_px`), and the sheet must not contain the nadir
    seen from F (a sheet around the lens' own reflection could otherwise have a visible outline).

    Parameters
    ----------
    model, board : camera model (mirror frame) and board.
    T_mirror_board : (4, 4) or (B, 4, 4) board poses, m.
    width, height : image size, px.

    Returns
    -------
    bool, or (B,) bool for a batch of poses.
    """
    T = check_shape(T_mirror_board, "...,4,4", "T_mirror_board")
    batch = T.ndim > 2
    Tb = T.reshape(-1, 4, 4)
    x0, x1, y0, y1 = board.extent()
    gx, gy = np.meshgrid(np.linspace(x0, x1, n_grid), np.linspace(y0, y1, n_grid))
    grid = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=-1)
    pts = np.concatenate([board.object_points(), board.outline(n_per_side), grid])
    q = board_points_px(model, pts, Tb, width, height)
    ok = np.all(np.isfinite(q), axis=(-1, -2))
    # the nadir ray from F, intersected with each board plane
    R, t = Tb[:, :3, :3], Tb[:, :3, 3]
    o_b = -np.einsum("bji,bj->bi", R, t)
    d_b = np.einsum("bji,j->bi", R, np.array([0.0, 0.0, -1.0]))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -o_b[:, 2] / d_b[:, 2]
    xy = o_b[:, :2] + s[:, None] * d_b[:, :2]
    nadir = np.isfinite(s) & (s > 0) & (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
    ok &= ~nadir
    return ok.reshape(T.shape[:-2]) if batch else bool(ok[0])


@dataclass(frozen=True, eq=False)
class BoardView:
    """One rendered view of a board with its ground truth.

    Attributes
    ----------
    image : (height, width) image of ``effects.dtype``.
    corners_px : (N, 2) float pixels (x, y) of the board corners, NaN where not visible.
    corner_ids : (N,) int ids of the corners (OpenCV's ChArUco ids; the index for a checkerboard).
    visible : (N,) bool, the corner is visible (its pixel is finite).
    T_mirror_board : (4, 4) board pose, m.
    wholly_visible : every corner and the whole sheet is inside the mirror image.
    board : the board.
    """

    image: NDArray
    corners_px: NDArray
    corner_ids: NDArray
    visible: NDArray
    T_mirror_board: NDArray
    wholly_visible: bool
    board: Board | None = field(default=None)


def render_board_view(model, board: Board, T_mirror_board: ArrayLike, width: int, height: int, *,
                      rng: np.random.Generator, effects: ImageEffects = ImageEffects(), supersample: int = 4,
                      background: Callable[[NDArray], NDArray] | float | None = None) -> BoardView:
    """Render a board at a known pose and give the pixel of each of its corners.

    Parameters
    ----------
    model : camera model (e.g. :class:`~panocal.models.HyperbolicCamera`), mirror frame.
    board : :class:`Checkerboard` or :class:`CharucoBoard`.
    T_mirror_board : (4, 4) board pose, m.
    width, height : image size, px.
    rng : random generator; draws the environment (unless ``background`` is given), then the noise.
    effects : defects added by :func:`~panocal.synth.render.render_mirror_image`.
    supersample : samples per pixel side at edges.
    background : radiance behind the board (see :func:`board_shader`); None draws an :func:`environment`.

    Returns
    -------
    :class:`BoardView`. The corner pixels come from ``model.project``, so they carry the same lens
    distortion and misalignment as the image.

    Examples
    --------
    >>> from panocal.synth.camera import default_camera
    >>> cam, board = default_camera(320, 320), Checkerboard(4, 3, 0.05)
    >>> T = random_board_poses(cam, board, 1, rng=np.random.default_rng(1))[0]
    >>> view = render_board_view(cam, board, T, 320, 320, rng=np.random.default_rng(2))
    >>> view.image.shape, bool(view.visible.all()), view.wholly_visible
    ((320, 320), True, True)
    """
    T = check_shape(T_mirror_board, "4,4", "T_mirror_board").copy()
    if background is None:
        background = environment(rng)
    image = render_mirror_image(model, width, height, board_shader(board, T, background), rng=rng,
                                effects=effects, supersample=supersample)
    corners = board_points_px(model, board.object_points(), T, width, height)
    visible = np.all(np.isfinite(corners), axis=-1)
    wholly = bool(visible.all()) and board_wholly_visible(model, board, T, width, height)
    return BoardView(image=image, corners_px=corners, corner_ids=board.corner_ids, visible=visible,
                     T_mirror_board=T, wholly_visible=wholly, board=board)


# ---------------------------------------------------------------------------------------------
# poses
# ---------------------------------------------------------------------------------------------
def _axis_angle(axis: NDArray, angle: NDArray) -> NDArray:
    """(B, 3, 3) rotations by ``angle`` (B,) rad about unit ``axis`` (B, 3) (Rodrigues)."""
    K = skew(axis)
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def _draw_poses(model, board: Board, m: int, rng: np.random.Generator, distance, tilt, roll) -> NDArray:
    lo = float(getattr(model, "hole_elevation", -math.pi / 2))
    hi = float(getattr(model, "rim_elevation", math.pi / 2))
    phi = rng.uniform(-math.pi, math.pi, m)
    eta = rng.uniform(lo, hi, m)
    dist = rng.uniform(distance[0], distance[1], m)
    beta = rng.uniform(0.0, 2.0 * math.pi, m)
    tau = np.radians(rng.uniform(tilt[0], tilt[1], m))
    rho = np.radians(rng.uniform(roll[0], roll[1], m))

    z0 = np.stack([np.cos(eta) * np.cos(phi), np.cos(eta) * np.sin(phi), np.sin(eta)], axis=-1)
    x0 = np.stack([-np.sin(phi), np.cos(phi), np.zeros(m)], axis=-1)
    y0 = np.cross(z0, x0)
    R0 = np.stack([x0, y0, z0], axis=-1)  # columns: board axes facing F (+z away from F)
    R_tilt = _axis_angle(np.stack([np.cos(beta), np.sin(beta), np.zeros(m)], axis=-1), tau)
    R_roll = _axis_angle(np.tile([0.0, 0.0, 1.0], (m, 1)), rho)
    R = R0 @ R_tilt @ R_roll
    centre = dist[:, None] * z0
    t = centre - R @ board.centre()
    return T_from_R_t(R, t)


def _check_draws(name: str, value, minimum: int) -> int:
    """A count of poses or draws (not a board side, so not capped as one): an integer >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ParameterError(f"random_board_poses: {name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def random_board_poses(model, board: Board, n: int, *, rng: np.random.Generator,
                       distance: tuple[float, float] = (0.4, 1.2), tilt_deg: tuple[float, float] = (0.0, 50.0),
                       roll_deg: tuple[float, float] = (-180.0, 180.0), wholly_visible: bool = True,
                       image_size: tuple[int, int] | None = None, max_tries: int | None = None) -> NDArray:
    """Random poses of a board around a catadioptric camera.

    The sheet's centre is put at a uniform azimuth, an elevation uniform between
    ``model.hole_elevation`` and ``model.rim_elevation`` (what the mirror sees, rad) and a distance
    from F uniform in ``distance``; the printed face looks at F, then the board is tilted by an angle
    uniform in ``tilt_deg`` about a random in-plane axis and turned about its normal by ``roll_deg``.

    Parameters
    ----------
    model : camera model, mirror frame.
    board : the board.
    n : number of poses.
    rng : random generator.
    distance : (min, max) distance of the sheet's centre from F, m.
    tilt_deg, roll_deg : (min, max) tilt away from facing F and in-plane rotation, degrees.
    wholly_visible : keep only poses for which :func:`board_wholly_visible` holds (reject and redraw).
    image_size : (width, height) px for the visibility test; default ``(2 cx + 1, 2 cy + 1)``.
    max_tries : most candidate poses drawn in all; default ``200 n + 200``.

    Returns
    -------
    (n, 4, 4) poses ``T_mirror_board``, m.

    Raises
    ------
    ParameterError
        For bad ranges, or when ``max_tries`` draws do not give ``n`` wholly visible poses.
    """
    n = _check_draws("n", n, minimum=0)
    distance = _check_range("distance", distance, 1e-9, math.inf)
    tilt = _check_range("tilt_deg", tilt_deg, 0.0, 90.0)
    roll = _check_range("roll_deg", roll_deg, -360.0, 360.0)
    if image_size is None:
        image_size = (int(round(2 * model.cx + 1)), int(round(2 * model.cy + 1)))
    width, height = image_size
    max_tries = 200 * n + 200 if max_tries is None else _check_draws("max_tries", max_tries, minimum=1)
    if not wholly_visible:
        return _draw_poses(model, board, n, rng, distance, tilt, roll)
    kept: list[NDArray] = []
    tried = 0
    while sum(len(k) for k in kept) < n and tried < max_tries:
        m = min(max(4 * n, 16), max_tries - tried)
        T = _draw_poses(model, board, m, rng, distance, tilt, roll)
        tried += m
        kept.append(T[board_wholly_visible(model, board, T, width, height)])
    poses = np.concatenate(kept) if kept else np.zeros((0, 4, 4))
    if len(poses) < n:
        raise ParameterError(f"random_board_poses: found only {len(poses)} of n={n} wholly visible poses in "
                           f"max_tries={max_tries} draws; use a smaller board, a larger distance or a smaller tilt")
    return poses[:n]


def render_board_set(model, board: Board, n: int, *, rng: np.random.Generator, width: int, height: int,
                     effects: ImageEffects = ImageEffects(), supersample: int = 4, **pose_kwargs) -> list[BoardView]:
    """``n`` views of a board at :func:`random_board_poses`, all in front of one :func:`environment`.

    Parameters
    ----------
    model, board, n, rng : as for :func:`random_board_poses`.
    width, height : image size, px.
    effects, supersample : as for :func:`render_board_view`.
    **pose_kwargs : passed to :func:`random_board_poses` (``distance``, ``tilt_deg``, ...).

    Returns
    -------
    list of :class:`BoardView`.
    """
    pose_kwargs.setdefault("image_size", (width, height))
    poses = random_board_poses(model, board, n, rng=rng, **pose_kwargs)
    env = environment(rng)
    return [render_board_view(model, board, T, width, height, rng=rng, effects=effects, supersample=supersample,
                              background=env) for T in poses]
