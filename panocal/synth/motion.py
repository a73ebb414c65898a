"""A rig that moves through a synthetic scene: paths, a corridor, and the images of every set.

:mod:`panocal.synth.scene` puts a rig at the origin of its world; here the rig walks. Frames: the
world frame W of the scene (m, z up); the rig frame R of :class:`~panocal.synth.scene.SyntheticRig`;
set ``s`` has the pose ``T_world_rig[s]`` (``p_world = transform(T_world_rig[s], p_rig)``), so its
camera ``i`` is at ``T_world_rig[s] @ rig.T_rig_cam[i]``. Angles are radians inside, degrees only in
the arguments that say so.

* :func:`plan_path` / :func:`rig_path` -- a closed walk at walking speed with small, smooth, seeded
  roll and pitch and the yaw following the path (1.2 m/s at about 2 sets a second by default:
  0.5 to 0.6 m between sets): ``"loop"`` goes round the textured room of
  :func:`~panocal.synth.scene.make_scene` (a star-shaped curve around the room's centre, kept clear
  of its pillars and boxes by the rig's size plus a margin), ``"corridor"`` goes down one side of a
  long corridor (:func:`make_corridor_scene`) and back up the other. Both end where they started
  (after a whole number of laps), so the last sets revisit the first: a loop to close (a walk of
  too few sets for 3/4 of a lap stays open, at walking speed).
* :func:`make_corridor_scene` -- a long corridor textured like the room, with pillars and boxes
  against its walls.
* :class:`MovingWorld` / :func:`make_moving_world` -- a scene, a rig, its path, and the rendered
  images of set ``s`` (:meth:`MovingWorld.images`, through :func:`~panocal.synth.scene.render_rig`
  with the rig's cameras moved to the set's pose, cached), and the ground truth a session records
  (:meth:`MovingWorld.ground_truth`; :func:`scene_of` rebuilds the scene from it).

Everything random is drawn from the seeds given, so a path, a scene and every image are
deterministic.

Examples
--------
>>> p = plan_path("corridor", 40)
>>> p.T_world_rig.shape, round(p.speed_m_s, 2)
((40, 4, 4), 1.2)
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from panocal.errors import ParameterError
from panocal.geometry.poses import invert_T, rot_x, rot_y, rot_z, transform
from panocal.synth.camera import default_camera
from panocal.synth.render import ImageEffects
from panocal.synth.scene import Observations, Scene, SyntheticRig, make_scene, observe, render_rig

__all__ = ["KINDS", "RigPath", "MovingWorld", "plan_path", "rig_path", "make_corridor_scene", "corridor_length_m",
           "make_moving_world", "scene_of", "clearance_m", "tilt_rad"]

#: the paths: a loop through the room, and out and back along a corridor
KINDS = ("loop", "corridor")
#: free space (m) kept between the rig's outermost camera (plus its mirror) and any surface
MARGIN_M = 0.3
#: radius (m) added to the outermost camera centre for the mirror and its housing
MIRROR_RADIUS_M = 0.1
#: half the distance (m) between the corridor path's two straight legs (its turns' radius)
CORRIDOR_LEG_M = 0.6
#: largest number of sets a path is planned for
MAX_SETS = 100_000


@dataclass(frozen=True, eq=False)
class RigPath:
    """A planned walk.

    Attributes
    ----------
    kind : ``"loop"`` or ``"corridor"``.
    T_world_rig : (S, 4, 4) pose of the rig at each set, world frame, m.
    rate_hz : sets per second at ``speed_m_s`` (the step is chosen so the walk closes).
    speed_m_s : walking speed, m/s.
    lap_m : length of one lap of the closed curve, m.
    laps : whole laps walked from the first set to the last (which is back at the first); 0 for a
        walk too short to close (less than 3/4 of a lap at the nominal rate: an open stretch of the
        curve at the nominal step).
    """

    kind: str
    T_world_rig: NDArray
    rate_hz: float
    speed_m_s: float
    lap_m: float
    laps: int

    @property
    def closed(self) -> bool:
        """Whether the last set is back at the first (a loop to close)."""
        return self.laps > 0

    @property
    def length_m(self) -> float:
        """Length of the walk from the first set to the last, m."""
        n = self.T_world_rig.shape[0]
        return self.lap_m * self.laps if self.laps else (n - 1) * self.step_m

    @property
    def step_m(self) -> float:
        """Distance between consecutive sets along the curve, m."""
        return self.speed_m_s / self.rate_hz


# ---------------------------------------------------------------------------------------------
# the corridor
# ---------------------------------------------------------------------------------------------
def _rig_radius(rig: SyntheticRig | None) -> float:
    """Horizontal radius (m) of the rig: its outermost camera centre plus the mirror."""
    if rig is None:
        rig = SyntheticRig.vertical_square()
    return float(np.max(np.hypot(rig.centres[:, 0], rig.centres[:, 1]))) + MIRROR_RADIUS_M


def corridor_length_m(n_sets: int, *, speed_m_s: float = 1.2, rate_hz: float = 2.0,
                      rig: SyntheticRig | None = None) -> float:
    """Length (m) of a corridor whose out-and-back walk of ``n_sets`` sets at ``speed_m_s`` and
    ``rate_hz`` is one lap (at least 8 m)."""
    walk = (int(n_sets) - 1) * speed_m_s / rate_hz
    straight = max(4.0, 0.5 * (walk - 2 * math.pi * CORRIDOR_LEG_M))
    return max(8.0, straight + 2 * (CORRIDOR_LEG_M + _rig_radius(rig) + MARGIN_M) + 0.2)


def make_corridor_scene(rng: np.random.Generator, *, length_m: float = 30.0, width_m: float = 4.4,
                        height_m: float = 3.2, floor_m: float = -1.6, spacing_m: float = 2.5,
                        depth_m: float = 0.45, texel_size: float = 0.008) -> Scene:
    """A long corridor along +x, textured like the room of :func:`~panocal.synth.scene.make_scene`.

    The corridor is the box ``x in [-1.5, length_m - 1.5]``, ``|y| <= width_m / 2``, ``z in
    [floor_m, floor_m + height_m]`` (world frame, m; the rig's height is z = 0). Every ``spacing_m``
    or so along each wall stands a pillar (full height) or a box (0.5 to 1.4 m high), at most
    ``depth_m`` deep and against the wall, so the middle ``width_m - 2 depth_m`` stays free.

    Parameters
    ----------
    rng : random generator (objects and textures).
    length_m, width_m, height_m : the corridor's size, m.
    floor_m : height of the floor, m.
    spacing_m : mean distance between objects along a wall, m.
    depth_m : largest depth of an object from its wall, m.
    texel_size : texel size, m (coarser than the room's 5 mm: the corridor is large).

    Returns
    -------
    Scene
    """
    vals = {"length_m": length_m, "width_m": width_m, "height_m": height_m, "spacing_m": spacing_m,
            "depth_m": depth_m, "texel_size": texel_size}
    for k, v in vals.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ParameterError(f"corridor scene: {k} must be a positive number, got {v!r}")
    if not (4.0 <= length_m <= 1000.0 and 2 * depth_m + 1.0 < width_m <= 50.0 and 2.0 <= height_m <= 50.0):
        raise ParameterError(f"corridor scene: length {length_m} m (4..1000), width {width_m} m (> 2 depth + 1 "
                             f"m, <= 50) or height {height_m} m (2..50) out of range")
    lo = np.array([-1.5, -width_m / 2, floor_m])
    hi = np.array([length_m - 1.5, width_m / 2, floor_m + height_m])
    objects = []
    for side in (-1.0, 1.0):
        x = lo[0] + rng.uniform(0.3, 1.0) * spacing_m
        while True:
            w = rng.uniform(0.3, 1.0)
            if x + w > hi[0] - 0.3:
                break
            d = rng.uniform(0.2, depth_m)
            pillar = rng.random() < 0.4
            top = hi[2] if pillar else floor_m + rng.uniform(0.5, 1.4)
            y0, y1 = (lo[1], lo[1] + d) if side < 0 else (hi[1] - d, hi[1])
            objects.append((f"{'pillar' if pillar else 'box'}{len(objects) + 1}", (x, y0, floor_m), (x + w, y1, top)))
            x += w + spacing_m * rng.uniform(0.5, 1.5)
    return make_scene(rng, room_lo=lo, room_hi=hi, objects=objects, texel_size=texel_size)


# ---------------------------------------------------------------------------------------------
# closed curves through the free space
# ---------------------------------------------------------------------------------------------
def _ray_box_2d(d: NDArray, lo: NDArray, hi: NDArray) -> NDArray:
    """(A,) distance from the origin along unit directions d (A, 2) to where it enters the 2-D box
    [lo, hi] (inf where it misses; 0 inside)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (lo[None] - 0.0) / d
        t1 = (hi[None] - 0.0) / d
    tn = np.nanmax(np.fmin(t0, t1), axis=1)
    tf = np.nanmin(np.fmax(t0, t1), axis=1)
    return np.where((tn <= tf) & (tf > 0), np.maximum(tn, 0.0), np.inf)


def _free_xy(scene: Scene, clear: float, xy: NDArray) -> NDArray:
    """(M,) bool: points xy (M, 2) are at least ``clear`` m inside the room's walls and outside every
    object's footprint grown by ``clear`` (a square grow: conservative)."""
    lo, hi = scene.box_lo[0, :2] + clear, scene.box_hi[0, :2] - clear
    ok = np.all((xy >= lo) & (xy <= hi), axis=1)
    for b in range(1, scene.n_boxes):
        inside = np.all((xy > scene.box_lo[b, :2] - clear) & (xy < scene.box_hi[b, :2] + clear), axis=1)
        ok &= ~inside
    return ok


def _loop_curve(scene: Scene, clear: float, n: int = 1440) -> NDArray:
    """(n, 2) a closed star-shaped curve (counter-clockwise) around the room's free centre, each point
    at least ``clear`` from every wall and object footprint."""
    # the centre: the origin (the static rig's place, kept free by make_scene) if free, else the room's
    c = np.zeros(2)
    if not _free_xy(scene, clear + 0.3, c[None])[0]:
        c = 0.5 * (scene.box_lo[0, :2] + scene.box_hi[0, :2])
        if not _free_xy(scene, clear + 0.3, c[None])[0]:
            raise ParameterError("loop path: neither the origin nor the room's centre is free for the rig")
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    d = np.stack([np.cos(th), np.sin(th)], axis=1)
    # free distance along each azimuth: the room's walls pulled in, the objects grown, by `clear`
    lo, hi = scene.box_lo[0, :2] + clear - c, scene.box_hi[0, :2] - clear - c
    with np.errstate(divide="ignore"):
        free = np.min(np.where(d > 0, hi / d, np.where(d < 0, lo / d, np.inf)), axis=1)
    for b in range(1, scene.n_boxes):
        free = np.minimum(free, _ray_box_2d(d, scene.box_lo[b, :2] - clear - c, scene.box_hi[b, :2] + clear - c))
    # stay in the middle of the free space (a walk, not a wall hug), then smooth: the smallest within
    # +-30 degrees, a circular Gaussian of 10 degrees
    r = np.minimum(0.85 * free, 4.0)
    w = int(round(n * 30 / 360))
    r = np.min(np.stack([np.roll(r, k) for k in range(-w, w + 1)]), axis=0)
    sig = n * 10 / 360
    k = np.arange(-3 * int(sig), 3 * int(sig) + 1)
    g = np.exp(-0.5 * (k / sig) ** 2)
    g /= g.sum()
    r = np.sum(np.stack([np.roll(r, j) for j in k]) * g[:, None], axis=0)
    for _ in range(60):  # smoothing may cut a corner: shrink towards the (free) centre until clear
        xy = c + r[:, None] * d
        if _free_xy(scene, clear, xy).all():
            return xy
        r *= 0.97
    raise ParameterError(f"loop path: no closed curve keeps {clear:.2f} m clear of the scene's objects")


def _stadium_curve(scene: Scene, clear: float, leg: float = CORRIDOR_LEG_M, n_per_m: int = 40) -> NDArray:
    """(M, 2) a closed counter-clockwise stadium along the corridor's x axis: out along y = -leg, a
    half-turn of radius ``leg`` at the far end, back along y = +leg, a half-turn at the start."""
    y0 = 0.5 * (scene.box_lo[0, 1] + scene.box_hi[0, 1])
    x0 = scene.box_lo[0, 0] + clear + leg + 0.1
    x1 = scene.box_hi[0, 0] - clear - leg - 0.1
    if x1 - x0 < 1.0:
        raise ParameterError(f"corridor path: the corridor ({scene.box_hi[0, 0] - scene.box_lo[0, 0]:.1f} m) is "
                             f"too short for the rig")
    m = max(2, int((x1 - x0) * n_per_m))
    a = max(8, int(math.pi * leg * n_per_m))
    xs = np.linspace(x0, x1, m, endpoint=False)
    ang = np.linspace(-np.pi / 2, np.pi / 2, a, endpoint=False)
    out = np.stack([xs, np.full(m, y0 - leg)], axis=1)
    turn1 = np.stack([x1 + leg * np.cos(ang), y0 + leg * np.sin(ang)], axis=1)
    back = np.stack([xs[::-1] + (x1 - x0) / m, np.full(m, y0 + leg)], axis=1)
    turn0 = np.stack([x0 - leg * np.cos(ang), y0 - leg * np.sin(ang)], axis=1)
    xy = np.concatenate([out, turn1, back, turn0])
    if not _free_xy(scene, clear, xy).all():
        raise ParameterError(f"corridor path: objects stand within {clear:.2f} m of the path (the corridor is "
                             f"too narrow for the rig)")
    return xy


def _smooth_noise(rng: np.random.Generator, t: NDArray, bound: float, n_terms: int = 4,
                  f_range: tuple[float, float] = (0.04, 0.3)) -> NDArray:
    """(S,) a smooth random signal of time t (S,), s: sinusoids of random frequency (Hz), phase and
    weight, scaled so that |signal| <= bound everywhere (and reaching about 0.7 bound)."""
    f = rng.uniform(*f_range, n_terms)
    ph = rng.uniform(0, 2 * np.pi, n_terms)
    a = rng.uniform(0.3, 1.0, n_terms)
    a /= a.sum()
    return bound * np.sum(a[:, None] * np.sin(2 * np.pi * f[:, None] * t[None] + ph[:, None]), axis=0)


def _walk(kind: str, xy: NDArray, n_sets: int, speed_m_s: float, rate_hz: float, tilt_deg: float, bob_m: float,
          seed: int) -> RigPath:
    """Walk the closed curve xy (M, 2) with ``n_sets`` sets, the last back at the first."""
    seg = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    lap = float(s_knots[-1])
    walk = (n_sets - 1) * speed_m_s / rate_hz
    laps = int(walk / lap + 0.25)  # close the walk when it is at least 3/4 of a lap at the nominal rate
    step = laps * lap / (n_sets - 1) if laps else speed_m_s / rate_hz
    s = (np.arange(n_sets) * step) % lap
    if laps:
        s[-1] = 0.0  # exactly back at the start (a whole number of laps)
    closed = np.concatenate([xy, xy[:1]])
    x = np.interp(s, s_knots, closed[:, 0])
    y = np.interp(s, s_knots, closed[:, 1])
    # heading: the tangent, from points a little ahead and behind on the curve
    h = 0.25
    ahead = np.stack([np.interp((s + h) % lap, s_knots, closed[:, 0]), np.interp((s + h) % lap, s_knots, closed[:, 1])], 1)
    behind = np.stack([np.interp((s - h) % lap, s_knots, closed[:, 0]), np.interp((s - h) % lap, s_knots, closed[:, 1])], 1)
    tangent = ahead - behind
    yaw = np.arctan2(tangent[:, 1], tangent[:, 0])
    rate = speed_m_s / step
    t = np.arange(n_sets) / rate
    rng = np.random.default_rng([int(seed), 17])
    tilt = math.radians(tilt_deg) / math.sqrt(2.0)  # roll and pitch each: the total tilt stays <= tilt_deg
    roll = _smooth_noise(rng, t, tilt)
    pitch = _smooth_noise(rng, t, tilt)
    z = _smooth_noise(rng, t, bob_m, f_range=(0.3, 0.9))
    T = np.zeros((n_sets, 4, 4))
    for k in range(n_sets):
        T[k, :3, :3] = rot_z(yaw[k]) @ rot_y(pitch[k]) @ rot_x(roll[k])
    T[:, :3, 3] = np.stack([x, y, z], axis=1)
    T[:, 3, 3] = 1.0
    T.setflags(write=False)
    return RigPath(kind=kind, T_world_rig=T, rate_hz=float(rate), speed_m_s=float(speed_m_s), lap_m=lap, laps=laps)


def plan_path(kind: str, n_sets: int, *, scene: Scene | None = None, rig: SyntheticRig | None = None,
              speed_m_s: float = 1.2, rate_hz: float = 2.0, tilt_deg: float = 3.0, bob_m: float = 0.02,
              seed: int = 0) -> RigPath:
    """A closed walk of ``n_sets`` sets through ``scene``.

    Parameters
    ----------
    kind : ``"loop"`` (round the room of :func:`~panocal.synth.scene.make_scene`) or ``"corridor"``
        (down a corridor of :func:`make_corridor_scene` and back).
    n_sets : number of sets (2 to 100000; 30 to 200 are the designed range).
    scene : the scene to walk through; None for ``Scene.default(seed)`` (loop) or the corridor of
        ``make_corridor_scene(default_rng(seed), length_m=corridor_length_m(n_sets, ...))``.
    rig : the rig whose size the path keeps clear of the objects; None for the default rig.
    speed_m_s : walking speed, m/s.
    rate_hz : the nominal set rate, Hz. The step between sets is ``speed_m_s / rate_hz`` adjusted so
        the walk is a whole number of laps (the last set is back at the first); :attr:`RigPath.rate_hz`
        is the rate that gives. A walk shorter than 3/4 of a lap (few sets) keeps the nominal step and
        does not close (``laps == 0``).
    tilt_deg : bound on the rig's tilt (the angle of its z axis from the vertical), degrees; roll
        and pitch are smooth seeded signals of about a tenth of a hertz.
    bob_m : bound on the rig's height change (a walker's bob), m.
    seed : seed of the tilts and the bob (and of the default scene).

    Returns
    -------
    RigPath
    """
    if kind not in KINDS:
        raise ParameterError(f"rig path: kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if isinstance(n_sets, bool) or not isinstance(n_sets, (int, np.integer)) or not 2 <= n_sets <= MAX_SETS:
        raise ParameterError(f"rig path: n_sets must be an integer in [2, {MAX_SETS}], got {n_sets!r}")
    for name, v, lo, hi in (("speed_m_s", speed_m_s, 0.01, 50.0), ("rate_hz", rate_hz, 0.01, 1000.0),
                            ("tilt_deg", tilt_deg, 0.0, 30.0), ("bob_m", bob_m, 0.0, 0.5)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
            raise ParameterError(f"rig path: {name} must be a number in [{lo}, {hi}], got {v!r}")
    clear = _rig_radius(rig) + MARGIN_M
    if scene is None:
        scene = scene_of(_default_spec(kind, int(n_sets), speed_m_s, rate_hz, rig), seed)
    xy = _loop_curve(scene, clear) if kind == "loop" else _stadium_curve(scene, clear)
    return _walk(kind, xy, int(n_sets), float(speed_m_s), float(rate_hz), float(tilt_deg), float(bob_m), int(seed))


def rig_path(kind: str, n_sets: int, *, speed_m_s: float = 1.2, rate_hz: float = 2.0, tilt_deg: float = 3.0,
             seed: int = 0, scene: Scene | None = None, rig: SyntheticRig | None = None) -> NDArray:
    """(S, 4, 4) ``T_world_rig`` of the walk :func:`plan_path` plans (same arguments), world frame, m."""
    return plan_path(kind, n_sets, scene=scene, rig=rig, speed_m_s=speed_m_s, rate_hz=rate_hz, tilt_deg=tilt_deg,
                     seed=seed).T_world_rig


def tilt_rad(T_world_rig: NDArray) -> NDArray:
    """(S,) angle between each pose's z axis and the world's vertical, rad."""
    return np.arccos(np.clip(np.asarray(T_world_rig)[:, 2, 2], -1.0, 1.0))


def clearance_m(scene: Scene, rig: SyntheticRig, T_world_rig: NDArray) -> NDArray:
    """(S,) the smallest distance (m) from any camera centre of the rig at each pose to the scene:
    to the room's walls, floor and ceiling from inside, to every object from outside (negative
    inside an object or outside the room)."""
    T = np.asarray(T_world_rig)
    C = np.einsum("sij,cj->sci", T[:, :3, :3], rig.centres) + T[:, None, :3, 3]  # (S, C, 3) world
    room = np.minimum(C - scene.box_lo[0], scene.box_hi[0] - C).min(axis=-1)
    d = room
    for b in range(1, scene.n_boxes):
        lo, hi = scene.box_lo[b], scene.box_hi[b]
        gap = np.maximum(np.maximum(lo - C, C - hi), 0.0)
        outside = np.linalg.norm(gap, axis=-1)
        inside = np.minimum(C - lo, hi - C).min(axis=-1)
        d = np.minimum(d, np.where(outside > 0, outside, -inside))
    return d.min(axis=1)


# ---------------------------------------------------------------------------------------------
# the moving world
# ---------------------------------------------------------------------------------------------
def _default_spec(kind: str, n_sets: int, speed_m_s: float, rate_hz: float, rig: SyntheticRig | None) -> dict:
    if kind == "loop":
        return {"kind": "room"}
    return {"kind": "corridor", "length_m": round(corridor_length_m(n_sets, speed_m_s=speed_m_s, rate_hz=rate_hz,
                                                                    rig=rig), 3)}


def scene_of(spec: dict, seed: int) -> Scene:
    """The scene a moving world's ground truth names: ``{"kind": "room"}`` is ``Scene.default(seed)``,
    ``{"kind": "corridor", "length_m": L}`` is ``make_corridor_scene(default_rng(seed), length_m=L)``."""
    kind = spec.get("kind") if isinstance(spec, dict) else None
    if kind == "room":
        return Scene.default(int(seed))
    if kind == "corridor":
        return make_corridor_scene(np.random.default_rng(int(seed)), length_m=float(spec["length_m"]))
    raise ParameterError(f"moving world: unknown scene {spec!r} (room or corridor)")


@dataclass(eq=False)
class MovingWorld:
    """A rig walking through a scene, and the images of every set (see :func:`make_moving_world`).

    Attributes
    ----------
    kind : the path, ``"loop"`` or ``"corridor"``.
    seed : the seed of the scene, the path and the images.
    scene : the scene (world frame W, m).
    scene_spec : how :func:`scene_of` rebuilds ``scene`` from ``seed`` (JSON).
    rig : the cameras, ``T_rig_cam`` in the rig frame.
    path : the walk; ``T_world_rig`` (S, 4, 4) is its poses.
    size : (width, height) of the images, px.
    supersample, channels, effects : as in :func:`~panocal.synth.scene.render_rig`.
    cache_sets : rendered sets kept (the drivers of every camera ask for the same set in turn).
    """

    kind: str
    seed: int
    scene: Scene
    scene_spec: dict
    rig: SyntheticRig
    path: RigPath
    size: tuple[int, int]
    supersample: int = 2
    channels: int = 3
    effects: ImageEffects = ImageEffects(dtype="uint8")
    cache_sets: int = 4
    _cache: OrderedDict = field(default_factory=OrderedDict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def T_world_rig(self) -> NDArray:
        """(S, 4, 4) the rig's pose at each set, world frame, m."""
        return self.path.T_world_rig

    @property
    def n_sets(self) -> int:
        return self.T_world_rig.shape[0]

    def __len__(self) -> int:
        return self.n_sets

    def _check(self, s: int) -> int:
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 0 <= s < self.n_sets:
            raise ParameterError(f"moving world: set {s!r} out of range 0..{self.n_sets - 1}")
        return int(s)

    def rig_at(self, s: int) -> SyntheticRig:
        """The rig's cameras at set ``s``: ``T_world_cam = T_world_rig[s] @ T_rig_cam`` (in the
        ``T_rig_cam`` slot, so :func:`~panocal.synth.scene.render_rig` and
        :func:`~panocal.synth.scene.observe` see the world frame)."""
        s = self._check(s)
        return SyntheticRig(self.rig.names, self.T_world_rig[s] @ self.rig.T_rig_cam, self.rig.models)

    def images(self, s: int) -> dict[str, NDArray]:
        """Every camera's image of set ``s``: camera name -> (H, W, 3) RGB (or (H, W) grey) of
        ``effects.dtype``. Rendered once (noise seeded by ``(seed, s)``), then from the cache; safe
        to call from several threads (one renders, the others wait for it)."""
        s = self._check(s)
        with self._lock:
            hit = self._cache.get(s)
            if hit is not None:
                self._cache.move_to_end(s)
                return hit
            imgs = render_rig(self.scene, self.rig_at(s), rng=np.random.default_rng([self.seed, 1, s]),
                              width=self.size[0], height=self.size[1], effects=self.effects, channels=self.channels,
                              supersample=self.supersample)
            for im in imgs.values():
                im.flags.writeable = False
            self._cache[s] = imgs
            while len(self._cache) > max(1, self.cache_sets):
                self._cache.popitem(last=False)
            return imgs

    def observe(self, s: int, points_world: NDArray) -> Observations:
        """:func:`~panocal.synth.scene.observe` of world points (N, 3), m, by the rig at set ``s``
        (rays ``v_rig`` in the world frame)."""
        return observe(self.scene, self.rig_at(s), points_world)

    def truth_points(self, s: int, n_points: int = 300, *, min_views: int = 2) -> NDArray:
        """(n, 3) ground-truth points (texture corners) seen by at least ``min_views`` cameras of the rig
        at set ``s``, world frame, m; at most ``n_points``, drawn with a seed of ``(seed, s)``."""
        rng = np.random.default_rng([self.seed, 2, self._check(s)])
        order = rng.permutation(self.scene.feature_uv.shape[0])
        cand = self.scene.surface_point(self.scene.feature_surface[order], self.scene.feature_uv[order])
        near = np.linalg.norm(cand - self.T_world_rig[s, :3, 3], axis=1) < 15.0  # a corridor is long
        cand = cand[near]
        seen = self.observe(s, cand).n_views >= min_views
        return cand[seen][:n_points]

    def to_rig(self, s: int, points_world: NDArray) -> NDArray:
        """World points (N, 3) in the rig frame of set ``s``, m."""
        return transform(invert_T(self.T_world_rig[self._check(s)]), points_world)

    def ground_truth(self) -> dict[str, Any]:
        """What a session records of this world (JSON): the seed, the scene, the path and the true
        ``T_world_rig`` of every set (set number as a string -> 4 x 4 list), read back by
        :func:`panocal.session.truth.true_rig_poses`."""
        return {"synthetic_seed": int(self.seed), "scene": dict(self.scene_spec), "motion": self.kind,
                "rate_hz": float(self.path.rate_hz), "speed_m_s": float(self.path.speed_m_s),
                "T_world_rig": {str(k): T.tolist() for k, T in enumerate(self.T_world_rig)}}


def make_moving_world(kind: str = "loop", n_sets: int = 30, size: tuple[int, int] = (640, 640), seed: int = 0, *,
                      rig: SyntheticRig | None = None, layout=None, speed_m_s: float = 1.2, rate_hz: float = 2.0,
                      tilt_deg: float = 3.0, supersample: int = 2, channels: int = 3,
                      effects: ImageEffects = ImageEffects(dtype="uint8")) -> MovingWorld:
    """A rig walking ``n_sets`` sets through a scene; images are rendered on demand.

    Parameters
    ----------
    kind : ``"loop"`` (the room ``Scene.default(seed)``, the scene a static world of ``seed`` has) or
        ``"corridor"`` (a corridor of :func:`make_corridor_scene` long enough for the walk).
    n_sets : number of sets.
    size : (width, height) of the images, px.
    seed : seed of the scene, the path's tilts and the images' noise.
    rig : the cameras; None for ``layout``'s, or the default vertical square, with
        ``default_camera(*size)``.
    layout : a :class:`panocal.rigs.layout.RigLayout` to take the cameras from (when ``rig`` is None).
    speed_m_s, rate_hz, tilt_deg : as in :func:`plan_path`.
    supersample, channels, effects : as in :func:`~panocal.synth.scene.render_rig`; ``supersample=1``
        renders about 3 times faster.

    Returns
    -------
    MovingWorld
    """
    w, h = (int(size), int(size)) if np.isscalar(size) else (int(size[0]), int(size[1]))
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise ParameterError(f"moving world: image size must be 16 to 8192 px a side, got {w} x {h}")
    if supersample not in (1, 2, 3, 4):
        raise ParameterError(f"moving world: supersample must be 1 to 4, got {supersample!r}")
    if rig is None:
        model = default_camera(w, h)
        rig = SyntheticRig.from_layout(layout, model) if layout is not None else SyntheticRig.vertical_square(model=model)
    if kind not in KINDS:
        raise ParameterError(f"moving world: kind must be one of {', '.join(KINDS)}, got {kind!r}")
    spec = _default_spec(kind, int(n_sets), speed_m_s, rate_hz, rig)
    scene = scene_of(spec, seed)
    path = plan_path(kind, n_sets, scene=scene, rig=rig, speed_m_s=speed_m_s, rate_hz=rate_hz, tilt_deg=tilt_deg,
                     seed=seed)
    return MovingWorld(kind=kind, seed=int(seed), scene=scene, scene_spec=spec, rig=rig, path=path, size=(w, h),
                       supersample=int(supersample), channels=int(channels), effects=effects)
