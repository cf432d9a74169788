"""Classical normal estimators: PCA plane fit and n-jet fit over cached kNN neighbourhoods (docs/method.md §6).

``pca_normals`` and ``jet_normals`` take the cloud and a kNN index and return one unit normal per query;
``planeless_neighbourhoods`` says where no plane fits. Only the first k columns of the index are read, so one kNN
at the largest k serves every smaller k.

The normals are unoriented. Their sign is fixed by one rule, the component of largest magnitude is positive, so the
result does not depend on the sign an eigen solver happens to return. Arithmetic is float64 throughout; queries are
processed in row blocks so temporaries stay near ``_BLOCK_FLOATS`` floats whatever Q and k are.
"""
from __future__ import annotations

import numpy as np

from pipeline.validation import Count, check, int_in
from stages.ops._checks import check_float_rows
from stages.ops.pca import LINE_SPREAD

__all__ = ["pca_normals", "jet_normals", "jet_coefficient_count", "planeless_neighbourhoods"]

# About 16 MiB of float64 per (rows, k, width) temporary: large enough that per-block overhead is negligible, small
# enough that k = 450 over 100k queries never holds the whole gathered neighbourhood tensor.
_BLOCK_FLOATS = 1 << 21
MAX_JET_DEGREE = 4


def jet_coefficient_count(degree: int) -> int:
    """The unknowns of a jet fit.

    Args:
        degree: the jet's degree, >= 0.

    Returns:
        The number of monomials x^a y^b with a + b <= degree.
    """
    return (degree + 1) * (degree + 2) // 2


def pca_normals(points: np.ndarray, idx: np.ndarray, k: int, *, block_rows: int | None = None) -> np.ndarray:
    """Plane-fit normals: the eigenvector of the smallest eigenvalue of each neighbourhood's covariance.

    The covariance is taken about the neighbourhood centroid (as CGAL's and Open3D's PCA estimators do). Its smallest
    eigenvector comes from a closed form that agrees with ``np.linalg.eigh`` within 1e-9 rad, far below float32
    rounding, wherever that eigenvector is well defined, and from ``eigh`` itself where it is nearly not
    (``_smallest_eigenvectors``). A degenerate neighbourhood (all points equal or collinear) has no unique normal; the
    result is then some unit vector orthogonal to the spread.

    Args:
        points: (N, 3) float32 or float64, finite; the cloud.
        idx: (Q, K) int32 kNN index into ``points``; idx[q, j] = i means point i is the j-th nearest neighbour of
            query q (j=0 the query itself), sorted by distance, entries in [0, N).
        k: neighbourhood size, 3 <= k <= K; the first k columns of ``idx`` are used.
        block_rows: queries per block; default sized so one (rows, k, 3) float64 block is about 2**21 floats.

    Returns:
        (Q, 3) float32: [q] query q's unit normal, unoriented, largest-magnitude component positive.
    """
    points, idx, k, block_rows = _validate(points, idx, k, block_rows, min_k=3, width=3)
    # (3, N): each coordinate contiguous, so each is gathered with one 1-D take; the copy is made once per call and
    # costs less than gathering one block of 2000 neighbourhoods at k = 112.
    coords = np.ascontiguousarray(points.T)
    out = np.empty((idx.shape[0], 3), dtype=np.float32)
    for start in range(0, idx.shape[0], block_rows):
        rows = slice(start, start + block_rows)
        out[rows] = _canonical_sign(_smallest_eigenvectors(_centroid_covariances(coords, idx[rows, :k])))
    return out


