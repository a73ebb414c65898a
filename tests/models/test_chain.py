"""The central models' projection chain with gradients (panocal.models.chain): it is each model's
own projection, and its gradients are the chain's derivatives."""

import numpy as np
import pytest

from panocal.errors import ParameterError
from panocal.models import HyperbolicCamera, ParaboloidCamera, UnifiedCamera
from panocal.models.chain import THETA, chain_parameters, chain_project


def _models():
    yield HyperbolicCamera(a=0.015, b=0.0125, f=900.0, cx=640.2, cy=638.9)
    yield HyperbolicCamera(a=0.015, b=0.0125, f=900.0, cx=640.2, cy=638.9, distortion=(-0.08, 0.01, 0.002, -0.001),
                           misalignment=(0.02, -0.015, 0.0, 0.0, 0.0))
    yield ParaboloidCamera.from_unified(300.0, 511.0, 512.5, distortion=(-0.05, 0.004, 0.001, 0.0005))
    yield UnifiedCamera(xi=0.92, gamma=380.0, cx=630.5, cy=431.1, distortion=(-0.07, 0.013, 0.017, -0.003))
    yield UnifiedCamera(xi=1.6, gamma=520.0, cx=640.5, cy=640.1, distortion=(0.03, -0.002, 0.001, 0.0005))  # fisheye-like


def _points(model, rng, n=300):
    """Points whose pixels fall in the model's image (rays through random pixels, at 2 m)."""
    w = 2 * (model.cx + 1)
    q = rng.uniform([0.2 * w, 0.2 * w], [0.8 * w, 0.8 * w], (n, 2))
    d = model.unproject(q)
    ok = np.all(np.isfinite(d), axis=1)
    return 2.0 * d[ok] / np.linalg.norm(d[ok], axis=1, keepdims=True)


@pytest.mark.parametrize("model", list(_models()), ids=lambda m: f"{type(m).__name__}")
def test_the_chain_is_the_models_own_projection(model, rng):
    p = _points(model, rng)
    assert len(p) > 100
    theta, pinhole = chain_parameters(model)
    q, _, _ = chain_project(p, theta, pinhole=pinhole)
    assert np.allclose(q, model.project(p), atol=1e-8)


@pytest.mark.parametrize("model", list(_models()), ids=lambda m: f"{type(m).__name__}")
def test_gradients_match_central_differences(model, rng):
    p = _points(model, rng, 60)
    theta, pinhole = chain_parameters(model)
    _, dq_dp, dq_dtheta = chain_project(p, theta, pinhole=pinhole)
    for j, name in enumerate(THETA):
        if name.startswith("tilt") and not pinhole:
            assert np.all(dq_dtheta[:, :, j] == 0)  # no tilt on the unified plane
            continue
        h = 1e-7 * max(abs(theta[j]), 1e-2)
        tp, tm = theta.copy(), theta.copy()
        tp[j] += h
        tm[j] -= h
        num = (chain_project(p, tp, pinhole=pinhole)[0] - chain_project(p, tm, pinhole=pinhole)[0]) / (2 * h)
        assert np.allclose(dq_dtheta[:, :, j], num, rtol=1e-5, atol=1e-4), name
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-7
        num = (chain_project(p + e, theta, pinhole=pinhole)[0] - chain_project(p - e, theta, pinhole=pinhole)[0]) / 2e-7
        assert np.allclose(dq_dp[:, :, k], num, rtol=1e-5, atol=1e-3)


def test_a_lens_offset_has_no_chain():
    cam = HyperbolicCamera(a=0.015, b=0.0125, f=900.0, cx=640.0, cy=640.0, misalignment=(0, 0, 0.002, 0, 0))
    with pytest.raises(ParameterError, match="non-central"):
        chain_parameters(cam)


@pytest.mark.parametrize("model", list(_models()), ids=lambda m: f"{type(m).__name__}")
def test_every_central_family_projects_with_gradients_on_its_theta(model, rng):
    """model.project_with_gradients is the model's own projection, and its gradients are those of
    the model's own project under changes of its flat vector theta (through with_theta) and of the
    point: the function the calibration's solver calls."""
    p = _points(model, rng, 60)
    q, dq_dp, dq_dtheta = model.project_with_gradients(p)
    assert q.shape == (len(p), 2) and dq_dp.shape == (len(p), 2, 3) and dq_dtheta.shape == (len(p), 2, len(THETA))
    assert np.allclose(q, model.project(p), atol=1e-8)
    theta = model.theta
    for j, name in enumerate(THETA):
        if (name == "xi" and isinstance(model, ParaboloidCamera)) or (name.startswith("tilt") and not model.chain_pinhole):
            continue  # the family holds it (a paraboloid's xi = 1; no tilt on the unified plane)
        h = 1e-7 * max(abs(theta[j]), 1e-2)
        tp, tm = theta.copy(), theta.copy()
        tp[j] += h
        tm[j] -= h
        num = (model.with_theta(tp).project(p, check=False) - model.with_theta(tm).project(p, check=False)) / (2 * h)
        assert np.allclose(dq_dtheta[:, :, j], num, rtol=1e-5, atol=1e-4), name
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-7
        num = (model.project(p + e, check=False) - model.project(p - e, check=False)) / 2e-7
        assert np.allclose(dq_dp[:, :, k], num, rtol=1e-5, atol=1e-3)
    # batch axes first, as project; and no pixel where the model sees nothing
    qb, Jp, Jt = model.project_with_gradients(p[:24].reshape(2, 3, 4, 3))
    assert qb.shape == (2, 3, 4, 2) and Jp.shape == (2, 3, 4, 2, 3) and Jt.shape == (2, 3, 4, 2, len(THETA))
    assert np.array_equal(qb.reshape(-1, 2), q[:24])
    behind = np.array([[0.0, 0.0, 1.0], [1e-3, 0.0, 2.0]])  # along the axis, towards the lens
    assert np.isnan(model.project_with_gradients(behind)[0]).all()
    assert np.isnan(model.project(behind)).all()


@pytest.mark.parametrize("model", list(_models()), ids=lambda m: f"{type(m).__name__}")
def test_with_theta_gives_the_model_back_and_refuses_what_the_family_cannot_hold(model):
    back = model.with_theta(model.theta)
    assert type(back) is type(model) and np.allclose(back.params, model.params, rtol=1e-12)
    assert np.allclose(back.theta, model.theta, rtol=1e-12, atol=1e-15)
    assert back.rim_radius == model.rim_radius and back.hole_radius == model.hole_radius
    t = model.theta
    with pytest.raises(ParameterError, match=r"theta must be \(10,\)"):
        model.with_theta(t[:4])
    bad = t.copy()
    bad[1] = np.nan
    with pytest.raises(ParameterError, match="finite"):
        model.with_theta(bad)
    if not model.chain_pinhole:
        tilted = t.copy()
        tilted[8] = 0.01
        with pytest.raises(ParameterError, match="no lens tilt"):
            model.with_theta(tilted)
