"""Variants against their laws: uniform noise of width s*Lmax, the gradient's log-slope, 30 striped slabs, pidx."""
import numpy as np
import pytest
import trimesh
from scipy import stats

from stages.synth.mesh_sampling import sample_mesh
from stages.synth.variants import NOISE_LEVELS, add_white_noise, gradient_face_weights, pidx, striped_face_weights
from tests.stages.synth.test_mesh_sampling import plane_grid

# The notes' striped law written out: d_i = 10 ** (-1 + 2 (i - 1) / 29), i = 1..30, laid out d1, d30, d3, d28, ...,
# d29, d2 (odd i ascending at odd slabs, even i descending at even slabs).
_D = 10.0 ** (-1.0 + 2.0 * np.arange(30) / 29.0)
STRIPED_SLABS = np.array([_D[s] if s % 2 == 0 else _D[30 - s] for s in range(30)])


def strip():
    """A 1 x 0.02 strip in z = 0 in 600 x 1 cells: its L1 coordinate f ~ x, and area is uniform in f."""
    mesh = plane_grid(600, 1, (1.0, 0.02))
    centroids = mesh.triangles_center
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    f = (centroids - lo).sum(axis=1) / (hi - lo).sum()
    return mesh, centroids, lo, hi, f


def _density_by_bin(mesh, face_ids, bins, n_bins):
    """Points per unit area in each bin of faces (bins[f] = bin of face f), and the counts."""
    counts = np.bincount(bins[face_ids], minlength=n_bins)
    return counts / np.bincount(bins, mesh.area_faces, n_bins), counts


@pytest.mark.parametrize("s", NOISE_LEVELS)
def test_noise_offsets_are_uniform_of_width_s_lmax(s):
    rng = np.random.default_rng(11)
    points = rng.random((20000, 3)) * np.array([2.0, 1.0, 0.5])
    lmax = np.ptp(points, axis=0).max()
    offsets = add_white_noise(points, s, np.random.default_rng(12)) - points
    width = s * lmax
    assert np.all(np.abs(offsets) <= width / 2 + 1e-12)
    for axis in range(3):
        # Exact law: uniform on [-width/2, width/2] in every axis.
        ks = stats.kstest(offsets[:, axis], stats.uniform(loc=-width / 2, scale=width).cdf)
        assert ks.pvalue > 1e-3, (axis, ks)
    # Independent axes: the sample correlation between axes is ~ 1/sqrt(N) = 0.007.
    assert np.abs(np.corrcoef(offsets.T)[np.triu_indices(3, 1)]).max() < 0.03


@pytest.mark.parametrize("s", NOISE_LEVELS)
@pytest.mark.parametrize("surface", ["box", "sphere"])
def test_noise_along_the_normal_has_std_s_lmax_over_sqrt12(s, surface):
    # Per-axis iid offsets of variance w^2/12 project on any unit n with variance |n|^2 w^2/12 = w^2/12, whether n is
    # an axis (box) or not (sphere).
    mesh = trimesh.creation.box(extents=(2.0, 1.0, 0.5)) if surface == "box" else trimesh.creation.icosphere(3)
    points, normals, _ = sample_mesh(mesh.vertices, mesh.faces, 20000, np.random.default_rng(13))
    noisy = add_white_noise(points, s, np.random.default_rng(14))
    along = ((noisy - points) * normals).sum(axis=1)
    predicted = s * np.ptp(points, axis=0).max() / np.sqrt(12.0)
    # The std of a sample std of 20000 uniform-like values is ~0.3 %; 2 % leaves wide margin.
    assert along.std() == pytest.approx(predicted, rel=0.02)
    assert abs(along.mean()) < 0.05 * predicted


def test_zero_noise_returns_the_points():
    points = np.random.default_rng(0).random((10, 3))
    np.testing.assert_array_equal(add_white_noise(points, 0.0, np.random.default_rng(1)), points)


def test_gradient_weights_closed_form():
    lo, hi = np.zeros(3), np.array([1.0, 2.0, 1.0])
    # L1 coordinates 0, 1/4, 1/2, 1: weight exp(f log2(0.01)) (log2(1) = 0).
    centroids = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.5, 1.0, 0.5], [1.0, 2.0, 1.0]])
    f = np.array([0.0, 0.25, 0.5, 1.0])
    np.testing.assert_allclose(gradient_face_weights(centroids, lo, hi), np.exp(f * np.log2(0.01)), rtol=1e-14)
    custom = gradient_face_weights(centroids, lo, hi, density_at_min=4.0, density_at_max=0.5)
    np.testing.assert_allclose(custom, np.exp((1 - f) * 2.0 + f * -1.0), rtol=1e-14)


def test_gradient_density_slope_along_l1_coordinate():
    mesh, centroids, lo, hi, f = strip()
    weights = gradient_face_weights(centroids, lo, hi)
    _, _, face_ids = sample_mesh(mesh.vertices, mesh.faces, 100000, np.random.default_rng(21), face_weights=weights)
    bins = np.minimum((f * 25).astype(int), 24)
    density, counts = _density_by_bin(mesh, face_ids, bins, 25)
    f_bin = np.bincount(bins, f * mesh.area_faces, 25) / np.bincount(bins, mesh.area_faces, 25)
    # Weighted fit of log density = a + b f (Poisson: var(log count) ~ 1 / count).
    sqrt_w = np.sqrt(counts)
    design = np.stack([np.ones(25), f_bin], axis=1) * sqrt_w[:, None]
    _, slope = np.linalg.lstsq(design, np.log(density) * sqrt_w, rcond=None)[0]
    # The notes' law exp((1-f) log2(1) + f log2(0.01)) has log-density slope log2(0.01) = -6.644 (not ln(0.01) =
    # -4.605: the protocol mixes exp with log2). Measured: -6.616 with this seed, -6.620 to -6.664 with seeds 0-2.
    assert slope == pytest.approx(np.log2(0.01), abs=0.15)
    assert abs(slope - np.log(0.01)) > 1.5


