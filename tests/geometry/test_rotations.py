"""Rotation vectors <-> matrices (panocal.geometry.poses), against the law and against scipy."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from panocal.geometry import R_from_rotvec, T_from_rt, rotvec_from_R, rt_from_T


def _rotvecs(rng, n):
    w = rng.normal(size=(n, 3))
    return w / np.linalg.norm(w, axis=1, keepdims=True) * rng.uniform(0.0, np.pi, n)[:, None]


def test_a_rotation_vector_turns_about_its_axis_by_its_length(rng):
    w = _rotvecs(rng, 500)
    R = R_from_rotvec(w)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-14)     # orthonormal
    assert np.allclose(np.linalg.det(R), 1.0)                                # proper
    assert np.allclose(np.einsum("nij,nj->ni", R, w), w, atol=1e-14)       # the axis stays
    angle = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert np.allclose(angle, np.linalg.norm(w, axis=1), atol=1e-7)
    # counter-clockwise: a quarter turn about z takes x to y
    assert np.allclose(R_from_rotvec([0, 0, np.pi / 2]) @ [1, 0, 0], [0, 1, 0])


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-6, 1e-3, 1.0, 3.0, np.pi - 1e-9, np.pi])
def test_round_trip_closes_near_zero_and_near_pi(rng, angle):
    axis = rng.normal(size=(50, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    w = axis * angle
    back = rotvec_from_R(R_from_rotvec(w))
    # at pi, w and -w are the same rotation
    assert np.allclose(R_from_rotvec(back), R_from_rotvec(w), atol=1e-12)
    if angle < np.pi - 1e-6:
        assert np.allclose(back, w, atol=1e-12)


def test_same_as_scipy_and_nearest_rotation_of_a_noisy_matrix(rng):
    w = _rotvecs(rng, 1000)
    assert np.allclose(R_from_rotvec(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-14)
    noisy = Rotation.from_rotvec(w).as_matrix() + rng.normal(scale=1e-3, size=(1000, 3, 3))
    ours = R_from_rotvec(rotvec_from_R(noisy))
    theirs = Rotation.from_matrix(noisy).as_matrix()
    assert np.allclose(ours, theirs, atol=1e-9)
    # the nearest rotation: no other rotation close by is nearer (Frobenius)
    d0 = np.linalg.norm(ours - noisy, axis=(1, 2))
    for _ in range(5):
        other = R_from_rotvec(rotvec_from_R(ours) + rng.normal(scale=1e-4, size=(1000, 3)))
        assert np.all(np.linalg.norm(other - noisy, axis=(1, 2)) >= d0 - 1e-12)


def test_batch_shapes_and_poses_round_trip(rng):
    rt = np.concatenate([_rotvecs(rng, 12), rng.normal(size=(12, 3))], axis=1).reshape(3, 4, 6)
    assert R_from_rotvec(rt[..., :3]).shape == (3, 4, 3, 3)
    assert np.allclose(rt_from_T(T_from_rt(rt)), rt, atol=1e-12)
