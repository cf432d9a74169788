"""The normal-based denoiser against closed forms: a noisy plane with exact normals, a 90-degree edge, the identity
at zero shrink, flip and rotation invariance, the spread of a known edge."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from stages.ops.denoise import (
    denoise_points,
    feature_spread,
    filter_normals,
    plane_distance,
    sharp_features,
    update_positions,
)

SIGMA = 0.01  # positional noise, 1% of the patches' half width


def _knn(points: np.ndarray, k: int) -> np.ndarray:
    return cKDTree(points).query(points, k=k)[1].astype(np.int32)


def _angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    return np.degrees(np.arctan2(cross, np.abs(np.sum(a * b, axis=1))))


def _jitter(normals: np.ndarray, degrees: float, rng: np.random.Generator) -> np.ndarray:
    """normals tilted by about ``degrees`` (a random tangent offset of that size in radians)."""
    offset = rng.normal(0, np.radians(degrees), normals.shape)
    offset -= np.sum(offset * normals, axis=1, keepdims=True) * normals
    tilted = normals + offset
    return tilted / np.linalg.norm(tilted, axis=1, keepdims=True)


def _noisy_plane(n: int = 3000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-1, 1, (n, 2)), rng.normal(0, SIGMA, n)]


def _roof(n: int = 4000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(clean points, their normals, noisy points) of two unit squares meeting at 90 degrees along the y axis: plane
    A z = 0 (x >= 0) and plane B x = 0 (z >= 0)."""
    rng = np.random.default_rng(seed)
    m = n // 2
    a = np.c_[rng.uniform(0, 1, m), rng.uniform(-1, 1, m), np.zeros(m)]
    b = np.c_[np.zeros(m), rng.uniform(-1, 1, m), rng.uniform(0, 1, m)]
    normals = np.r_[np.tile([0.0, 0, 1], (m, 1)), np.tile([1.0, 0, 0], (m, 1))]
    clean = np.r_[a, b]
    return clean, normals, clean + rng.normal(0, SIGMA, clean.shape)


def _roof_distance(points: np.ndarray) -> np.ndarray:
    """Distance to the union of the two half planes (y unbounded)."""
    x, z = points[:, 0], points[:, 2]
    to_a = np.where(x >= 0, np.abs(z), np.hypot(x, z))
    to_b = np.where(z >= 0, np.abs(x), np.hypot(x, z))
    return np.minimum(to_a, to_b)


def test_plane_with_exact_normals_moves_every_point_toward_it():
    points = _noisy_plane()
    normals = np.tile([0.0, 0, 1], (len(points), 1))
    result = denoise_points(points, normals, k=16, position_iterations=10)
    before, after = np.abs(points[:, 2]), np.abs(result.points[:, 2])
    # measured: mean 7.9e-3 -> 8.6e-4 (9.2x), max 3.9e-2 -> 2.8e-3 (14x)
    assert after.mean() < before.mean() / 5
    assert after.max() < before.max() / 5
    assert after.max() < SIGMA / 2  # every point ends within half the noise's sigma of the plane
    # the move is along the normals only: nothing slides within the plane
    np.testing.assert_allclose(result.points[:, :2], points[:, :2], atol=1e-12)
    np.testing.assert_allclose(np.abs(result.normals[:, 2]), 1.0, atol=1e-12)


def test_rotated_plane_gives_rotated_result():
    points = _noisy_plane(1500, seed=1)
    q, _ = np.linalg.qr(np.random.default_rng(2).normal(size=(3, 3)))
    normals = np.tile([0.0, 0, 1], (len(points), 1))
    plain = denoise_points(points, normals, k=12, rounds=1)
    turned = denoise_points(points @ q.T, normals @ q.T, k=12, rounds=1)
    np.testing.assert_allclose(turned.points, plain.points @ q.T, atol=1e-9)


def test_filter_removes_normal_noise_on_a_plane_and_keeps_each_normals_side():
    rng = np.random.default_rng(3)
    points = _noisy_plane(2000, seed=3)
    exact = np.tile([0.0, 0, 1], (len(points), 1))
    noisy = _jitter(exact, 10.0, rng) * rng.choice([-1.0, 1.0], (len(points), 1))  # unoriented
    filtered = filter_normals(noisy, _knn(points, 16))
    assert np.sqrt(np.mean(_angles_deg(noisy, exact) ** 2)) > 9
    assert np.sqrt(np.mean(_angles_deg(filtered, exact) ** 2)) < 2
    assert (np.sum(filtered * noisy, axis=1) > 0).all()


