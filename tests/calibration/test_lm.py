"""The calibration's Levenberg-Marquardt (panocal.calibration.lm) against scipy's least_squares."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from panocal.calibration import lm
from panocal.calibration.lm import BlockJacobian, solve


class _Similarity:
    """Points P (M, 2) seen in n_v views: q = s R(theta) P + t_v, unknowns x = (s, theta, t_0, ... t_nv)
    -- global unknowns and one block (b = 2) per view, the calibration's structure."""

    def __init__(self, rng, n_v=6, m=40, noise=0.01, outliers=0):
        self.P = rng.uniform(-1, 1, (n_v * m, 2))
        self.view = np.repeat(np.arange(n_v), m)
        self.n_v = n_v
        self.x_true = np.concatenate([[1.7, 0.3], rng.normal(0, 2, 2 * n_v)])
        self.q = self.project(self.x_true) + rng.normal(0, noise, self.P.shape)
        if outliers:
            bad = rng.choice(len(self.q), outliers, replace=False)
            self.q[bad] += rng.normal(0, 3, (outliers, 2))

    def project(self, x):
        s, th = x[0], x[1]
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        return s * self.P @ R.T + x[2:].reshape(-1, 2)[self.view]

    def residuals(self, x):
        return (self.project(x) - self.q).ravel()

    def jacobian(self, x):
        s, th = x[0], x[1]
        c, sn = np.cos(th), np.sin(th)
        X, Y = self.P[:, 0], self.P[:, 1]
        d_s = np.stack([c * X - sn * Y, sn * X + c * Y], axis=1)             # (M, 2)
        d_th = s * np.stack([-sn * X - c * Y, c * X - sn * Y], axis=1)
        rows = np.zeros((len(X), 2, 4))
        rows[:, :, 0], rows[:, :, 1] = d_s, d_th
        rows[:, 0, 2], rows[:, 1, 3] = 1.0, 1.0
        return BlockJacobian(rows.reshape(-1, 4), np.repeat(self.view, 2), n_i=2, n_blocks=self.n_v, b=2)

    def dense(self, x):
        return self.jacobian(x).toarray()


def test_block_jacobian_products_are_the_dense_matrixs(rng):
    prob = _Similarity(rng)
    x = prob.x_true + 0.1
    J = prob.jacobian(x)
    D = J.toarray()
    # the analytic Jacobian is the residuals' (central differences)
    h = 1e-6
    num = np.stack([(prob.residuals(x + h * e) - prob.residuals(x - h * e)) / (2 * h) for e in np.eye(len(x))], 1)
    assert np.allclose(D, num, atol=1e-6)
    w = rng.uniform(0.1, 1.0, len(D))
    A_ii, A_ip, A_pp = J.normal(w)
    full = D.T @ (w[:, None] * D)
    assert np.allclose(A_ii, full[:2, :2])
    for v in range(prob.n_v):
        assert np.allclose(A_ip[v], full[:2, 2 + 2 * v: 4 + 2 * v])
        assert np.allclose(A_pp[v], full[2 + 2 * v: 4 + 2 * v, 2 + 2 * v: 4 + 2 * v])
    r = rng.normal(size=len(D))
    g_i, g_p = J.rmatvec(r)
    assert np.allclose(np.concatenate([g_i, g_p.ravel()]), D.T @ r)
    assert np.allclose(J.matvec(x), D @ x)
    assert np.allclose(J.T @ J, D.T @ D)


@pytest.mark.parametrize("loss", ["linear", "soft_l1", "huber", "cauchy", "arctan"])
def test_same_minimum_as_scipy(rng, loss):
    prob = _Similarity(rng, outliers=0 if loss == "linear" else 12)
    x0 = prob.x_true + np.concatenate([[-0.4, 0.3], rng.normal(0, 0.5, 2 * prob.n_v)])
    ours = solve(prob.residuals, prob.jacobian, x0, loss=loss, f_scale=0.05)
    ref = least_squares(prob.residuals, x0, jac=prob.dense, loss=loss, f_scale=0.05, xtol=1e-14, ftol=1e-14,
                        gtol=1e-14)
    assert ours.success, ours.message
    assert ours.cost <= ref.cost * (1 + 1e-9) + 1e-15
    assert np.allclose(ours.x, ref.x, atol=1e-7)
    # the truth comes back (within the noise)
    assert abs(ours.x[0] - 1.7) < 0.01 and abs(ours.x[1] - 0.3) < 0.01


