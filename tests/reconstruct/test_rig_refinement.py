"""The mapper's bundle adjustment refining the rig's internal geometry, held to the rig calibration's
1-sigmas (MapOptions.refine_rig, panocal/reconstruct/rig_prior.py; docs/maths.md §13)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pyceres")

from panocal.errors import ParameterError  # noqa: E402
from panocal.models.chain import THETA  # noqa: E402
from panocal.reconstruct.map_uncertainty import CameraPrior  # noqa: E402
from panocal.reconstruct.rig_prior import _PosePrior  # noqa: E402
from tests.reconstruct.test_map_uncertainty import _trial, _world  # noqa: E402

SIG_ROT, SIG_POS = np.radians([0.05, 0.05, 0.05]), np.full(3, 0.003)


def _priors(rig, sig_rot=SIG_ROT, sig_pos=SIG_POS):
    return {n: CameraPrior(m, Tc[:3, :3], {}, sig_rot, sig_pos) for n, m, Tc in zip(rig.names, rig.models, rig.T_rig_cam)}


def _errors(rig):
    """Camera c turned by 0.05 deg about z, camera d's centre 3.6 mm off: what the calibration got wrong."""
    N = len(rig)
    dth, dphi, dC = np.zeros((N, len(THETA))), np.zeros((N, 3)), np.zeros((N, 3))
    dphi[2] = np.radians([0.0, 0.0, 0.05])
    dC[3] = [0.0, 0.003, -0.002]
    return dth, dphi, dC


def test_refining_the_rig_finds_what_its_calibration_got_wrong_and_keeps_the_scale():
    rig, X, T = _world()
    C_true = rig.T_rig_cam[:, :3, 3]
    runs = {}
    for refine in (False, True):
        _, a = _trial(rig, X, T, 7, calibration=False, rig_pose=False, priors=_priors(rig), errors=_errors(rig),
                      noise_px=0.05, refine_rig=refine)
        runs[refine] = a
    held, refined = runs[False], runs[True]
    assert held["stats"]["rig"] == {"refined": False}
    assert np.allclose(held["centres"], C_true + _errors(rig)[2])           # held: the calibration's centres
    # refined: camera d's centre to within 0.3 mm of the truth (3.6 mm off before), camera c's turn undone
    err = np.linalg.norm(refined["centres"] - C_true, axis=1)
    assert err[3] < 3e-4 and err.max() < 3e-4, err
    cams = refined["stats"]["rig"]["cameras"]
    assert abs(cams["c"]["rotation_deg"][2] + 0.05) < 0.002, cams["c"]
    assert set(cams) == {"b", "c", "d"} and refined["stats"]["rig"]["reference"] == "a"
    # the baselines keep the map's metric scale: the rig's size within 0.02 %
    size = np.linalg.norm(refined["centres"] - refined["centres"].mean(0), axis=1).sum()
    assert abs(size / np.linalg.norm(C_true - C_true.mean(0), axis=1).sum() - 1) < 2e-4
    # and the map is better for it
    e_held = np.median(np.linalg.norm(held["err"][held["n_sets"] >= 2], axis=1))
    e_ref = np.median(np.linalg.norm(refined["err"][refined["n_sets"] >= 2], axis=1))
    assert e_ref < 0.8 * e_held, (e_ref, e_held)


def test_a_camera_whose_prior_is_exact_stays_where_it_was_calibrated():
    """The prior is on each camera's pose relative to the reference (a): with the reference's and d's
    1-sigmas zero, d is held where its calibration put it (3.6 mm from the truth), the others move."""
    rig, X, T = _world()
    priors = _priors(rig)
    for n in ("a", "d"):
        priors[n] = CameraPrior(priors[n].model, priors[n].R_rig_cam, {}, np.zeros(3), np.zeros(3))
    _, a = _trial(rig, X, T, 7, calibration=False, rig_pose=False, priors=priors, errors=_errors(rig),
                  noise_px=0.05, refine_rig=True)
    C_est = rig.T_rig_cam[:, :3, 3] + _errors(rig)[2]
    assert np.array_equal(a["centres"][[0, 3]], C_est[[0, 3]])
    assert set(a["stats"]["rig"]["cameras"]) == {"b", "c"}
    assert abs(a["stats"]["rig"]["cameras"]["c"]["rotation_deg"][2] + 0.05) < 0.005


def test_refining_needs_the_calibrations_and_their_sigmas():
    rig, X, T = _world()
    with pytest.raises(ParameterError, match="refining the rig needs every camera's calibration"):
        _trial(rig, X, T, 7, calibration=False, rig_pose=False, priors=None, noise_px=0.05, refine_rig=True)
    with pytest.raises(ParameterError, match="nothing holds the map's scale"):
        _trial(rig, X, T, 7, calibration=False, rig_pose=False, priors=_priors(rig, np.zeros(3), np.zeros(3)),
               noise_px=0.05, refine_rig=True)


def test_the_prior_residuals_jacobian_is_its_derivative():
    rng = np.random.default_rng(3)
    cost = _PosePrior(np.zeros(3), np.array([0.6, 0.0, 0.0]), SIG_ROT, SIG_POS)
    q = np.r_[rng.normal(0, 1e-3, 3), 1.0]
    x = np.r_[q / np.linalg.norm(q), rng.normal(0, 0.6, 3)]
    res, J = np.zeros(6), [np.zeros(42)]
    assert cost.Evaluate([x], res, J)
    J = J[0].reshape(6, 7)
    num = np.stack([(cost.residual(x + h) - cost.residual(x - h)) / 2e-6 for h in np.eye(7) * 1e-6], axis=1)
    assert np.allclose(J, num, atol=1e-3 * np.abs(num).max()), np.abs(J - num).max()
