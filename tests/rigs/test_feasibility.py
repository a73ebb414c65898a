"""The rig feasibility analysis: conditioning and error maps, the range answer, the written report."""

import json
import math
import time

import numpy as np
import pytest

from panocal.errors import ParameterError
from panocal.geometry.epipolar import epipolar_planes, orthogonality_circles, plane_conditioning, unit
from panocal.geometry.uncertainty import expected_error, pano_scale_from_width, triangulation_covariance
from panocal.rigs.feasibility import (circle_trace, feasibility_maps, plane_trace, range_profile,
                                      write_feasibility)
from panocal.rigs.layout import load_layout

S = pano_scale_from_width(4000)


@pytest.fixture(scope="module")
def box_default():
    t0 = time.perf_counter()
    r = feasibility_maps("box")
    return r, time.perf_counter() - t0


@pytest.fixture(scope="module")
def vsquare():
    return feasibility_maps("vertical-square", extent_m=5.0, step_m=0.1, n_azimuths=72)


@pytest.fixture(scope="module")
def hsquare():
    return feasibility_maps("horizontal-square", extent_m=5.0, step_m=0.1, n_azimuths=72)


def test_default_box_analysis(box_default):
    r, _elapsed = box_default  # speed is a benchmark's business: under load this took 26 s
    assert [s.label for s in r.slices] == ["z=-0.300 m", "z=+0.000 m", "z=+0.300 m", "azimuth 0.0 deg",
                                           "azimuth 90.0 deg"]
    assert all(s.conditioning.shape == (401, 401) == s.error_m.shape for s in r.slices)
    assert r.step_m == pytest.approx(0.05) and r.critical is None and len(r.circles) == 48
    assert [rp.label for rp in r.ranges] == ["z=-0.300 m", "z=+0.000 m", "z=+0.300 m"]
    assert r.ranges[0].azimuth_rad.shape == (360,)
    # no critical point (docs/maths.md §6): ~0.03 at 10 m, less only toward the map's corners (14 m)
    assert 0.02 < r.min_conditioning < 0.03
    assert np.linalg.norm(r.min_conditioning_at[:2]) > 13
    for s in r.slices:
        P = s.points()
        near = np.linalg.norm(P - s.origin, axis=-1) <= 10.0
        assert s.conditioning[near].min() > 0.03
    # every camera sees every point (no elevation limits) but for points on its own axis (zenith and
    # nadir, never imaged: here the grid points at the centres), so every error is finite
    for s in r.slices:
        P = s.points()
        on_axis = (np.hypot(*(P[..., None, :2] - r.centres[:, :2]).transpose(3, 0, 1, 2)) < 1e-9).sum(axis=-1)
        assert np.array_equal(s.n_visible, 8 - on_axis) and np.isfinite(s.error_m).all()
    assert r.slices[2].n_visible.min() == 6          # at (0.3, 0.3): on the axes of a and e
    g = r.guaranteed_range_m
    assert 1.0 < g <= r.median_range_m < 10.0
    # the range is where the error crosses the target, checked independently along a few azimuths
    rp = r.range_for(0.0)
    for k in (0, 45, 100, 271):
        a, d = rp.azimuth_rad[k], rp.range_m[k]
        u = np.array([math.cos(a), math.sin(a), 0.0])
        e = expected_error(triangulation_covariance(rp.centre + np.array([[d - 0.01], [d + 0.01]]) * u,
                                                    r.centres, S, 0.5))
        assert e[0] <= 0.01 < e[1]


def test_maps_agree_with_the_spec_primitives(box_default, rng):
    r, _ = box_default
    C = r.centres
    for s in (r.slices[1], r.slices[3]):
        k = rng.integers(0, 401, (2, 40))
        X = s.points()[k[0], k[1]]
        d = unit(X[:, None, :] - C)
        cond = plane_conditioning(epipolar_planes(C, d).normals)
        assert np.allclose(s.conditioning[k[0], k[1]], cond, atol=1e-10)
        err = expected_error(triangulation_covariance(X, C, S, 0.5))
        assert np.allclose(s.error_m[k[0], k[1]], err, rtol=1e-12)
        # the slice's grid is where it says: plot coordinates and points agree
        assert np.allclose(s.to_plot(X), np.c_[s.plot_u[k[1]], s.plot_v[k[0]]])


