"""Ray-triangulation covariance from equirectangular panorama noise (docs/maths.md §3, §7)."""

import numpy as np
import pytest

from panocal.errors import ParameterError
from panocal.geometry.uncertainty import (angle_jacobian, expected_error, pano_scale_from_width,
                                          triangulation_covariance, triangulation_information)
from panocal.rigs.layout import load_layout

S = pano_scale_from_width(4000)          # 636.6 px/rad
SIGMA = 0.5


def angles(X, C):
    """(azimuth, elevation) (..., N) of X (..., 3) from every centre C (N, 3), rad."""
    v = X[..., None, :] - C
    return np.arctan2(v[..., 1], v[..., 0]), np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1]))


def gauss_newton(u, v, C, s, X0, iters=10):
    """ML triangulation of (M,) points from panorama pixels u, v (M, N): Gauss-Newton on px residuals."""
    X = X0.copy()
    for _ in range(iters):
        phi, eta = angles(X, C)
        ru = (u - s * phi + np.pi * s) % (2 * np.pi * s) - np.pi * s         # azimuth wraps
        rv = v - s * eta
        J = s * angle_jacobian(X[:, None, :] - C)                            # (M, N, 2, 3)
        r = np.stack([ru, rv], axis=-1)
        A = np.einsum("mnki,mnkj->mij", J, J)
        g = np.einsum("mnki,mnk->mi", J, r)
        X = X + np.linalg.solve(A, g[..., None])[..., 0]
    return X


def midpoint(u, v, C, s):
    """Linear least-squares ray midpoint (docs/maths.md §7's recommended start): (M, 3)."""
    phi, eta = u / s, v / s
    d = np.stack([np.cos(eta) * np.cos(phi), np.cos(eta) * np.sin(phi), np.sin(eta)], axis=-1)   # (M, N, 3)
    P = np.eye(3) - d[..., :, None] * d[..., None, :]
    return np.linalg.solve(P.sum(axis=1), np.einsum("mnij,nj->mi", P, C)[..., None])[..., 0]


def test_jacobian_matches_finite_differences(rng):
    v = rng.uniform(-3, 3, (20, 3))
    J = angle_jacobian(v)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        pa, ea = angles(v + e, np.zeros((1, 3)))
        pb, eb = angles(v - e, np.zeros((1, 3)))
        assert np.allclose(J[:, 0, k], (pa - pb)[:, 0] / (2 * h), atol=1e-6)
        assert np.allclose(J[:, 1, k], (ea - eb)[:, 0] / (2 * h), atol=1e-6)
    assert np.isnan(angle_jacobian([0.0, 0.0, 2.0])).all()     # no azimuth on the axis


def test_information_is_the_sum_of_jacobian_products(rng):
    C = load_layout("box").centres
    X = np.concatenate([rng.uniform(-4, 4, (50, 3)), rng.uniform(-1, 1, (20, 3)) + [0, 0, 5]])   # incl. steep
    vis = rng.random((70, 8)) > 0.2
    info, n = triangulation_information(X, C, S, SIGMA, vis)
    J = angle_jacobian(X[:, None, :] - C)                                      # (M, N, 2, 3)
    ref = (S / SIGMA) ** 2 * np.einsum("mn,mnki,mnkj->mij", vis, J, J)
    assert np.allclose(info, ref, rtol=1e-12, atol=0) and np.array_equal(n, vis.sum(axis=1))
    cov = triangulation_covariance(X, C, S, SIGMA, vis)
    ok = n >= 2
    assert np.allclose(cov[ok] @ info[ok], np.eye(3), atol=1e-8)


@pytest.mark.parametrize("name", ["box", "vertical-square", "horizontal-square"])
def test_covariance_matches_monte_carlo(name):
    rng = np.random.default_rng(7)
    C = load_layout(name).centres
    M = 2000
    for Xt in (np.array([3.0, 1.0, 0.5]), np.array([-1.5, 2.5, -1.0]), np.array([0.5, -4.0, 1.2]),
               np.array([1.0, -0.6, 2.5])):                                  # steep: 60-70 deg up
        phi, eta = angles(Xt, C)
        u = S * phi + SIGMA * rng.standard_normal((M, len(C)))
        v = S * eta + SIGMA * rng.standard_normal((M, len(C)))
        X = gauss_newton(u, v, C, S, midpoint(u, v, C, S))
        rms = np.sqrt(np.mean(np.sum((X - Xt) ** 2, axis=-1)))
        cov = triangulation_covariance(Xt, C, S, SIGMA)
        assert rms == pytest.approx(float(expected_error(cov)), rel=0.10)
        # the full covariance too, not just its trace
        emp = np.cov((X - Xt).T)
        assert np.abs(emp - cov).max() < 0.15 * np.trace(cov)


def test_error_grows_like_distance_squared():
    C = load_layout("box").centres
    d = np.array([0.8, 0.55, 0.1]) / np.linalg.norm([0.8, 0.55, 0.1])
    r = np.array([20.0, 40.0, 80.0])
    e = expected_error(triangulation_covariance(r[:, None] * d, C, S, SIGMA))
    assert e[1] / e[0] == pytest.approx(4.0, rel=0.05)
    assert e[2] / e[1] == pytest.approx(4.0, rel=0.02)
    # and linearly with the noise and the inverse of the panorama scale
    e2 = expected_error(triangulation_covariance(r[:, None] * d, C, S / 2, 2 * SIGMA))
    assert np.allclose(e2, 4 * e)


def test_visibility_and_degenerate_cases():
    C = load_layout("vertical-square").centres
    X = np.array([[2.0, -1.0, 0.3], [2.0, -1.0, 0.3], [2.0, -1.0, 0.3]])
    vis = np.array([[True] * 4, [True, True, False, False], [True, False, False, False]])
    e = expected_error(triangulation_covariance(X, C, S, SIGMA, visible=vis))
    assert e[0] < e[1] < np.inf and e[2] == np.inf
    # two cameras, X on their baseline line: depth is unobservable; just off it, it is (badly)
    pair = C[[0, 2]]                                   # a and c, baseline along (1, 1, 0) at z = tz
    assert np.isinf(expected_error(triangulation_covariance([0.9, 0.9, 0.3], pair, S, SIGMA)))
    assert 0.05 < expected_error(triangulation_covariance([0.9, 0.9, 0.35], pair, S, SIGMA)) < np.inf
    # on a camera's own axis (zenith, nadir: never imaged) that camera does not count
    assert np.isinf(expected_error(triangulation_covariance([0.3, 0.3, 2.0], C[:2], S, SIGMA)))
    # no critical plane for ray triangulation (docs/maths.md §6): on Pi0 of the vertical square the error is
    # what it is just beside it
    on_pi0 = np.array([[1.5, 1.5, 0.4], [-2.0, -2.0, -1.0], [4.0, 4.0, 0.0]])
    beside = on_pi0 + 0.05 * np.array([1.0, -1.0, 0.0]) / np.sqrt(2)
    e_on = expected_error(triangulation_covariance(on_pi0, C, S, SIGMA))
    assert np.allclose(e_on, expected_error(triangulation_covariance(beside, C, S, SIGMA)), rtol=0.05)
    assert e_on.max() < 0.05
    with pytest.raises(ParameterError):
        triangulation_covariance(X, C, S, 0.0)
    with pytest.raises(ParameterError):
        pano_scale_from_width(-1)
