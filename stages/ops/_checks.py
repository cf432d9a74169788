"""Boundary validation shared by the ops: one wording for every op's failures."""
from __future__ import annotations

import numpy as np


def check_points(points: np.ndarray) -> np.ndarray:
    """``points`` as an array if it is float32/float64 (N, 3) and finite; else ValueError saying what arrived."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.dtype.kind != "f":
        raise ValueError(f"points must be float32 or float64 (N, 3); got {points.dtype} {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError(f"points must be finite; got {np.count_nonzero(~np.isfinite(points))} non-finite values")
    return points