def test_critical_planes_show_on_the_maps(vsquare, hsquare):
    # vertical square: default slices include its critical plane Pi0 (azimuth 45 deg)
    labels = [s.label for s in vsquare.slices]
    assert labels == ["z=-0.300 m", "z=+0.000 m", "z=+0.300 m", "azimuth 0.0 deg", "azimuth 90.0 deg",
                      "azimuth 45.0 deg"]
    pi0 = vsquare.slices[5]
    assert pi0.conditioning.max() < 1e-6
    assert plane_trace(vsquare.critical, pi0)[0] == "whole"
    # on a horizontal slice, sigma3/sigma1 ~ 0 exactly on the trace x = y and clearly not beside it
    h = vsquare.slices[2]
    kind, (a, b, c) = plane_trace(vsquare.critical, h)
    assert kind == "line" and a == pytest.approx(-b) and c == pytest.approx(0.0, abs=1e-12)
    diag = np.diag(h.conditioning)
    assert diag.max() < 1e-6
    P = h.points()
    dist = np.abs(P[..., 0] - P[..., 1]) / math.sqrt(2)
    near_rig = np.linalg.norm(P[..., :2], axis=-1) < 3.0
    assert h.conditioning[(dist > 0.3) & near_rig].min() > 0.01
    # ... while ray triangulation does not care (docs/maths.md §6): the error on x = y equals its neighbours'
    e = h.error_m
    k = np.arange(1, len(e) - 1)
    far = np.abs(h.u[k]) > 1.0                                # away from the cameras on the diagonal
    assert np.allclose(e[k, k][far], 0.5 * (e[k, k + 1] + e[k, k - 1])[far], rtol=0.01)
    # horizontal square: z = 0 (camera height) is critical, everywhere on that slice
    z0 = hsquare.slices[0]
    assert z0.label == "z=+0.000 m" and z0.conditioning.max() < 1e-6
    assert plane_trace(hsquare.critical, z0)[0] == "whole"
    v = hsquare.slices[1]
    off = np.abs(v.points()[..., 2]) > 0.3
    assert v.conditioning[off & (np.abs(v.points()[..., 0]) < 3)].min() > 1e-3
    assert np.isfinite(z0.error_m).all() and z0.error_m.min() < 0.01


def test_circle_traces(vsquare):
    sl = {s.label: s for s in vsquare.slices}
    top, xz = sl["z=+0.300 m"], sl["azimuth 0.0 deg"]
    circles = vsquare.circles
    horiz = [c for c in circles if c.normal[2] == 1]
    assert len(horiz) == 2
    upper = next(c for c in horiz if c.centre[2] > 0)
    kind, pts = circle_trace(upper, top)
    assert kind == "whole" and np.allclose(np.hypot(pts[:, 0], pts[:, 1]), math.hypot(0.3, 0.3))
    kind, pts = circle_trace(upper, xz)                    # crosses the x-z plane at x = +-|t|
    assert kind == "points" and len(pts) == 2
    assert np.allclose(sorted(pts[:, 0]), [-math.hypot(0.3, 0.3), math.hypot(0.3, 0.3)]) and np.allclose(pts[:, 1], 0.3)
    lower = next(c for c in horiz if c.centre[2] < 0)
    assert circle_trace(lower, top) == ("points", pytest.approx(np.zeros((0, 2))))
    # the corrected (36)/(37) circles (radius tz, centred on (+-tx, +-ty, 0)) miss the x-z plane here
    assert all(len(circle_trace(c, xz)[1]) == 0 for c in circles if c.normal[2] == 0)
    # ... and touch z = +tz at a camera (their top point is Ca or Cc)
    for c in (c for c in circles if c.normal[2] == 0):
        kind, pts = circle_trace(c, top)
        assert kind == "points" and len(pts) >= 1
        assert np.min(np.linalg.norm(vsquare.centres[[0, 2], :2][:, None] - pts[None], axis=-1)) < 1e-6


def test_range_shrinks_with_noise_and_grows_with_the_target():
    kw = dict(extent_m=8.0, step_m=0.2, vertical_azimuths_deg=[], n_azimuths=72)
    r1 = feasibility_maps("vertical-square", sigma_px=0.5, **kw)
    r2 = feasibility_maps("vertical-square", sigma_px=1.0, **kw)
    r3 = feasibility_maps("vertical-square", sigma_px=0.5, target_m=0.02, **kw)
    assert [s.kind for s in r1.slices] == ["horizontal"] * 3
    g1, g2, g3 = r1.guaranteed_range_m, r2.guaranteed_range_m, r3.guaranteed_range_m
    assert 0 < g2 < g1 < g3
    # far from the rig the error ~ sigma * distance^2, so the range ~ sqrt(target / sigma)
    assert g2 / g1 == pytest.approx(1 / math.sqrt(2), rel=0.08)
    assert g3 / g1 == pytest.approx(math.sqrt(2), rel=0.08)
    assert all((a.range_m >= b.range_m).all() for a, b in zip(r1.ranges, r2.ranges))
    assert not any(rp.capped.any() for rp in r1.ranges)


def test_range_capped_and_visibility():
    C = load_layout("box").centres
    rp = range_profile(C, [0, 0, 0], target_m=0.01, pano_scale=S, sigma_px=0.01, max_radius_m=4.0, n_azimuths=24)
    assert rp.capped.all() and np.all(rp.range_m == 4.0) and rp.guaranteed_m == 4.0
    full = feasibility_maps("box", extent_m=5.0, step_m=0.1, vertical_azimuths_deg=[0.0], n_azimuths=72)
    lim = feasibility_maps("box", extent_m=5.0, step_m=0.1, vertical_azimuths_deg=[0.0], n_azimuths=72,
                           elevation_range_deg=(-30.0, 30.0))
    for a, b in zip(full.slices, lim.slices):
        assert (b.n_visible <= a.n_visible).all() and (b.n_visible < a.n_visible).any()
        seen = b.n_visible >= 2
        assert np.isinf(b.error_m[~seen]).all() and np.isfinite(b.error_m[seen]).all()
        assert (b.error_m[seen] >= a.error_m[seen] * (1 - 1e-12)).all()
    # at z = 0 the centroid is 35 deg below the upper and above the lower cameras: seen by none of them,
    # so nothing is guaranteed from it, but far out the target is still met
    z0 = lim.range_for(0.0)
    assert z0.guaranteed_m == 0.0 and z0.outer_range_m.min() > 3.0
    assert lim.guaranteed_range_m <= full.guaranteed_range_m


