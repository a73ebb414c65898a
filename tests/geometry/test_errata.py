"""The corrections to the paper that no other test checks directly (docs/maths.md §8).

Each test names its erratum. They check the paper's own formulas against geometry, numerically:
the roots of eq. (7), the images of eq. (9), the rows (17)-(22), the solution (25), the
eigenvalue criterion (29)-(33) and the always-singular triples of the rank discussion.
"""

import itertools
import math

import numpy as np

from panocal.geometry.epipolar import epipolar_planes
from panocal.geometry.planes import planes_best_triple

A, B = 0.03, 0.025
E = math.hypot(A, B)
F = 1500.0
TX, TY, TZ = 0.3, 0.2, 0.4                       # a deliberately non-symmetric vertical square
CENTRES = np.array([[TX, TY, TZ], [TX, TY, -TZ], [-TX, -TY, TZ], [-TX, -TY, -TZ]])   # a, b, c, d
# the paper's row order m1..m6 as camera pairs: ab, cd, ac, bd, ad, bc
PAPER_PAIRS = [(0, 1), (2, 3), (0, 2), (1, 3), (0, 3), (1, 2)]


def _on_mirror(x):
    """(x² + y²)/a² - (z + e)²/b² + 1: zero on the mirror's quadric."""
    return (x[..., 0] ** 2 + x[..., 1] ** 2) / A**2 - (x[..., 2] + E) ** 2 / B**2 + 1.0


def _points(rng, n=500):
    p = rng.normal(size=(n, 3)) * [2.0, 2.0, 1.0]
    return p[np.linalg.norm(p, axis=1) > 0.2]


def test_erratum_1_eq_7_roots_are_plus_minus_over_minus_plus(rng):
    p = _points(rng)
    R, Z = np.linalg.norm(p, axis=1), p[:, 2]
    physical = A**2 / (B * R - E * Z)
    other = -(A**2) / (B * R + E * Z)
    for lam in (physical, other):
        assert np.abs(_on_mirror(lam[:, None] * p)).max() < 1e-9
    # the physical root is on the upper sheet (z + e >= b) wherever the ray from F meets it
    seen = B * R - E * Z > 0
    assert np.all(physical[seen] > 0) and np.all(physical[seen] * Z[seen] + E >= B * (1 - 1e-12))
    # the paper's sign pairs, +a²/(bR + eZ) and -a²/(bR - eZ), are not roots
    for lam in (A**2 / (B * R + E * Z), -(A**2) / (B * R - E * Z)):
        assert np.median(np.abs(_on_mirror(lam[:, None] * p))) > 1.0


def test_erratum_2_eq_9_images_of_both_roots(rng):
    p = _points(rng)
    X, R, Z = p[:, :2], np.linalg.norm(p, axis=1), p[:, 2]
    for lam, den in ((A**2 / (B * R - E * Z), 2 * B * E * R - (E**2 + B**2) * Z),
                     (-(A**2) / (B * R + E * Z), (A**2 - 2 * E**2) * Z - 2 * B * E * R)):
        x = lam[:, None] * p
        lens = F * x[:, :2] / (x[:, 2:] + 2 * E)           # eq. (8): pinhole at C = (0, 0, -2e)
        assert np.abs(lens - F * A**2 * X / den[:, None]).max() < 1e-6
    # the paper's lower sign, (a² + 2e²)Z - 2be|X|, is not the other root's image
    lam = -(A**2) / (B * R + E * Z)
    x = lam[:, None] * p
    lens = F * x[:, :2] / (x[:, 2:] + 2 * E)
    paper = F * A**2 * X / ((A**2 + 2 * E**2) * Z - 2 * B * E * R)[:, None]
    assert np.median(np.abs(lens - paper)) > 1.0


