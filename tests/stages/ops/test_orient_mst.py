"""Hoppe MST orientation and sign correction against analytic normals and a slow per-point BFS oracle."""
import numpy as np
import pytest

from benchmarks.fixtures import hoppe_loop
from stages.ops.baselines import pca_normals
from stages.ops.knn import KnnIndex
from stages.ops.metrics import oriented_angles, rmse
from stages.ops.orient_mst import graph_neighbours, orient_mst, orient_through_cloud, sign_correct

_MIRROR = np.array([-1.0, 1.0, 1.0])


def sphere_with_normals(n: int, seed: int = 0, centre=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) float32 points uniform on the unit sphere about ``centre`` and their outward unit normals."""
    v = np.random.default_rng(seed).normal(size=(n, 3))
    normals = v / np.linalg.norm(v, axis=1, keepdims=True)
    return (normals + centre).astype(np.float32), normals.astype(np.float32)


def torus_with_normals(n: int, seed: int = 0, big: float = 1.0, small: float = 0.35) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) float32 points area-uniform on a torus about the z axis and their outward unit normals.

    The area element is proportional to big + small cos(theta), so theta is drawn by rejection against it.
    """
    rng = np.random.default_rng(seed)
    theta = np.empty(0)
    while theta.size < n:
        candidate = rng.uniform(0, 2 * np.pi, size=2 * n)
        keep = rng.uniform(0, big + small, size=2 * n) < big + small * np.cos(candidate)
        theta = np.concatenate([theta, candidate[keep]])
    theta, phi = theta[:n], rng.uniform(0, 2 * np.pi, size=n)
    ring = big + small * np.cos(theta)
    points = np.column_stack([ring * np.cos(phi), ring * np.sin(phi), small * np.sin(theta)])
    normals = np.column_stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)])
    return points.astype(np.float32), normals.astype(np.float32)


def pca_of(points: np.ndarray, k: int = 20) -> np.ndarray:
    """Unoriented PCA normals (N, 3) float32 of a cloud, through the project's kNN and PCA ops."""
    return pca_normals(points, KnnIndex(points).query(np.arange(len(points)), k).idx, k)


