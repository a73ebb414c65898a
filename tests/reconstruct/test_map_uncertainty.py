"""Every map point's 1-sigma (panocal.reconstruct.map_uncertainty), checked by Monte-Carlo: maps made
again and again from rays with pixel noise, calibration errors and rig-pose errors drawn from their
1-sigmas; the errors against the truth, per axis over the predicted 1-sigma, fall within 1 and 3 of
it as often as a Gaussian's do (68.3 % and 99.7 %, within 2 points)."""

import numpy as np
import pytest

from panocal.geometry.poses import R_from_rotvec, invert_T, rot_z, transform
from panocal.geometry.uncertainty import expected_error, triangulation_covariance
from panocal.models.chain import THETA
from panocal.reconstruct.bundle import adjust
from panocal.reconstruct.map_uncertainty import CameraPrior, camera_prior, ray_jacobian
from panocal.reconstruct.mapping import MapOptions, SetPoints
from panocal.synth.camera import default_camera
from panocal.synth.scene import SyntheticRig

W, SIG_PX, S = 1000, 0.5, 6
SIG_THETA = {"gamma": 0.3, "cx": 0.3, "cy": 0.3, "xi": 0.0005}
SIG_ROT, SIG_POS = np.radians([0.01, 0.01, 0.01]), np.full(3, 2e-4)


def _world(n: int = 1500, sets: int = S):
    """The rig, ``n`` landmarks on the walls of a 10 m room and ``sets`` rig poses around a 1 m loop."""
    rng = np.random.default_rng(0)
    rig = SyntheticRig.vertical_square(model=default_camera(320, 320))
    face, t, z = rng.integers(0, 4, n), rng.uniform(-5, 5, n), rng.uniform(-1.5, 2.0, n)
    X = np.stack([np.where(face == 0, 5, np.where(face == 1, -5, t)),
                  np.where(face == 2, 5, np.where(face == 3, -5, t)), z], 1)   # the walls of a 10 m room
    T = np.tile(np.eye(4), (sets, 1, 1))
    for s in range(sets):
        a = 2 * np.pi * s / sets
        T[s, :3, :3], T[s, :3, 3] = rot_z(a + np.pi / 2), [np.cos(a) - 1, np.sin(a), 0.02 * np.sin(3 * a)]
    return rig, X, T