def _paper_rows(X):
    """(..., 6, 4) the paper's rows m1..m6 (eqs. 17-22) from exact observations of X (..., 3)."""
    Xx, Xy, Xz = X[..., 0], X[..., 1], X[..., 2]
    th = np.arctan2(Xy - TY, Xx - TX)
    om = np.arctan2(Xy + TY, Xx + TX)
    r1, r2 = np.hypot(Xx - TX, Xy - TY), np.hypot(Xx + TX, Xy + TY)
    ta, tb, tc, td = (Xz - TZ) / r1, (Xz + TZ) / r1, (Xz - TZ) / r2, (Xz + TZ) / r2
    s, c, so, co, sw = np.sin(th), np.cos(th), np.sin(om), np.cos(om), np.sin(om - th)
    zero = np.zeros_like(th)
    rows = [(s, -c, zero, -s * TX + c * TY), (so, -co, zero, so * TX - co * TY),
            (tc * s - ta * so, ta * co - tc * c, sw, -sw * TZ), (td * s - tb * so, tb * co - td * c, sw, sw * TZ),
            (td * s - ta * so, ta * co - td * c, sw, zero), (tc * s - tb * so, tb * co - tc * c, sw, zero)]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def test_erratum_11_rows_17_to_22_hold_for_exact_data(rng):
    X = rng.uniform(-5, 5, (400, 3))
    M = _paper_rows(X)
    res = np.einsum("npk,nk->np", M, np.c_[X, np.ones(len(X))])
    scale = np.linalg.norm(M[..., :3], axis=-1) * (1 + np.linalg.norm(X, axis=1))[:, None]
    assert np.abs(res / scale).max() < 1e-12
    # row k is the plane through X and its pair of centres, the construction of docs/maths.md §6
    d = X[:, None, :] - CENTRES
    ours = epipolar_planes(CENTRES, d / np.linalg.norm(d, axis=-1, keepdims=True))
    for k, pair in enumerate(PAPER_PAIRS):
        n = M[:, k, :3] / np.linalg.norm(M[:, k, :3], axis=-1, keepdims=True)
        assert np.abs(np.abs(np.sum(n * ours.normals[:, ours.pairs.index(pair)], axis=-1)) - 1).max() < 1e-9


def test_erratum_8_eq_25_needs_the_minus_sign(rng):
    X = rng.uniform(-5, 5, (200, 3))
    X = X[np.abs(TY * X[:, 0] - TX * X[:, 1]) > 0.3]           # away from the critical plane
    d = X[:, None, :] - CENTRES
    Xb, triple, ratio = planes_best_triple(CENTRES, d)
    assert np.abs(Xb - X).max() < 1e-9 and np.all(ratio > 0)
    # the paper's X = M̄⁻¹ m4 (no minus sign) lands elsewhere
    rows = epipolar_planes(CENTRES, d).rows
    Mb = np.take_along_axis(rows, triple[..., None], axis=1)
    paper = np.linalg.solve(Mb[..., :3], Mb[..., 3:])[..., 0]
    assert np.median(np.linalg.norm(paper - X, axis=1)) > 0.5


def test_erratum_10_equal_eigenvalues_mean_orthogonal_only_for_unit_normals():
    # on the corrected circle of eq. (36) (through Ca and Cb, centre (tx, ty, 0), radius tz, in the
    # vertical plane perpendicular to Pi0) the planes ab, ac, bd are mutually orthogonal
    s = np.linspace(0.05, 2 * math.pi, 60, endpoint=False)
    w = np.array([-TY, TX, 0.0]) / math.hypot(TX, TY)
    X = np.array([TX, TY, 0.0]) + TZ * (np.cos(s)[:, None] * w + np.sin(s)[:, None] * np.array([0.0, 0.0, 1.0]))
    X = X[np.abs(np.abs(np.sin(s)) - 1) > 0.05]               # not at the centres Ca, Cb themselves
    M = _paper_rows(X)[:, [0, 2, 3]]                          # m1 (ab), m3 (ac), m4 (bd)

    def ratio(N):                                             # smallest over largest eigenvalue of N Nᵀ
        ev = np.linalg.eigvalsh(np.einsum("nik,njk->nij", N, N))
        return ev[:, 0] / ev[:, 2]

    unit = M[..., :3] / np.linalg.norm(M[..., :3], axis=-1, keepdims=True)
    assert np.abs(ratio(unit) - 1).max() < 1e-9
    raw = ratio(M[..., :3])
    assert raw.max() < 0.7 and raw.min() < 0.05               # the raw rows never say "orthogonal" here
    # G_R from the 4-vectors depends on where the world origin is; Ḡ does not
    shift = np.array([0.5, -0.3, 0.2])
    Ms = M.copy()
    Ms[..., 3] = M[..., 3] + np.einsum("npk,k->np", M[..., :3], shift)   # the same planes, origin moved by -shift
    assert np.abs(ratio(M) - ratio(Ms)).max() > 0.05


