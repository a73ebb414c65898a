"""Triangulation: exact rays close exactly; noisy rays reproduce docs/maths.md §7's figures."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from panocal.geometry.planes import planes_best_triple, planes_least_squares
from panocal.geometry.triangulate import (azimuth_elevation, pano_residuals, refine_gauss_newton, triangulate,
                                          triangulate_dlt, triangulate_midpoint)

T = 0.5 / np.sqrt(2)  # docs/maths.md §7: rigs of 1 m sides
RIGS = {"V4": np.array([[T, T, .5], [T, T, -.5], [-T, -T, .5], [-T, -T, -.5]]),
        "H4": np.array([[.5, .5, 0], [-.5, .5, 0], [-.5, -.5, 0], [.5, -.5, 0]]),
        "B8": np.array([[x, y, z] for z in (.5, -.5) for x, y in ((.5, .5), (-.5, .5), (-.5, -.5), (.5, -.5))])}
S = 4000 / (2 * np.pi)  # px/rad of a 4000 px equirectangular panorama


def _points(n, rng):
    r, ph, z = rng.uniform(1.5, 10, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-1.5, 1.5, n)
    return np.stack([r * np.cos(ph), r * np.sin(ph), z], -1)


def _rays(ae):
    return np.stack([np.cos(ae[..., 1]) * np.cos(ae[..., 0]), np.cos(ae[..., 1]) * np.sin(ae[..., 0]),
                     np.sin(ae[..., 1])], -1)


def _noisy(X, C, rng, sigma_px=0.5):
    ae = azimuth_elevation(X[..., None, :] - C)
    ae_n = ae + rng.normal(scale=sigma_px / S, size=ae.shape)
    return _rays(ae_n), ae_n


@pytest.mark.parametrize("rig", sorted(RIGS))
def test_exact_rays_give_the_point(rig):
    C = RIGS[rig]
    X = _points(500, np.random.default_rng(0))
    d = X[:, None] - C
    for f in (triangulate_midpoint, triangulate_dlt):
        assert np.abs(f(C, d) - X).max() < 1e-9
    assert np.abs(triangulate(C, d, pano_scale=S).X - X).max() < 1e-9
    assert np.nanmax(np.abs(planes_least_squares(C, d)[0] - X)) < 1e-8


def test_ray_triangulation_has_no_critical_plane():
    """On Π0 (t_y X = t_x Y, which holds the vertical square's centres) the planes coincide;
    rays still meet exactly (docs/maths.md §6)."""
    C = RIGS["V4"]
    s = np.linspace(-8, 8, 50)
    X = np.stack([s, s, np.linspace(-1, 1, 50)], -1)  # on Π0
    X = X[np.linalg.norm(X[:, :2], axis=1) > 1.0]
    d = X[:, None] - C
    Xp, ratio = planes_least_squares(C, d)
    assert ratio.max() < 1e-6 and np.isnan(Xp).all()
    assert np.abs(triangulate_midpoint(C, d) - X).max() < 1e-9
    res = triangulate(C, d, pano_scale=S)
    assert np.abs(res.X - X).max() < 1e-9 and res.near_critical.all() and res.conditioning.max() < 1e-6
    off = X + np.array([0.0, 0.0, 0.0]) + np.array([1.0, -1.0, 0.0]) * 1.5  # 2.1 m off Π0
    res = triangulate(C, off[:, None] - C, pano_scale=S)
    assert not res.near_critical.any() and res.conditioning.min() > 0.02


def test_missing_cameras_and_too_few_views():
    C = RIGS["V4"]
    X = np.array([[3.0, 1.0, 0.2], [2.0, -4.0, 1.0]])
    d = X[:, None] - C
    vis = np.array([[True, False, True, False], [True, False, False, False]])
    res = triangulate(C, d, pano_scale=S, visible=vis)
    assert np.abs(res.X[0] - X[0]).max() < 1e-9 and np.isnan(res.X[1]).all()
    assert res.n_views.tolist() == [2, 1] and np.isnan(res.residuals_px[0, 1]).all()
    d[0, 1] = np.nan  # a NaN ray is an unseen camera
    assert np.abs(triangulate_midpoint(C, d)[0] - X[0]).max() < 1e-9


def test_gauss_newton_reaches_the_panorama_pixel_optimum():
    C = RIGS["V4"]
    rng = np.random.default_rng(3)
    X = _points(20, rng)
    d, ae = _noisy(X, C, rng)
    Xm = triangulate_midpoint(C, d)
    Xg = refine_gauss_newton(Xm, C, d, S, iters=2)
    X1 = refine_gauss_newton(Xm, C, d, S)  # the default: one step from the midpoint
    for k in range(len(X)):  # an independent optimiser on the exact (atan2) pixel residuals
        ref = least_squares(lambda x: pano_residuals(x, C, ae[k], S).ravel(), X[k], xtol=1e-14, ftol=1e-14).x
        assert np.linalg.norm(Xg[k] - ref) < 1e-6 * np.linalg.norm(X[k])
        # one step closes all but a small fraction of the midpoint's distance to the optimum
        assert np.linalg.norm(X1[k] - ref) < 0.02 * np.linalg.norm(Xm[k] - ref) + 1e-9
    assert np.sum(pano_residuals(X1, C, ae, S) ** 2) < np.sum(pano_residuals(Xm, C, ae, S) ** 2)


# docs/maths.md §7: median / p95 3-D error (mm), 1500 points x 10 draws, 0.5 px on a 4000 px panorama
SPEC7 = {("V4", "triple"): (15.4, 99), ("H4", "triple"): (45.3, 918), ("B8", "triple"): (9.9, 60.0),
         ("V4", "planes"): (12.9, 84), ("H4", "planes"): (38.8, 801), ("B8", "planes"): (7.5, 43.6),
         ("V4", "midpoint"): (11.6, 71), ("H4", "midpoint"): (14.4, 85), ("B8", "midpoint"): (7.2, 42.3),
         ("V4", "gauss-newton"): (11.6, 71), ("H4", "gauss-newton"): (14.2, 85), ("B8", "gauss-newton"): (7.1, 42.3)}


@pytest.mark.parametrize("rig", sorted(RIGS))
def test_errors_reproduce_spec_section_7(rig):
    C = RIGS[rig]
    rng = np.random.default_rng(1)
    X = _points(1500, rng)
    err = {m: [] for m in ("triple", "planes", "midpoint", "gauss-newton")}
    for _ in range(10):
        d, _ = _noisy(X, C, rng)
        err["triple"].append(planes_best_triple(C, d)[0] - X)
        err["planes"].append(planes_least_squares(C, d)[0] - X)
        for m in ("midpoint", "gauss-newton"):
            err[m].append(triangulate(C, d, pano_scale=S, method=m).X - X)
    med = {}
    for m, e in err.items():
        e = 1e3 * np.linalg.norm(np.concatenate(e), axis=1)
        med[m] = np.nanmedian(e)
        want_med, want_p95 = SPEC7[(rig, m)]
        print(f"{rig} {m:13s} median {med[m]:6.1f} mm (SPEC {want_med}), p95 {np.nanpercentile(e, 95):6.0f} "
              f"(SPEC {want_p95})")
        assert abs(med[m] / want_med - 1) < 0.10
    assert med["midpoint"] <= 1.05 * med["gauss-newton"]  # the default is within 5 % of the optimum
    assert med["triple"] > med["planes"] > 0.99 * med["gauss-newton"]
