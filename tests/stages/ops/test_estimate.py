"""Whole-cloud normals: the one-shot nanoflann kNN holds cKDTree's neighbour sets, both kNN paths give the same
normals, and those match an independent per-point eigen solve."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from stages.ops import estimate as estimate_module
from stages.ops.estimate import BLOCK, estimate_normals, nanoflann_knn


def _cloud(kind: str, n: int, seed: int) -> np.ndarray:
    """(about n, 3) float64 test clouds: uniform in a cube, every point repeated three times, or an integer lattice
    (every distance tied many ways)."""
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        return rng.random((n, 3))
    if kind == "duplicates":
        return np.repeat(rng.random((n // 3, 3)), 3, axis=0)
    side = round(n ** (1 / 3))
    return np.stack(np.meshgrid(*[np.arange(side, dtype=np.float64)] * 3), axis=-1).reshape(-1, 3)


@pytest.mark.parametrize("kind", ["uniform", "duplicates", "lattice"])
@pytest.mark.parametrize("k", [1, 6, 112])
def test_nanoflann_neighbour_sets_are_ckdtrees_up_to_ties(kind, k):
    points = _cloud(kind, 1500, seed=k)
    order, idx = nanoflann_knn(points, k)
    assert order.shape == (len(points),) and np.array_equal(np.sort(order), np.arange(len(points)))
    assert idx.shape == (len(points), k)
    # k + 1 neighbours of cKDTree: the distance past the k-th tells where a tie crosses the cut
    dist, ref = cKDTree(points).query(points[order], k=k + 1)
    ref, dist = ref.reshape(len(points), -1), dist.reshape(len(points), -1)

    def distances(ids):
        return np.linalg.norm(points[ids] - points[order][:, None], axis=2)

    # rows sorted by distance holding the same distances: the same neighbours up to which tied point is taken
    got = distances(idx)
    assert (np.diff(got, axis=1) >= 0).all()
    np.testing.assert_array_equal(got, np.sort(distances(ref[:, :k]), axis=1))
    untied = dist[:, k - 1] < dist[:, k]
    if kind == "duplicates" and k % 3:
        assert not untied.any()  # three copies of every point: a cut at k % 3 != 0 falls between copies
    else:
        assert untied.any()
    assert all(set(a) == set(b) for a, b in zip(idx[untied], ref[untied, :k]))


@pytest.mark.parametrize("method", ["pca", "jet"])
@pytest.mark.parametrize("kind", ["uniform", "duplicates"])
def test_one_shot_and_block_paths_give_the_same_normals(method, kind, monkeypatch):
    points = _cloud(kind, 2 * BLOCK + 777, seed=3)  # not a multiple of BLOCK: a short last block
    seen = []
    one_shot = estimate_normals(points, method, 30, on_block=seen.append)
    assert sum(seen) == len(points) and len(seen) == -(-len(points) // BLOCK)
    monkeypatch.setattr(estimate_module, "ONE_SHOT_ENTRIES", 0)
    seen.clear()
    blocks = estimate_normals(points, method, 30, on_block=seen.append)
    assert sum(seen) == len(points)
    # tied neighbours may be summed in another order: equal up to float32 rounding
    np.testing.assert_allclose(one_shot, blocks, rtol=0, atol=1.2e-7)


def test_pca_estimate_matches_a_per_point_eigen_solve():
    rng = np.random.default_rng(4)
    xy = rng.uniform(-1, 1, size=(6000, 2))
    points = np.column_stack([xy, 0.2 * np.sin(3 * xy[:, 0]) + rng.normal(scale=0.01, size=6000)]) + [50.0, -20.0, 7.0]
    normals = estimate_normals(points.astype(np.float32), "pca", 112)
    assert normals.dtype == np.float32 and normals.shape == (6000, 3)
    tree = cKDTree(points.astype(np.float32).astype(np.float64))
    check = rng.choice(6000, size=300, replace=False)
    for q in check:
        nbrs = tree.data[tree.query(tree.data[q], k=112)[1]]
        eigenvalues, eigenvectors = np.linalg.eigh(np.cov(nbrs, rowvar=False))
        reference = eigenvectors[:, np.argmin(eigenvalues)]
        cross = np.linalg.norm(np.cross(normals[q].astype(np.float64), reference))
        assert np.degrees(np.arctan2(cross, abs(normals[q] @ reference))) < 1e-5  # float32 rounding: ~6e-6
