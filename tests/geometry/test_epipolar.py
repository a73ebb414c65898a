"""Epipolar planes, their conditioning, the critical plane and the orthogonality circles (docs/maths.md §4-§6)."""

import itertools

import numpy as np
import pytest

from panocal.errors import ShapeError
from panocal.geometry.epipolar import (critical_plane, epipolar_planes, exact_epipolar_normals,
                                       exact_plane_conditioning, orthogonality_circles, plane_conditioning, unit)
from panocal.rigs.layout import load_layout

TX, TY, TZ = 0.3, 0.2, 0.4          # a deliberately non-symmetric vertical square


def rays(X, C):
    """(..., N, 3) exact unit rays from every centre toward X (..., 3)."""
    return unit(X[..., None, :] - C)


@pytest.fixture
def vsquare():
    return load_layout("vertical-square", dimensions={"tx": TX, "ty": TY, "tz": TZ}).centres


@pytest.mark.parametrize("name, n_planes", [("box", 28), ("vertical-square", 6), ("horizontal-square", 6)])
def test_exact_planes_pass_through_the_point_and_both_centres(name, n_planes, rng):
    C = load_layout(name).centres
    X = rng.uniform(-6, 6, (500, 3))
    planes = epipolar_planes(C, rays(X, C))
    assert planes.rows.shape == (500, n_planes, 4) and len(planes.pairs) == n_planes
    assert planes.valid.all()
    res = np.einsum("mpk,mk->mp", planes.rows, np.c_[X, np.ones(len(X))])
    assert np.abs(res).max() < 1e-12
    assert np.allclose(np.linalg.norm(planes.normals, axis=-1), 1.0, atol=1e-14)
    # noisy rays: the plane still holds both centres exactly (docs/maths.md §6), but no longer X
    d = rays(X, C) + 0.01 * rng.standard_normal((500, len(C), 3))
    noisy = epipolar_planes(C, d)
    i, j = np.array(noisy.pairs).T
    for k in (i, j):
        assert np.abs(np.einsum("mpk,pk->mp", noisy.normals, C[k]) + noisy.rows[..., 3]).max() < 1e-12
    assert np.abs(np.einsum("mpk,mk->mp", noisy.rows, np.c_[X, np.ones(len(X))])).max() > 1e-3


def test_pairs_argument_and_shapes(vsquare):
    X = np.array([1.0, 2.0, 0.5])
    planes = epipolar_planes(vsquare, rays(X, vsquare), pairs=[(1, 0), (2, 3)])
    full = epipolar_planes(vsquare, rays(X, vsquare))
    # swapping a pair flips n but gives the same plane
    assert np.allclose(planes.rows[0], -full.rows[0]) or np.allclose(planes.rows[0], full.rows[0])
    assert np.allclose(planes.rows[1], full.rows[full.pairs.index((2, 3))])
    with pytest.raises(ShapeError):
        epipolar_planes(vsquare, np.zeros((3, 3)))
    with pytest.raises(ShapeError):
        epipolar_planes(vsquare, rays(X, vsquare), pairs=[(0, 0)])


def test_degenerate_rows_are_nan_and_masked():
    C = load_layout("box").centres
    a, b = C[0], C[1]                                  # baseline a-b
    X = np.array([a + 2.5 * (b - a),                   # beyond b on the baseline line
                  0.5 * (a + b),                       # between them
                  C[3]])                               # at camera d's centre: no ray from d
    d = X[:, None, :] - C
    planes = epipolar_planes(C, d)
    k = planes.pairs.index((0, 1))
    assert not planes.valid[0, k] and not planes.valid[1, k]
    assert np.isnan(planes.rows[0, k]).all()
    assert planes.valid[0].sum() == 27                 # only that one plane is undefined
    dead = [q for q, p in enumerate(planes.pairs) if 3 in p]
    assert not planes.valid[2, dead].any() and planes.valid[2].sum() == 28 - 7
    # the remaining planes are still exact, and the system still has rank 3 (docs/maths.md §6: box, baselines)
    ok = planes.valid[0]
    assert np.abs(planes.rows[0, ok] @ np.append(X[0], 1.0)).max() < 1e-12
    assert plane_conditioning(planes.normals)[0] > 0.05
    # the fast exact normals agree, NaN pattern included
    fast = exact_epipolar_normals(X, C)
    assert np.array_equal(np.isnan(fast), np.isnan(planes.normals))


