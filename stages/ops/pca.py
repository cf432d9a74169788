"""PCA frames of local patches and the patches expressed in them (docs/method.md §2.5).

``pca_frames`` gives each patch's frame U; ``normalise_patch`` the patch centred, scaled and rotated into it.
Row-vector convention: a patch point p maps to p' = p @ U, back to the world by p' @ U.T.

U is computed as the eigenvectors of the 3x3 covariance of the centred, normalised patch, in float64. That is
the left-singular basis of SHS's SVD of the 3 x k centred patch, up to the sign of each column; LAPACK leaves
those signs to the implementation, so ours are fixed instead: each column's entry of largest magnitude is
positive. det(U) may be -1 (a reflection), as in SHS; it is harmless for unoriented normals and U.T still inverts U.
§2.5's re-centring on the query cancels the mean subtraction, so a normalised patch is just
((p - p_query) / radius) @ U; the mean only matters for the covariance.
"""
from __future__ import annotations

import numpy as np

from pipeline.validation import Count, check
from stages.ops._checks import check_points

# Patches per block: the float64 gather of a block is block * k * 24 bytes, 34 MB at k = 700.
DEFAULT_BLOCK = 2048
# A cloud whose second principal spread (standard deviation) is below this fraction of its first lies on one line to
# float32 precision: a unit line written with 6 decimals strays about 3e-7 from it. No plane fits it anywhere.
LINE_SPREAD = 1e-5


def cloud_degeneracy(points: np.ndarray) -> str | None:
    """Why no normal is defined anywhere on a cloud (cheap: one 3x3 covariance).

    Args:
        points: (N, 3) float, finite.

    Returns:
        ``all N points are identical`` or ``all N points lie on one line``; None when the cloud spans a plane or
        more.
    """
    points = check_points(points)
    if np.ptp(points, axis=0).max() == 0:
        return f"all {len(points)} points are identical"
    centred = points.astype(np.float64) - points.mean(axis=0)
    spread = np.sqrt(np.clip(np.linalg.eigvalsh(centred.T @ centred), 0, None))  # ascending
    if spread[1] <= LINE_SPREAD * spread[2]:
        return f"all {len(points)} points lie on one line"
    return None


