"""Where a calibration fit starts: gamma from the board's lines, and each board's pose from its rays.

Both work on any central model's rays (docs/maths.md §11): :func:`init_gamma_from_lines` is Mei's
line-image initialisation at xi = 1, :func:`pose_from_rays` a homography between the board plane
and the rays. The fit (:mod:`panocal.calibration.fit`), the rig calibration and the wizard's
coverage start from them.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from panocal.calibration.boards import Board, Checkerboard
from panocal.geometry import rotvec_from_R

__all__ = ["init_gamma_from_lines", "pose_from_rays"]


def _grid_position(board: Board, ids: NDArray) -> NDArray:
    """(N, 2) (row, col) of corner ids on the board's grid."""
    ncols = board.cols if isinstance(board, Checkerboard) else board.squares_x - 1
    return np.stack([ids // ncols, ids % ncols], axis=1)


def init_gamma_from_lines(corners: list[NDArray], ids: list[NDArray], board: Board, c: NDArray) -> float | None:
    """Mei's line-image initialisation of gamma (px) at xi = 1.

    With xi = 1 a pixel m (relative to the principal point c) lifts to the direction
    ``(m_u, m_v, gamma/2 - |m|²/(2 gamma))``; the directions of a 3-D line's points are coplanar
    with F, so ``n_x m_u + n_y m_v + A + B |m|² = 0`` with ``gamma² = -A/B``. Every row and column
    of every board with at least 4 corners gives an estimate; the median is returned (None if no
    line is usable).
    """
    estimates = []
    for q, i in zip(corners, ids):
        if len(i) < 4:
            continue
        rc = _grid_position(board, np.asarray(i))
        m = q - c
        for axis in (0, 1):
            for value in np.unique(rc[:, axis]):
                sel = rc[:, axis] == value
                if sel.sum() < 4:
                    continue
                mm = m[sel]
                A = np.column_stack([mm[:, 0], mm[:, 1], np.ones(len(mm)), (mm**2).sum(axis=1)])
                scale = np.array([1.0, 1.0, 1.0, 1.0 / max(np.abs(mm).max(), 1.0)])  # conditioning
                _, sv, vt = np.linalg.svd(A * scale)
                w = vt[-1] * scale
                if sv[-1] > 1e-3 * sv[0] * math.sqrt(len(mm)):  # not a line image at xi = 1
                    continue
                if w[3] == 0 or not -w[2] / w[3] > 0:
                    continue
                # radial lines (through the image centre) carry no information on gamma
                if abs(w[2]) < 1e-6 * np.linalg.norm(w[:2]) * np.abs(mm).max():
                    continue
                estimates.append(math.sqrt(-w[2] / w[3]))
    if not estimates:
        return None
    return float(np.median(estimates))


def pose_from_rays(P_board: NDArray, d: NDArray) -> NDArray | None:
    """(6,) ``rt_mirror_board`` from board points (N, 3) with z = 0 and their unit rays (N, 3).

    A direct linear homography ``d ∝ [r1 r2 t] (x, y, 1)`` from the board plane to the rays (which
    may point anywhere on the sphere), decomposed and made a rotation; None if degenerate.
    """
    ok = np.isfinite(d).all(axis=1)
    if ok.sum() < 4:
        return None
    xy = P_board[ok, :2]
    d = d[ok]
    mu = xy.mean(axis=0)
    s = math.sqrt(2.0) / max(np.linalg.norm(xy - mu, axis=1).mean(), 1e-12)
    x = np.column_stack([(xy - mu) * s, np.ones(len(xy))])
    u, v, w = d[:, 0:1], d[:, 1:2], d[:, 2:3]
    z = np.zeros_like(x)
    A = np.vstack([np.hstack([z, -w * x, v * x]), np.hstack([w * x, z, -u * x])])
    _, _, vt = np.linalg.svd(A, full_matrices=False)  # (2N, 9): the full U would be 2N x 2N
    Hn = vt[-1].reshape(3, 3)
    N = np.array([[s, 0, -s * mu[0]], [0, s, -s * mu[1]], [0, 0, 1.0]])
    H = Hn @ N
    lam = 2.0 / (np.linalg.norm(H[:, 0]) + np.linalg.norm(H[:, 1]))
    X = (H @ np.column_stack([xy, np.ones(len(xy))]).T).T
    if np.sum(np.sum(X * d, axis=1)) < 0:
        lam = -lam
    r1, r2, t = lam * H[:, 0], lam * H[:, 1], lam * H[:, 2]
    U, _, Vt = np.linalg.svd(np.column_stack([r1, r2, np.cross(r1, r2)]))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    if not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
        return None
    return np.concatenate([rotvec_from_R(R), t])
