"""PCA frames (docs/method.md §2.5): planes map their normal to +-z, known axes come back in variance order, frames
rotate with the input, and they match a slow per-patch SVD up to column signs."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.ops.knn import knn
from stages.ops.pca import band_frames, normalise_patch, patch_radius, pca_frames, residual_frames, ruled_frames


def _patches(points: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    got = knn(points, queries, k)
    return got.idx, got.dist[:, -1]


def _anisotropic_cloud(stds, rotation: np.ndarray, n: int = 2000, seed: int = 0) -> np.ndarray:
    """Gaussian points with the given std along the rows of rotation (row-vector convention: p = local @ R)."""
    local = np.random.default_rng(seed).normal(size=(n, 3)) * np.asarray(stds)
    return local @ rotation


def _svd_frames(points: np.ndarray, idx: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Slow reference, as SHS does it: per patch, SVD of the 3 x k centred normalised patch."""
    frames = []
    for row, r in zip(idx, radius):
        patch = (points[row].astype(np.float64) - points[row[0]]) / r
        frames.append(np.linalg.svd((patch - patch.mean(axis=0)).T)[0])
    return np.array(frames)


def test_noisy_plane_patch_maps_its_normal_to_z():
    rng = np.random.default_rng(1)
    normal = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    basis = Rotation.align_vectors([normal], [[0.0, 0.0, 1.0]])[0].as_matrix().T
    local = np.column_stack([rng.uniform(-1, 1, 3000), rng.uniform(-1, 1, 3000), rng.normal(0, 0.005, 3000)])
    points = (local @ basis).astype(np.float32)
    np.testing.assert_allclose(basis[2], normal, atol=1e-12)
    idx, radius = _patches(points, np.arange(0, 3000, 150), 200)
    frames = pca_frames(points, idx, radius)
    assert frames.dtype == np.float32 and frames.shape == (20, 3, 3)
    assert (np.abs(frames[:, :, 2] @ normal) > 0.999).all()
    # The patch's z coordinate is its offset along the true normal over the radius, up to sign, give or take
    # |offset| / radius <= 1 times the angle between column 2 and the normal.
    patch = normalise_patch(points, idx, radius, frames)
    along_normal = (points[idx] - points[idx[:, :1]]).astype(np.float64) @ normal / radius[:, None]
    angle = np.arcsin(np.linalg.norm(np.cross(frames[:, :, 2].astype(np.float64), normal), axis=1))
    assert (np.abs(np.abs(patch[:, :, 2]) - np.abs(along_normal)) <= angle[:, None] + 1e-5).all()


def test_known_axes_come_back_in_decreasing_variance():
    rotation = Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix()
    points = _anisotropic_cloud([3.0, 1.0, 0.2], rotation)
    idx = np.arange(2000, dtype=np.int32)[None]  # one patch holding the whole cloud
    frames = pca_frames(points, idx, np.array([1.0]))[0].astype(np.float64)
    np.testing.assert_allclose(np.abs(frames.T @ rotation.T), np.eye(3), atol=0.02)
    np.testing.assert_allclose(frames.T @ frames, np.eye(3), atol=1e-6)
    variances = normalise_patch(points, idx, np.array([1.0]), frames[None])[0].var(axis=0)
    assert variances[0] > variances[1] > variances[2]


def test_frames_match_a_per_patch_svd_up_to_column_signs():
    points = _anisotropic_cloud([1.0, 0.6, 0.1], np.eye(3), n=1500, seed=2).astype(np.float32)
    idx, radius = _patches(points, np.arange(0, 1500, 37), 120)
    got = pca_frames(points, idx, radius, block=7).astype(np.float64)
    want = _svd_frames(points, idx, radius)
    np.testing.assert_allclose(np.abs(np.einsum("qij,qij->qj", got, want)), 1.0, atol=1e-4)
    # Our sign rule: each column's entry of largest magnitude is positive.
    largest = np.take_along_axis(got, np.abs(got).argmax(axis=1)[:, None, :], axis=1)
    assert (largest > 0).all()


