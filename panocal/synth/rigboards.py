"""Boards seen by several cameras of a rig at once: ground truth for the rig calibration.

:func:`random_rig_board_poses` puts a board around a rig where two or more cameras see all of
it; :func:`rig_board_captures` turns the poses into per-camera corner detections (projection
plus noise, no rendering), and :func:`render_rig_board_sets` into images.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from panocal.calibration.boards import Board
from panocal.calibration.result import Detection
from panocal.errors import ParameterError
from panocal.geometry.poses import invert_T
from panocal.synth.boards import _axis_angle, board_points_px, board_wholly_visible, board_shader, environment
from panocal.synth.render import ImageEffects, render_mirror_image

__all__ = ["random_rig_board_poses", "rig_board_captures", "render_rig_board_sets"]


def _sizes(rig, image_size):
    if image_size is not None:
        return [tuple(image_size)] * len(rig)
    return [(int(round(2 * m.cx + 1)), int(round(2 * m.cy + 1))) for m in rig.models]


def random_rig_board_poses(rig, board: Board, n: int, *, rng: np.random.Generator, min_cameras: int = 2,
                           distance: tuple[float, float] = (0.7, 1.6), elevation_deg: tuple[float, float] = (-25, 25),
                           tilt_deg: tuple[float, float] = (0.0, 35.0), image_size=None,
                           max_tries: int | None = None) -> tuple[NDArray, NDArray]:
    """Random board poses around a rig, each wholly seen by at least ``min_cameras`` cameras.

    The sheet's centre is put at a uniform azimuth around the rig's centroid, an elevation uniform
    in ``elevation_deg`` and a distance uniform in ``distance`` (m); its printed face looks at the
    centroid, then it is tilted by up to ``tilt_deg`` about a random in-plane axis and turned
    about its normal at random.

    Parameters
    ----------
    rig : :class:`panocal.synth.SyntheticRig`.
    board : the board.
    n : number of poses.
    rng : random generator.
    image_size : (width, height) px of every camera; default each model's ``(2 cx + 1, 2 cy + 1)``.

    Returns
    -------
    T_rig_board : (n, 4, 4) board poses in the rig frame, m.
    seen : (n, N) bool, which cameras see each board whole.
    """
    if n < 0 or min_cameras < 1:
        raise ParameterError(f"random_rig_board_poses: need n >= 0 and min_cameras >= 1, got {n}, {min_cameras}")
    sizes = _sizes(rig, image_size)
    centroid = rig.centres.mean(axis=0)
    max_tries = 400 * n + 400 if max_tries is None else max_tries
    T_cam_rig = invert_T(rig.T_rig_cam)
    kept_T, kept_s = [], []
    tried = 0
    while sum(len(k) for k in kept_T) < n and tried < max_tries:
        m = min(max(8 * n, 32), max_tries - tried)
        tried += m
        phi = rng.uniform(-math.pi, math.pi, m)
        eta = np.radians(rng.uniform(*elevation_deg, m))
        dist = rng.uniform(*distance, m)
        out = np.stack([np.cos(eta) * np.cos(phi), np.cos(eta) * np.sin(phi), np.sin(eta)], axis=-1)
        z0 = out  # board +z points away from the rig (the printed face, -z, looks at it)
        x0 = np.stack([-np.sin(phi), np.cos(phi), np.zeros(m)], axis=-1)
        y0 = np.cross(z0, x0)
        R0 = np.stack([x0, y0, z0], axis=-1)
        beta = rng.uniform(0, 2 * math.pi, m)
        R_tilt = _axis_angle(np.stack([np.cos(beta), np.sin(beta), np.zeros(m)], axis=-1),
                             np.radians(rng.uniform(*tilt_deg, m)))
        R_roll = _axis_angle(np.tile([0.0, 0.0, 1.0], (m, 1)), rng.uniform(-math.pi, math.pi, m))
        R = R0 @ R_tilt @ R_roll
        T = np.tile(np.eye(4), (m, 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = centroid + dist[:, None] * out - R @ board.centre()
        seen = np.stack([board_wholly_visible(rig.models[c], board, T_cam_rig[c] @ T, *sizes[c])
                         for c in range(len(rig))], axis=1)
        ok = seen.sum(axis=1) >= min_cameras
        kept_T.append(T[ok])
        kept_s.append(seen[ok])
    T = np.concatenate(kept_T) if kept_T else np.zeros((0, 4, 4))
    seen = np.concatenate(kept_s) if kept_s else np.zeros((0, len(rig)), bool)
    if len(T) < n:
        raise ParameterError(f"random_rig_board_poses: found only {len(T)} of {n} poses seen by {min_cameras}+ "
                             f"cameras in {max_tries} draws; move the board closer or use a smaller one")
    return T[:n], seen[:n]


def rig_board_captures(rig, board: Board, T_rig_board: NDArray, *, rng: np.random.Generator | None = None,
                       noise_px: float = 0.0, image_size=None, wholly: bool = True) -> list[dict[str, Detection]]:
    """Per-camera corner detections of boards at known poses: projection plus Gaussian noise.

    Parameters
    ----------
    rig : :class:`panocal.synth.SyntheticRig`.
    board : the board.
    T_rig_board : (S, 4, 4) board poses in the rig frame, m (one synchronised set each).
    noise_px : standard deviation of the noise on each corner coordinate, px.
    wholly : a camera reports the board only when it sees all of it (else every visible corner).

    Returns
    -------
    One dict per set: camera name -> :class:`Detection` (``file`` = ``"set{index}/{camera}"``); cameras
    that do not see the board are left out.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    sizes = _sizes(rig, image_size)
    T_cam_rig = invert_T(rig.T_rig_cam)
    P = board.object_points()
    out = []
    for s, T in enumerate(np.asarray(T_rig_board).reshape(-1, 4, 4)):
        sets = {}
        for c, name in enumerate(rig.names):
            T_cb = T_cam_rig[c] @ T
            if wholly and not board_wholly_visible(rig.models[c], board, T_cb, *sizes[c]):
                continue
            q = board_points_px(rig.models[c], P, T_cb, *sizes[c])
            ok = np.isfinite(q).all(axis=1)
            if ok.sum() < 6:
                continue
            q = q[ok] + rng.normal(scale=noise_px, size=(int(ok.sum()), 2))
            sets[name] = Detection(file=f"set{s:03d}/{name}", found=True, corners_px=q, ids=np.flatnonzero(ok),
                                   method="truth")
        out.append(sets)
    return out


def render_rig_board_sets(rig, board: Board, T_rig_board: NDArray, *, rng: np.random.Generator,
                          effects: ImageEffects = ImageEffects(), supersample: int = 2,
                          image_size=None, only: NDArray | None = None) -> list[dict[str, NDArray]]:
    """Rendered images of boards at known poses: one dict camera name -> image per set (every
    camera, whether it sees the board or not, unless ``only`` (S, N) bool says which to render,
    e.g. the ``seen`` of :func:`random_rig_board_poses`)."""
    sizes = _sizes(rig, image_size)
    T_cam_rig = invert_T(rig.T_rig_cam)
    env = environment(rng)
    out = []
    for k, T in enumerate(np.asarray(T_rig_board).reshape(-1, 4, 4)):
        imgs = {}
        for c, name in enumerate(rig.names):
            if only is not None and not only[k, c]:
                continue
            shader = board_shader(board, T_cam_rig[c] @ T, env)
            imgs[name] = render_mirror_image(rig.models[c], *sizes[c], shader, effects=effects, rng=rng,
                                             supersample=supersample)
        out.append(imgs)
    return out
