"""The PCPNet variants of a clean sample: white noise, the two density laws, and the 5000 evaluation indices.

    add_white_noise(points (N,3) f64, s, rng)                      -> (N,3) f64
    gradient_face_weights(face_centroids (F,3), bbmin (3,), bbmax (3,)) -> (F,) f64   (_ddist_minmax)
    striped_face_weights(face_centroids (F,3), bbmin (3,), bbmax (3,))  -> (F,) f64   (_ddist_minmax_layers)
    pidx(n_points, count=5000, *, rng)                             -> (count,) i64

The laws are those of docs/protocol.md §3, i.e. of ``sample_mesh.m`` and of the released files:

* Noise: every coordinate gets an independent offset (u - 1/2) * s * Lmax, u uniform in [0, 1), where Lmax is the
  longest side of the clean cloud's bounding box. The generator's active branch draws Gaussian noise instead, but the
  released ``_noise_white_`` files match the uniform law (kurtosis, bounding-box growth), so that is what we draw.
* Both density laws depend on the L1 bounding-box coordinate of a face centroid c,
  f = sum(c - bbmin) / sum(bbmax - bbmin) in [0, 1], with the bounding box of the mesh's vertices.
  Gradient (``minmax``, params (1, 0.01)): weight exp((1 - f) log2(1) + f log2(0.01)). The protocol mixes exp with
  log2, so the log-density falls with slope log2(0.01) = -6.64 per unit f (a 1 : 768 range, not 1 : 100); we keep
  that, as the released files were made with it.
  Striped (``minmax_layers``, params (30, 0.1, 10)): 30 slabs of equal width in f; the 30 densities
  d_1 < ... < d_30 = 2**linspace(log2 0.1, log2 10, 30) are laid out as d_1, d_30, d_3, d_28, ..., d_29, d_2
  (odd entries ascending interleaved with even entries reversed), so neighbouring slabs alternate thin and dense.
* pidx: ``randsample(N, 5000, false) - 1``: distinct zero-based indices in the order drawn (not sorted).

The weights multiply face areas in :func:`stages.synth.mesh_sampling.sample_mesh`; they are densities per unit area.
"""
from __future__ import annotations

import numpy as np

from pipeline.validation import Count, NonNegativeFloat, PositiveFloat, check, int_in
from stages.synth._checks import as_point_rows

__all__ = ["NOISE_LEVELS", "add_white_noise", "gradient_face_weights", "striped_face_weights", "pidx"]

NOISE_LEVELS = (0.01, 0.05, 0.1)
"""The white-noise levels s of the PCPNet test and training lists (``_noise_white_1.00e-02`` etc.)."""

# f of a centroid computed in floating point may leave [0, 1] by a few ulps; more than this means a wrong box.
_F_SLACK = 1e-9


def add_white_noise(points: np.ndarray, s: float, rng: np.random.Generator) -> np.ndarray:
    """Add per-axis uniform noise of width ``s * Lmax`` to every coordinate.

    Args:
        points: (N, 3) float, finite; the clean cloud. Lmax is the longest side of its bounding box.
        s: noise level, a finite float >= 0 (0.01, 0.05, 0.1 in the protocol); 0 returns a copy.
        rng: the only source of randomness; draws one (N, 3) block of uniforms.

    Returns:
        (N, 3) float64: points + (u - 1/2) * s * Lmax, u uniform in [0, 1) per coordinate.
    """
    points = as_point_rows(points, "points")
    s = _nonnegative_float(s, "s")
    _check_rng(rng)
    lmax = float(np.max(points.max(axis=0) - points.min(axis=0)))
    return points + (rng.random(points.shape) - 0.5) * (s * lmax)


def gradient_face_weights(
    face_centroids: np.ndarray,
    bbmin: np.ndarray,
    bbmax: np.ndarray,
    *,
    density_at_min: float = 1.0,
    density_at_max: float = 0.01,
) -> np.ndarray:
    """Face density weights of the gradient variant (``_ddist_minmax``).

    Args:
        face_centroids: (F, 3) float, finite; centroid of each face, inside [bbmin, bbmax].
        bbmin, bbmax: (3,) float; the mesh's bounding box (of all its vertices), with sum(bbmax - bbmin) > 0.
        density_at_min, density_at_max: positive floats, the protocol's params (1, 0.01) at f = 0 and f = 1.

    Returns:
        (F,) float64 weights exp((1 - f) log2(density_at_min) + f log2(density_at_max)), f the L1 box coordinate.
    """
    f = _l1_coordinate(face_centroids, bbmin, bbmax)
    lo = np.log2(_positive_float(density_at_min, "density_at_min"))
    hi = np.log2(_positive_float(density_at_max, "density_at_max"))
    return np.exp((1.0 - f) * lo + f * hi)


