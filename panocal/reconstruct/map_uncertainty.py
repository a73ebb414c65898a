"""Every map point's 1-sigma, propagated to first order from everything it rests on (docs/maths.md §13).

A landmark of the map is the bundle adjustment's estimate from its observations, and so are the
sets' poses. Its error comes from

* **pixel noise** on every observation (``sigma_px`` panorama px per direction), through the whole
  adjustment: the landmark's own geometry and the uncertainty of the poses it is seen from (which
  in turn rest on every other observation). This is the adjustment's covariance,
  ``s² H⁻¹`` for the Gauss-Newton matrix H of poses and landmarks, whose landmark blocks follow
  from the Schur complement on the poses::

      S = H_TT - sum_L H_TL H_LL⁻¹ H_LT,   Σ_T = s² S⁻¹,
      Σ_L = s² (H_LL⁻¹ + H_LL⁻¹ H_LT S⁻¹ H_TL H_LL⁻¹);

* **each camera's calibration** (its 1-sigmas on the model's flat vector θ, from its calibration
  file) and **its pose in the rig** (1-sigmas of its rotation and centre, from the rig calibration):
  errors every observation of that camera shares, in every set. They are not re-estimated by the
  map, so they enter as *consider parameters*: for each, the change ``δx = -H⁻¹ Jᵀ J_k`` it makes in
  the adjusted poses and landmarks (``J_k`` the residuals' sensitivity to it), and
  ``Σ_L += sum_k sigma_k² δx_L,k δx_L,kᵀ``.

The residual of an observation is the angle between its observed ray ``r`` (rig frame) and the
direction to its landmark, in panorama px: ``e = (W / 2 pi) Bᵀ u``, ``u = v / |v|``,
``v = R_sᵀ (X - t_s) - C_c`` (B (3, 2) an orthonormal basis of the plane normal to r).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from panocal.geometry.poses import skew
from panocal.models.chain import THETA

__all__ = ["CameraPrior", "camera_prior", "ray_jacobian", "landmark_covariances"]


@dataclass(frozen=True)
class CameraPrior:
    """What is known of one rig camera's own errors.

    model : its central model (mirror frame); R_rig_cam : (3, 3) its rotation in the rig;
    sigma_theta : 1-sigma of the model's flat-vector entries (:data:`panocal.models.chain.THETA`
    names; those absent are exact); sigma_rot_rad, sigma_pos_m : (3,) 1-sigma of its rotation
    (rad, about the rig axes) and centre (m) in the rig.
    """

    model: object
    R_rig_cam: NDArray
    sigma_theta: dict
    sigma_rot_rad: NDArray
    sigma_pos_m: NDArray


def camera_prior(calibration) -> CameraPrior:
    """The :class:`CameraPrior` of a :class:`~panocal.io.calibfile.Calibration`: its model, its rig
    pose's rotation and 1-sigmas (``rig.sigma_rotation_deg``, ``rig.sigma_position_mm``), and its
    fitted parameters' 1-sigmas as θ entries (the family's ``theta_sigmas``; the file keeps no
    correlations, so the 1-sigmas are taken as independent)."""
    model = calibration.model
    sig = {k: float(v) for k, v in (calibration.sigma or {}).items() if v is not None and math.isfinite(float(v))}
    theta = model.theta_sigmas(sig)
    rig = getattr(calibration, "rig", None) or {}
    rot = np.radians(np.asarray(rig.get("sigma_rotation_deg", (0.0, 0.0, 0.0)), float))
    pos = 1e-3 * np.asarray(rig.get("sigma_position_mm", (0.0, 0.0, 0.0)), float)
    T = np.asarray(calibration.T_rig_cam if calibration.T_rig_cam is not None else np.eye(4), float)
    return CameraPrior(model, T[:3, :3], theta, np.nan_to_num(rot), np.nan_to_num(pos))


def ray_jacobian(prior: CameraPrior, rays: NDArray) -> tuple[list[str], NDArray]:
    """``(names, J)``: d ray / d θ_k (O, 3, K) of a camera's rays (O, 3) (rig frame, unit), for the
    θ entries with a 1-sigma: the ray its image pixel would give with θ_k changed (central differences
    through the model's own ``project``/``unproject``)."""
    names = [n for n, s in prior.sigma_theta.items() if s > 0]
    R = np.asarray(prior.R_rig_cam, float)
    model = prior.model
    q = model.project(np.asarray(rays, float) @ R, check=False)  # R^T r: the mirror-frame direction
    J = np.zeros((len(rays), 3, len(names)))
    theta = model.theta
    for k, n in enumerate(names):
        j = THETA.index(n)
        h = 1e-6 * max(abs(theta[j]), 1e-2) if n in ("xi", "gamma", "cx", "cy") else 1e-6
        tp, tm = theta.copy(), theta.copy()
        tp[j] += h
        tm[j] -= h
        if n == "xi":
            tp[j] = min(tp[j], 1.0 - 1e-9) if getattr(model, "chain_pinhole", False) else tp[j]
        dp = model.with_theta(tp).unproject(q) @ R.T
        dm = model.with_theta(tm).unproject(q) @ R.T
        J[:, :, k] = (dp - dm) / (tp[j] - tm[j])
    return names, np.nan_to_num(J)


def _basis(r: NDArray) -> NDArray:
    """(O, 3, 2) an orthonormal basis of the plane normal to each unit ray (O, 3)."""
    a = np.where(np.abs(r[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    b1 = np.cross(r, a)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 = np.cross(r, b1)
    return np.stack([b1, b2], axis=2)


def landmark_covariances(X: NDArray, T_world_rig: NDArray, obs_lm: NDArray, obs_set: NDArray, obs_cam: NDArray,
                         obs_ray: NDArray, centres: NDArray, pano_width: int, sigma_px: float, *,
                         adjusted: NDArray, fix: int, priors=None) -> NDArray:
    """(L, 3, 3) every landmark's covariance (world frame, m²); see the module.

    Parameters
    ----------
    X : (L, 3) landmarks, world frame, m. T_world_rig : (S, 4, 4) the sets' poses.
    obs_lm, obs_set, obs_cam : (O,) int the observations' landmark, set and camera; obs_ray : (O, 3)
        their unit rays, rig frame. centres : (N, 3) the cameras' centres, rig frame, m.
    pano_width : px (residuals in panorama px). sigma_px : the pixel noise, px.
    adjusted : (L,) bool, the landmarks of the adjustment (the others follow their one set's pose).
    fix : the set whose pose holds the gauge.
    priors : per camera a :class:`CameraPrior` (its calibration and rig pose 1-sigmas), or None.
    """
    L = len(X)
    s_px = pano_width / (2 * math.pi)
    R_s = T_world_rig[obs_set, :3, :3]
    X_rig = np.einsum("oji,oj->oi", R_s, X[obs_lm] - T_world_rig[obs_set, :3, 3])  # R_s^T (X - t_s)
    v = X_rig - centres[obs_cam]
    dist = np.linalg.norm(v, axis=1)
    u = v / dist[:, None]
    B = _basis(obs_ray)                                        # (O, 3, 2)
    P = (np.eye(3) - u[:, :, None] * u[:, None, :]) / dist[:, None, None]
    BtP = s_px * np.einsum("oai,oij->oaj", np.swapaxes(B, 1, 2), P)  # (O, 2, 3): de/dX_rig
    J_X = np.einsum("oaj,okj->oak", BtP, R_s)                  # de/dX = BtP R_s^T ... (R_s^T)_jk = R_s[k, j]
    J_T = np.concatenate([BtP @ skew(X_rig), -BtP], axis=2)   # (O, 2, 6): right perturbation of T_world_rig
    sets = np.unique(obs_set)
    free = [s for s in sets if s != fix]
    col = {s: i for i, s in enumerate(free)}
    nT = 6 * len(free)
    # per landmark H_LL (3x3); per observation's (landmark, set) the coupling H_TL
    H_LL = np.zeros((L, 3, 3))
    np.add.at(H_LL, obs_lm, np.einsum("oai,oaj->oij", J_X, J_X))
    H_LL[~adjusted] += np.eye(3) * 1e-18
    Hinv = np.linalg.inv(H_LL + np.eye(3) * 1e-18 * np.trace(H_LL, axis1=1, axis2=2)[:, None, None])
    is_free = obs_set != fix
    H_TT = np.zeros((nT, nT))
    # pairs (landmark, set) with their summed couplings
    key = obs_lm * (len(T_world_rig) + 1) + obs_set
    uk, inv = np.unique(key, return_inverse=True)
    pair_lm, pair_set = uk // (len(T_world_rig) + 1), uk % (len(T_world_rig) + 1)
    H_TL = np.zeros((len(uk), 6, 3))
    np.add.at(H_TL, inv, np.einsum("oai,oaj->oij", J_T, J_X))
    JtJ_T = np.einsum("oai,oaj->oij", J_T, J_T)
    for s in free:
        sel = obs_set == s
        c = 6 * col[s]
        H_TT[c:c + 6, c:c + 6] += JtJ_T[sel].sum(axis=0)
    # only the adjusted landmarks couple the poses; the others follow their set
    pair_ok = adjusted[pair_lm] & (pair_set != fix)
    pl, ps, ph = pair_lm[pair_ok], pair_set[pair_ok], H_TL[pair_ok]
    M = np.einsum("pij,pjk->pik", ph, Hinv[pl])                # H_TL H_LL^-1, (pairs, 6, 3)
    S = H_TT.copy()
    order = np.argsort(pl, kind="stable")
    pl_o, ps_o, M_o, ph_o = pl[order], ps[order], M[order], ph[order]
    starts = np.flatnonzero(np.r_[True, np.diff(pl_o) != 0]) if len(pl_o) else np.zeros(0, int)
    ends = np.r_[starts[1:], len(pl_o)]
    # per adjusted landmark: its poses' columns and its stacked H_TL H_LL^-1 (6k, 3)
    groups = [(int(pl_o[a]), np.concatenate([np.arange(6 * col[s], 6 * col[s] + 6) for s in ps_o[a:b]]),
               M_o[a:b].reshape(-1, 3)) for a, b in zip(starts, ends)]
    for (_, cols, Ml), a, b in zip(groups, starts, ends):       # S -= sum_L H_TL H_LL^-1 H_LT
        S[np.ix_(cols, cols)] -= Ml @ ph_o[a:b].reshape(-1, 3).T
    try:
        Sinv = np.linalg.inv(S) if nT else np.zeros((0, 0))
    except np.linalg.LinAlgError:
        Sinv = np.linalg.pinv(S)
    sig2 = float(sigma_px) ** 2
    cov = np.array(Hinv) * sig2
    # the poses' share: H_LL^-1 H_LT S^-1 H_TL H_LL^-1, per adjusted landmark
    for lm, cols, Ml in groups:
        cov[lm] += sig2 * Ml.T @ Sinv[np.ix_(cols, cols)] @ Ml
    # a landmark of one set (not adjusted): its set's pose uncertainty moves it rigidly
    single_obs = ~adjusted[obs_lm] & is_free
    if single_obs.any():
        Sigma_T = sig2 * Sinv
        first = {}
        for o in np.flatnonzero(single_obs):
            first.setdefault(int(obs_lm[o]), o)
        for lm, o in first.items():
            s = int(obs_set[o])
            c = 6 * col[s]
            R = T_world_rig[s, :3, :3]
            G = np.concatenate([-R @ skew(X_rig[o]), R], axis=1)  # dX/dξ_s (world), X = T_s exp(ξ) X_rig
            cov[lm] += G @ Sigma_T[c:c + 6, c:c + 6] @ G.T
    if priors:
        cov += _consider(priors, J_X, J_T, obs_lm, obs_set, obs_cam, obs_ray, BtP, s_px, Hinv, Sinv, col, groups, L)
    return cov


def _consider(priors, J_X, J_T, obs_lm, obs_set, obs_cam, obs_ray, BtP, s_px, Hinv, Sinv, col, groups, L) -> NDArray:
    """The calibrations' and the rig poses' share of every landmark's covariance (consider parameters)."""
    cov = np.zeros((L, 3, 3))
    Bt = np.swapaxes(_basis(obs_ray), 1, 2)                     # (O, 2, 3)
    nT = Sinv.shape[0]
    for c, prior in enumerate(priors):
        sel = np.flatnonzero(obs_cam == c)
        if prior is None or not len(sel):
            continue
        names, Jr = ray_jacobian(prior, obs_ray[sel])           # (o, 3, K)
        cols = [-s_px * np.einsum("oaj,ojk->oak", Bt[sel], Jr)]  # de/dθ = -(W/2pi) B^T dr/dθ
        sig = [np.array([prior.sigma_theta[n] for n in names])]
        cols.append(s_px * np.einsum("oaj,ojk->oak", Bt[sel], skew(obs_ray[sel])))  # the camera turned in the rig
        sig.append(np.asarray(prior.sigma_rot_rad, float))
        cols.append(-BtP[sel])                                  # its centre moved in the rig
        sig.append(np.asarray(prior.sigma_pos_m, float))
        Jk = np.concatenate(cols, axis=2)                       # (o, 2, K + 6)
        sk = np.concatenate(sig)
        keep = sk > 0
        if not keep.any():
            continue
        Jk, sk = Jk[:, :, keep], sk[keep]
        K = Jk.shape[2]
        # g = J^T J_k: per landmark (3, K) and per free set (6, K)
        g_L = np.zeros((L, 3, K))
        np.add.at(g_L, obs_lm[sel], np.einsum("oai,oak->oik", J_X[sel], Jk))
        g_T = np.zeros((nT, K))
        for s, ci in col.items():
            m = obs_set[sel] == s
            if m.any():
                g_T[6 * ci:6 * ci + 6] += np.einsum("oai,oak->ik", J_T[sel][m], Jk[m])
        # δT = S^-1 (-g_T + sum_L H_TL H_LL^-1 g_L); δL = H_LL^-1 (-g_L - H_LT δT)
        rhs = -g_T.copy()
        for lm, rc, Ml in groups:
            rhs[rc] += Ml @ g_L[lm]
        dT = Sinv @ rhs if nT else np.zeros((0, K))
        dL = -np.einsum("lij,ljk->lik", Hinv, g_L)
        for lm, rc, Ml in groups:
            dL[lm] -= Ml.T @ dT[rc]
        cov += np.einsum("lik,k,ljk->lij", dL, sk**2, dL)
    return cov