def patch_radius(points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The radius of each patch: the distance from its query to its last, farthest point.

    Args:
        points: (N, 3) float. idx: (Q, k) int ids, rows sorted by distance (``knn``): idx[q, 0] query q,
            idx[q, -1] its farthest neighbour.

    Returns:
        (Q,) float32: [q] the distance from points[idx[q, 0]] to points[idx[q, -1]].
    """
    return np.linalg.norm(points[idx[:, -1]] - points[idx[:, 0]], axis=1).astype(np.float32)


def pca_frames(points: np.ndarray, idx: np.ndarray, radius: np.ndarray, *, block: int = DEFAULT_BLOCK) -> np.ndarray:
    """The PCA frames U of the normalised patches.

    Args:
        points: (N, 3) float, finite.
        idx: (Q, k) int32 ids in [0, N) from ``knn`` with point-id queries: idx[q, j] = i means point i is the j-th
            nearest neighbour of query q; idx[q, 0] is the query itself, the patch centre.
        radius: (Q,) float, finite, > 0: the k-th neighbour distance (``knn(...).dist[:, -1]``).
        block: int >= 1, patches per block (bounds memory, never changes the result).

    Returns:
        (Q, 3, 3) float32: frames[q] = U, whose columns are the principal directions of patch q in decreasing
        variance: column 2, the least-variance direction, is roughly the surface normal.
    """
    return _frames_and_least_variance(*_check_patches(points, idx, radius, block), block)[0]


def ruled_frames(rule: str, points: np.ndarray, narrow: np.ndarray, wide: np.ndarray, *,
                 width: float, band_k: int | None = None) -> np.ndarray:
    """The frames of a frame rule that is computed from two neighbour sets (docs/method.md §2.3): ``residual``
    (``residual_frames``) or ``band`` (``band_frames`` of half-width ``width``, whose narrow patch is the first
    ``band_k`` of ``wide``, or the first k = narrow's width where None).

    Args:
        rule: ``residual`` or ``band``.
        points: (N, 3) float, finite.
        narrow: (Q, k) int32 ids, rows sorted by distance, [q, 0] the query.
        wide: (Q, F) int32 ids, the same queries' F > k nearest, sorted by distance.
        width: float > 0, ``band_frames``' width (``band`` only).
        band_k: int or None, ``band_frames``' k (``band`` only; None: narrow's width).

    Returns:
        (Q, 3, 3) float32 frames, as ``pca_frames``.
    """
    narrow, wide = np.ascontiguousarray(narrow), np.ascontiguousarray(wide)
    if rule == "residual":
        return residual_frames(points, narrow, wide)[0]
    if rule == "band":
        return band_frames(points, wide, narrow.shape[1] if band_k is None else band_k, width=width)[0]
    raise ValueError(f"rule must be 'residual' or 'band'; got {rule!r}")


def residual_frames(points: np.ndarray, narrow: np.ndarray, wide: np.ndarray, *,
                    block: int = DEFAULT_BLOCK) -> tuple[np.ndarray, np.ndarray]:
    """Each patch's PCA frame over its ``wide`` neighbours where the residual of the plane fit looks like noise, and
    over its ``narrow`` ones where it looks like the surface's own bending (docs/method.md §2.3, frame rule).

    The least variance of a plane fit (per point, in the cloud's units) is about the noise's variance at any scale,
    while a surface's bending adds a term that grows as r^4, so as k^2 for a surface sampled at even density. The
    ratio wide / narrow is therefore about 1 where noise dominates and about (F / k)^2 where bending does; the wide
    frame is taken where it is below their geometric middle, F / k.

    Args:
        points: (N, 3) float, finite.
        narrow: (Q, k) int32 ids, rows sorted by distance, [q, 0] the query (``pca_frames``'s idx).
        wide: (Q, F) int32 ids, the same queries' F > k nearest, sorted by distance.
        block: int >= 1, patches per block (bounds memory, never changes the result).

    Returns:
        frames: (Q, 3, 3) float32, [q] the frame ``pca_frames`` gives over the chosen set of patch q.
        took_wide: (Q,) bool, [q] True where the frame is that of the wide set.
    """
    narrow, wide = np.asarray(narrow), np.asarray(wide)
    if wide.ndim != 2 or narrow.ndim != 2 or len(wide) != len(narrow) or wide.shape[1] <= narrow.shape[1]:
        raise ValueError(f"wide must be (Q, F) with F > k for narrow (Q, k) = {narrow.shape}; got {wide.shape}")
    fits = [_frames_and_least_variance(*_check_patches(points, ids, patch_radius(points, ids), block), block)
            for ids in (narrow, wide)]
    (narrow_frames, narrow_least), (wide_frames, wide_least) = fits
    took_wide = wide_least < narrow_least * (wide.shape[1] / narrow.shape[1])
    return np.where(took_wide[:, None, None], wide_frames, narrow_frames), took_wide


def _frames_and_least_variance(points: np.ndarray, idx: np.ndarray, radius: np.ndarray,
                               block: int) -> tuple[np.ndarray, np.ndarray]:
    """``pca_frames`` of checked inputs, and (Q,) float64 [q] the least variance per point of patch q's plane fit in
    the cloud's units (the covariance's smallest eigenvalue / k x radius^2)."""
    frames = np.empty((len(idx), 3, 3), dtype=np.float32)
    least = np.empty(len(idx), dtype=np.float64)
    for start in range(0, len(idx), block):
        rows = slice(start, start + block)
        patch = _normalised(points, idx[rows], radius[rows])
        centred = patch - patch.mean(axis=1, keepdims=True)
        values, frames[rows] = _principal_axes(centred.transpose(0, 2, 1) @ centred)
        least[rows] = values[:, 0] / idx.shape[1] * radius[rows].astype(np.float64) ** 2
    return frames, least


def band_frames(points: np.ndarray, wide: np.ndarray, k: int, *, width: float,
                block: int = DEFAULT_BLOCK) -> tuple[np.ndarray, np.ndarray]:
    """Each patch's PCA frame over those of its F nearest points that lie within ``width`` standard deviations of
    the plane fitted to its k nearest (docs/method.md §2.3, frame rule ``band``).

    Noise scatters the points about the surface by its own deviation at every scale, so the narrow fit's residual
    deviation spans the noise and the band keeps nearly all F points: the wide fit, which averages the noise. On a
    clean surface the deviation is the narrow patch's own bending, and the band drops what lies farther from its
    plane: the far side of a thin wall, the faces beyond an edge, a surface curving away. The narrow points
    themselves are kept but for at most k / width^2 of them (Chebyshev's bound on their own mean square distance).

    Args:
        points: (N, 3) float, finite.
        wide: (Q, F) int32 ids, rows sorted by distance, [q, 0] query q: its first k the narrow patch.
        k: int, 3 <= k < F.
        width: float > 0, the band's half-width in deviations of the narrow fit's residual.
        block: int >= 1, patches per block (bounds memory, never changes the result).

    Returns:
        frames: (Q, 3, 3) float32, [q] the frame ``pca_frames`` gives over patch q's kept points.
        kept: (Q,) int32, [q] how many of the F points patch q's fit kept.
    """
    points, wide, radius = _check_patches(points, wide, patch_radius(points, np.asarray(wide)), block)
    if not 3 <= k < wide.shape[1]:
        raise ValueError(f"k must lie in [3, F) for wide (Q, F) = {wide.shape}; got {k}")
    if not width > 0:
        raise ValueError(f"width must be > 0; got {width}")
    frames = np.empty((len(wide), 3, 3), dtype=np.float32)
    kept = np.empty(len(wide), dtype=np.int32)
    for start in range(0, len(wide), block):
        rows = slice(start, start + block)
        patch = _normalised(points, wide[rows], radius[rows])
        centre = patch[:, :k].mean(axis=1, keepdims=True)
        narrow = patch[:, :k] - centre
        _, axes = _principal_axes(narrow.transpose(0, 2, 1) @ narrow)
        distance = np.abs((patch - centre) @ axes[:, :, 2:])[:, :, 0]
        # the deviation from the same distances the band compares, so that Chebyshev's bound holds as computed
        deviation = np.sqrt(np.mean(distance[:, :k] ** 2, axis=1))
        inside = (distance <= width * deviation[:, None]).astype(np.float64)
        count = inside.sum(axis=1)
        mean = (patch * inside[:, :, None]).sum(axis=1, keepdims=True) / count[:, None, None]
        centred = (patch - mean) * inside[:, :, None]
        _, frames[rows] = _principal_axes(centred.transpose(0, 2, 1) @ centred)
        kept[rows] = count
    return frames, kept


def _principal_axes(covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (B, 3) ascending and the frames (B, 3, 3), columns by decreasing variance, each column's entry
    of largest magnitude positive, of (B, 3, 3) symmetric covariances."""
    values, vectors = np.linalg.eigh(covariance)
    # eigh sorts eigenvalues up; the frame lists directions by decreasing variance.
    vectors = vectors[:, :, ::-1]
    largest = np.take_along_axis(vectors, np.abs(vectors).argmax(axis=1)[:, None, :], axis=1)
    return values, vectors * np.where(largest < 0, -1.0, 1.0)


def normalise_patch(
    points: np.ndarray, idx: np.ndarray, radius: np.ndarray, frames: np.ndarray, *, block: int = DEFAULT_BLOCK
) -> np.ndarray:
    """Patches centred at their queries, scaled by 1 / radius (so they lie in the unit ball) and rotated by their
    frames.

    Args:
        points, idx, radius, block: as ``pca_frames``.
        frames: (Q, 3, 3) float, finite, usually ``pca_frames``'s: frames[q] patch q's U.

    Returns:
        (Q, k, 3) float32: [q, j] neighbour idx[q, j] in patch q's frame, ((p - p_query) / radius[q]) @ U; row 0
        the origin.
    """
    points, idx, radius = _check_patches(points, idx, radius, block)
    frames = np.asarray(frames)
    if frames.shape != (len(idx), 3, 3) or frames.dtype.kind != "f":
        raise ValueError(f"frames must be float (Q, 3, 3) with Q = {len(idx)}; got {frames.dtype} {frames.shape}")
    if not np.isfinite(frames).all():
        raise ValueError(f"frames must be finite; got {np.count_nonzero(~np.isfinite(frames))} non-finite values")
    out = np.empty((*idx.shape, 3), dtype=np.float32)
    for start in range(0, len(idx), block):
        rows = slice(start, start + block)
        out[rows] = _normalised(points, idx[rows], radius[rows]) @ frames[rows].astype(np.float64)
    return out


def _normalised(points: np.ndarray, idx: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Patches minus their query, over their radius.

    Args:
        points: (N, 3) float. idx: (B, k) int ids, idx[:, 0] the queries. radius: (B,) float.

    Returns:
        (B, k, 3) float64: [b, j] (points[idx[b, j]] - points[idx[b, 0]]) / radius[b].
    """
    patch = points[idx].astype(np.float64)
    patch -= patch[:, :1]
    patch /= radius[:, None, None].astype(np.float64)
    return patch


def _check_patches(
    points: np.ndarray, idx: np.ndarray, radius: np.ndarray, block: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.dtype.kind != "f":
        raise ValueError(f"points must be float32 or float64 (N, 3); got {points.dtype} {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError(f"points must be finite; got {np.count_nonzero(~np.isfinite(points))} non-finite values")
    idx = np.asarray(idx)
    if idx.ndim != 2 or idx.shape[1] < 1 or idx.dtype != np.int32:
        raise ValueError(f"idx must be int32 (Q, k) with k >= 1; got {idx.dtype} {idx.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= len(points)):
        raise ValueError(
            f"idx must be ids in [0, N); got values in [{idx.min()}, {idx.max()}] (N = {len(points)})"
        )
    radius = np.asarray(radius)
    if radius.shape != (len(idx),) or radius.dtype.kind != "f":
        raise ValueError(f"radius must be float (Q,) with Q = {len(idx)}; got {radius.dtype} {radius.shape}")
    good = np.isfinite(radius) & (radius > 0)
    if not good.all():
        raise ValueError(f"radius must be finite and > 0; got {np.count_nonzero(~good)} bad values")
    check("block", block, Count)
    return points, idx, radius