def _assert_consistent(oriented: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Every oriented normal on the same side of its analytic normal; returns the (N,) dots."""
    dots = np.einsum("ij,ij->i", oriented.astype(np.float64), truth)
    assert (dots > 0).all() or (dots < 0).all(), f"{(dots > 0).sum()} outward, {(dots < 0).sum()} inward"
    return dots


@pytest.mark.parametrize("make", [sphere_with_normals, torus_with_normals], ids=["sphere", "torus"])
def test_pca_normals_fully_consistent_and_top_up(make):
    points, truth = make(4000)
    normals = pca_of(points)
    oriented = orient_mst(points, normals)
    assert oriented.dtype == np.float32 and oriented.shape == points.shape
    # Only signs change.
    np.testing.assert_array_equal(np.abs(oriented), np.abs(normals))
    _assert_consistent(oriented, truth)
    assert oriented[np.argmax(points[:, 2]), 2] > 0
    # A closed surface's top point has an outward +z normal, so the whole result is outward.
    assert (np.einsum("ij,ij->i", oriented, truth) > 0).all()


def test_matches_slow_bfs_oracle_with_random_signs():
    # Two clusters (two components) and random sign-scrambled, noisy normals, so many edges flip.
    rng = np.random.default_rng(3)
    first, n1 = sphere_with_normals(150, seed=1)
    second, n2 = sphere_with_normals(120, seed=2, centre=(10.0, 0.0, 0.0))
    points = np.concatenate([first, second])
    normals = np.concatenate([n1, n2]) + rng.normal(scale=0.3, size=(270, 3))
    normals *= rng.choice([-1.0, 1.0], size=(270, 1))
    for k in (3, 8, 20):
        np.testing.assert_array_equal(orient_mst(points, normals, k=k), hoppe_loop(points, normals, k))


def test_orienting_through_the_cloud_reaches_a_sparse_subset():
    """A thin torus's 150 scattered evaluation points are too sparse for a 6-NN graph of their own (it links
    opposite walls of the tube); through the 6000-point cloud, with PCA normals as the bridge, every one comes out
    outward (or every one inward)."""
    points, truth = torus_with_normals(6000, seed=8, small=0.1)
    ids = np.random.default_rng(9).choice(6000, 150, replace=False)
    index = KnnIndex(points)
    bridge = pca_normals(index.points, index.query(np.arange(6000), 20).idx, 20)
    scrambled = truth[ids] * np.random.default_rng(10).choice([-1.0, 1.0], size=(150, 1))
    oriented = orient_through_cloud(points, ids, scrambled, bridge, k=6)
    assert np.array_equal(np.abs(oriented), np.abs(scrambled))
    dots = (oriented * truth[ids]).sum(1)
    assert (dots > 0).all() or (dots < 0).all()
    alone = (orient_mst(points[ids], scrambled, k=6) * truth[ids]).sum(1)
    assert 0 < (alone > 0).sum() < 150  # the subset's own graph does not manage it
    # every point evaluated: the same as orienting the cloud itself, with or without a precomputed graph
    everything = np.arange(6000)
    np.testing.assert_array_equal(orient_through_cloud(points, everything, bridge, truth, k=6),
                                  orient_mst(points, bridge, k=6))
    np.testing.assert_array_equal(orient_mst(points, bridge, k=6, neighbours=graph_neighbours(points, 6)),
                                  orient_mst(points, bridge, k=6))


def test_separate_components_each_seeded_at_their_top():
    a, truth_a = sphere_with_normals(2000, seed=4)
    b, truth_b = sphere_with_normals(2000, seed=5, centre=(20.0, 0.0, -5.0))
    points, truth = np.concatenate([a, b]), np.concatenate([truth_a, truth_b])
    # Flip one sphere entirely so the second component cannot inherit the first one's sign by accident.
    normals = np.concatenate([pca_of(a), -pca_of(b)])
    oriented = orient_mst(points, normals)
    for part in (slice(0, 2000), slice(2000, 4000)):
        assert oriented[part][np.argmax(points[part, 2]), 2] > 0
        assert (np.einsum("ij,ij->i", oriented[part], truth[part]) > 0).all()


def test_mirrored_cloud_still_consistent():
    points, truth = torus_with_normals(4000, seed=6)
    normals = pca_of(points)
    mirrored = orient_mst(points * _MIRROR, normals * _MIRROR)
    _assert_consistent(mirrored, truth * _MIRROR)
    # Mirroring the input mirrors the output: x -> -x changes no edge cost, no height and no dot product.
    np.testing.assert_array_equal(mirrored, orient_mst(points, normals) * _MIRROR)


@pytest.mark.parametrize("mirror", [False, True], ids=["cap", "mirrored-cap"])
def test_global_flip_rescues_an_all_inward_result(mirror):
    # A bowl: the sphere below z = -0.3. Its highest points are on the rim, whose outward (radial) normals point
    # down, so seeding "+z" makes the whole bowl inward: a consistent result that the global flip must accept.
    points, truth = sphere_with_normals(12000, seed=7)
    keep = points[:, 2] < -0.3
    points, truth = points[keep], truth[keep]
    if mirror:
        points, truth = points * _MIRROR, truth * _MIRROR
    oriented = orient_mst(points, pca_of(points))
    assert (_assert_consistent(oriented, truth) < 0).all()
    raw = oriented_angles(oriented, truth, global_flip=False)
    flipped = oriented_angles(oriented, truth, global_flip=True)
    assert not raw.flipped and raw.angles.min() > 90
    assert flipped.flipped and rmse(flipped.angles) < 3.0


def test_zero_cost_edges_keep_the_graph_connected():
    # A vertical grid (x = 0) whose normals are +-e_x with scrambled signs: every edge costs exactly 0 before the
    # epsilon. Dropped edges would leave isolated points, each its own seed, and a seed with n_z = 0 keeps its sign,
    # so the scramble would survive. Connected, every normal follows the single seed.
    ticks = np.arange(20, dtype=np.float64)
    points = np.stack(np.meshgrid([0.0], ticks, ticks), axis=-1).reshape(-1, 3)
    normals = np.tile([1.0, 0.0, 0.0], (400, 1)) * np.where(np.arange(400) % 3 == 0, -1.0, 1.0)[:, None]
    oriented = orient_mst(points, normals, k=4)
    assert (oriented == oriented[0]).all()


def test_sign_correct_closed_cases():
    normals = np.array([[0, 0, 2], [0, 0, 1], [1, 0, 0], [0, 3, 0], [0, 0, -1], [1, 1, 0]], dtype=np.float64)
    field = np.array([[0, 0, 1], [0, 0, -5], [0, 1, 0], [0, 0, 0], [0.1, 0, -1], [-1, 0.5, 0]])
    expected = np.array([[0, 0, 2], [0, 0, -1], [1, 0, 0], [0, 3, 0], [0, 0, -1], [-1, -1, 0]], dtype=np.float32)
    out = sign_correct(normals, field)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, expected)


def test_sign_correct_takes_only_the_sign():
    rng = np.random.default_rng(8)
    normals = rng.normal(size=(500, 3))
    field = rng.normal(size=(500, 3))
    out = sign_correct(normals, field)
    np.testing.assert_allclose(np.abs(out), np.abs(normals).astype(np.float32))
    assert (np.einsum("ij,ij->i", out, field) >= 0).all()


@pytest.mark.parametrize(
    "points, normals, k, message",
    [
        (np.zeros((10, 2)), np.ones((10, 3)), 3, r"points must be float32 or float64 \(N, 3\); got float64 \(10, 2\)"),
        (np.zeros((10, 3), dtype=np.int32), np.ones((10, 3)), 3, r"points must be float32 or float64 \(N, 3\)"),
        (np.full((10, 3), np.nan), np.ones((10, 3)), 3, r"points must be finite; got 30 non-finite"),
        (np.zeros((10, 3)), np.ones((9, 3)), 3, r"normals must have one row per point \(N = 10, 3\); got \(9, 3\)"),
        (np.zeros((10, 3)), np.ones((10, 4)), 3, r"normals must be a float array \(N, 3\)"),
        (np.zeros((10, 3)), np.r_[np.ones((9, 3)), [[np.inf, 0, 0]]], 3, r"normals must be finite; row 9"),
        (np.zeros((10, 3)), np.r_[np.ones((4, 3)), np.zeros((6, 3))], 3, r"non-zero rows.*row 4 is zero \(6 zero"),
        (np.zeros((10, 3)), np.ones((10, 3)), 0, r"k must be >= 1; got 0 \(N = 10\)"),
        (np.zeros((10, 3)), np.ones((10, 3)), 10, r"k must be <= 9; got 10 \(N = 10\)"),
        (np.zeros((10, 3)), np.ones((10, 3)), 2.0, r"k must be an int; got 2\.0 \(N = 10\)"),
        (np.zeros((10, 3)), np.ones((10, 3)), True, r"k must be an int; got True \(N = 10\)"),
    ],
)
def test_orient_mst_rejects(points, normals, k, message):
    with pytest.raises(ValueError, match=message):
        orient_mst(points, normals, k=k)


def test_sign_correct_rejects():
    with pytest.raises(ValueError, match=r"field must have the shape of normals \(4, 3\); got \(5, 3\)"):
        sign_correct(np.ones((4, 3)), np.ones((5, 3)))
    with pytest.raises(ValueError, match=r"field must be a float array \(N, 3\); got int64 \(4, 3\)"):
        sign_correct(np.ones((4, 3)), np.ones((4, 3), dtype=np.int64))
    with pytest.raises(ValueError, match=r"normals must be finite; row 2"):
        sign_correct(np.r_[np.ones((2, 3)), [[0, np.nan, 0]]], np.ones((3, 3)))