def jet_normals(
    points: np.ndarray, idx: np.ndarray, k: int, degree: int = 2, *, block_rows: int | None = None
) -> np.ndarray:
    """n-jet normals (Cazals & Pouget; the method of CGAL's ``jet_estimate_normals``).

    Per query: the PCA frame of the k neighbours (height axis = smallest-eigenvalue direction); origin moved to the
    query, idx[q, 0] (CGAL also takes the first point of the range as origin); a least-squares fit of the height
    polynomial h(u, v) = sum_{a+b<=degree} beta_ab u^a v^b; the normal is (-h_u, -h_v, 1) at (0, 0) = (-beta_10,
    -beta_01, 1) in that frame, rotated back to world coordinates.

    The fit is exact whenever the neighbourhood lies on the graph of a polynomial of degree <= ``degree`` over the PCA
    plane (e.g. a quadric z = f(x, y) sampled symmetrically about its vertex, whatever the query's position on it).

    Conditioning: local coordinates are divided by the neighbourhood radius (largest distance from the query), so
    they lie in [-1, 1] and the monomials up to degree 4 stay O(1). The scaling is the same on all three axes, so the
    gradient, and hence the normal, is unchanged by it. The system is solved by batched normal equations with a ridge
    of 1e-12 times the mean diagonal: negligible for a well-posed fit, and it keeps a degenerate neighbourhood
    (repeated or collinear points) solvable instead of failing the whole block.

    Args:
        points: (N, 3) float32 or float64, finite; the cloud.
        idx: (Q, K) int32 kNN index into ``points``; idx[q, j] = i means point i is the j-th nearest neighbour of
            query q (j=0 the query itself), sorted by distance, entries in [0, N).
        k: neighbourhood size, jet_coefficient_count(degree) <= k <= K (6 for degree 2).
        degree: 1..4, default 2 (CGAL's default).
        block_rows: queries per block; default sized so one (rows, k, #coefficients) float64 block is about 2**21
            floats.

    Returns:
        (Q, 3) float32: [q] query q's unit normal, unoriented, largest-magnitude component positive.
    """
    check("degree", degree, int_in(1, MAX_JET_DEGREE))
    n_coef = jet_coefficient_count(int(degree))
    points, idx, k, block_rows = _validate(points, idx, k, block_rows, min_k=n_coef, width=n_coef)
    out = np.empty((idx.shape[0], 3), dtype=np.float32)
    for start in range(0, idx.shape[0], block_rows):
        rows = slice(start, start + block_rows)
        out[rows] = _canonical_sign(_jet_block(_offsets(points, idx[rows, :k]), int(degree)))
    return out


def planeless_neighbourhoods(points: np.ndarray, idx: np.ndarray, k: int, *,
                             block_rows: int | None = None) -> np.ndarray:
    """Where a neighbourhood has no plane.

    A neighbourhood has no plane when its points all coincide (the rule ``pca_frames`` refuses a patch by: it has
    no radius) or lie on one line: its second principal spread (standard deviation) is at most ``LINE_SPREAD`` of
    its first, the rule ``cloud_degeneracy`` applies to a whole cloud. ``pca_normals`` and ``jet_normals`` give such
    a neighbourhood some unit vector orthogonal to its line (any unit vector where its points coincide): a
    valid-looking normal that means nothing.

    Args:
        points, idx, k, block_rows: as ``pca_normals`` (3 <= k <= K).

    Returns:
        (Q,) bool: [q] True where neighbourhood q, the first k columns of idx[q], has no plane.
    """
    points, idx, k, block_rows = _validate(points, idx, k, block_rows, min_k=3, width=3)
    coords = np.ascontiguousarray(points.T)
    out = np.empty(idx.shape[0], dtype=bool)
    for start in range(0, idx.shape[0], block_rows):
        rows = slice(start, start + block_rows)
        xx, yy, zz, xy, xz, yz = _centroid_covariances(coords, idx[rows, :k])
        scatter = np.stack([np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1), np.stack([xz, yz, zz], -1)], 1)
        spread = np.sqrt(np.clip(np.linalg.eigvalsh(scatter), 0, None))  # ascending
        out[rows] = spread[:, 1] <= LINE_SPREAD * spread[:, 2]
    return out


def _jet_block(offsets: np.ndarray, degree: int) -> np.ndarray:
    """Unit jet normals of a block of neighbourhoods.

    Args:
        offsets: (B, k, 3) float64, [b, j] neighbour j of neighbourhood b minus its query. degree: the jet's.

    Returns:
        (B, 3) float64: [b] neighbourhood b's unit normal, any sign.
    """
    frames = _pca_frames(offsets)  # columns: height axis, then the two in-plane axes
    # (B, 3, k) rows height, u, v: coordinates about the query in the PCA frame, each row contiguous for the products.
    local = frames.transpose(0, 2, 1) @ offsets.transpose(0, 2, 1)
    radius = np.sqrt((local**2).sum(axis=1).max(axis=1))
    radius[radius == 0] = 1.0  # all points equal: nothing to scale, and no division by zero
    local /= radius[:, None, None]
    height, u, v = local[:, 0], local[:, 1], local[:, 2]
    # Ordered by total degree, so exponents[1] == (1, 0) and exponents[2] == (0, 1): the gradient coefficients.
    exponents = [(a, total - a) for total in range(degree + 1) for a in range(total, -1, -1)]
    column = {e: i for i, e in enumerate(exponents)}
    design = np.empty((offsets.shape[0], len(exponents), offsets.shape[1]))  # (B, m, k)
    design[:, 0] = 1.0
    # Each monomial is a lower one times u (or v), which is much cheaper than a float power.
    for i, (a, b) in enumerate(exponents[1:], start=1):
        design[:, i] = design[:, column[(a - 1, b)]] * u if a else design[:, column[(a, b - 1)]] * v
    gram = design @ design.transpose(0, 2, 1)
    diag = np.arange(len(exponents))
    gram[:, diag, diag] += 1e-12 * np.trace(gram, axis1=1, axis2=2)[:, None] / len(exponents)
    beta = np.linalg.solve(gram, design @ height[..., None])[..., 0]
    local_normal = np.stack([np.ones_like(beta[:, 1]), -beta[:, 1], -beta[:, 2]], axis=1)
    normal = (frames @ local_normal[..., None])[..., 0]
    return normal / np.linalg.norm(normal, axis=1, keepdims=True)