def test_a_binding_bound_is_held_and_the_rest_is_optimal(rng):
    prob = _Similarity(rng)
    lo = np.full(len(prob.x_true), -np.inf)
    hi = np.full(len(prob.x_true), np.inf)
    hi[0] = 1.5  # below the true scale 1.7: the bound binds
    x0 = prob.x_true.copy()
    x0[0] = 1.0
    ours = solve(prob.residuals, prob.jacobian, x0, lo, hi)
    ref = least_squares(prob.residuals, x0, jac=prob.dense, bounds=(lo, hi), xtol=1e-14, ftol=1e-14, gtol=1e-14)
    assert ours.x[0] == pytest.approx(1.5, abs=1e-12)
    assert np.allclose(ours.x, ref.x, atol=1e-7)
    J, r = prob.dense(ours.x), prob.residuals(ours.x)
    assert (J.T @ r)[0] < 0                   # the cost would fall beyond the bound
    step = np.linalg.lstsq(J[:, 1:], -r, rcond=None)[0]
    assert np.abs(step).max() < 1e-6          # no Gauss-Newton step left in the free unknowns (1-sigma: 1e-3)


def test_start_outside_the_box_is_moved_in_and_evaluations_are_counted(rng):
    prob = _Similarity(rng)
    lo = np.full(len(prob.x_true), -np.inf)
    lo[0] = 2.0
    sol = solve(prob.residuals, prob.jacobian, prob.x_true, lo=lo)
    assert sol.x[0] == 2.0
    short = solve(prob.residuals, prob.jacobian, prob.x_true + 1.0, max_nfev=2)
    assert not short.success and short.status == 0 and short.nfev == 2


def test_unknown_loss_is_named(rng):
    prob = _Similarity(rng)
    with pytest.raises(ValueError, match="unknown loss 'l3'"):
        solve(prob.residuals, prob.jacobian, prob.x_true, loss="l3")


def test_difference_jacobian_of_owners_and_blocks_is_the_full_one(rng):
    """The rig's structure: 3 cameras (globals: 2 each, the first camera 1) and 5 sets (blocks of 2);
    a residual depends on its camera's globals and its set's block."""
    n_cam, n_set, m = 3, 5, 7
    owner_columns = np.array([[0, -1], [1, 2], [3, 4]])
    n_i = 5
    cam = rng.integers(0, n_cam, n_set * m)
    blk = np.repeat(np.arange(n_set), m)
    a = rng.normal(size=(len(cam), 2))

    def fun(x):
        g = x[:n_i]
        gl = np.stack([g[np.maximum(owner_columns[c], 0)] * (owner_columns[c] >= 0) for c in cam])
        bl = x[n_i:].reshape(n_set, 2)[blk]
        return np.sin(gl[:, 0] * bl[:, 0] + a[:, 0]) + gl[:, 1] ** 2 * bl[:, 1] + np.exp(0.1 * bl[:, 0]) * a[:, 1]

    x = rng.normal(size=n_i + 2 * n_set)
    r0 = fun(x)
    J = lm.difference_jacobian(fun, x, r0, n_i=n_i, n_blocks=n_set, b=2, row_block=blk, row_owner=cam,
                               owner_columns=owner_columns, step=1e-7).toarray()
    full = np.stack([(fun(x + 1e-7 * e) - r0) / 1e-7 for e in np.eye(len(x))], axis=1)
    assert np.allclose(J, full, atol=1e-12)


def test_outlier_threshold_is_five_robust_sigmas_or_one_pixel(rng):
    r = rng.normal(0, 0.5, (20000, 2))
    assert lm.outlier_threshold(r) == pytest.approx(2.5, rel=0.03)        # 5 sigma of 0.5 px
    assert lm.outlier_threshold(rng.normal(0, 0.05, 1000)) == 1.0          # the 1 px floor
    assert lm.outlier_threshold(r, 3.0) == 3.0                             # given
    r[:100] = np.nan
    assert np.isfinite(lm.outlier_threshold(r))