def test_rotating_the_input_rotates_the_frames():
    rotation = Rotation.from_euler("zyx", [110, 25, -60], degrees=True).as_matrix()
    points = _anisotropic_cloud([1.0, 0.5, 0.05], np.eye(3), n=1200, seed=3)
    turned = points @ rotation
    queries = np.arange(0, 1200, 53)
    idx, radius = _patches(points, queries, 90)
    frames = pca_frames(points, idx, radius).astype(np.float64)
    turned_frames = pca_frames(turned, idx, radius).astype(np.float64)
    # p' = p R gives covariance R^T C R, whose eigenvectors are R^T u: U' = R^T U up to column signs.
    signs = np.sign(np.einsum("qij,qij->qj", turned_frames, rotation.T @ frames))
    np.testing.assert_allclose(turned_frames, rotation.T @ frames * signs[:, None, :], atol=1e-4)
    # So the normalised patch is the same up to the sign of each coordinate.
    patch = normalise_patch(points, idx, radius, frames)
    turned_patch = normalise_patch(turned, idx, radius, turned_frames)
    np.testing.assert_allclose(turned_patch, patch * signs[:, None, :], atol=1e-5)


def test_normalised_patch_puts_the_query_at_the_origin_inside_the_unit_ball():
    points = _anisotropic_cloud([1.0, 1.0, 0.3], np.eye(3), n=800, seed=4).astype(np.float32)
    idx, radius = _patches(points, np.arange(0, 800, 31), 64)
    patch = normalise_patch(points, idx, radius, pca_frames(points, idx, radius), block=5)
    assert patch.shape == (26, 64, 3) and patch.dtype == np.float32
    np.testing.assert_array_equal(patch[:, 0], 0.0)
    norms = np.linalg.norm(patch, axis=-1)
    np.testing.assert_allclose(norms.max(axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(norms[:, -1], 1.0, rtol=1e-5)


def test_block_never_changes_the_frames():
    points = _anisotropic_cloud([1.0, 0.7, 0.2], np.eye(3), n=600, seed=5)
    idx, radius = _patches(points, np.arange(0, 600, 19), 50)
    whole = pca_frames(points, idx, radius)
    for block in (1, 4, 9):
        np.testing.assert_array_equal(pca_frames(points, idx, radius, block=block), whole)


GOOD = {"points": np.random.default_rng(0).random((6, 3)), "idx": np.array([[0, 1, 2], [3, 4, 5]], dtype=np.int32),
        "radius": np.array([1.0, 2.0])}


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        ({"points": np.zeros((6, 2))}, r"points must be float32 or float64 \(N, 3\); got float64 \(6, 2\)"),
        ({"points": np.full((6, 3), np.inf)}, r"points must be finite; got 18 non-finite values"),
        ({"idx": GOOD["idx"].astype(np.int64)}, r"idx must be int32 \(Q, k\) with k >= 1; got int64 \(2, 3\)"),
        ({"idx": np.zeros(3, dtype=np.int32)}, r"idx must be int32 \(Q, k\) with k >= 1; got int32 \(3,\)"),
        ({"idx": np.zeros((2, 0), dtype=np.int32)}, r"idx must be int32 \(Q, k\) with k >= 1; got int32 \(2, 0\)"),
        ({"idx": np.array([[0, -1, 2], [3, 4, 5]], dtype=np.int32)},
         r"idx must be ids in \[0, N\); got values in \[-1, 5\] \(N = 6\)"),
        ({"idx": np.array([[0, 1, 2], [3, 4, 6]], dtype=np.int32)},
         r"idx must be ids in \[0, N\); got values in \[0, 6\] \(N = 6\)"),
        ({"radius": np.array([1.0])}, r"radius must be float \(Q,\) with Q = 2; got float64 \(1,\)"),
        ({"radius": np.array([1, 2])}, r"radius must be float \(Q,\) with Q = 2; got int64 \(2,\)"),
        ({"radius": np.array([0.0, np.nan])}, r"radius must be finite and > 0; got 2 bad values"),
        ({"radius": np.array([np.inf, 1.0])}, r"radius must be finite and > 0; got 1 bad values"),
        ({"block": 0}, r"block must be >= 1; got 0"),
    ],
)
@pytest.mark.parametrize("op", ["pca_frames", "normalise_patch"])
def test_bad_patches_are_refused(op, bad, match):
    args = GOOD | bad
    with pytest.raises(ValueError, match=match):
        if op == "pca_frames":
            pca_frames(**args)
        else:
            normalise_patch(**args, frames=np.tile(np.eye(3), (2, 1, 1)))