def _offsets(points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Neighbour positions minus their query's.

    Args:
        points: (N, 3) float. idx: (B, k) int ids, idx[:, 0] the queries.

    Returns:
        (B, k, 3): [b, j] points[idx[b, j]] - points[idx[b, 0]].
    """
    # np.take is several times faster than fancy indexing with int32 indices.
    nbrs = np.take(points, idx, axis=0)
    return nbrs - nbrs[:, :1]


def _pca_frames(offsets: np.ndarray) -> np.ndarray:
    """The eigenvectors of each neighbourhood's centroid covariance.

    The covariance comes from sums of the offsets (S - m m^T / k). The shift to the query already removed the
    cloud's position, so the subtraction cancels only at the neighbourhood's own scale, and a second pass to centre
    the block is saved.

    Args:
        offsets: (B, k, 3) float64, [b, j] neighbour j of neighbourhood b minus its query.

    Returns:
        (B, 3, 3) float64: [b, :, c] neighbourhood b's c-th eigenvector, eigenvalues ascending in c.
    """
    k = offsets.shape[1]
    offsets_t = offsets.transpose(0, 2, 1)
    total = offsets_t @ np.ones((k, 1))  # (B, 3, 1); a matmul sums a strided axis far faster than .sum
    cov = offsets_t @ offsets - total @ total.transpose(0, 2, 1) / k
    return np.linalg.eigh(cov)[1]


def _centroid_covariances(coords: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Each neighbourhood's scatter matrix about its centroid (k times the covariance).

    Each coordinate is gathered into a contiguous (B, k) array and shifted to the query (column 0), so the scatter
    S - s s^T / k from the sums s and S of the shifted coordinates cancels only at the neighbourhood's own scale.
    Contiguous rows let the gathers be 1-D takes and S row-wise einsum dot products: a quarter of the time of an
    interleaved (B, k, 3) gather and the batched (B, 3, k) @ (B, k, 3) matmul over it (``_pca_frames``), measured
    on armadillo100k at k = 112.

    Args:
        coords: (3, N) float64, [a, i] coordinate a of point i. idx: (B, k) int ids, idx[:, 0] the queries.

    Returns:
        (6, B) float64: rows xx, yy, zz, xy, xz, yz, column b neighbourhood b's entries.
    """
    k = idx.shape[1]
    x, y, z = (np.take(c, idx) for c in coords)
    for c in (x, y, z):
        c -= c[:, :1]
    sx, sy, sz = x.sum(axis=1), y.sum(axis=1), z.sum(axis=1)
    return np.stack([
        np.einsum("bk,bk->b", x, x) - sx * sx / k,
        np.einsum("bk,bk->b", y, y) - sy * sy / k,
        np.einsum("bk,bk->b", z, z) - sz * sz / k,
        np.einsum("bk,bk->b", x, y) - sx * sy / k,
        np.einsum("bk,bk->b", x, z) - sx * sz / k,
        np.einsum("bk,bk->b", y, z) - sy * sz / k,
    ])


# Below this gap (lambda1 - lambda0) / (lambda2 - lambda0) the closed form's smallest eigenvalue, and with it the
# eigenvector, loses accuracy (acos is ill-conditioned as the two smallest eigenvalues meet): measured against LAPACK
# the angle is about 5e-16 / gap^2 rad, so at most 1e-9 rad above the threshold, far below float32 rounding (6e-8)
# (tests/stages/ops/test_baselines.py).
_CLOSED_FORM_MIN_GAP = 1e-3


def _smallest_eigenvectors(cov: np.ndarray) -> np.ndarray:
    """The unit eigenvectors of the smallest eigenvalues of symmetric 3x3 matrices, any sign.

    Closed form (O. K. Smith 1961; Open3D's FastEigen3x3 is built the same way): the eigenvalues from the
    trigonometric solution of the characteristic cubic of B = (A - q I) / p, then the null vector of A - lambda0 I as
    the longest cross product of two of its rows. A few dozen whole-array operations instead of one LAPACK call per
    matrix: a sixth of the time of a batched ``np.linalg.eigh``. Rows whose computed smallest eigenvalue is (nearly)
    repeated, all-equal neighbourhoods included, get ``eigh``'s answer: there the eigenvector is ill-defined, and
    the closed form's error (see ``_CLOSED_FORM_MIN_GAP``) would grow without bound.

    Args:
        cov: (6, B) float64, rows xx, yy, zz, xy, xz, yz, column b matrix b's entries.

    Returns:
        (B, 3) float64: [b] matrix b's eigenvector.
    """
    # Divide by the trace: the closed form's cubes and squared cross products stay far from overflow at any scale.
    trace = cov[0] + cov[1] + cov[2]
    a00, a11, a22, a01, a02, a12 = cov / np.where(trace > 0, trace, 1.0)
    q = (a00 + a11 + a22) / 3
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6)
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    # det(B) / 2 = cos(3 angle); p = 0 (A = q I) has no angle, and eigh takes that row below.
    half_det = np.clip(det / (2 * np.where(p > 0, p, 1.0) ** 3), -1.0, 1.0)
    angle = np.arccos(half_det) / 3
    largest = q + 2 * p * np.cos(angle)
    smallest = q + 2 * p * np.cos(angle + 2 * np.pi / 3)
    middle = 3 * q - largest - smallest
    d00, d11, d22 = a00 - smallest, a11 - smallest, a22 - smallest
    # Cross products of the rows (d00, a01, a02), (a01, d11, a12), (a02, a12, d22) of A - smallest I.
    crosses = np.array([
        [a01 * a12 - a02 * d11, a02 * a01 - d00 * a12, d00 * d11 - a01 * a01],
        [a01 * d22 - a02 * a12, a02 * a02 - d00 * d22, d00 * a12 - a01 * a02],
        [d11 * d22 - a12 * a12, a12 * a02 - a01 * d22, a01 * a12 - d11 * a02],
    ])  # (3 candidates, 3, B)
    lengths = np.einsum("cib,cib->cb", crosses, crosses)
    best = lengths.argmax(axis=0)
    columns = np.arange(cov.shape[1])
    longest = np.sqrt(lengths[best, columns])
    # A zero longest cross product means a repeated smallest eigenvalue: such a row is eigh's below.
    vectors = crosses[best, :, columns] / np.where(longest > 0, longest, 1.0)[:, None]  # (B, 3)
    lapack = np.flatnonzero(~(middle - smallest > _CLOSED_FORM_MIN_GAP * (largest - smallest)))
    if len(lapack):
        xx, yy, zz, xy, xz, yz = cov[:, lapack]
        matrices = np.stack([xx, xy, xz, xy, yy, yz, xz, yz, zz], axis=1).reshape(-1, 3, 3)
        vectors[lapack] = np.linalg.eigh(matrices)[1][:, :, 0]
    return vectors


