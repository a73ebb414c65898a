"""A synthetic person holding a checkerboard around a camera (or a rig), for the wizard and its tests.

:class:`SyntheticBoards` draws a pool of board poses once and hands out frames the way a person
would show a board to a camera: hold it still for a while, move it away, show it at the next
place while it settles, hold it still again. Nothing is interpolated: a *hold* repeats the pose's
image with a little fresh sensor noise, the *settle* frames show the same image shifted by a few
pixels (the board is not yet steady), and the *move* frames show the room without the board.
Now and then the person comes back to an earlier place (a near duplicate the wizard should refuse).

Every camera of a rig sees the same board: a frame's pose is a function of its sequence number
only, so cameras triggered together (:class:`PulseTrigger`, one frame per pulse each) show the same
moment. The walk follows the camera being calibrated (:meth:`SyntheticBoards.set_active`): its own
poses (drawn around it with :func:`panocal.synth.boards.random_board_poses`) sorted by azimuth, and
in a rig also poses that two or more cameras see whole
(:func:`panocal.synth.rigboards.random_rig_board_poses`), so the kept sets calibrate the rig.

Images are rendered on first use (:func:`panocal.synth.boards.render_board_view`, about 0.1 s at
480 px) and cached, so a pose costs its render once per camera.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from panocal.capture.base import TriggerController, TriggerStatus, monotonic_ns
from panocal.capture.synthetic import SyntheticDriver
from panocal.geometry.poses import invert_T
from panocal.synth.boards import board_points_px, environment, random_board_poses, render_board_view
from panocal.synth.render import render_mirror_image
from panocal.synth.rigboards import random_rig_board_poses
from panocal.synth.scene import SyntheticRig
from panocal.wizard.coverage import PolarGrid

__all__ = ["Walk", "SyntheticBoards", "PulseTrigger", "synthetic_drivers", "single_camera_rig"]


@dataclass(frozen=True)
class Walk:
    """How the synthetic person moves the board, in frames.

    Attributes
    ----------
    hold : frames the board is held still at a place.
    settle : frames at the new place before it is still (shifted by a few px, decreasing).
    move : frames without the board between two places.
    revisit_every : every this many places, one earlier place is shown again (0: never).
    noise : standard deviation of the per-frame sensor noise, grey levels.
    """

    hold: int = 12
    settle: int = 3
    move: int = 2
    revisit_every: int = 6
    noise: float = 1.5

    @property
    def period(self) -> int:
        return self.move + self.settle + self.hold


class SyntheticBoards:
    """Board poses around a rig's cameras and the frames each camera sees of them.

    Parameters
    ----------
    rig : a :class:`panocal.synth.scene.SyntheticRig` (one camera at the origin for a single camera).
    board : the board.
    size : (width, height) of every image, px.
    n_poses : poses drawn around each camera (for its own calibration).
    n_shared : poses that two or more cameras see whole (rigs only).
    walk : the person's timing.
    seed : seed of the poses, the room and the noise.
    distance : (min, max) distance of the board from a camera, m.
    tilt_deg : (min, max) tilt of the board away from facing the camera, deg.

    Attributes
    ----------
    names : the cameras.
    poses : (P, 4, 4) every pose ``T_rig_board``, m.
    order : camera name -> pose indices in the order the person shows them to that camera.
    """

    def __init__(self, rig, board, *, size: tuple[int, int] = (480, 480), n_poses: int = 30, n_shared: int = 16,
                 walk: Walk = Walk(), seed: int = 0, distance: tuple[float, float] = (0.3, 0.8),
                 tilt_deg: tuple[float, float] = (0.0, 50.0)):
        self.rig = rig
        self.board = board
        self.size = (int(size[0]), int(size[1]))
        self.walk = walk
        self.names = tuple(rig.names)
        rng = np.random.default_rng(seed)
        self._env = environment(rng)
        self._seed = int(seed)
        w, h = self.size
        poses, own = [], {}
        for c, name in enumerate(self.names):
            T_mb = random_board_poses(rig.models[c], board, 4 * n_poses, rng=rng, distance=distance,
                                      tilt_deg=tilt_deg, image_size=self.size)
            T_mb = T_mb[self._balanced(rig.models[c], T_mb, n_poses)]
            own[name] = list(range(len(poses), len(poses) + len(T_mb)))
            poses.extend(rig.T_rig_cam[c] @ T for T in T_mb)
        shared: dict[str, list[int]] = {n: [] for n in self.names}
        if len(self.names) > 1 and n_shared > 0:
            T_s, seen = random_rig_board_poses(rig, board, n_shared, rng=rng, image_size=self.size)
            for T, s in zip(T_s, seen):
                for c in np.flatnonzero(s):
                    shared[self.names[c]].append(len(poses))
                poses.append(T)
        self.poses = np.array(poses)
        self._T_cam_rig = invert_T(np.asarray(rig.T_rig_cam))
        self.order = {n: self._walk_order(c, own[n] + shared[n], rng) for c, n in enumerate(self.names)}
        self._active = self.names[0]
        self._lock = threading.Lock()
        self._cache: dict[tuple[str, int], NDArray] = {}
        self._background: dict[str, NDArray] = {}
        self._noise = [np.rint(rng.normal(0.0, walk.noise, (h, w))).astype(np.int16) for _ in range(5)]

    # ---- the walk ---------------------------------------------------------------------------
    def _balanced(self, model, T_mb: NDArray, n: int, n_rings: int = 3) -> NDArray:
        """Indices of ``n`` of the poses ``T_mb``, taken in turn from the inner, middle and outer
        rings of the mirror image (by the ring its outermost corners reach), as a person would show
        the board high and low."""

        g = PolarGrid.from_model(model, self.size)
        q = board_points_px(model, self.board.object_points(), T_mb, *self.size)
        r = np.sort(np.hypot(q[..., 0] - g.centre_px[0], q[..., 1] - g.centre_px[1]), axis=1)[:, -3]
        ring = np.clip(((r - g.r_inner) / (g.r_outer - g.r_inner) * n_rings).astype(int), 0, n_rings - 1)
        pools = [list(np.flatnonzero(ring == k)) for k in range(n_rings)]
        out: list[int] = []
        while len(out) < n and any(pools):
            for p in pools:
                if p and len(out) < n:
                    out.append(int(p.pop(0)))
        return np.array(out, dtype=int)

    def _walk_order(self, c: int, idx: list[int], rng: np.random.Generator) -> list[int]:
        """Pose indices sorted by azimuth around camera ``c``, with earlier places revisited."""
        T_cb = self._T_cam_rig[c] @ self.poses[idx]
        centre = (T_cb[:, :3, :3] @ self.board.centre()) + T_cb[:, :3, 3]
        az = np.arctan2(centre[:, 1], centre[:, 0])
        seq = [idx[k] for k in np.argsort(az)]
        k = self.walk.revisit_every
        if k <= 0:
            return seq
        out: list[int] = []
        for i, p in enumerate(seq):
            out.append(p)
            if (i + 1) % k == 0:
                out.append(seq[int(rng.integers(0, i + 1))])
        return out

    def set_active(self, name: str) -> None:
        """Walk around camera ``name`` from now on."""
        if name not in self.names:
            raise KeyError(name)
        self._active = name

    @property
    def active(self) -> str:
        return self._active

    def state(self, sequence: int) -> tuple[str, int | None, tuple[int, int]]:
        """What frame ``sequence`` shows: ("move" | "settle" | "hold", pose index or None, (dx, dy) px)."""
        w = self.walk
        order = self.order[self._active]
        place, phase = divmod(int(sequence), w.period)
        pose = order[place % len(order)]
        if phase < w.move:
            return "move", None, (0, 0)
        phase -= w.move
        if phase < w.settle:
            amp = 3 * (w.settle - phase)  # 3 px per settle frame left: 9, 6, 3
            a = 2.0 * math.pi * ((place * 7 + phase * 3) % 16) / 16.0
            return "settle", pose, (int(round(amp * math.cos(a))), int(round(amp * math.sin(a))))
        return "hold", pose, (0, 0)

    def T_mirror_board(self, name: str, pose: int) -> NDArray:
        """(4, 4) pose ``pose`` in camera ``name``'s mirror frame, m."""
        return self._T_cam_rig[self.names.index(name)] @ self.poses[pose]

    # ---- images -------------------------------------------------------------------------------
    def _render(self, name: str, pose: int | None) -> NDArray:
        c = self.names.index(name)
        model = self.rig.models[c]
        w, h = self.size
        rng = np.random.default_rng([self._seed, c, 0 if pose is None else pose + 1])
        if pose is not None:
            T = self.T_mirror_board(name, pose)
            q = board_points_px(model, self.board.outline(8), T, w, h)
            if np.isfinite(q).all(axis=1).any():
                return render_board_view(model, self.board, T, w, h, rng=rng, background=self._env,
                                         supersample=2).image
        if name not in self._background:
            env = self._env
            self._background[name] = render_mirror_image(model, w, h, lambda o, d: env(d), rng=rng, supersample=2)
        return self._background[name]

    def image(self, name: str, pose: int | None) -> NDArray:
        """Camera ``name``'s noise-free image of pose ``pose`` (None: the room without the board)."""
        key = (name, -1 if pose is None else int(pose))
        with self._lock:
            img = self._cache.get(key)
        if img is None:
            img = self._render(name, pose)
            img.flags.writeable = False
            with self._lock:
                self._cache[key] = img
        return img

    def frame(self, name: str, sequence: int) -> NDArray:
        """Camera ``name``'s frame number ``sequence``: (H, W) uint8."""
        kind, pose, (dx, dy) = self.state(sequence)
        img = self.image(name, pose)
        if dx or dy:
            img = np.roll(img, (dy, dx), axis=(0, 1))
        noise = self._noise[int(sequence) % len(self._noise)]
        return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)

    def source(self, name: str):
        """``source(sequence) -> image`` for a :class:`~panocal.capture.synthetic.SyntheticDriver`."""
        if name not in self.names:
            raise KeyError(name)
        return lambda sequence: self.frame(name, sequence)

    def truth(self, name: str):
        """The true camera model of ``name`` (mirror frame, m)."""
        return self.rig.models[self.names.index(name)]


