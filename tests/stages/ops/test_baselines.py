"""PCA and n-jet normals against closed forms and an independent per-point loop."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from stages.ops import baselines
from stages.ops.baselines import jet_coefficient_count, jet_normals, pca_normals


def _knn(points: np.ndarray, k: int) -> np.ndarray:
    """(N, 3) -> (N, k) int32, each row sorted by distance with the point itself first."""
    return cKDTree(points).query(points, k=k)[1].astype(np.int32)


def _angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sign-free angle between row vectors, in degrees.

    atan2(|a x b|, |a . b|) in float64: arccos of a dot product near 1 would turn float32 rounding of the unit
    vectors (~1e-7) into ~0.01 degrees of apparent error.
    """
    a, b = a.astype(np.float64), b.astype(np.float64)
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    return np.degrees(np.arctan2(cross, np.abs(np.sum(a * b, axis=1))))


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _wavy_surface(rng: np.random.Generator, n: int) -> np.ndarray:
    """Points near z = 0.3 sin(2x) cos(3y): a clear smallest eigenvalue in every neighbourhood."""
    xy = rng.uniform(-1.0, 1.0, size=(n, 2))
    z = 0.3 * np.sin(2 * xy[:, 0]) * np.cos(3 * xy[:, 1]) + rng.normal(scale=0.005, size=n)
    return np.column_stack([xy, z])


def _symmetric_grid() -> np.ndarray:
    """(121, 2) grid on [-1, 1]^2, exactly symmetric under (x, y) -> (-x, -y)."""
    ticks = np.arange(-5, 6) / 5.0
    return np.stack(np.meshgrid(ticks, ticks), axis=-1).reshape(-1, 2)


def _pca_loop_svd(points: np.ndarray, idx: np.ndarray, k: int) -> np.ndarray:
    """Slow oracle: per query, the last right-singular vector of the centred neighbourhood."""
    out = np.empty((idx.shape[0], 3))
    for q in range(idx.shape[0]):
        nbrs = points[idx[q, :k]].astype(np.float64)
        out[q] = np.linalg.svd(nbrs - nbrs.mean(axis=0))[2][-1]
    return out


def test_pca_plane_gives_ez():
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1, 1, size=(300, 2)), np.zeros(300)])
    for k in (3, 10, 40):
        normals = pca_normals(points, _knn(points, 40), k)
        assert normals.dtype == np.float32 and normals.shape == (300, 3)
        # The sign rule (largest component positive) makes it exactly +e_z, not just +-e_z.
        np.testing.assert_allclose(normals, np.tile([0.0, 0.0, 1.0], (300, 1)), atol=1e-6)


def test_pca_rotated_plane_and_sign_rule():
    rng = np.random.default_rng(1)
    rot = _rotation(rng)
    points = np.column_stack([rng.uniform(-1, 1, size=(200, 2)), np.zeros(200)]) @ rot.T + [3.0, -2.0, 7.0]
    normals = pca_normals(points.astype(np.float32), _knn(points, 12), 12)
    assert _angles_deg(normals, np.tile(rot[:, 2], (200, 1))).max() < 1e-3
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    largest = normals[np.arange(200), np.abs(normals).argmax(axis=1)]
    assert (largest > 0).all()


def test_pca_sphere_is_radial():
    # Fibonacci sphere: dense and even, so PCA's bias from lopsided neighbourhoods is small; the true normals are
    # the positions.
    n = 20000
    i = np.arange(n) + 0.5
    polar, azimuth = np.arccos(1 - 2 * i / n), np.pi * (1 + 5**0.5) * i
    points = np.column_stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)])
    errors = _angles_deg(pca_normals(points, _knn(points, 20), 20), points)
    assert errors.max() < 0.6 and errors.mean() < 0.2


@pytest.mark.parametrize("k", [3, 8, 30])
@pytest.mark.parametrize("block_rows", [None, 1, 7])
def test_pca_matches_per_point_svd(k, block_rows):
    rng = np.random.default_rng(2)
    points = _wavy_surface(rng, 400).astype(np.float32)
    idx = _knn(points, 30)[rng.choice(400, size=50, replace=False)]  # Q = 50: block 7 does not divide it
    ours = pca_normals(points, idx, k, block_rows=block_rows)
    assert _angles_deg(ours, _pca_loop_svd(points, idx, k)).max() < 1e-4