def _canonical_sign(normals: np.ndarray) -> np.ndarray:
    """Flip each row so its largest-magnitude component is positive.

    Args:
        normals: (B, 3) float.

    Returns:
        (B, 3): [b] normals[b] or -normals[b].
    """
    largest = np.take_along_axis(normals, np.abs(normals).argmax(axis=1)[:, None], axis=1)
    return np.where(largest < 0, -normals, normals)


def _validate(
    points: np.ndarray, idx: np.ndarray, k: int, block_rows: int | None, *, min_k: int, width: int
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Check the shared arguments; return float64 points, idx, int k and a concrete block size."""
    points = check_float_rows(points, "points")
    idx = np.asarray(idx)
    if idx.ndim != 2 or idx.dtype != np.int32:
        raise ValueError(f"idx must be int32 (Q, K); got {idx.dtype} {idx.shape}")
    check("k", k, int_in(min_k, idx.shape[1]), f" (K = {idx.shape[1]})")
    k = int(k)
    used = idx[:, :k]
    if used.size and (used.min() < 0 or used.max() >= points.shape[0]):
        bad = int(used.min()) if used.min() < 0 else int(used.max())
        raise ValueError(f"idx entries (first k={k} columns) must be in [0, N={points.shape[0]}); got {bad}")
    if block_rows is None:
        block_rows = max(1, _BLOCK_FLOATS // (k * width))
    else:
        check("block_rows", block_rows, Count)
    return points, idx, k, int(block_rows)
