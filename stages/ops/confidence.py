"""Per-point confidences of a training cloud against its clean twin (docs/method.md §7) and CND normals (§8).

A training cloud (N points) is matched to its noise-free twin (M points; a clean cloud is its own twin):
``surface_distance`` gives d_s and each noisy point's nearest clean point, ``normal_discrepancy`` d_n,
``confidence_from_distance`` c_s = exp(-d_s / (s sigma_s)) (s the clean cloud's bounding-box diagonal, §9.6) and
c_n = exp(-d_n / sigma_n), ``corrected_normals`` the CND training targets, and ``index_correspondence`` whether
X_noisy[i] is X_clean[i] plus noise (a data check). Normals may have any non-zero length: only directions count.

The raw distances d_s and d_n are what a cache keeps, so the matching computes no confidence;
``confidence_from_distance`` maps them for any sigma.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from pipeline.validation import NonNegativeFloat, PositiveFloat, check
from stages.ops._checks import check_points
from stages.ops.knn import KnnIndex

# Median of the chi distribution with 3 degrees of freedom, sqrt(chi2(3).median()): the median length of an
# isotropic 3D Gaussian offset with per-axis std 1.
CHI3_MEDIAN = 1.5381722544550522

# Index correspondence is declared when the median offset is at most this many times the expected median;
# re-sampled clouds miss by orders of magnitude (a typical spacing of surface points, not the noise std).
CORRESPONDENCE_FACTOR = 2.0


class SurfaceMatch(NamedTuple):
    """Each noisy point's nearest clean point.

    d_s: (N,) float32. d_s[i] is the Euclidean distance (not squared) from noisy point i to its nearest clean point.
    nearest: (N,) int32. nearest[i] = j means clean point j is the nearest clean point to noisy point i.
    """

    d_s: np.ndarray
    nearest: np.ndarray


@dataclass(frozen=True)
class Correspondence:
    """Whether a noisy cloud keeps its clean twin's point order (docs/method.md §7 data check).

    n_noisy, n_clean: N and M. median_offset: median of ||X_noisy[i] - X_clean[i]|| (nan when N != M).
    expected_median: CHI3_MEDIAN * noise_std, that median if X_noisy[i] = X_clean[i] + Gaussian noise.
    corresponds: N == M and median_offset <= CORRESPONDENCE_FACTOR * expected_median + tolerance, where the
    tolerance, 1e-6 of the clean bounding-box diagonal, absorbs rounding when noise_std = 0.
    """

    n_noisy: int
    n_clean: int
    median_offset: float
    expected_median: float
    corresponds: bool


def bbox_diagonal(points: np.ndarray) -> float:
    """The length of a cloud's axis-aligned bounding-box diagonal: the scale s of c_s.

    Args:
        points: (N, 3) float, finite, N >= 1.

    Returns:
        ||max over i of points[i] - min over i of points[i]||, a float.
    """
    points = _check_cloud("points", points)
    return float(np.linalg.norm(points.max(axis=0).astype(np.float64) - points.min(axis=0)))


def confidence_from_distance(d: np.ndarray, sigma: float, scale: float = 1.0) -> np.ndarray:
    """Confidences from distances: c_s from d_s with scale = s, c_n from d_n with scale = 1.

    Args:
        d: (N,) float, finite, >= 0: d[i] point i's d_s or d_n.
        sigma: finite float > 0 (sigma_s or sigma_n). scale: finite float > 0.

    Returns:
        (N,) float32: [i] exp(-d[i] / (scale * sigma)).
    """
    d = np.asarray(d)
    if d.ndim != 1 or d.dtype.kind != "f":
        raise ValueError(f"d must be float (N,); got {d.dtype} {d.shape}")
    good = np.isfinite(d) & (d >= 0)
    if not good.all():
        raise ValueError(f"d must be finite and >= 0; got {np.count_nonzero(~good)} bad values")
    check("sigma", sigma, PositiveFloat)
    check("scale", scale, PositiveFloat)
    return np.exp(-d.astype(np.float64) / (scale * sigma)).astype(np.float32)


def surface_distance(noisy_points: np.ndarray, clean_points: np.ndarray) -> SurfaceMatch:
    """d_s and the nearest clean point of every noisy point (docs/method.md §7).

    Args:
        noisy_points: (N, 3) float, finite, the training cloud. clean_points: (M, 3) float, finite, M >= 1, its
            noise-free twin.

    Returns:
        SurfaceMatch(d_s (N,) float32, nearest (N,) int32), as its docstring says.
    """
    noisy_points = check_points(noisy_points, "noisy_points")
    clean_points = _check_cloud("clean_points", clean_points)
    # k = 1 through the shared kNN op, which picks the backend measured fastest at small k.
    found = KnnIndex(clean_points).query(np.asarray(noisy_points, dtype=np.float64), 1)
    return SurfaceMatch(found.dist[:, 0], found.idx[:, 0])


def normal_discrepancy(noisy_normals: np.ndarray, clean_normals: np.ndarray, nearest: np.ndarray) -> np.ndarray:
    """d_n of every noisy point against the clean normal at its nearest clean point (docs/method.md §7).

    Args:
        noisy_normals: (N, 3) float, finite, non-zero rows: row i noisy point i's annotated normal.
        clean_normals: (M, 3) float, finite, non-zero rows: row j clean point j's.
        nearest: (N,) integer ids in [0, M), from ``surface_distance``.

    Returns:
        (N,) float32: [i] the unoriented angle between noisy normal i and clean normal nearest[i], over pi / 2,
        in [0, 1].
    """
    noisy_normals = _check_normals("noisy_normals", noisy_normals)
    clean_normals = _check_normals("clean_normals", clean_normals)
    nearest = _check_nearest(nearest, len(clean_normals), n=len(noisy_normals))
    a, b = noisy_normals.astype(np.float64), clean_normals[nearest].astype(np.float64)
    # atan2(|a x b|, |a . b|) is the unoriented angle in [0, pi/2] at full precision near 0 and 90 degrees, and
    # needs no unit lengths; arccos(|cos|) loses half the digits near 0.
    angle = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.abs((a * b).sum(axis=1)))
    return (angle / (np.pi / 2)).astype(np.float32)


def corrected_normals(clean_normals: np.ndarray, nearest: np.ndarray) -> np.ndarray:
    """The CND-corrected normal of every noisy point (§8): its nearest clean point's.

    Args:
        clean_normals: (M, 3) float, finite. nearest: (N,) integer ids in [0, M), from ``surface_distance``.

    Returns:
        (N, 3) in clean_normals' dtype: [i] clean_normals[nearest[i]].
    """
    clean_normals = check_points(clean_normals, "clean_normals")
    return clean_normals[_check_nearest(nearest, len(clean_normals))]


def index_correspondence(noisy_points: np.ndarray, clean_points: np.ndarray, noise_std: float) -> Correspondence:
    """Measure ||X_noisy[i] - X_clean[i]|| against the noise the noisy cloud should carry.

    Args:
        noisy_points: (N, 3) float, finite. clean_points: (M, 3) float, finite, M >= 1.
        noise_std: finite float >= 0, the per-axis standard deviation of the noise, in the clouds' units.

    Returns:
        Correspondence, as its docstring says.
    """
    noisy_points = check_points(noisy_points, "noisy_points")
    clean_points = _check_cloud("clean_points", clean_points)
    check("noise_std", noise_std, NonNegativeFloat)
    expected = CHI3_MEDIAN * float(noise_std)
    if len(noisy_points) != len(clean_points):
        return Correspondence(len(noisy_points), len(clean_points), float("nan"), expected, False)
    offsets = np.linalg.norm(noisy_points.astype(np.float64) - clean_points, axis=1)
    median = float(np.median(offsets))
    corresponds = median <= CORRESPONDENCE_FACTOR * expected + 1e-6 * bbox_diagonal(clean_points)
    return Correspondence(len(noisy_points), len(clean_points), median, expected, corresponds)


def _check_cloud(name: str, points: np.ndarray) -> np.ndarray:
    points = check_points(points, name)
    if not len(points):
        raise ValueError(f"{name} must hold at least one point; got (0, 3)")
    return points


def _check_normals(name: str, normals: np.ndarray) -> np.ndarray:
    normals = check_points(normals, name)
    zero = ~normals.any(axis=1)
    if zero.any():
        raise ValueError(f"{name} must have non-zero rows; got {np.count_nonzero(zero)} zero rows")
    return normals


def _check_nearest(nearest: np.ndarray, m: int, n: int | None = None) -> np.ndarray:
    """nearest must be (N,) integer ids into M clean points; n, when given, is the N it must match."""
    nearest = np.asarray(nearest)
    if nearest.ndim != 1 or nearest.dtype.kind not in "iu" or (n is not None and len(nearest) != n):
        expected = "(N,)" if n is None else f"(N,) with N = {n}"
        raise ValueError(f"nearest must be integer ids {expected}; got {nearest.dtype} {nearest.shape}")
    if len(nearest) and (nearest.min() < 0 or nearest.max() >= m):
        raise ValueError(f"nearest must be ids in [0, M); got values in [{nearest.min()}, {nearest.max()}] (M = {m})")
    return nearest