def striped_face_weights(
    face_centroids: np.ndarray,
    bbmin: np.ndarray,
    bbmax: np.ndarray,
    *,
    layers: int = 30,
    min_density: float = 0.1,
    max_density: float = 10.0,
) -> np.ndarray:
    """Face density weights of the striped variant (``_ddist_minmax_layers``).

    Args:
        face_centroids: (F, 3) float, finite; centroid of each face, inside [bbmin, bbmax].
        bbmin, bbmax: (3,) float; the mesh's bounding box (of all its vertices), with sum(bbmax - bbmin) > 0.
        layers: number of slabs in f, a positive int (30).
        min_density, max_density: positive floats, the densities' geometric range (0.1, 10).

    Returns:
        (F,) float64: the density of the slab min(layers, floor(f * layers) + 1) (1-based) holding each centroid,
        slab densities laid out as the module docstring says.
    """
    f = _l1_coordinate(face_centroids, bbmin, bbmax)
    check("layers", layers, Count)
    lo = _positive_float(min_density, "min_density")
    hi = _positive_float(max_density, "max_density")
    slab = np.minimum(layers - 1, np.floor(f * layers).astype(np.int64))
    return _layer_densities(int(layers), lo, hi)[slab]


def pidx(n_points: int, count: int = 5000, *, rng: np.random.Generator) -> np.ndarray:
    """The evaluation subset: ``count`` distinct indices into a cloud of ``n_points``, in the order drawn.

    Args:
        n_points: cloud size N, a positive int.
        count: subset size, an int in [1, N] (5000 in the protocol).
        rng: the only source of randomness.

    Returns:
        (count,) int64; pidx[j] = i means point i is the j-th evaluation point. Zero-based, distinct, unsorted.
    """
    check("n_points", n_points, Count)
    check("count", count, int_in(1, n_points), f" (n_points = {n_points})")
    _check_rng(rng)
    return rng.choice(int(n_points), size=int(count), replace=False).astype(np.int64)


def _layer_densities(layers: int, lo: float, hi: float) -> np.ndarray:
    """(layers,) slab densities: odd-numbered of the ascending list in order, interleaved with the even ones reversed.

    With an odd count the even list is one short; as in ``sample_mesh.m`` a 0 is prepended to it (so it lands last
    after reversal) and the interleaved list is cut to ``layers`` entries, dropping that 0.
    """
    ascending = 2.0 ** np.linspace(np.log2(lo), np.log2(hi), layers)
    odd, even = ascending[0::2], ascending[1::2]
    if len(odd) > len(even):
        even = np.concatenate([[0.0], even])
    return np.stack([odd, even[::-1]], axis=1).reshape(-1)[:layers]


def _l1_coordinate(face_centroids: np.ndarray, bbmin: np.ndarray, bbmax: np.ndarray) -> np.ndarray:
    """(F,) f = sum(c - bbmin) / sum(bbmax - bbmin), checked to lie in [0, 1] and clipped to it."""
    centroids = as_point_rows(face_centroids, "face_centroids")
    lo = _as_corner(bbmin, "bbmin")
    hi = _as_corner(bbmax, "bbmax")
    extent = float(np.sum(hi - lo))
    if np.any(hi < lo) or not extent > 0:
        raise ValueError(
            f"bbmax must be >= bbmin with a positive L1 extent; got bbmin {lo.tolist()}, bbmax {hi.tolist()}"
        )
    f = (centroids - lo).sum(axis=1) / extent
    if f.min() < -_F_SLACK or f.max() > 1 + _F_SLACK:
        raise ValueError(f"face_centroids must lie inside [bbmin, bbmax]; L1 coordinates span [{f.min()}, {f.max()}]")
    return np.clip(f, 0.0, 1.0)


def _as_corner(corner: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(corner)
    if arr.shape != (3,) or not np.issubdtype(arr.dtype, np.number) or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be a finite numeric array (3,); got {arr.dtype} {arr.shape} {arr.tolist()}")
    return arr.astype(np.float64)


def _nonnegative_float(value: float, name: str) -> float:
    check(name, value, NonNegativeFloat)
    return float(value)


def _positive_float(value: float, name: str) -> float:
    check(name, value, PositiveFloat)
    return float(value)


def _check_rng(rng: np.random.Generator) -> None:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator; got {type(rng).__name__}")
