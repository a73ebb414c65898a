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


class _SimilarityRounds:
    """:class:`_Similarity` as :func:`lm.fit_rounds` drives it: the observations ``keep`` in use."""

    def __init__(self, sim, keep):
        self.sim, self.keep = sim, keep
        self.rows = np.flatnonzero(keep)

    def residuals(self, x):
        return (self.sim.project(x) - self.sim.q)[self.rows].ravel()

    def jacobian(self, x):
        J = self.sim.jacobian(x)
        sel = np.repeat(self.rows * 2, 2) + np.tile([0, 1], len(self.rows))
        return BlockJacobian(J.data[sel], J.block[sel], n_i=2, n_blocks=self.sim.n_v, b=2)

    def solve(self, x0, loss):
        return solve(self.residuals, self.jacobian, x0, loss=loss, f_scale=1.0)

    def all_residuals(self, x):
        return self.sim.project(x) - self.sim.q

    def restricted(self, x, inlier, threshold):
        return _SimilarityRounds(self.sim, inlier), x, not np.array_equal(inlier, self.keep)


def test_fit_rounds_drops_the_outliers_and_ends_with_the_plain_fit_of_the_rest(rng):
    """The one solve loop (robust round, outliers out, plain rounds, covariance): its answer is the
    plain least squares of exactly the observations within 5 robust sigmas, with s² (JᵀJ)⁻¹."""
    sim = _Similarity(rng, noise=0.3)
    bad = rng.choice(len(sim.q), 12, replace=False)
    sim.q[bad] += rng.choice([-8.0, 8.0], (12, 2))
    x0 = sim.x_true + np.concatenate([[-0.4, 0.3], rng.normal(0, 0.5, 2 * sim.n_v)])
    out = lm.fit_rounds(_SimilarityRounds(sim, np.ones(len(sim.q), bool)), x0)
    keep = out.problem.keep
    e = np.linalg.norm(sim.project(out.x) - sim.q, axis=1)
    assert np.array_equal(keep, e <= out.threshold)                  # the last round's rule, at its answer
    assert np.array_equal(np.flatnonzero(~keep), np.sort(bad)) and out.threshold == pytest.approx(1.5, rel=0.15)
    plain = least_squares(lambda x: (sim.project(x) - sim.q)[keep].ravel(), out.x, method="lm", xtol=1e-15)
    assert np.allclose(out.x, plain.x, atol=1e-9)
    J = sim.dense(out.x).reshape(len(sim.q), 2, -1)[keep].reshape(-1, len(out.x))
    s2 = np.sum(plain.fun**2) / (J.shape[0] - J.shape[1])
    cov = s2 * np.linalg.inv(J.T @ J)
    assert np.allclose(out.covariance, cov, rtol=1e-6, atol=1e-9 * np.abs(cov).max())
    assert np.allclose(out.x[:2], sim.x_true[:2], atol=0.05) and 1 <= out.rounds <= 3


def test_the_single_camera_fit_and_the_rig_fit_share_the_solve_loop(monkeypatch, rng):
    """Both fits run lm.fit_rounds (and no outlier loop of their own)."""
    import dataclasses

    from panocal.calibration.fit import FitOptions, fit_calibration
    from panocal.calibration.boards import Checkerboard
    from panocal.rigs.calibrate import calibrate_rig
    from panocal.synth.failure_sets import make_set
    from panocal.synth.rigboards import random_rig_board_poses, rig_board_captures
    from panocal.synth.scene import SyntheticRig

    calls = []
    real = lm.fit_rounds
    monkeypatch.setattr(lm, "fit_rounds", lambda problem, *a, **k: calls.append(type(problem).__name__) or
                        real(problem, *a, **k))
    s = make_set("ideal", seed=0, n_views=8, width=640, height=640)
    dets = list(s.detections)
    bad = dets[1].corners_px.copy()
    bad[:2] += 6.0  # two gross corners: the loop finds them
    dets[1] = dataclasses.replace(dets[1], corners_px=bad)
    res = fit_calibration(dets, s.board, s.image_size, prior=s.prior, options=FitOptions(**s.explicit))
    assert res.ok and "2 corner(s) rejected" in (res.views[1].reason or "")
    board = Checkerboard(9, 6, 0.04)
    rig = SyntheticRig.vertical_square()
    T, _ = random_rig_board_poses(rig, board, 12, rng=np.random.default_rng(0))
    caps = rig_board_captures(rig, board, T, noise_px=0.2, rng=np.random.default_rng(1))
    assert calibrate_rig(dict(zip(rig.names, rig.models)), caps, board).ok
    assert calls == ["_ViewRounds", "_Problem"]