class PulseTrigger(TriggerController):
    """An in-process trigger for synthetic cameras: every :meth:`fire` pulses each driver once,
    so their sequence numbers advance together (one frame per pulse)."""

    name = "trigger (synthetic)"

    def __init__(self, drivers):
        self.drivers = list(drivers)
        self.pulses = 0
        self.period_s = 0.0
        self.last_fire_ns = 0

    def close(self) -> None:
        pass

    def fire(self) -> int:
        self.pulses += 1
        t = monotonic_ns()
        self.last_fire_ns = t
        for d in self.drivers:
            d.pulse(self.pulses, t)
        return self.pulses

    def arm(self, armed: bool = True) -> None:
        pass

    def set_period(self, period_s: float) -> None:
        self.period_s = float(period_s)

    def status(self) -> TriggerStatus:
        return TriggerStatus(False, self.period_s, self.pulses, "synthetic")

    def firmware_version(self) -> str:
        return "synthetic"


def synthetic_drivers(boards: SyntheticBoards, fps: float = 10.0) -> tuple[dict, PulseTrigger]:
    """One :class:`~panocal.capture.synthetic.SyntheticDriver` per camera of ``boards``, and the
    trigger that fires them together."""

    drivers = {n: SyntheticDriver(n, boards.source(n), fps=fps, seed=i) for i, n in enumerate(boards.names)}
    return drivers, PulseTrigger(drivers.values())


def single_camera_rig(model, name: str = "cam"):
    """A :class:`~panocal.synth.scene.SyntheticRig` of one camera at the origin."""

    return SyntheticRig.from_centres([name], [[0.0, 0.0, 0.0]], model)