def test_write_feasibility(vsquare, tmp_path):
    paths = write_feasibility(vsquare, tmp_path / "out")
    names = [p.name for p in paths]
    pngs = [p for p in paths if p.suffix == ".png"]
    assert len(pngs) == len(vsquare.slices) == 6
    assert names[-3:] == ["feasibility.npz", "summary.json", "index.html"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000 for p in pngs)
    assert not list((tmp_path / "out").glob("*.part"))
    with np.load(tmp_path / "out" / "feasibility.npz", allow_pickle=False) as z:
        assert z["camera_names"].tolist() == ["a", "b", "c", "d"]
        assert z["slice_labels"].tolist() == [s.label for s in vsquare.slices]
        for k, s in enumerate(vsquare.slices):
            assert np.array_equal(z[f"slice{k}_conditioning"], s.conditioning)
            assert np.array_equal(z[f"slice{k}_error_m"], s.error_m)
            assert np.array_equal(z[f"slice{k}_u_m"], s.u)
        assert z["range_slice_index"].tolist() == [0, 1, 2]
        assert np.array_equal(z["range0_range_m"], vsquare.ranges[0].range_m)
        assert z["critical_plane"].shape == (1, 4) and z["circle_radii_m"].shape == (4,)
        assert float(z["target_m"]) == 0.01 and float(z["sigma_px"]) == 0.5
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["target_m"] == 0.01 and summary["pano_width_px"] == 4000 and summary["sigma_px"] == 0.5
    assert summary["guaranteed_range_m"] == pytest.approx(vsquare.guaranteed_range_m)
    assert summary["guaranteed_range_m"] > 0
    assert summary["median_range_m"] == pytest.approx(vsquare.median_range_m)
    assert summary["min_conditioning"] == pytest.approx(vsquare.min_conditioning)
    per = {s["label"]: s for s in summary["slices"]}
    assert per["z=+0.300 m"]["guaranteed_range_m"] == pytest.approx(vsquare.range_for(0.3).guaranteed_m)
    assert "guaranteed_range_m" not in per["azimuth 45.0 deg"]
    page = (tmp_path / "out" / "index.html").read_text()
    assert all(f'src="{p.name}"' in page for p in pngs)
    assert f"{summary['guaranteed_range_m']:.3g}" in page


def test_parameters_are_checked():
    with pytest.raises(ParameterError):
        feasibility_maps("box", sigma_px=0)
    with pytest.raises(ParameterError):
        feasibility_maps("box", extent_m=-1)
    with pytest.raises(ParameterError):
        feasibility_maps("box", step_m=0.001)                 # 20001 samples a side
    with pytest.raises(ParameterError):
        feasibility_maps("box", elevation_range_deg=(30, -30))
    with pytest.raises(ParameterError):
        feasibility_maps("box", target_m=0.0)


def test_a_collinear_rig_is_critical_everywhere(tmp_path):
    from panocal.rigs.layout import layout_from_dict

    pair = layout_from_dict({"format": "panocal.rig-layout", "version": 1, "name": "pair",
                             "cameras": [{"name": "a", "position": [0, 0, 0]}, {"name": "b", "position": [1, 0, 0]}]})
    r = feasibility_maps(pair, extent_m=3.0, step_m=0.25, n_azimuths=12)
    assert r.critical.shape == (2, 4) and r.min_conditioning == 0.0
    assert all(s.conditioning.max() == 0.0 for s in r.slices) and not r.circles
    # the centroid is on the baseline: depth along it is unobservable there, so nothing is guaranteed
    assert r.guaranteed_range_m == 0.0 and r.ranges[0].outer_range_m.max() > 0.5
    assert len(write_feasibility(r, tmp_path)) == len(r.slices) + 3
    assert orthogonality_circles(pair.centres) == []


def test_cli_feasibility_prints_the_range_and_writes_the_maps(tmp_path):
    import json
    import subprocess
    import sys

    out = tmp_path / "feas"
    res = subprocess.run([sys.executable, "-m", "panocal.cli", "rig", "feasibility", "--rig", "horizontal-square",
                          "-o", str(out), "--extent", "6", "--target", "0.02"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["target_m"] == 0.02 and summary["guaranteed_range_m"] > 0
    assert f"20 mm or better out to {summary['guaranteed_range_m']:.2f} m" in res.stdout
    assert "critical plane: yes" in res.stdout and (out / "index.html").exists()
    assert len(list(out.glob("*.png"))) >= 3