def _trial(rig, Xw, T_true, seed, *, calibration: bool, rig_pose: bool, priors, errors=None, noise_px=SIG_PX,
           refine_rig=False):
    """One map from rays the truth gives through this trial's wrong calibrations and rig, with noise;
    ``errors``: (per camera a theta change (10,), rotation changes (N, 3) rad, centre changes (N, 3) m)
    instead of draws; ``refine_rig``: the adjustment refines the rig (MapOptions.refine_rig)."""
    rng = np.random.default_rng(seed)
    C, N = rig.T_rig_cam[:, :3, 3], len(rig)
    if errors is None:
        dth = np.zeros((N, len(THETA)))
        for k, sg in SIG_THETA.items():
            dth[:, THETA.index(k)] = rng.normal(0, sg, N) * calibration
        errors = (dth, rng.normal(0, SIG_ROT, (N, 3)) * rig_pose, rng.normal(0, SIG_POS, (N, 3)) * rig_pose)
    dth, dphi, dC = errors
    est = [m.with_theta(m.theta + dth[c]) for c, m in enumerate(rig.models)]
    C_est = C + dC
    sets = []
    for s in range(len(T_true)):
        X_rig = transform(invert_T(T_true[s]), Xw)
        rays = np.full((len(Xw), N, 3), np.nan)
        for c in range(N):
            R = rig.T_rig_cam[c, :3, :3]
            d = X_rig - C[c]
            q = rig.models[c].project(d @ R)
            ok = np.isfinite(q).all(1) & (np.linalg.norm(d, axis=1) > 1.0)
            r = (est[c].unproject(q[ok]) @ R.T) @ R_from_rotvec(dphi[c]).T
            e = rng.normal(0, noise_px * 2 * np.pi / W, r.shape)
            r = r + e - np.sum(e * r, 1, keepdims=True) * r
            rays[ok, c] = r / np.linalg.norm(r, axis=1, keepdims=True)
        vis = np.isfinite(rays[..., 0])
        keep = np.flatnonzero(vis.sum(1) >= 2)
        A, b = np.zeros((len(keep), 3, 3)), np.zeros((len(keep), 3))
        for c in range(N):
            v = vis[keep, c]
            r = rays[keep[v], c]
            P = np.eye(3) - r[:, :, None] * r[:, None, :]
            A[v] += P
            b[v] += P @ C_est[c]
        X = np.linalg.solve(A, b[:, :, None])[:, :, 0]
        sig = expected_error(triangulation_covariance(X, C_est, W / (2 * np.pi), SIG_PX, visible=vis[keep]))
        obs = [np.flatnonzero(vis[keep, c]) for c in range(N)]
        sp = SetPoints(s, X, sig, np.zeros((len(keep), 128), np.float32), np.zeros((len(keep), 3), np.uint8),
                       np.concatenate(obs), np.concatenate([np.full(len(o), c) for c, o in enumerate(obs)]),
                       np.concatenate([rays[keep[o], c] for c, o in enumerate(obs)]), C_est, W, names=tuple(rig.names))
        sets.append((sp, keep))
    offsets = np.concatenate([[0], np.cumsum([len(sp) for sp, _ in sets])])
    _, label = np.unique(np.concatenate([k for _, k in sets]), return_inverse=True)   # landmarks by the truth
    T0 = invert_T(T_true[0]) @ T_true
    a = adjust([sp for sp, _ in sets], T0, np.ones(len(T_true), bool), label, offsets, MapOptions(noise_px=max(noise_px, 1e-9), refine_rig=refine_rig),
               fix=0, priors=priors)
    truth = np.concatenate([k for _, k in sets])
    lm = a["landmark_of"]
    ids = np.zeros(len(a["X"]), int)
    ids[lm[lm >= 0]] = truth[lm >= 0]
    err = a["X"] - transform(invert_T(T_true[0]), Xw[ids])      # the map's frame: the first set's rig frame
    z = err / np.sqrt(np.einsum("lii->li", a["cov"]))
    a["err"] = err
    return z[a["n_sets"] >= 2].ravel(), a


def _fractions(trials, **kw):
    rig, X, T = _world()
    priors = {n: CameraPrior(m, Tc[:3, :3], SIG_THETA if kw["calibration"] else {},
                             SIG_ROT * kw["rig_pose"], SIG_POS * kw["rig_pose"])
              for n, m, Tc in zip(rig.names, rig.models, rig.T_rig_cam)}
    z = np.concatenate([_trial(rig, X, T, 100 + k, priors=priors, **kw)[0] for k in range(trials)])
    return np.mean(np.abs(z) < 1), np.mean(np.abs(z) < 3)


def test_pixel_noise_through_the_adjustment_gives_honest_sigmas():
    one, three = _fractions(3, calibration=False, rig_pose=False)
    assert abs(one - 0.683) < 0.02 and abs(three - 0.997) < 0.02, (one, three)


@pytest.mark.parametrize("what", ["gamma", "cx", "rotation", "centre"])
def test_a_calibration_or_rig_error_moves_the_map_as_propagated(what):
    """No pixel noise and one known error of one camera: every landmark moves by what the first-order
    propagation predicts (its predicted 1-sigma, for an error of one 1-sigma), through the whole
    adjustment (the poses move too)."""
    rig, X, T = _world()
    N = len(rig)
    dth, dphi, dC = np.zeros((N, len(THETA))), np.zeros((N, 3)), np.zeros((N, 3))
    sig_theta, sig_rot, sig_pos = {}, np.zeros(3), np.zeros(3)
    if what in ("gamma", "cx"):
        sig_theta = {what: {"gamma": 0.5, "cx": 0.5}[what]}
        dth[1, THETA.index(what)] = sig_theta[what]
    elif what == "rotation":
        sig_rot = np.radians([0.0, 0.0, 0.05])
        dphi[2] = sig_rot
    else:
        sig_pos = np.array([0.0, 0.002, 0.0])
        dC[3] = sig_pos
    cam = {"gamma": 1, "cx": 1, "rotation": 2, "centre": 3}[what]
    priors = {n: CameraPrior(m, Tc[:3, :3], sig_theta if k == cam else {}, sig_rot if k == cam else np.zeros(3),
                             sig_pos if k == cam else np.zeros(3))
              for k, (n, m, Tc) in enumerate(zip(rig.names, rig.models, rig.T_rig_cam))}
    _, a = _trial(rig, X, T, 7, calibration=False, rig_pose=False, priors=priors, errors=(dth, dphi, dC), noise_px=0.0)
    adj = a["n_sets"] >= 2
    moved = np.linalg.norm(a["err"][adj], axis=1)
    predicted = np.sqrt(np.trace(a["cov"][adj], axis1=1, axis2=2))
    big = predicted > np.percentile(predicted, 25)
    assert np.median(moved[big]) > 1e-4                        # the error matters (0.1 mm and more)
    ratio = moved[big] / predicted[big]
    assert np.percentile(ratio, 10) > 0.9 and np.percentile(ratio, 90) < 1.1, np.percentile(ratio, [10, 50, 90])


