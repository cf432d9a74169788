"""Boundary validation shared by the ops: one wording for every op's failures."""
from __future__ import annotations

import numpy as np


def check_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    """``points`` as an array if it is float32/float64 (N, 3) and finite; else ValueError saying what arrived.

    Args:
        points: the array to check. name: what the error calls it.

    Returns:
        (N, 3) float32 or float64, points itself.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.dtype.kind != "f":
        raise ValueError(f"{name} must be float32 or float64 (N, 3); got {points.dtype} {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError(f"{name} must be finite; got {np.count_nonzero(~np.isfinite(points))} non-finite values")
    return points


def check_float_rows(vectors: np.ndarray, name: str, rows: str = "N") -> np.ndarray:
    """``vectors`` as float64 if it is a finite float (rows, 3) array; else ValueError naming the first bad row.

    Args:
        vectors: the array to check. name: what the error calls it. rows: what the error calls its first dimension.

    Returns:
        (rows, 3) float64.
    """
    vectors = np.asarray(vectors)
    if vectors.ndim != 2 or vectors.shape[1] != 3 or not np.issubdtype(vectors.dtype, np.floating):
        raise ValueError(f"{name} must be a float array ({rows}, 3); got {vectors.dtype} {vectors.shape}")
    if not np.isfinite(vectors).all():
        bad = int(np.flatnonzero(~np.isfinite(vectors).all(axis=1))[0])
        raise ValueError(f"{name} must be finite; row {bad} is {vectors[bad].tolist()}")
    return vectors.astype(np.float64, copy=False)
