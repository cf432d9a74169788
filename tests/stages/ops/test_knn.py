"""kNN against a brute-force loop over a product of sizes, both backends, ties, duplicates and row blocks."""
import itertools

import numpy as np
import pytest

from benchmarks.fixtures import sphere_cloud
from stages.ops import knn as knn_module
from stages.ops.knn import KnnIndex, knn, knn_backend


def _brute_knn(points: np.ndarray, positions: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Slow reference: every distance in float64, one query at a time, stable sort."""
    idx, dist = [], []
    for p in positions.astype(np.float64):
        d = np.sqrt(((points.astype(np.float64) - p) ** 2).sum(axis=1))
        order = np.argsort(d, kind="stable")[:k]
        idx.append(order)
        dist.append(d[order])
    return np.array(idx).reshape(-1, k), np.array(dist).reshape(-1, k)


@pytest.fixture(params=["pykdtree", "scipy"])
def backend(request, monkeypatch):
    """Force one backend for every k by moving the crossover."""
    monkeypatch.setattr(knn_module, "PYKDTREE_MAX_K", 10**9 if request.param == "pykdtree" else 0)
    return request.param


def _cases():
    for n, block in itertools.product((2, 17, 300), (5, 4096)):
        for k in sorted({1, 2, n - 1, n} | ({150} if n == 300 else set())):
            yield n, k, block


@pytest.mark.parametrize(("n", "k", "block"), list(_cases()))
def test_knn_equals_brute_force(backend, n, k, block):
    rng = np.random.default_rng(n * 1000 + k)
    points = rng.random((n, 3)).astype(np.float32)
    assert knn_backend(k) == backend

    ids = rng.permutation(n)[: min(n, 23)]
    got = knn(points, ids, k, block=block)
    want_idx, want_dist = _brute_knn(points, points[ids], k)
    assert got.idx.dtype == np.int32 and got.dist.dtype == np.float32
    assert got.idx.shape == got.dist.shape == (len(ids), k)
    np.testing.assert_array_equal(got.idx, want_idx)
    np.testing.assert_allclose(got.dist, want_dist, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(got.idx[:, 0], ids)

    positions = rng.random((13, 3))
    got = knn(points, positions, k, block=block)
    want_idx, want_dist = _brute_knn(points, positions, k)
    np.testing.assert_array_equal(got.idx, want_idx)
    np.testing.assert_allclose(got.dist, want_dist, rtol=1e-6, atol=1e-7)


def test_lattice_ties_give_brute_force_distances(backend):
    # An integer grid has many equidistant neighbours: ids may come in any order among equal distances, but the
    # distances, the query-first slot and the set of strictly closer points are fixed.
    grid = np.stack(np.meshgrid(*[np.arange(5.0)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    ids = np.arange(len(grid))
    k = 27
    got = knn(grid, ids, k, block=10)
    _, want_dist = _brute_knn(grid, grid, k)
    np.testing.assert_allclose(got.dist, want_dist, rtol=1e-6)
    np.testing.assert_array_equal(got.idx[:, 0], ids)
    true_dist = np.linalg.norm(grid[got.idx] - grid[:, None], axis=-1)
    np.testing.assert_allclose(got.dist, true_dist, rtol=1e-6)
    for q in range(len(grid)):
        assert len(set(got.idx[q])) == k
        closer = np.flatnonzero(np.linalg.norm(grid - grid[q], axis=1) < want_dist[q, -1] - 1e-9)
        assert set(closer) <= set(got.idx[q])


@pytest.mark.parametrize("copies", [2, 4, 9])
def test_duplicates_keep_the_query_first(backend, copies):
    rng = np.random.default_rng(copies)
    points = rng.random((40, 3))
    twins = np.arange(copies) * 3
    points[twins] = points[0]
    ids = np.arange(40)
    for k in (1, 2, copies, copies + 3):
        got = knn(points, ids, k, block=6)
        np.testing.assert_array_equal(got.idx[:, 0], ids)
        assert (np.diff(got.dist, axis=1) >= 0).all()
        for q in ids:
            assert len(set(got.idx[q])) == k
        _, want_dist = _brute_knn(points, points, k)
        np.testing.assert_allclose(got.dist, want_dist, rtol=1e-6)


def test_row_block_never_changes_the_result(backend):
    points = sphere_cloud(500, seed=3)
    ids = np.arange(0, 500, 29)  # 18 queries: no block below divides it except 1
    whole = knn(points, ids, 40, block=4096)
    for block in (1, 5, 7, 17):
        part = knn(points, ids, 40, block=block)
        np.testing.assert_array_equal(part.idx, whole.idx)
        np.testing.assert_array_equal(part.dist, whole.dist)


def test_leaf_order_visit_is_invisible_in_the_result(backend):
    """Queries are visited in the tree's leaf order: any permutation of the ids permutes the rows and nothing else,
    and the order itself is a permutation that groups neighbouring points."""
    points = sphere_cloud(3000, seed=5)
    index = KnnIndex(points)
    ids = np.random.default_rng(6).permutation(3000)[:700]
    order = index.locality_order(ids)
    assert np.array_equal(np.sort(order), np.arange(700))
    steps = np.linalg.norm(np.diff(points[ids[order]], axis=0), axis=1)
    assert np.median(steps) < 0.5 * np.median(np.linalg.norm(np.diff(points[ids], axis=0), axis=1))
    whole = index.query(ids, 40, block=64)
    perm = np.random.default_rng(7).permutation(700)
    shuffled = index.query(ids[perm], 40, block=64, workers=1)
    np.testing.assert_array_equal(shuffled.idx, whole.idx[perm])
    np.testing.assert_array_equal(shuffled.dist, whole.dist[perm])
    brute_idx, _ = _brute_knn(points, points[ids[:5]], 40)
    np.testing.assert_array_equal(np.sort(whole.idx[:5], axis=1), np.sort(brute_idx, axis=1))


def test_index_reuse_matches_fresh_calls_on_both_sides_of_the_crossover():
    points = sphere_cloud(2000, seed=4)
    index = KnnIndex(points)
    ids = np.arange(0, 2000, 97)
    for k in (16, knn_module.PYKDTREE_MAX_K, knn_module.PYKDTREE_MAX_K + 1, 700, 16):
        reused, fresh = index.query(ids, k), knn(points, ids, k)
        np.testing.assert_array_equal(reused.idx, fresh.idx)
        np.testing.assert_array_equal(reused.dist, fresh.dist)
    assert index.n == 2000


def test_no_queries_give_empty_rows():
    got = knn(sphere_cloud(10), np.zeros(0, dtype=np.int64), 3)
    assert got.idx.shape == (0, 3) and got.dist.shape == (0, 3)


@pytest.mark.parametrize(
    ("points", "match"),
    [
        (np.zeros((5, 2)), r"points must be float32 or float64 \(N, 3\); got float64 \(5, 2\)"),
        (np.zeros(5), r"points must be float32 or float64 \(N, 3\); got float64 \(5,\)"),
        (np.zeros((5, 3), dtype=np.int64), r"points must be float32 or float64 \(N, 3\); got int64 \(5, 3\)"),
        (np.array([[0.0, np.nan, 0.0]] * 5), r"points must be finite; got 5 non-finite values"),
    ],
)
def test_bad_points_are_refused(points, match):
    with pytest.raises(ValueError, match=match):
        knn(points, np.arange(2), 1)


@pytest.mark.parametrize(
    ("queries", "k", "block", "match"),
    [
        (np.arange(3), 0, 8, r"k must be >= 1; got 0 \(N = 10\)"),
        (np.arange(3), 11, 8, r"k must be <= 10; got 11 \(N = 10\)"),
        (np.arange(3), 2.0, 8, r"k must be an int; got 2\.0 \(N = 10\)"),
        (np.arange(3), True, 8, r"k must be an int; got True \(N = 10\)"),
        (np.arange(3), 2, 0, r"block must be >= 1; got 0"),
        (np.array([0, 10]), 2, 8, r"queries must be point ids in \[0, N\); got values in \[0, 10\] \(N = 10\)"),
        (np.array([-1, 3]), 2, 8, r"queries must be point ids in \[0, N\); got values in \[-1, 3\] \(N = 10\)"),
        (np.zeros((4, 2)), 2, 8,
         r"queries must be integer ids \(Q,\) or float positions \(Q, 3\); got float64 \(4, 2\)"),
        (np.zeros(4), 2, 8, r"queries must be integer ids \(Q,\) or float positions \(Q, 3\); got float64 \(4,\)"),
        (np.array([True]), 2, 8, r"queries must be integer ids \(Q,\) or float positions \(Q, 3\); got bool \(1,\)"),
        (np.full((2, 3), np.inf), 2, 8, r"queries must be finite; got 6 non-finite values"),
    ],
)
def test_bad_queries_k_and_block_are_refused(queries, k, block, match):
    with pytest.raises(ValueError, match=match):
        knn(sphere_cloud(10), queries, k, block=block)