@pytest.mark.slow
def test_the_calibrations_uncertainty_is_propagated():
    """Pixel noise, calibration and rig-pose errors together, over 1,000 trials (8 sets, 300 landmarks;
    about 20 minutes on one core). The calibration and rig errors are shared by every observation of a
    camera, so each trial's points err together: the fraction within 1 sigma varies by about 30 points
    from one trial to the next, and only many trials pin its mean. The issue's bound: within 2 points of
    68.3 % and 99.7 %, with the mean known to better than 1 point (its standard error)."""
    rig, X, T = _world(n=300, sets=8)
    priors = {n: CameraPrior(m, Tc[:3, :3], SIG_THETA, SIG_ROT, SIG_POS)
              for n, m, Tc in zip(rig.names, rig.models, rig.T_rig_cam)}
    ones, threes = [], []
    for k in range(1000):
        z, _ = _trial(rig, X, T, 100 + k, calibration=True, rig_pose=True, priors=priors)
        ones.append(np.mean(np.abs(z) < 1))
        threes.append(np.mean(np.abs(z) < 3))
    se = np.std(ones, ddof=1) / np.sqrt(len(ones))
    print(f"within 1 sigma {100 * np.mean(ones):.2f} % (standard error {100 * se:.2f}), within 3 sigma "
          f"{100 * np.mean(threes):.3f} %, {len(ones)} trials")
    assert se < 0.01
    assert abs(np.mean(ones) - 0.683) < 0.02, (np.mean(ones), se)
    assert abs(np.mean(threes) - 0.997) < 0.02, np.mean(threes)


def test_ray_jacobian_is_the_models_own_change_and_priors_come_from_calibration_files():
    rig, _, _ = _world()
    m, R = rig.models[1], rig.T_rig_cam[1, :3, :3]
    d = np.random.default_rng(1).normal(size=(300, 3))
    d[:, 2] = -np.abs(d[:, 2]) * 0.3
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    q = m.project(d)
    ok = np.isfinite(q).all(1)
    names, J = ray_jacobian(CameraPrior(m, R, SIG_THETA, np.zeros(3), np.zeros(3)), d[ok] @ R.T)
    for k, n in enumerate(names):
        th = m.theta.copy()
        th[THETA.index(n)] += 1e-3 * SIG_THETA[n]
        change = (m.with_theta(th).unproject(q[ok]) - d[ok]) @ R.T / (1e-3 * SIG_THETA[n])
        assert np.allclose(change, J[:, :, k], rtol=1e-3, atol=1e-6), n
    from panocal.io.calibfile import Calibration
    cal = Calibration(model=m, camera_name="b", image_size=(320, 320), T_rig_cam=rig.T_rig_cam[1],
                      sigma={"f": 0.5, "cx": 0.2, "cy": 0.2, "xi": 1e-4},
                      rig={"layout": "x", "sigma_rotation_deg": [0.01, 0.02, 0.03], "sigma_position_mm": [0.1, 0.2, 0.3]})
    p = camera_prior(cal)
    xi = m.to_unified()[0]
    assert p.sigma_theta == pytest.approx({"cx": 0.2, "cy": 0.2, "xi": 1e-4, "gamma": 0.5 * np.sqrt(1 - xi * xi)})
    assert np.allclose(p.sigma_rot_rad, np.radians([0.01, 0.02, 0.03])) and np.allclose(p.sigma_pos_m, [1e-4, 2e-4, 3e-4])