def test_erratum_12_four_triples_are_always_singular(rng):
    X = rng.uniform(-4, 4, (300, 3))
    off = np.abs(TY * X[:, 0] - TX * X[:, 1]) > 0.2           # off the critical plane t_y X = t_x Y
    v = X[:, None, :] - CENTRES
    normals = {pair: np.cross(v[:, pair[0]], v[:, pair[1]]) for pair in PAPER_PAIRS}  # polynomial normals
    always = {frozenset(s) for s in ([0, 2, 4], [0, 3, 5], [1, 2, 5], [1, 3, 4])}      # m1m3m5, m1m4m6, ...
    want = 16 * TZ**2 * (TY * X[:, 0] - TX * X[:, 1]) ** 2
    for triple in itertools.combinations(range(6), 3):
        det = np.linalg.det(np.stack([normals[PAPER_PAIRS[k]] for k in triple], axis=1))
        scale = np.prod([np.linalg.norm(normals[PAPER_PAIRS[k]], axis=1) for k in triple], axis=0)
        if frozenset(triple) in always:
            assert np.abs(det / scale).max() < 1e-12, triple
        else:
            assert np.allclose(np.abs(det), want, rtol=1e-9, atol=1e-12), triple
            assert np.all(np.abs(det[off]) > 0)


def test_erratum_4_eqs_13_14_use_the_2d_norm_and_the_unfactored_form(rng):
    from panocal.models import HyperbolicCamera

    cam = HyperbolicCamera(a=A, b=B, f=F, cx=0.0, cy=0.0)
    # pixels of the mirror's image, and the horizon's image circle (z = 0 on the mirror: f = 2e/λ')
    rho = rng.uniform(50.0, 0.99 * F * A / B, 300)
    az = rng.uniform(-math.pi, math.pi, 300)
    lam_h = 2 * E / F                                        # λ' on the horizon row
    rho_h = math.sqrt(max(((E * F - A**2 / lam_h) / B) ** 2 - F**2, 0.0))
    rho = np.append(rho, rho_h)
    az = np.append(az, 0.3)
    m = np.c_[rho * np.cos(az), rho * np.sin(az)]
    N = np.sqrt(rho**2 + F**2)
    lam = A**2 / (E * F - B * N)                             # eq. (12)
    fp = 2.0
    x_p = (fp / rho)[:, None] * np.c_[m, F - 2 * E / lam]    # eq. (14), unfactored, 2-D norm |m|
    assert np.allclose(np.linalg.norm(x_p[:, :2], axis=1), fp)                 # on the cylinder of radius f_p
    d = cam.unproject(m)
    assert np.abs(np.cross(x_p, d)).max() < 1e-9 and np.all(np.sum(x_p * d, axis=1) > 0)   # on the pixel's ray
    assert abs(x_p[-1, 2]) < 1e-9                            # the last pixel is on the horizon row
    # with the 3-D norm the point leaves the cylinder
    bad = (fp / N)[:, None] * np.c_[m, F - 2 * E / lam]
    assert np.abs(np.linalg.norm(bad[:, :2], axis=1) - fp).min() > 1e-3
    # the factored form f_p (f - 2e/λ')/|m| (m/(f - 2e/λ'), 1) divides by f - 2e/λ', which vanishes on
    # the horizon row (0 · m/0 there), while the unfactored form above is finite on it
    assert abs(F - 2 * E / lam[-1]) < 1e-9 * F and np.all(np.isfinite(x_p[-1]))