@pytest.mark.parametrize(
    ("frames", "match"),
    [
        (np.eye(3)[None], r"frames must be float \(Q, 3, 3\) with Q = 2; got float64 \(1, 3, 3\)"),
        (np.zeros((2, 3, 3), dtype=np.int32), r"frames must be float \(Q, 3, 3\) with Q = 2; got int32 \(2, 3, 3\)"),
        (np.full((2, 3, 3), np.nan), r"frames must be finite; got 18 non-finite values"),
    ],
)
def test_bad_frames_are_refused(frames, match):
    with pytest.raises(ValueError, match=match):
        normalise_patch(**GOOD, frames=frames)


def _surfaces(n: int = 20000, seed: int = 0) -> dict[str, np.ndarray]:
    """A plane under noise (its residual the noise's) and a noise-free unit sphere (its residual the bending's)."""
    rng = np.random.default_rng(seed)
    plane = np.column_stack([rng.uniform(-1, 1, (n, 2)), rng.normal(0, 0.01, n)])
    v = rng.normal(size=(n, 3))
    return {"noisy plane": plane.astype(np.float32),
            "sphere": (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)}


@pytest.mark.parametrize(("surface", "wide"), [("noisy plane", True), ("sphere", False)])
def test_residual_frames_take_the_wide_fit_under_noise_and_the_narrow_one_on_a_bent_surface(surface, wide):
    points = _surfaces()[surface]
    idx = knn(points, np.arange(0, len(points), 97), 512).idx
    frames, took_wide = residual_frames(points, idx[:, :128], idx)
    assert took_wide.shape == (len(idx),) and (took_wide == wide).all()
    chosen = idx if wide else idx[:, :128]
    np.testing.assert_array_equal(frames, pca_frames(points, chosen, patch_radius(points, chosen)))


def test_residual_frames_compare_the_per_point_least_variances_against_the_ratio_of_the_counts():
    # a plane whose noise grows away from the origin: between the two cases, so both choices occur
    rng = np.random.default_rng(3)
    xy = rng.uniform(-1, 1, (30000, 2))
    z = rng.normal(0, 1, 30000) * 0.02 * np.abs(xy[:, 0]) + 2 * (xy ** 2).sum(axis=1)
    points = np.column_stack([xy, z]).astype(np.float32)
    idx = knn(points, np.arange(0, 30000, 61), 300).idx
    _, took_wide = residual_frames(points, idx[:, :60], idx)

    def least(ids):  # independent: numpy's biased covariance of each patch, its smallest eigenvalue
        return np.array([np.linalg.eigvalsh(np.cov(points[row].astype(np.float64).T, bias=True))[0] for row in ids])

    expected = least(idx) < least(idx[:, :60]) * (300 / 60)
    assert 0.1 < expected.mean() < 0.9 and np.array_equal(took_wide, expected)


def test_residual_frames_refuse_a_wide_set_no_wider_than_the_narrow_one():
    points = _surfaces()["sphere"]
    idx = knn(points, np.arange(10), 64).idx
    with pytest.raises(ValueError, match="F > k"):
        residual_frames(points, idx, idx[:, :32])


