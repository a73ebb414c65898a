"""Every registered model: round trips, batching, serialisation (one test for all, COLMAP-style)."""

import numpy as np
import pytest

from panocal.errors import PanocalError
from panocal.models import (
    MODELS,
    HyperbolicCamera,
    KannalaBrandtCamera,
    LineCamera,
    LineMotionCamera,
    PanoramaCamera,
    ParaboloidCamera,
    UnifiedCamera,
    get_model,
)


def _unit_circle(t):
    return np.stack([np.cos(t), np.sin(t)], axis=1)


EXAMPLES = {
    "line": (LineCamera(f=500.0, cx=200.0), lambda r: r.uniform(0, 400, (50, 1))),
    "line_motion": (LineMotionCamera(f=500.0, cx=200.0, cy=0.0, pitch=0.01),
                    lambda r: r.uniform(0, 400, (50, 2))),
    "panorama": (PanoramaCamera.full_turn(1000, 0.3, -1.0), lambda r: r.uniform(0, 150, (50, 2))),
    "hyperbolic": (HyperbolicCamera(a=0.015, b=0.0125, f=900.0, cx=640.0, cy=640.0, rim_radius=0.035,
                                    hole_radius=90.0),
                   lambda r: 640.0 + r.uniform(100, 600, (50, 1)) * _unit_circle(r.uniform(0, 2 * np.pi, 50))),
    "paraboloid": (ParaboloidCamera(h=0.02, magnification=20000.0, cx=640.0, cy=640.0, rim_radius=0.03,
                                    hole_radius=80.0, distortion=(0.03, -0.004, 0.001, -0.0005)),
                   lambda r: 640.0 + r.uniform(60, 640, (50, 1)) * _unit_circle(r.uniform(0, 2 * np.pi, 50))),
    "unified": (UnifiedCamera(xi=1.3, gamma=900.0, cx=640.0, cy=640.0, rim_radius=600.0, hole_radius=70.0,
                              distortion=(0.04, -0.003, 0.0008, 0.0004)),
                lambda r: 640.0 + r.uniform(50, 650, (50, 1)) * _unit_circle(r.uniform(0, 2 * np.pi, 50))),
    "kannala_brandt": (KannalaBrandtCamera(fx=300.0, fy=302.0, cx=640.0, cy=640.0, k1=-0.01, k2=0.002, k3=-1e-4,
                                           k4=0.0, rim_radius=600.0, hole_radius=40.0, max_theta=np.radians(100)),
                       lambda r: 640.0 + r.uniform(0, 650, (50, 1)) * _unit_circle(r.uniform(0, 2 * np.pi, 50))),
}


def test_every_model_has_an_example():
    assert set(EXAMPLES) == set(MODELS)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_project_unproject_round_trip(name, rng):
    model, sample = EXAMPLES[name]
    q = sample(rng)
    o, d = model.rays(q)
    ok = np.isfinite(d[..., 0])
    assert ok.mean() > 0.5
    # a point along each ray projects back to the same pixel
    p = o[ok] + 3.0 * d[ok]
    assert np.abs(model.project(p) - q[ok]).max() < 1e-9


@pytest.mark.parametrize("name", sorted(MODELS))
def test_batched_equals_loop(name, rng):
    model, sample = EXAMPLES[name]
    q = sample(rng)[:12]
    d = model.unproject(q.reshape(3, 4, -1))
    loop = np.array([model.unproject(qi) for qi in q]).reshape(3, 4, 3)
    assert np.array_equal(np.isnan(d), np.isnan(loop))
    assert np.allclose(d[np.isfinite(d)], loop[np.isfinite(loop)], rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_dict_round_trip_keeps_every_parameter_and_unit(name):
    model, _ = EXAMPLES[name]
    d = model.to_dict()
    assert d["model"] == name
    assert set(d["units"]) == set(type(model).param_units())
    back = MODELS[name].from_dict(d)
    assert back == model
    assert np.array_equal(back.params, model.params)


def test_unknown_model_name():
    with pytest.raises(PanocalError, match="unknown camera model 'fisheye'.*hyperbolic"):
        get_model("fisheye")
