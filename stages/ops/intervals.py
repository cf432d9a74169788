"""Spread over training seeds and paired bootstrap intervals for comparing two trained methods.

``seed_mean_std`` summarises S seeds' results; ``paired_bootstrap`` compares two methods' per-shape errors.
S: training seeds; H: test shapes. ``a[s, h]`` and ``b[s, h]`` are the per-shape unoriented RMSE (degrees) of two
methods on test shape h, both trained under seed s: row s of ``a`` is paired with row s of ``b``, column h with column
h, so the caller passes only the seeds both methods were trained under.

Definition. The statistic is the mean over seeds and shapes of d = a - b (negative: ``a`` has the lower error). Its
interval is a two-way paired bootstrap: each resample draws H shapes with replacement and, independently, S seeds with
replacement, and takes the mean of d over the drawn seed x shape grid, so both the shapes' variety and the seeds'
(training noise) widen the interval; a seed or shape drawn twice counts twice. The interval is the percentile interval
of the resampled statistics at ``level`` (low: the (1 - level)/2 quantile, high: the (1 + level)/2 quantile, numpy's
linear interpolation), and the difference is ``shown`` when the interval excludes 0. With S = 1 it reduces to the
usual paired bootstrap over shapes; it cannot say how another seed would move the difference.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SeedSummary", "PairedInterval", "seed_mean_std", "paired_bootstrap"]

# resamples per vectorised block: the (chunk, S) and (chunk, H) count matrices stay a few MB for H in the thousands
_CHUNK = 1000


@dataclass(frozen=True)
class SeedSummary:
    """Results summarised over the seed axis.

    mean: float64 of one seed's values' shape, the mean over the S seeds.
    std: float64, the same shape, the sample standard deviation over them (ddof=1; NaN for one seed).
    """

    mean: np.ndarray
    std: np.ndarray


@dataclass(frozen=True)
class PairedInterval:
    """A difference of two methods with its interval.

    difference: the mean of a - b over seeds and shapes. low, high: its percentile interval at ``level``.
    level: the interval's coverage. shown: whether the interval excludes 0.
    """

    difference: float
    low: float
    high: float
    level: float
    shown: bool


def seed_mean_std(values: np.ndarray) -> SeedSummary:
    """Mean and sample standard deviation (ddof=1) over axis 0.

    Args:
        values: (S, ...) float, S >= 1 seeds; values[s] is seed s's result (a number, a table row, ...).

    Returns:
        SeedSummary of two float64 arrays of shape values.shape[1:]; std is NaN everywhere when S = 1 (one seed has
        no spread), not numpy's warning.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim < 1 or values.shape[0] < 1:
        raise ValueError(f"values must be (S, ...) with S >= 1 seeds; got shape {values.shape}")
    mean = values.mean(axis=0)
    std = values.std(axis=0, ddof=1) if values.shape[0] > 1 else np.full(values.shape[1:], np.nan)
    return SeedSummary(mean, std)


def paired_bootstrap(a: np.ndarray, b: np.ndarray, *, resamples: int = 10_000, seed: int = 0,
                     level: float = 0.95) -> PairedInterval:
    """The mean of a - b over seeds and shapes with its two-way paired bootstrap interval (module docstring).

    Args:
        a: (S, H) float, finite; per-shape RMSE of the first method, row s trained under seed s, column h test shape h.
        b: (S, H) float, finite; the second method's, paired with ``a`` row by row and column by column.
        resamples: number of bootstrap resamples (>= 1).
        seed: seed of the numpy Generator drawing the resamples; the same seed gives the same interval.
        level: coverage of the percentile interval, in (0, 1).

    Returns:
        PairedInterval(difference, low, high, level, shown), plain floats and a bool.
    """
    a, b = np.asarray(a), np.asarray(b)
    for name, x in (("a", a), ("b", b)):
        if x.ndim != 2 or 0 in x.shape or x.dtype.kind not in "fiu":
            raise ValueError(f"{name} must be a numeric (S, H) array with S, H >= 1; got {x.dtype} {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError(f"{name} must be finite; got {np.count_nonzero(~np.isfinite(x))} non-finite values")
    if a.shape != b.shape:
        raise ValueError(f"a and b must pair seed by seed and shape by shape; got a {a.shape}, b {b.shape}")
    if not isinstance(resamples, (int, np.integer)) or resamples < 1:
        raise ValueError(f"resamples must be an int >= 1; got {resamples!r}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1); got {level!r}")
    d = a.astype(np.float64) - b.astype(np.float64)
    seeds, shapes = d.shape
    rng = np.random.default_rng(seed)
    statistics = np.empty(resamples)
    for start in range(0, resamples, _CHUNK):
        n = min(_CHUNK, resamples - start)
        seed_counts = _draw_counts(rng, n, seeds)
        shape_counts = _draw_counts(rng, n, shapes)
        # the mean over the drawn seed x shape grid is (seed counts) @ d @ (shape counts) / (S H): no (n, S, H) grid
        statistics[start:start + n] = ((seed_counts @ d) * shape_counts).sum(axis=1) / (seeds * shapes)
    low, high = np.quantile(statistics, [(1 - level) / 2, (1 + level) / 2])
    return PairedInterval(float(d.mean()), float(low), float(high), float(level), bool(low > 0 or high < 0))


def _draw_counts(rng: np.random.Generator, n: int, size: int) -> np.ndarray:
    """How often each item is drawn in bootstrap resamples.

    Args:
        rng: the generator. n: resamples. size: items, each resample drawing ``size`` with replacement.

    Returns:
        (n, size) float64: [r, i] how often item i is drawn in resample r.
    """
    drawn = rng.integers(0, size, size=(n, size)) + size * np.arange(n)[:, None]
    return np.bincount(drawn.ravel(), minlength=n * size).reshape(n, size).astype(np.float64)