def test_flips_commute():
    rng = np.random.default_rng(4)
    points = rng.normal(size=(500, 3))
    normals = rng.normal(size=(500, 3))
    idx = _knn(points, 10)
    unit = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    np.testing.assert_allclose(filter_normals(normals, idx, iterations=0), unit, atol=1e-15)
    flips = rng.choice([-1.0, 1.0], (500, 1))
    np.testing.assert_allclose(filter_normals(normals * flips, idx), filter_normals(normals, idx) * flips,
                               atol=1e-10)
    moved = update_positions(points, unit * flips, idx)
    np.testing.assert_allclose(moved, update_positions(points, unit, idx), atol=1e-12)


def test_sharp_edge_is_kept():
    clean, exact, noisy = _roof()
    rng = np.random.default_rng(5)
    normals = _jitter(exact, 10.0, rng)
    result = denoise_points(noisy, normals, k=16, position_iterations=10)
    near = (clean[:, 0] < 0.05) & (clean[:, 2] < 0.05)  # within 5 noise sigmas of the edge
    # the edge's points keep their own plane's normal rather than one averaged across the edge (45 degrees), and
    # lose most of their 10-degree noise (measured: median 2.9, 95th percentile 7.8 degrees; input 12.3 and 21.2)
    errors = _angles_deg(result.normals[near], exact[near])
    assert np.median(errors) < 4 and np.percentile(errors, 95) < 10
    # and come closer to the two planes, so the corner is not rounded off (rounding moves them away from both)
    assert _roof_distance(result.points[near]).mean() < _roof_distance(noisy[near]).mean() / 2
    assert _roof_distance(result.points).mean() < _roof_distance(noisy).mean() / 3
    # the edge is found from the filtered normals: most clean edge points are detected, few flat ones
    truth = sharp_features(exact, _knn(clean, 16))
    found = sharp_features(result.normals, _knn(result.points, 16))
    assert truth.sum() > 100
    assert (found & truth).sum() / truth.sum() > 0.8
    assert (found & truth).sum() / found.sum() > 0.8


def test_feature_spread_of_known_neighbourhoods():
    normals = np.r_[np.tile([0.0, 0, 1], (4, 1)), np.tile([1.0, 0, 0], (4, 1))]
    half = np.tile(np.arange(8, dtype=np.int32), (8, 1))  # every point's neighbourhood: all eight
    np.testing.assert_allclose(feature_spread(normals, half), 0.5)
    quarter = np.tile(np.array([0, 1, 2, 3, 4, 5, 0, 1], np.int32), (8, 1))  # 2 of 8 on the other side
    np.testing.assert_allclose(feature_spread(normals, quarter), 0.25)
    np.testing.assert_allclose(feature_spread(normals, np.tile(np.arange(4, dtype=np.int32), (8, 1))), 0.0,
                               atol=1e-15)


@pytest.mark.parametrize("call, match", [
    (lambda p, n, i: filter_normals(n, i[:, :0].astype(np.float32)), r"idx must be an integer array \(50, k\)"),
    (lambda p, n, i: filter_normals(n, i + 50), r"idx must hold point ids in \[0, 50\); got values in \[50,"),
    (lambda p, n, i: filter_normals(n, i, shrink=-1.0),
     r"shrink and iterations must be >= 0 and sigma > 0; got shrink=-1.0"),
    (lambda p, n, i: filter_normals(n * 0, i), r"normals must be nonzero; row 0 is zero"),
    (lambda p, n, i: denoise_points(p, n[:10]), r"normals must have one row per point \(50, 3\); got \(10, 3\)"),
    (lambda p, n, i: denoise_points(p, n, k=51), r"k must be an int in \[2, N = 50\]; got 51"),
    (lambda p, n, i: denoise_points(p, n, step=0.0), r"step must be in \(0, 1\] and sigma > 0; got step=0.0"),
])
def test_refusals(call, match):
    rng = np.random.default_rng(6)
    points, normals = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    with pytest.raises(ValueError, match=match):
        call(points, normals, _knn(points, 5))


def test_plane_distance_is_the_distance_to_the_nearest_points_tangent_plane():
    rng = np.random.default_rng(7)
    clean = np.c_[rng.uniform(-1, 1, (400, 2)), np.zeros(400)]  # the plane z = 0, sampled at spacing ~0.1
    normals = np.tile([0.0, 0, 1], (400, 1))
    points = np.c_[rng.uniform(-0.9, 0.9, (50, 2)), rng.normal(0, 0.01, 50)]
    distance, nearest = plane_distance(points, clean, normals)
    np.testing.assert_allclose(distance, np.abs(points[:, 2]), atol=1e-12)  # not the spacing-sized point distance
    np.testing.assert_array_equal(nearest, cKDTree(clean).query(points)[1])