def test_pca_reads_only_the_first_k_columns():
    rng = np.random.default_rng(3)
    points = _wavy_surface(rng, 500)
    idx = _knn(points, 60)
    for k in (10, 25):
        np.testing.assert_array_equal(pca_normals(points, idx, k), pca_normals(points, idx[:, :k].copy(), k))
        np.testing.assert_array_equal(jet_normals(points, idx, k), jet_normals(points, idx[:, :k].copy(), k))


def test_pca_armadillo_matches_per_point_eigen(pcpnet_dir):
    points = np.loadtxt(pcpnet_dir / "armadillo100k.xyz").astype(np.float32)
    queries = np.loadtxt(pcpnet_dir / "armadillo100k.pidx", dtype=np.int64)[:300]
    idx = cKDTree(points).query(points[queries], k=112)[1].astype(np.int32)
    assert (idx[:, 0] == queries).all()  # the kNN convention: each query is its own nearest neighbour
    ours = pca_normals(points, idx, 112)
    reference = np.empty((len(queries), 3))
    for q in range(len(queries)):
        eigenvalues, eigenvectors = np.linalg.eigh(np.cov(points[idx[q]].astype(np.float64), rowvar=False))
        reference[q] = eigenvectors[:, np.argmin(eigenvalues)]
    assert _angles_deg(ours, reference).max() < 1e-3


def _spectra(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) ascending eigenvalues: random ones over 16 decades, exact planes, round disks, lines, gaps around the
    closed form's threshold, and all-equal spectra (zero included)."""
    values = np.sort(rng.uniform(0.0, 1.0, size=(n, 3)), axis=1) * 10.0 ** rng.uniform(-8, 8, size=(n, 1))
    part = n // 8
    values[:part, 0] = 0.0  # an exact plane
    values[part:2 * part, 2] = values[part:2 * part, 1]  # a round disk: the two largest equal
    values[2 * part:3 * part, :2] = 0.0  # a line
    gaps = 10.0 ** rng.uniform(-6, 0, size=part)  # (lambda1 - lambda0) / (lambda2 - lambda0) on both sides of 1e-3
    values[3 * part:4 * part] = np.column_stack([np.zeros(part), gaps, np.ones(part)])
    values[4 * part:5 * part] = values[4 * part:5 * part, :1]  # lambda I
    values[5 * part] = 0.0
    return values


def test_closed_form_smallest_eigenvector_matches_lapack():
    rng = np.random.default_rng(11)
    values = _spectra(rng, 40000)
    rot = np.linalg.qr(rng.normal(size=(len(values), 3, 3)))[0]
    matrices = rot @ (values[:, :, None] * rot.transpose(0, 2, 1))
    cov = np.stack([matrices[:, 0, 0], matrices[:, 1, 1], matrices[:, 2, 2],
                    matrices[:, 0, 1], matrices[:, 0, 2], matrices[:, 1, 2]])
    got = baselines._smallest_eigenvectors(cov)
    # eigh of the same matrices as _smallest_eigenvectors assembles them from the six entries (exactly symmetric)
    xx, yy, zz, xy, xz, yz = cov
    lapack = np.linalg.eigh(np.stack([xx, xy, xz, xy, yy, yz, xz, yz, zz], axis=1).reshape(-1, 3, 3))
    reference = lapack[1][:, :, 0]
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-12)
    spread = values[:, 2] - values[:, 0]
    gap = np.divide(values[:, 1] - values[:, 0], spread, out=np.zeros(len(values)), where=spread > 0)
    clear = gap > 2e-3  # clear of the threshold, whichever side the rounded eigenvalues fall
    assert clear.sum() > 25000 and (~clear).sum() > 10000
    error = np.radians(_angles_deg(got, reference))  # radians
    # about 5e-16 / gap^2: at most 1e-9 rad next to the threshold, LAPACK's own rounding once the gap is wide
    assert error[clear].max() < 1e-9 and error[gap > 0.1].max() < 1e-12
    # where the smallest eigenvalue is nearly repeated the eigenvector is LAPACK's own
    near = (gap > 0) & (gap < 5e-4)
    assert near.sum() > 1000
    np.testing.assert_array_equal(got[near], reference[near])
    # a line's two zero eigenvalues split by rounding alone, either way: any answer orthogonal to the line will do
    line = (values[:, 0] == values[:, 1]) & (values[:, 1] < values[:, 2])
    assert line.sum() == 5000
    assert np.abs(np.einsum("bi,bi->b", got[line], rot[line, :, 2])).max() < 1e-9