def _thin_wall(seed: int = 0, noise: float = 0.0) -> np.ndarray:
    """(N, 3) float32: a sheet z = 0 (scattered by ``noise``) and, 0.12-0.45 above it, a sheet of slope 0.3 over
    x in [-0.1, 1], the far side of a thin wall: in the 512 nearest of some queries, never in their 64 nearest."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (20000, 2))
    near = np.column_stack([xy, rng.normal(0, noise, 20000) if noise else np.zeros(20000)])
    x, y = rng.uniform(-0.1, 1, 11000), rng.uniform(-1, 1, 11000)
    far = np.column_stack([x, y, 0.15 + 0.3 * x])
    return np.concatenate([near, far]).astype(np.float32)


def _band_by_hand(points: np.ndarray, row: np.ndarray, k: int, width: float) -> np.ndarray:
    """Independent: the ids of ``row`` (one query's F nearest) within ``width`` RMS distances of its first k's
    plane, the plane from numpy's covariance."""
    patch = points[row].astype(np.float64)
    centre = patch[:k].mean(axis=0)
    normal = np.linalg.eigh(np.cov(patch[:k].T, bias=True))[1][:, 0]
    distance = np.abs((patch - centre) @ normal)
    return row[distance <= width * np.sqrt(np.mean(distance[:k] ** 2))]


@pytest.mark.parametrize("noise", [0.0, 0.002])
def test_band_frames_fit_the_points_near_the_narrow_plane_and_leave_the_far_side_of_a_thin_wall(noise):
    points = _thin_wall(noise=noise)
    idx = knn(points, np.arange(0, 20000, 401), 512).idx
    idx = idx[np.linalg.norm(points[idx[:, 0], :2], axis=1) < 0.5]  # queries whose 64 nearest are all on z = 0
    frames, kept = band_frames(points, idx, 64, width=4.0)
    for q, row in enumerate(idx):
        inside = _band_by_hand(points, row, 64, 4.0)
        assert kept[q] == len(inside) and (inside < 20000).all()  # the tilted sheet is left out
        assert abs(frames[q, :, 2] @ pca_frames(points, inside[None], patch_radius(points, inside[None]))[0, :, 2]) \
            > 1 - 1e-5
        assert abs(frames[q, 2, 2]) > np.cos(np.radians(0.5))  # the near sheet's normal, z
    walled = (idx >= 20000).any(axis=1)  # queries whose 512 nearest reach the far side
    on_sheet = (idx[walled] < 20000).sum(axis=1)  # the band keeps (nearly) all of the near sheet, alone
    assert walled.any() and (kept[walled] >= (on_sheet if noise == 0 else 0.95 * on_sheet)).all()
    wide = pca_frames(points, idx[walled], patch_radius(points, idx[walled]))
    assert (np.abs(wide[:, 2, 2]) < np.cos(np.radians(3))).any()  # where the wide fit is tilted


def test_band_frames_keep_every_point_of_a_noisy_plane_and_give_its_wide_frame():
    points = _surfaces()["noisy plane"]
    idx = knn(points, np.arange(0, len(points), 97), 512).idx
    frames, kept = band_frames(points, idx, 128, width=4.0)
    every = kept == 512
    assert every.mean() > 0.9 and (kept > 500).all()
    np.testing.assert_allclose(frames[every], pca_frames(points, idx[every], patch_radius(points, idx[every])),
                               atol=1e-5)


@pytest.mark.parametrize("width", [1.5, 2.0, 4.0])
def test_band_frames_keep_the_narrow_points_but_for_chebyshevs_share_and_rotate_with_the_cloud(width):
    rng = np.random.default_rng(8)
    points = (rng.normal(size=(5000, 3)) * [1.0, 0.6, 0.3]).astype(np.float32)  # no plane anywhere
    idx = knn(points, np.arange(0, 5000, 37), 200).idx
    frames, kept = band_frames(points, idx, 50, width=width)
    assert (kept >= np.ceil(50 * (1 - 1 / width ** 2))).all() and (kept < 200).any()
    rotation = Rotation.from_euler("xyz", [0.7, 0.2, -1.1]).as_matrix()
    turned, kept_turned = band_frames((points.astype(np.float64) @ rotation.T).astype(np.float32), idx, 50,
                                      width=width)
    same = kept_turned == kept  # a point on the band's edge may fall either side in float32
    assert same.mean() > 0.95
    cosine = np.abs(np.einsum("qi,qi->q", frames[same, :, 2] @ rotation.T, turned[same, :, 2]))
    assert (cosine > 1 - 1e-4).all()


@pytest.mark.parametrize(("k", "width", "match"), [(2, 4.0, r"k must lie in \[3, F\)"), (64, 4.0, r"k must lie in"),
                                                   (10, 0.0, "width must be > 0")])
def test_band_frames_refuse_a_narrow_patch_outside_the_wide_one_or_a_band_of_no_width(k, width, match):
    points = _surfaces()["sphere"]
    idx = knn(points, np.arange(10), 64).idx
    with pytest.raises(ValueError, match=match):
        band_frames(points, idx, k, width=width)


def test_ruled_frames_give_each_rules_op_and_refuse_an_unknown_rule():
    points = _surfaces()["noisy plane"]
    idx = knn(points, np.arange(0, len(points), 211), 256).idx
    np.testing.assert_array_equal(ruled_frames("residual", points, idx[:, :64], idx, width=3.0),
                                  residual_frames(points, idx[:, :64], idx)[0])
    np.testing.assert_array_equal(ruled_frames("band", points, idx[:, :64], idx, width=3.0),
                                  band_frames(points, idx, 64, width=3.0)[0])
    with pytest.raises(ValueError, match="rule must be 'residual' or 'band'; got 'wide'"):
        ruled_frames("wide", points, idx[:, :64], idx, width=3.0)
