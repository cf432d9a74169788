"""Analytic rounded boxes: exact normals (radial on the sphere), the surface identity, area-uniform sampling."""
import numpy as np
import pytest
from scipy import stats

from stages.synth.analytic import (
    ANALYTIC_SHAPES,
    cylinder_analytic,
    sample_rounded_box,
    sheet_analytic,
    sphere_analytic,
)


def _closest_on_box(points, L):
    return np.clip(points, -np.asarray(L) / 2, np.asarray(L) / 2)


def test_sphere_normals_are_exactly_radial():
    points, normals = sphere_analytic(5000, np.random.default_rng(0))
    assert points.shape == normals.shape == (5000, 3) and points.dtype == normals.dtype == np.float64
    # r = 1, L = 0: the point is the unit normal itself, bit for bit.
    np.testing.assert_array_equal(points, normals)
    np.testing.assert_allclose(np.linalg.norm(points, axis=1), 1.0, atol=1e-15)
    # Uniform on the sphere (Archimedes): each coordinate is uniform on [-1, 1].
    for axis in range(3):
        assert stats.kstest(points[:, axis], stats.uniform(loc=-1, scale=2).cdf).pvalue > 1e-3


@pytest.mark.parametrize(
    ("r", "L"),
    [(1.0, (2.0, 0.0, 0.0)), (0.01, (1.98, 0.5, 0.0)), (0.1, (0.8, 0.8, 0.8)), (0.3, (0.0, 1.0, 2.0))],
)
def test_rounded_box_points_are_at_distance_r_along_their_normal(r, L):
    points, normals = sample_rounded_box(r, np.array(L), 5000, np.random.default_rng(1))
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-15)
    # Minkowski sum of box and ball: p = clip(p, box) + r n exactly, for every piece.
    np.testing.assert_allclose(points, _closest_on_box(points, L) + r * normals, atol=1e-14)
    half = np.asarray(L) / 2 + r
    np.testing.assert_allclose(np.abs(points).max(axis=0), half, rtol=0.02)
    assert np.all(np.abs(points) <= half + 1e-14)


def test_pieces_are_drawn_by_area():
    # cylinder_analytic: the straight part |x| <= 1 (area 2 pi r L = 4 pi) and the two caps (4 pi r^2 = 4 pi) split
    # the points 50/50.
    points, _ = cylinder_analytic(20000, np.random.default_rng(2))
    on_tube = np.count_nonzero(np.abs(points[:, 0]) <= 1.0)
    assert stats.binomtest(on_tube, 20000, 0.5).pvalue > 1e-3
    # sheet_analytic: flat faces 2 * 1.98 * 0.5, edges 2 pi r (1.98 + 0.5), corners 4 pi r^2.
    r, (lx, ly, _) = 0.01, (1.98, 0.5, 0.0)
    flat, edge, corner = 2 * lx * ly, 2 * np.pi * r * (lx + ly), 4 * np.pi * r * r
    points, normals = sheet_analytic(20000, np.random.default_rng(3))
    on_flat = np.count_nonzero(np.abs(normals[:, 2]) == 1.0)
    assert stats.binomtest(on_flat, 20000, flat / (flat + edge + corner)).pvalue > 1e-3


def test_registry_has_the_three_pcpnet_shapes():
    assert set(ANALYTIC_SHAPES) == {"sphere_analytic", "cylinder_analytic", "sheet_analytic"}
    assert ANALYTIC_SHAPES["cylinder_analytic"].L == (2.0, 0.0, 0.0)
    assert ANALYTIC_SHAPES["sheet_analytic"].r == 0.01
    for spec in ANALYTIC_SHAPES.values():
        assert spec.description and spec.category in {"smooth", "thin"}


def test_same_generator_state_same_points_other_state_differs():
    first = sheet_analytic(1000, np.random.default_rng(9))
    again = sheet_analytic(1000, np.random.default_rng(9))
    other = sheet_analytic(1000, np.random.default_rng(10))
    assert first[0].tobytes() == again[0].tobytes() and first[1].tobytes() == again[1].tobytes()
    assert first[0].tobytes() != other[0].tobytes()


@pytest.mark.parametrize(
    ("args", "error", "match"),
    [
        ((0.0, np.zeros(3), 10), ValueError, r"r must be > 0; got 0\.0"),
        ((1.0, np.zeros(2), 10), ValueError, r"L must be a finite numeric array \(3,\) of side lengths >= 0"),
        ((1.0, np.array([1.0, -1.0, 0.0]), 10), ValueError, r"side lengths >= 0; got \[1.0, -1.0, 0.0\]"),
        ((1.0, np.zeros(3), 0), ValueError, r"n must be >= 1; got 0"),
    ],
)
def test_invalid_arguments_are_named(args, error, match):
    with pytest.raises(error, match=match):
        sample_rounded_box(*args, np.random.default_rng(0))
    with pytest.raises(TypeError, match=r"rng must be a numpy.random.Generator; got NoneType"):
        sample_rounded_box(1.0, np.zeros(3), 10, None)
