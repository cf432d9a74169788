"""Confidences (docs/method.md §7) and CND normals (§8) on closed forms: a clean cloud scores 1, a point lifted d off
a sampled plane is d away, angles of 0, 45, 90, 135 and 180 degrees, c = 1/e at d = sigma."""
import numpy as np
import pytest
from scipy import stats

from stages.ops.confidence import (
    CHI3_MEDIAN,
    bbox_diagonal,
    confidence_from_distance,
    corrected_normals,
    index_correspondence,
    normal_discrepancy,
    surface_distance,
)


def _plane_grid(n: int = 21, spacing: float = 0.1) -> np.ndarray:
    """(n * n, 3) float32 nodes of a square grid on the plane z = 0."""
    u = np.arange(n) * spacing
    x, y = np.meshgrid(u, u, indexing="ij")
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(n * n)]).astype(np.float32)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_a_clean_cloud_is_its_own_twin_with_confidence_one():
    rng = np.random.default_rng(0)
    clean = rng.random((500, 3)).astype(np.float32)
    normals = _unit(rng.normal(size=(500, 3))).astype(np.float32)
    surface = surface_distance(clean, clean)
    assert surface.d_s.dtype == np.float32 and surface.nearest.dtype == np.int32
    np.testing.assert_array_equal(surface.nearest, np.arange(500))
    np.testing.assert_array_equal(surface.d_s, 0.0)
    np.testing.assert_array_equal(confidence_from_distance(surface.d_s, 0.05, bbox_diagonal(clean)), 1.0)
    d_n = normal_discrepancy(normals, normals, surface.nearest)
    assert d_n.dtype == np.float32
    np.testing.assert_array_equal(d_n, 0.0)
    np.testing.assert_array_equal(confidence_from_distance(d_n, 0.06), 1.0)
    np.testing.assert_array_equal(corrected_normals(normals, surface.nearest), normals)


def test_a_point_lifted_off_a_sampled_plane_is_its_lift_away():
    clean = _plane_grid()
    scale = bbox_diagonal(clean)
    np.testing.assert_allclose(scale, np.sqrt(2) * 2.0, rtol=1e-6)
    # Above a grid node the node is the nearest sample at any height: every other one is sqrt(d^2 + h^2) away.
    nodes = np.array([0, 17, 220, 440])
    lifts = np.array([0.003, 0.04, 0.25, 1.3], dtype=np.float32)
    noisy = clean[nodes] + np.outer(lifts, [0, 0, 1]).astype(np.float32)
    got = surface_distance(noisy, clean)
    np.testing.assert_array_equal(got.nearest, nodes)
    np.testing.assert_allclose(got.d_s, lifts, rtol=1e-6)
    np.testing.assert_allclose(confidence_from_distance(got.d_s, 0.05, scale), np.exp(-lifts / (scale * 0.05)),
                               rtol=1e-5)


def test_corrected_normals_take_the_nearest_clean_normal():
    clean = _plane_grid(5)
    clean_normals = _unit(np.random.default_rng(1).normal(size=(25, 3))).astype(np.float32)
    noisy = clean[[3, 3, 24, 0]] + np.float32(0.01)
    nearest = surface_distance(noisy, clean).nearest
    np.testing.assert_array_equal(nearest, [3, 3, 24, 0])
    got = corrected_normals(clean_normals, nearest)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, clean_normals[[3, 3, 24, 0]])


