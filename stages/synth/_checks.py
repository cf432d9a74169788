"""Boundary validation shared by the generator modules."""
from __future__ import annotations

import numpy as np


def as_point_rows(array: np.ndarray, name: str, rows: str = "N") -> np.ndarray:
    """``array`` as float64 if it is a non-empty, finite, numeric (rows, 3) array; else ValueError naming the first
    bad row."""
    arr = np.asarray(array)
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.issubdtype(arr.dtype, np.number) or len(arr) == 0:
        raise ValueError(f"{name} must be a non-empty numeric array ({rows}, 3); got {arr.dtype} {arr.shape}")
    arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"{name} must be finite; row {bad} is {arr[bad].tolist()}")
    return arr