def test_striped_weights_closed_form():
    lo, hi = np.zeros(3), np.array([3.0, 0.0, 0.0])
    # Centroids at slab centres, plus the slab edges f = 0 (first slab) and f = 1 (clamped into slab 30).
    f = np.concatenate([(np.arange(30) + 0.5) / 30, [0.0, 1.0]])
    centroids = np.stack([3.0 * f, np.zeros_like(f), np.zeros_like(f)], axis=1)
    weights = striped_face_weights(centroids, lo, hi)
    np.testing.assert_allclose(weights[:30], STRIPED_SLABS, rtol=1e-12)
    np.testing.assert_allclose(weights[30:], [STRIPED_SLABS[0], STRIPED_SLABS[-1]], rtol=1e-12)
    # An odd layer count pads the even list with a leading 0 that is cut off: d1, d4, d3, d2, d5.
    d = 2.0 ** np.linspace(np.log2(0.1), np.log2(10.0), 5)
    five = striped_face_weights(centroids[:30], lo, hi, layers=5)
    np.testing.assert_allclose(five[::6], [d[0], d[3], d[2], d[1], d[4]], rtol=1e-12)


def test_striped_density_shows_30_alternating_slabs():
    mesh, centroids, lo, hi, f = strip()
    weights = striped_face_weights(centroids, lo, hi)
    _, _, face_ids = sample_mesh(mesh.vertices, mesh.faces, 100000, np.random.default_rng(22), face_weights=weights)
    slab = np.minimum((f * 30).astype(int), 29)
    density, counts = _density_by_bin(mesh, face_ids, slab, 30)
    expected = STRIPED_SLABS * np.bincount(slab, mesh.area_faces, 30)
    # Measured: chi-square p = 0.36, densest / thinnest slab 96.5 (specified 100).
    assert stats.chisquare(counts, counts.sum() * expected / expected.sum()).pvalue > 1e-3
    # The pattern, read off the measured densities: odd slabs ascending, even slabs descending, and every neighbour
    # pair ordered as specified (thin-dense up to the middle, dense-thin after it).
    assert np.all(np.diff(density[0::2]) > 0) and np.all(np.diff(density[1::2]) < 0)
    np.testing.assert_array_equal(np.sign(np.diff(density)), np.sign(np.diff(STRIPED_SLABS)))
    assert density.max() / density.min() == pytest.approx(100.0, rel=0.25)


def test_pidx_is_distinct_zero_based_in_draw_order():
    subset = pidx(100000, rng=np.random.default_rng(5))
    assert subset.shape == (5000,) and subset.dtype == np.int64
    assert len(np.unique(subset)) == 5000 and subset.min() >= 0 and subset.max() < 100000
    assert np.any(np.diff(subset) < 0)
    assert pidx(100000, rng=np.random.default_rng(5)).tobytes() == subset.tobytes()
    assert pidx(100000, rng=np.random.default_rng(6)).tobytes() != subset.tobytes()
    np.testing.assert_array_equal(np.sort(pidx(7, 7, rng=np.random.default_rng(0))), np.arange(7))


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda: add_white_noise(np.zeros((3, 2)), 0.1, np.random.default_rng()), ValueError,
         r"points must be a non-empty numeric array \(N, 3\); got float64 \(3, 2\)"),
        (lambda: add_white_noise(np.array([[0.0, np.inf, 0]]), 0.1, np.random.default_rng()), ValueError,
         r"points must be finite; row 0 is \[0.0, inf, 0.0\]"),
        (lambda: add_white_noise(np.zeros((3, 3)), -0.1, np.random.default_rng()), ValueError,
         r"s must be >= 0; got -0\.1"),
        (lambda: add_white_noise(np.zeros((3, 3)), 0.1, 5), TypeError,
         r"rng must be a numpy.random.Generator; got int"),
        (lambda: gradient_face_weights(np.zeros((2, 3)), np.zeros(3), np.zeros(3)), ValueError,
         r"bbmax must be >= bbmin with a positive L1 extent"),
        (lambda: gradient_face_weights(np.full((2, 3), 2.0), np.zeros(3), np.ones(3)), ValueError,
         r"face_centroids must lie inside \[bbmin, bbmax\]; L1 coordinates span \[2.0, 2.0\]"),
        (lambda: gradient_face_weights(np.zeros((2, 3)), np.zeros(2), np.ones(3)), ValueError,
         r"bbmin must be a finite numeric array \(3,\)"),
        (lambda: gradient_face_weights(np.zeros((2, 3)), np.zeros(3), np.ones(3), density_at_max=0.0), ValueError,
         r"density_at_max must be > 0; got 0\.0"),
        (lambda: striped_face_weights(np.zeros((2, 3)), np.zeros(3), np.ones(3), layers=0), ValueError,
         r"layers must be >= 1; got 0"),
        (lambda: pidx(0, rng=np.random.default_rng()), ValueError, r"n_points must be >= 1; got 0"),
        (lambda: pidx(2000, rng=np.random.default_rng()), ValueError,
         r"count must be <= 2000; got 5000 \(n_points = 2000\)"),
    ],
)
def test_invalid_arguments_are_named(call, error, match):
    with pytest.raises(error, match=match):
        call()
