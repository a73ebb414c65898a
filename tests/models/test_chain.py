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