def test_pca_equals_the_eigh_implementation_to_float32_rounding():
    """The closed-form path against the batched-eigh one it replaced (``_pca_frames``, still the jet fit's), on a
    noisy surface, a cloud far from the origin, and one with every point repeated."""
    rng = np.random.default_rng(12)
    surface = _wavy_surface(rng, 3000)
    clouds = [surface, surface * 0.01 + [1e3, -2e3, 5e2], np.repeat(rng.normal(size=(1500, 3)), 2, axis=0)]
    for points in clouds:
        for k in (3, 18, 112):
            idx = _knn(points, k)
            before = baselines._canonical_sign(baselines._pca_frames(baselines._offsets(points, idx))[:, :, 0])
            np.testing.assert_allclose(pca_normals(points, idx, k), before.astype(np.float32), rtol=0, atol=1.2e-7)


def _quadric_case(rng, coef, extra=lambda x, y: 0.0):
    """Grid on z = a x^2 + b xy + c y^2 (+ extra), rigidly moved; returns points, idx, query ids and the rotation.

    In query-centred coordinates X = x - x0 this is z = a X^2 + b XY + c Y^2 + d X + e Y with
    d = 2 a x0 + b y0 and e = b x0 + 2 c y0, so the true normal at the query is normalise(-d, -e, 1). The grid is
    symmetric about the vertex, so the PCA height axis is exactly e_z and a degree-2 jet is an exact fit.
    """
    a, b, c = coef
    xy = _symmetric_grid()
    x, y = xy[:, 0], xy[:, 1]
    points = np.column_stack([x, y, a * x**2 + b * x * y + c * y**2 + extra(x, y)])
    rot, shift = _rotation(rng), rng.normal(size=3)
    world = points @ rot.T + shift
    queries = np.array([0, 17, 40, 60, 93, 120])  # corners, edge, centre and interior points
    idx = cKDTree(world).query(world[queries], k=len(world))[1].astype(np.int32)
    return world, idx, queries, rot


@pytest.mark.parametrize("degree", [2, 3, 4])
def test_jet_exact_on_quadric(degree):
    rng = np.random.default_rng(4)
    a, b, c = 0.3, 0.2, -0.25
    world, idx, queries, rot = _quadric_case(rng, (a, b, c))
    x0, y0 = _symmetric_grid()[queries].T
    expected = np.column_stack([-(2 * a * x0 + b * y0), -(b * x0 + 2 * c * y0), np.ones(len(queries))]) @ rot.T
    normals = jet_normals(world, idx, idx.shape[1], degree)
    assert np.radians(_angles_deg(normals, expected)).max() < 1e-6


def test_jet_degree4_exact_on_even_quartic_where_degree2_is_not():
    rng = np.random.default_rng(5)
    a, b, c = 0.3, 0.2, -0.25

    def quartic(x, y):
        return 0.2 * x**4 - 0.1 * x**2 * y**2 + 0.15 * y**4

    world, idx, queries, rot = _quadric_case(rng, (a, b, c), quartic)
    x0, y0 = _symmetric_grid()[queries].T
    f_x = 2 * a * x0 + b * y0 + 0.8 * x0**3 - 0.2 * x0 * y0**2
    f_y = b * x0 + 2 * c * y0 - 0.2 * x0**2 * y0 + 0.6 * y0**3
    expected = np.column_stack([-f_x, -f_y, np.ones(len(queries))]) @ rot.T
    k = idx.shape[1]
    assert np.radians(_angles_deg(jet_normals(world, idx, k, 4), expected)).max() < 1e-6
    assert _angles_deg(jet_normals(world, idx, k, 2), expected).max() > 0.1


def test_jet_degree1_is_pca():
    # A least-squares plane in the PCA frame has zero slope: cov(height, u) = cov(height, v) = 0 there.
    rng = np.random.default_rng(6)
    points = _wavy_surface(rng, 600)
    idx = _knn(points, 25)
    assert _angles_deg(jet_normals(points, idx, 25, 1), pca_normals(points, idx, 25)).max() < 1e-4