def test_exact_normals_equal_the_spec_construction(rng):
    C = load_layout("box", dimensions={"tx": 0.5, "ty": 0.4, "tz": 0.3}).centres
    X = rng.uniform(-5, 5, (300, 3))
    vis = rng.random((300, len(C))) > 0.3
    d = np.where(vis[..., None], rays(X, C), np.nan)
    ref = epipolar_planes(C, d).normals
    fast = exact_epipolar_normals(X, C, visible=vis)
    assert np.array_equal(np.isnan(fast), np.isnan(ref))
    assert np.nanmax(np.abs(fast - ref)) < 1e-13
    assert np.allclose(exact_plane_conditioning(X, C, visible=vis), plane_conditioning(ref), atol=1e-12)


def test_conditioning_is_the_singular_value_ratio(rng):
    N = unit(rng.standard_normal((50, 9, 3)))
    N[::3, 2] = np.nan                                # some undefined rows
    got = plane_conditioning(N)
    for k in range(len(N)):
        rows = N[k][np.isfinite(N[k]).all(axis=1)]
        s = np.linalg.svd(rows, compute_uv=False)
        assert got[k] == pytest.approx(s[2] / s[0], abs=1e-10)
    assert plane_conditioning(np.eye(3)) == pytest.approx(1.0)
    assert plane_conditioning(N[:, :2]).max() == 0.0   # two rows cannot fix a point


def test_conditioning_vanishes_exactly_on_the_critical_planes(vsquare, rng):
    # vertical square: Pi0, t_y X = t_x Y, holds all four centres (docs/maths.md §4, §6)
    s, z = rng.uniform(-8, 8, 400), rng.uniform(-5, 5, 400)
    on = np.c_[TX * s, TY * s, z]
    assert plane_conditioning(epipolar_planes(vsquare, rays(on, vsquare)).normals).max() < 1e-6
    # ... rank 1 there: all six planes coincide with Pi0
    n0 = unit(np.array([TY, -TX, 0.0]))
    nn = epipolar_planes(vsquare, rays(on, vsquare)).normals
    assert np.abs(np.abs(nn @ n0) - 1).max() < 1e-12
    # off Pi0 it is well away from 0 near the rig
    off = on[:50] + 1.0 * n0
    off = off[np.linalg.norm(off, axis=1) < 4]
    assert exact_plane_conditioning(off, vsquare).min() > 0.02
    # horizontal square: z = 0 (at camera height)
    H = load_layout("horizontal-square").centres
    flat = np.c_[rng.uniform(-8, 8, (400, 2)), np.zeros(400)]
    assert exact_plane_conditioning(flat, H).max() < 1e-6
    assert exact_plane_conditioning(flat + [0, 0, 1.0], H).min() > 1e-3


