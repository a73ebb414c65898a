"""Rigid transforms.

``T_a_b`` is a (4, 4) homogeneous matrix mapping points from frame b into frame a:
``p_a = transform(T_a_b, p_b)``, and ``T_a_c = T_a_b @ T_b_c``. ``rt_a_b`` is the same pose as a (6,)
vector (Rodrigues rotation vector in rad, then translation in m), the form optimisers use.

The rotation vector <-> matrix conversions are numpy's own (:func:`R_from_rotvec`,
:func:`rotvec_from_R`), not scipy's ``Rotation``: importing ``scipy.spatial`` takes 0.3 s, a fifth
of ``panocal calibrate``'s start (docs/maths.md §0 has the conventions).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import check_shape

__all__ = ["R_from_rotvec", "T_from_R_t", "T_from_rt", "invert_T", "kabsch_rotation", "rot_x", "rot_y", "rot_z",
           "rotate", "rotvec_from_R", "rt_from_T", "skew", "transform"]


def R_from_rotvec(w: ArrayLike) -> NDArray:
    """(..., 3, 3) rotation matrices from rotation vectors ``w`` (..., 3), rad (Rodrigues' formula:
    the axis w/|w|, the angle |w|, counter-clockwise; series near 0)."""
    w = np.asarray(w, dtype=float)
    th2 = np.sum(w * w, axis=-1)
    th = np.sqrt(th2)
    small = th < 1e-4
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, np.sin(th) / th)
        b = np.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, (1.0 - np.cos(th)) / th2)
    K = skew(w)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def skew(v: ArrayLike) -> NDArray:
    """(..., 3, 3) the cross-product matrices [v]x of vectors ``v`` (..., 3): ``skew(v) @ u = v x u``.

    >>> skew([1.0, 2.0, 3.0]) @ np.array([0.0, 0.0, 1.0])
    array([ 2., -1.,  0.])
    """
    v = np.asarray(v, dtype=float)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return K


def rotvec_from_R(R: ArrayLike) -> NDArray:
    """(..., 3) rotation vectors (rad, angle in [0, pi]) of rotation matrices ``R`` (..., 3, 3).

    Through the unit quaternion, computed from the largest of the diagonal and the trace
    (Shepperd's method): accurate near pi too. A matrix that is not exactly orthonormal gives the
    vector of its nearest rotation (in the Frobenius norm, through its SVD)."""
    R = np.asarray(R, dtype=float)
    U, _, Vt = np.linalg.svd(R.reshape(-1, 3, 3))
    U[:, :, 2] *= np.sign(np.linalg.det(U @ Vt))[:, None]
    r = U @ Vt
    n = len(r)
    diag = np.stack([r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], axis=1)
    trace = diag.sum(axis=1)
    choice = np.argmax(np.concatenate([diag, trace[:, None]], axis=1), axis=1)
    q = np.empty((n, 4))                                   # (x, y, z, w)
    rows = np.arange(n)
    m = choice == 3
    q[m, 0] = r[m, 2, 1] - r[m, 1, 2]
    q[m, 1] = r[m, 0, 2] - r[m, 2, 0]
    q[m, 2] = r[m, 1, 0] - r[m, 0, 1]
    q[m, 3] = 1.0 + trace[m]
    i = choice[~m]
    j, k = (i + 1) % 3, (i + 2) % 3
    rr = rows[~m]
    qm = np.empty((len(rr), 4))
    qm[np.arange(len(rr)), i] = 1.0 - trace[~m] + 2.0 * r[rr, i, i]
    qm[np.arange(len(rr)), j] = r[rr, j, i] + r[rr, i, j]
    qm[np.arange(len(rr)), k] = r[rr, k, i] + r[rr, i, k]
    qm[:, 3] = r[rr, k, j] - r[rr, j, k]
    q[~m] = qm
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(q[:, 3:4] < 0, -q, q)                    # w >= 0: the angle in [0, pi]
    v, qw = q[:, :3], q[:, 3]
    s = np.linalg.norm(v, axis=1)
    angle = 2.0 * np.arctan2(s, qw)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(s > 1e-12, angle / s, 2.0 / np.maximum(qw, 1e-300))  # 2 v / w near 0
    return (v * scale[:, None]).reshape(R.shape[:-2] + (3,))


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
    R = R_from_rotvec(rt[..., :3])
    return T_from_R_t(R, rt[..., 3:])


def rt_from_T(T: ArrayLike) -> NDArray:
    """(..., 6) [rotation vector (rad), translation (m)] from (..., 4, 4)."""
    T = check_shape(T, "...,4,4", "T")
    r = rotvec_from_R(T[..., :3, :3])
    return np.concatenate([r, T[..., :3, 3]], axis=-1)


def invert_T(T: ArrayLike) -> NDArray:
    """``T_b_a`` from ``T_a_b``, (..., 4, 4)."""
    T = check_shape(T, "...,4,4", "T")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return T_from_R_t(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def kabsch_rotation(H: ArrayLike) -> NDArray:
    """(3, 3) the rotation R minimising sum_i w_i |R u_i - v_i|², from ``H = sum_i w_i u_i v_iᵀ`` (3, 3)
    (Kabsch: R = V diag(1, 1, d) Uᵀ for H = U S Vᵀ, d = sign det(V Uᵀ), never a reflection).

    >>> bool(np.allclose(kabsch_rotation(np.eye(3)), np.eye(3)))
    True
    """
    U, _, Vt = np.linalg.svd(check_shape(H, "3,3", "H"))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    return Vt.T @ D @ U.T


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