@pytest.mark.parametrize(
    ("degrees", "d_n"),
    [(0, 0.0), (30, 1 / 3), (45, 0.5), (90, 1.0), (135, 0.5), (180, 0.0), (1e-4, 1e-4 / 90)],
)
def test_normal_discrepancy_is_the_unoriented_angle_over_ninety_degrees(degrees, d_n):
    theta = np.deg2rad(degrees)
    clean = np.array([[0.0, 0.0, 2.0]])  # lengths do not matter, only directions
    noisy = np.array([[np.sin(theta), 0.0, np.cos(theta)]]) * 0.5
    got = normal_discrepancy(noisy, clean, np.array([0]))
    np.testing.assert_allclose(got, [d_n], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(confidence_from_distance(got, 0.06), np.exp(-np.array([d_n]) / 0.06), rtol=1e-5)


def test_confidence_is_one_at_zero_and_one_over_e_at_sigma():
    np.testing.assert_allclose(confidence_from_distance(np.array([0.0, 0.06, 0.12]), 0.06), [1, np.e**-1, np.e**-2],
                               rtol=1e-6)
    np.testing.assert_allclose(confidence_from_distance(np.array([0.05 * 3.0]), 0.05, scale=3.0), [np.e**-1],
                               rtol=1e-6)
    # d_n = sigma_n: the angle sigma_n * 90 degrees gives c_n = 1/e.
    theta = 0.06 * np.pi / 2
    d_n = normal_discrepancy(np.array([[np.sin(theta), 0.0, np.cos(theta)]]), np.array([[0.0, 0.0, 1.0]]),
                             np.array([0]))
    np.testing.assert_allclose(confidence_from_distance(d_n, 0.06), [np.e**-1], rtol=1e-5)


def test_index_correspondence_tells_noise_from_resampling():
    rng = np.random.default_rng(2)
    clean = _unit(rng.normal(size=(4000, 3)))
    sigma = 0.01 * bbox_diagonal(clean)
    noisy = clean + rng.normal(0, sigma, size=clean.shape)
    same = index_correspondence(noisy, clean, sigma)
    assert same.corresponds and same.n_noisy == same.n_clean == 4000
    np.testing.assert_allclose(same.median_offset / same.expected_median, 1.0, atol=0.05)
    shuffled = index_correspondence(noisy[rng.permutation(4000)], clean, sigma)
    assert not shuffled.corresponds and shuffled.median_offset > 20 * shuffled.expected_median
    assert index_correspondence(clean, clean, 0.0).corresponds
    short = index_correspondence(noisy[:-1], clean, sigma)
    assert not short.corresponds and np.isnan(short.median_offset) and short.n_noisy == 3999


def test_chi3_median_constant():
    np.testing.assert_allclose(CHI3_MEDIAN, stats.chi(3).median(), rtol=1e-12)


POINTS = np.random.default_rng(3).random((4, 3))
NORMALS = _unit(np.random.default_rng(4).normal(size=(4, 3)))


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: bbox_diagonal(np.zeros((3, 2))), r"points must be float32 or float64 \(N, 3\); got float64 \(3, 2\)"),
        (lambda: bbox_diagonal(np.zeros((0, 3))), r"points must hold at least one point; got \(0, 3\)"),
        (lambda: surface_distance(POINTS.astype(int), POINTS),
         r"noisy_points must be float32 or float64 \(N, 3\); got int64 \(4, 3\)"),
        (lambda: surface_distance(POINTS, np.full((4, 3), np.nan)),
         r"clean_points must be finite; got 12 non-finite values"),
        (lambda: surface_distance(POINTS, np.zeros((0, 3))),
         r"clean_points must hold at least one point; got \(0, 3\)"),
        (lambda: normal_discrepancy(NORMALS * [[0], [1], [1], [1]], NORMALS, np.arange(4)),
         r"noisy_normals must have non-zero rows; got 1 zero rows"),
        (lambda: normal_discrepancy(NORMALS, NORMALS[:, :2], np.arange(4)),
         r"clean_normals must be float32 or float64 \(N, 3\); got float64 \(4, 2\)"),
        (lambda: normal_discrepancy(NORMALS, NORMALS, np.arange(3)),
         r"nearest must be integer ids \(N,\) with N = 4; got int64 \(3,\)"),
        (lambda: normal_discrepancy(NORMALS, NORMALS, np.zeros(4)),
         r"nearest must be integer ids \(N,\) with N = 4; got float64 \(4,\)"),
        (lambda: normal_discrepancy(NORMALS, NORMALS, np.array([0, 1, 2, 4])),
         r"nearest must be ids in \[0, M\); got values in \[0, 4\] \(M = 4\)"),
        (lambda: corrected_normals(NORMALS, np.array([[0]])),
         r"nearest must be integer ids \(N,\); got int64 \(1, 1\)"),
        (lambda: corrected_normals(NORMALS, np.array([-1])),
         r"nearest must be ids in \[0, M\); got values in \[-1, -1\] \(M = 4\)"),
        (lambda: confidence_from_distance(np.zeros((2, 1)), 0.1), r"d must be float \(N,\); got float64 \(2, 1\)"),
        (lambda: confidence_from_distance(np.array([0.1, -0.2, np.nan]), 0.1),
         r"d must be finite and >= 0; got 2 bad values"),
        (lambda: confidence_from_distance(np.zeros(2), "0.1"), r"sigma must be a float; got '0\.1'"),
        (lambda: confidence_from_distance(np.zeros(2), 0.1, scale=-1.0), r"scale must be > 0; got -1\.0"),
        (lambda: confidence_from_distance(np.zeros(2), True), r"sigma must be .*; got True"),
        (lambda: confidence_from_distance(np.zeros(2), 0.1, scale=float("inf")), r"scale must be .*; got inf"),
        (lambda: index_correspondence(POINTS, POINTS, -0.1), r"noise_std must be >= 0; got -0\.1"),
        (lambda: index_correspondence(POINTS, POINTS, np.nan), r"noise_std must be finite; got nan"),
    ],
)
def test_bad_confidence_arguments_are_refused(call, match):
    with pytest.raises(ValueError, match=match):
        call()