def test_box_has_no_critical_point(rng):
    """docs/maths.md §6: rank 3 everywhere, min sigma3/sigma1 ~ 0.03 out to 10 m (it falls off like 1/distance)."""
    C = load_layout("box").centres
    X = rng.uniform(-10, 10, (60000, 3))
    X = X[np.linalg.norm(X, axis=1) <= 10]
    u = unit(rng.standard_normal((5000, 3)))
    special = [10 * u, 5 * u]
    # the 28 baseline lines, the 6 faces and 6 diagonal rectangles, the symmetry planes
    t = np.linspace(-8, 8, 161)[:, None]
    special += [C[i] + t * (C[j] - C[i]) for i, j in itertools.combinations(range(8), 2)]
    for quad in [(0, 1, 2, 3), (0, 1, 5, 4), (0, 3, 7, 4), (0, 2, 6, 4), (0, 1, 6, 7), (0, 3, 6, 5)]:
        p = C[list(quad)]
        w = rng.uniform(-8, 8, (500, 2))
        special.append(p[0] + w[:, :1] * (p[1] - p[0]) + w[:, 1:] * (p[3] - p[0]))
    for mask in ([1, 1, 0], [1, 0, 1], [0, 1, 1]):          # the symmetry planes z = 0, y = 0, x = 0
        special.append(rng.uniform(-8, 8, (500, 3)) * mask)
    s = rng.uniform(-7, 7, (2, 500))
    special += [np.c_[s[0], s[0], s[1]], np.c_[s[0], -s[0], s[1]]]   # the diagonal planes x = +-y
    P = np.concatenate([X, *special])
    P = P[np.linalg.norm(P, axis=1) <= 10.0 + 1e-9]
    c = exact_plane_conditioning(P, C)
    assert 0.03 < c.min() < 0.035                     # reached on the 10 m sphere
    assert exact_plane_conditioning(10 * u, C).max() < 0.04
    assert exact_plane_conditioning(2 * u, C).min() > 0.1


def test_critical_plane(vsquare, rng):
    n = critical_plane(vsquare)
    assert n.shape == (4,)
    assert np.allclose(n, np.r_[unit(np.array([TY, -TX, 0.0])), 0.0])
    assert np.allclose(critical_plane(load_layout("horizontal-square").centres), [0, 0, 1, 0])
    assert critical_plane(load_layout("box").centres) is None
    tetra = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.3, 0.5]])
    assert critical_plane(tetra) is None
    # five random coplanar cameras: critical exactly on their plane (docs/maths.md §6)
    a, b = unit(rng.standard_normal(3)), unit(rng.standard_normal(3))
    c0 = rng.standard_normal(3)
    C5 = c0 + rng.uniform(-1, 1, (5, 1)) * a + rng.uniform(-1, 1, (5, 1)) * b
    plane = critical_plane(C5)
    assert np.abs(C5 @ plane[:3] + plane[3]).max() < 1e-12
    on = c0 + rng.uniform(-6, 6, (200, 1)) * a + rng.uniform(-6, 6, (200, 1)) * b
    assert exact_plane_conditioning(on, C5).max() < 1e-6
    assert exact_plane_conditioning(on + 0.5 * plane[:3], C5).min() > 1e-3
    # collinear centres: a pencil of planes through the line, and everything is critical
    line = np.array([[0, 0, 0], [0.5, 0.5, 1.0], [1.0, 1.0, 2.0]])
    pencil = critical_plane(line)
    assert pencil.shape == (2, 4)
    assert np.abs(line @ pencil[:, :3].T + pencil[:, 3]).max() < 1e-12
    assert abs(pencil[0, :3] @ pencil[1, :3]) < 1e-12
    assert exact_plane_conditioning(rng.uniform(-5, 5, (100, 3)), line).max() < 1e-6


def _max_cos(C, circle, triple, X):
    planes = epipolar_planes(C, rays(X, C))
    n = planes.normals[:, [planes.pairs.index(p) for p in triple]]            # (M, 3, 3)
    ok = np.isfinite(n).all(axis=(1, 2))
    G = np.abs(np.einsum("mai,mbi->mab", n[ok], n[ok]))
    return max(G[:, 0, 1].max(), G[:, 0, 2].max(), G[:, 1, 2].max()), ok.sum()


