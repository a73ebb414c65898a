"""The paper's line, line-motion and panorama cameras (eqs. 1-4, docs/maths.md §3)."""

import math

import numpy as np
import pytest

from panocal.errors import ParameterError
from panocal.models import LineCamera, LineMotionCamera, PanoramaCamera, cylinder_point, equirect_from_cylinder


def test_line_camera_is_eq_1(rng):
    cam = LineCamera(f=800.0, cx=320.0)
    p = np.stack([rng.uniform(-2, 2, 100), np.zeros(100), rng.uniform(0.5, 5, 100)], axis=1)
    u = cam.project(p)[:, 0]
    assert np.allclose(u, 320.0 + 800.0 * p[:, 0] / p[:, 2])
    # off the camera's plane, or behind it, nothing is imaged
    assert np.isnan(cam.project([0.1, 0.01, 1.0])).all()
    assert np.isnan(cam.project([0.1, 0.0, -1.0])).all()
    d = cam.unproject(u[:, None])
    assert np.abs(np.cross(d, p)).max() < 1e-12 and np.all(d[:, 1] == 0)


def test_line_motion_camera_is_eq_2_and_not_central(rng):
    cam = LineMotionCamera(f=800.0, cx=320.0, cy=10.0, pitch=0.005)
    p = np.stack([rng.uniform(-2, 2, 100), rng.uniform(-1, 1, 100), rng.uniform(0.5, 5, 100)], axis=1)
    q = cam.project(p)
    assert np.allclose(q[:, 0], 320.0 + 800.0 * p[:, 0] / p[:, 2])
    assert np.allclose(q[:, 1], 10.0 + p[:, 1] / 0.005)
    o, d = cam.rays(q)
    # each ray starts on the camera's centre line (the y axis) and passes through its point
    assert np.allclose(o[:, [0, 2]], 0.0)
    v = p - o
    assert np.abs(np.cross(d, v)).max() < 1e-12
    assert not cam.central and np.ptp(o[:, 1]) > 0.5


def test_eqs_3_and_4_compose_to_equirectangular(rng):
    p = rng.normal(size=(1000, 3))
    for f in (0.5, 1.0, 7.0):
        x_p = cylinder_point(p, f)
        # x_p is a 3-vector on the cylinder of radius f, on the ray through p
        assert np.allclose(np.linalg.norm(x_p[:, :2], axis=1), f)
        assert np.abs(np.cross(x_p, p)).max() < 1e-12
        uv = equirect_from_cylinder(x_p, f_s=100.0)
        # the cylinder radius cancels: (f_s phi, f_s eta) with eta the elevation
        phi = np.arctan2(p[:, 1], p[:, 0])
        eta = np.arctan2(p[:, 2], np.linalg.norm(p[:, :2], axis=1))
        assert np.allclose(uv, 100.0 * np.stack([phi, eta], axis=1), atol=1e-12)
    # the one-argument arctan of the paper is off by pi for every x_p < 0
    wrong = np.arctan(p[:, 1] / p[:, 0])
    assert np.allclose(np.abs(wrong - phi)[p[:, 0] < 0], math.pi)


def test_cylindrical_differs_from_equirect_by_tan():
    W = 4000
    eq = PanoramaCamera.full_turn(W, eta_top=0.6, eta_bottom=-0.6)
    cy = PanoramaCamera.full_turn(W, eta_top=0.6, eta_bottom=-0.6, projection="cylindrical")
    eta = math.radians(20.0)
    d = [math.cos(eta), 0.0, math.sin(eta)]
    f_s = W / (2 * math.pi)
    v_eq = eq.project(d)[1]
    v_cy = cy.project(d)[1]
    assert v_eq == pytest.approx(f_s * (0.6 - eta) - 0.5)
    assert v_cy == pytest.approx(f_s * (math.tan(0.6) - math.tan(eta)) - 0.5)
    # docs/maths.md §3 quotes "9.6 px at 20 degrees on a 4000 px panorama"; f_s (tan - id) gives 9.49 px
    assert (f_s * math.tan(eta) - f_s * eta) == pytest.approx(9.49, abs=0.01)


@pytest.mark.parametrize("projection", ["equirect", "cylindrical"])
def test_panorama_pixel_layout_and_round_trip(rng, projection):
    pano = PanoramaCamera.full_turn(2048, eta_top=0.4, eta_bottom=-1.1, projection=projection)
    # column i has its centre at phi = -pi + (i + 1/2)/f_s
    ang = pano.angles(np.array([[0.0, 0.0], [2047.0, 0.0]]))
    assert ang[0, 0] == pytest.approx(-math.pi + 0.5 / pano.f_s)
    assert ang[1, 0] == pytest.approx(math.pi - 0.5 / pano.f_s)
    q = np.stack([rng.uniform(-0.5, 2047.5, 500), rng.uniform(-0.5, pano.height - 0.5, 500)], axis=1)
    assert np.abs(pano.project(pano.unproject(q)) - q).max() < 1e-9
    assert np.isnan(pano.project([0.0, 0.0, 1.0])).all()


def test_panorama_rejects_bad_parameters():
    with pytest.raises(ParameterError, match="projection"):
        PanoramaCamera(f_s=100.0, eta_top=0.3, projection="fisheye")
    with pytest.raises(ParameterError, match="eta_top"):
        PanoramaCamera.full_turn(100, eta_top=-0.5, eta_bottom=0.5)