def test_jet_beats_pca_on_curved_surface():
    rng = np.random.default_rng(7)
    xy = rng.uniform(-1, 1, size=(3000, 2))
    points = np.column_stack([xy, 0.5 * xy[:, 0] ** 2 + 0.3 * xy[:, 1] ** 2])
    truth = np.column_stack([-xy[:, 0], -0.6 * xy[:, 1], np.ones(3000)])
    idx = _knn(points, 40)
    pca_error = _angles_deg(pca_normals(points, idx, 40), truth).mean()
    jet_error = _angles_deg(jet_normals(points, idx, 40, 2), truth).mean()
    assert jet_error < 0.25 * pca_error


@pytest.mark.parametrize("estimate", [pca_normals, jet_normals])
def test_rotating_the_cloud_rotates_the_normals(estimate):
    rng = np.random.default_rng(8)
    points = _wavy_surface(rng, 400)
    rot = _rotation(rng)
    idx = _knn(points, 20)
    moved = estimate(points @ rot.T + [10.0, 0.0, -5.0], idx, 20)
    assert _angles_deg(moved, estimate(points, idx, 20) @ rot.T).max() < 1e-3


def test_degenerate_neighbourhoods_give_unit_normals():
    line = np.column_stack([np.linspace(0, 1, 20), np.zeros(20), np.zeros(20)])
    repeated = np.zeros((20, 3))
    for points in (line, repeated):
        idx = np.tile(np.arange(20, dtype=np.int32), (3, 1))
        for normals in (pca_normals(points, idx, 20), jet_normals(points, idx, 20, 2)):
            np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)


def test_jet_coefficient_count():
    assert [jet_coefficient_count(d) for d in (1, 2, 3, 4)] == [3, 6, 10, 15]


_POINTS = np.random.default_rng(9).normal(size=(20, 3))
_IDX = _knn(_POINTS, 10)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: pca_normals(_POINTS[:, :2], _IDX, 5), r"points must be a float array \(N, 3\); got float64 \(20, 2\)"),
        (lambda: pca_normals(_POINTS[None], _IDX, 5),
         r"points must be a float array \(N, 3\); got float64 \(1, 20, 3\)"),
        (lambda: pca_normals(_POINTS.astype(int), _IDX, 5), r"points must be a float array \(N, 3\); got int64"),
        (lambda: pca_normals(np.where(np.arange(20)[:, None] == 4, np.nan, _POINTS), _IDX, 5),
         r"points must be finite; row 4 is"),
        (lambda: pca_normals(_POINTS, _IDX.astype(np.int64), 5), r"idx must be int32 \(Q, K\); got int64 \(20, 10\)"),
        (lambda: pca_normals(_POINTS, _IDX[0], 5), r"idx must be int32 \(Q, K\); got int32 \(10,\)"),
        (lambda: pca_normals(_POINTS, _IDX, 11), r"k must be <= 10; got 11 \(K = 10\)"),
        (lambda: pca_normals(_POINTS, _IDX, 2), r"k must be >= 3; got 2 \(K = 10\)"),
        (lambda: pca_normals(_POINTS, _IDX, 5.0), r"k must be an int; got 5\.0 \(K = 10\)"),
        (lambda: pca_normals(_POINTS, np.where(_IDX == 3, -1, _IDX).astype(np.int32), 10),
         r"idx entries \(first k=10 columns\) must be in \[0, N=20\); got -1"),
        (lambda: pca_normals(_POINTS, np.where(_IDX == 3, 20, _IDX).astype(np.int32), 10),
         r"idx entries \(first k=10 columns\) must be in \[0, N=20\); got 20"),
        (lambda: pca_normals(_POINTS, _IDX, 5, block_rows=0), r"block_rows must be >= 1; got 0"),
        (lambda: jet_normals(_POINTS, _IDX, 5, 2), r"k must be >= 6; got 5 \(K = 10\)"),
        (lambda: jet_normals(_POINTS, _IDX, 9, 3), r"k must be >= 10; got 9 \(K = 10\)"),
        (lambda: jet_normals(_POINTS, _IDX, 10, 0), r"degree must be >= 1; got 0"),
        (lambda: jet_normals(_POINTS, _IDX, 10, 5), r"degree must be <= 4; got 5"),
        (lambda: jet_normals(_POINTS, _IDX, 10, 2.0), r"degree must be an int; got 2\.0"),
    ],
)
def test_validation_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_out_of_range_entries_beyond_k_are_not_read():
    idx = _IDX.copy()
    idx[:, 8:] = -1
    assert pca_normals(_POINTS, idx, 8).shape == (20, 3)