def test_vertical_square_circles_are_spec_5(vsquare):
    circles = orthogonality_circles(vsquare)
    assert len(circles) == 4
    got = {(tuple(np.round(c.centre, 9)), tuple(np.round(c.normal, 9)), round(c.radius, 9)) for c in circles}
    u = unit(np.array([TX, TY, 0.0]))
    want = {((0.0, 0.0, TZ), (0.0, 0.0, 1.0), round(np.hypot(TX, TY), 9)),       # (34), (35)
            ((0.0, 0.0, -TZ), (0.0, 0.0, 1.0), round(np.hypot(TX, TY), 9)),
            ((TX, TY, 0.0), tuple(np.round(u, 9)), TZ),                           # corrected (36), (37)
            ((-TX, -TY, 0.0), tuple(np.round(u, 9)), TZ)}
    assert got == want
    for c in circles:
        X = c.points(32, phase=0.05)
        if c.normal[2] == 1:
            assert np.allclose(X[:, 0] ** 2 + X[:, 1] ** 2, TX ** 2 + TY ** 2) and np.allclose(X[:, 2], c.centre[2])
        else:                          # the sphere of (36)/(37) intersected with the plane perpendicular to Pi0
            s = np.sign(c.centre[0])
            assert np.allclose((X[:, 0] - s * TX) ** 2 + (X[:, 1] - s * TY) ** 2 + X[:, 2] ** 2, TZ ** 2)
            assert np.allclose(TX * (X[:, 0] - s * TX) + TY * (X[:, 1] - s * TY), 0.0)
    # the baselines: (34)/(35) from ab || cd with ac or bd, (36)/(37) from ac || bd with ab or cd
    assert {c.triples for c in circles} == {(((0, 1), (2, 3), (0, 2)),), (((0, 1), (2, 3), (1, 3)),),
                                            (((0, 2), (1, 3), (0, 1)),), (((0, 2), (1, 3), (2, 3)),)}


def test_horizontal_square_circles_are_spec_38_41():
    tx, ty = 0.3, 0.2
    C = load_layout("horizontal-square", dimensions={"tx": tx, "ty": ty}).centres
    got = {(tuple(np.round(c.centre, 9)), tuple(np.round(c.normal, 9)), round(c.radius, 9))
           for c in orthogonality_circles(C)}
    assert got == {((tx, 0.0, 0.0), (1.0, 0.0, 0.0), ty), ((-tx, 0.0, 0.0), (1.0, 0.0, 0.0), ty),
                   ((0.0, ty, 0.0), (0.0, 1.0, 0.0), tx), ((0.0, -ty, 0.0), (0.0, 1.0, 0.0), tx)}


@pytest.mark.parametrize("name, dims, count", [
    ("vertical-square", {"tx": TX, "ty": TY, "tz": TZ}, 4),
    ("horizontal-square", None, 4),
    ("box", {"tx": 0.5, "ty": 0.4, "tz": 0.3}, 54),           # docs/maths.md §5: 54 for a (0.5, 0.4, 0.3) box
    # A cube has 30 edge circles and 18 face-diagonal ones: 3 per diagonal direction, one of them
    # (radius t, centred on the rig centre) per direction. docs/maths.md §5 counts 45; its 3 missing circles are
    # the central ones whose normals (0, 1, 1) and (0, 1, -1) differ only in sign pattern. All 48 are
    # genuine loci: the |cos| check below covers every one of them.
    ("box", None, 48),
])
def test_points_on_every_circle_give_orthogonal_triples(name, dims, count):
    C = load_layout(name, dimensions=dims).centres
    circles = orthogonality_circles(C)
    assert len(circles) == count
    for c in circles:
        for triple in c.triples:
            worst, n_ok = _max_cos(C, c, triple, c.points(24, phase=0.1))
            assert n_ok >= 20 and worst < 1e-9
            # off the circle the triple is not orthogonal: the check can fail
            shifted = c.centre + 1.15 * (c.points(24, phase=0.1) - c.centre) + 0.05 * c.normal
            assert _max_cos(C, c, triple, shifted)[0] > 1e-3
