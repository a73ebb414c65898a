"""The detector's nearest neighbours (panocal.calibration.neighbours) against scipy's KD-tree."""

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from panocal.calibration.neighbours import components, kmeans, nearest, pairs_within


def _sets(rng):
    yield "uniform", rng.uniform(0, 1000, (700, 2))
    lattice = np.stack(np.meshgrid(np.arange(12.0), np.arange(9.0)), -1).reshape(-1, 2) * 40.0
    yield "lattice (ties)", lattice
    yield "board and clutter", np.concatenate([lattice * 0.5 + 300 + rng.normal(0, 0.2, lattice.shape),
                                               rng.uniform(0, 1280, (300, 2))])
    yield "a cluster and a far outlier", np.concatenate([rng.uniform(0, 10, (400, 2)), [[5000.0, 5000.0]]])
    yield "one point", np.array([[3.0, 4.0]])
    yield "a line", np.stack([np.arange(50.0), np.zeros(50)], axis=1)


@pytest.mark.parametrize("k", [1, 2, 5])
def test_nearest_distances_are_scipys(rng, k):
    for name, p in _sets(rng):
        kk = min(k, len(p))
        d, i = nearest(p, kk)
        D, _ = cKDTree(p).query(p, k=kk)
        assert np.allclose(d, D.reshape(len(p), kk), atol=1e-9), name
        assert np.allclose(np.linalg.norm(p[i] - p[:, None], axis=-1), d, atol=1e-9), name  # indices match
        assert np.all(i[:, 0] == np.arange(len(p))) or np.all(d[:, 0] == 0), name                 # itself first


def test_pairs_and_components_are_scipys(rng):
    for name, p in _sets(rng):
        for r in (0.5, 21.0, 45.0):
            got = pairs_within(p, r)
            want = cKDTree(p).query_pairs(r, output_type="ndarray")
            assert {tuple(x) for x in got} == {tuple(x) for x in want}, (name, r)
            assert np.all(got[:, 0] < got[:, 1])
            lab = components(len(p), got)
            n = len(p)
            _, ref = connected_components(coo_matrix((np.ones(len(want)), (want[:, 0], want[:, 1])), shape=(n, n)),
                                          directed=False)
            # the same partition of the points
            assert len(set(zip(lab, ref))) == len(set(lab)) == len(set(ref)), (name, r)


def test_a_long_chain_is_one_component():
    n = 2000
    pairs = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)[::-1]
    assert set(components(n, pairs)) == {0}
    assert components(3, np.zeros((0, 2), int)).tolist() == [0, 1, 2]


def test_bad_k_is_refused():
    with pytest.raises(ValueError, match="k = 3 neighbours of 2 points"):
        nearest(np.zeros((2, 2)), 3)


def test_kmeans_separates_two_blobs_and_is_deterministic(rng):
    a = rng.normal([0, 0, 1], 0.01, (60, 3))
    b = rng.normal([0.3, 0.1, 0.95], 0.01, (40, 3))
    p = np.concatenate([a, b])
    C, lab = kmeans(p, 2)
    assert len(set(lab[:60])) == 1 and len(set(lab[60:])) == 1 and lab[0] != lab[-1]
    assert np.allclose(C[lab[0]], a.mean(axis=0)) and np.allclose(C[lab[-1]], b.mean(axis=0))
    C2, lab2 = kmeans(p, 2)
    assert np.array_equal(lab, lab2) and np.array_equal(C, C2)
    with pytest.raises(ValueError, match="k = 3 clusters of 2 points"):
        kmeans(p[:2], 3)
