"""Rigid transforms.

``T_a_b`` is a (4, 4) homogeneous matrix mapping points from frame b into frame a:
``p_a = transform(T_a_b, p_b)``, and ``T_a_c = T_a_b @ T_b_c``. ``rt_a_b`` is the same pose as a (6,)
vector (Rodrigues rotation vector in rad, then translation in m), the form optimisers use.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from panocal.errors import check_shape

__all__ = ["T_from_R_t", "T_from_rt", "invert_T", "rot_x", "rot_y", "rot_z", "rotate", "rt_from_T", "transform"]


def T_from_R_t(R: ArrayLike, t: ArrayLike) -> NDArray:
    """(..., 4, 4) from rotations (..., 3, 3) and translations (..., 3) in m."""
    R = check_shape(R, "...,3,3", "R")
    t = check_shape(t, "...,3", "t")
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def T_from_rt(rt: ArrayLike) -> NDArray:
    """(..., 4, 4) from (..., 6) [rotation vector (rad), translation (m)]."""
    rt = check_shape(rt, "...,6", "rt")
    R = Rotation.from_rotvec(rt[..., :3].reshape(-1, 3)).as_matrix().reshape(rt.shape[:-1] + (3, 3))
    return T_from_R_t(R, rt[..., 3:])


def rt_from_T(T: ArrayLike) -> NDArray:
    """(..., 6) [rotation vector (rad), translation (m)] from (..., 4, 4)."""
    T = check_shape(T, "...,4,4", "T")
    r = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_rotvec().reshape(T.shape[:-2] + (3,))
    return np.concatenate([r, T[..., :3, 3]], axis=-1)


def invert_T(T: ArrayLike) -> NDArray:
    """``T_b_a`` from ``T_a_b``, (..., 4, 4)."""
    T = check_shape(T, "...,4,4", "T")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return T_from_R_t(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def transform(T_a_b: ArrayLike, p_b: ArrayLike) -> NDArray:
    """Points (..., 3) of frame b mapped into frame a by ``T_a_b`` (4, 4) or (..., 4, 4)."""
    T = check_shape(T_a_b, "...,4,4", "T_a_b")
    p = check_shape(p_b, "...,3", "p_b")
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]


def rotate(T_a_b: ArrayLike, v_b: ArrayLike) -> NDArray:
    """Directions (..., 3) of frame b rotated into frame a (no translation)."""
    T = check_shape(T_a_b, "...,4,4", "T_a_b")
    v = check_shape(v_b, "...,3", "v_b")
    return np.einsum("...ij,...j->...i", T[..., :3, :3], v)


def _rot(axis: int, angle: float) -> NDArray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i] = R[j, j] = c
    R[i, j], R[j, i] = -s, s
    return R


def rot_x(angle: float) -> NDArray:
    """(3, 3) rotation by ``angle`` rad about x."""
    return _rot(0, angle)


def rot_y(angle: float) -> NDArray:
    """(3, 3) rotation by ``angle`` rad about y."""
    return _rot(1, angle)


def rot_z(angle: float) -> NDArray:
    """(3, 3) rotation by ``angle`` rad about z."""
    return _rot(2, angle)
