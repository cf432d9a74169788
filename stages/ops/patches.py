"""Training and inference batches assembled from one shape's cached arrays by index gathers (docs/method.md §2.3-2.5).

Per shape (all loaded whole):
    points (N,3) f32, normals (N,3) f32 GT (or the CND-corrected targets), ids (Q,) int32 query ids,
    knn (Q,K) int32 neighbours sorted by distance (query first), kth (Q,) f32 K-th distance, frames (Q,3,3) f32,
    global_idx (D,Q,R) int32 eq. 1 draws with -1 fill, dmax (Q,) f32.
A sample is (row q, draw d). ``assemble`` returns, for B samples:
    patch (B,K,3) f32: (points[knn[q]] - p_q) / kth[q] @ frames[q]; the query at the origin, in the unit ball.
    global_sample (B,R,3) f32: (points[global_idx[d,q]] - p_q) / dmax[q] @ frames[q]; -1 slots are zeros.
    normal (B,3) f32: normals[ids[q]] @ frames[q], the target in the patch frame.
    neighbour_normals (B,M,3) f32: normals[knn[q,:M]] @ frames[q].
    frames (B,3,3) f32: to map a prediction n' back to the world frame, n' @ frames[q].T.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from pipeline.validation import check, int_in


@dataclass(frozen=True)
class ShapeArrays:
    """One shape's cached arrays (shapes as the module docstring says)."""

    points: np.ndarray
    normals: np.ndarray
    ids: np.ndarray
    knn: np.ndarray
    kth: np.ndarray
    frames: np.ndarray
    global_idx: np.ndarray
    dmax: np.ndarray

    def __post_init__(self) -> None:
        q = len(self.ids)
        expected = {"points": (None, 3), "normals": (len(self.points), 3), "knn": (q, None), "kth": (q,),
                    "frames": (q, 3, 3), "global_idx": (None, q, None), "dmax": (q,)}
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got)):
                raise ValueError(f"{name} must have shape {shape} (None: any); got {got}")


class Batch(NamedTuple):
    patch: np.ndarray
    global_sample: np.ndarray
    normal: np.ndarray
    neighbour_normals: np.ndarray
    frames: np.ndarray


def assemble(shape: ShapeArrays, rows: np.ndarray, draws: np.ndarray, m: int) -> Batch:
    """The batch of samples (rows[b], draws[b]); m neighbour normals per sample (m <= K)."""
    rows = np.asarray(rows, dtype=np.int64)
    draws = np.asarray(draws, dtype=np.int64)
    if rows.shape != draws.shape or rows.ndim != 1:
        raise ValueError(f"rows and draws must be equal-length 1-D; got {rows.shape} and {draws.shape}")
    if len(rows) and (rows.min() < 0 or rows.max() >= len(shape.ids)):
        raise ValueError(f"rows must be in [0, Q={len(shape.ids)}); got [{rows.min()}, {rows.max()}]")
    if len(draws) and (draws.min() < 0 or draws.max() >= shape.global_idx.shape[0]):
        raise ValueError(f"draws must be in [0, D={shape.global_idx.shape[0]}); got [{draws.min()}, {draws.max()}]")
    check("m", m, int_in(1, shape.knn.shape[1]), f" (K = {shape.knn.shape[1]})")
    frames = shape.frames[rows].astype(np.float32)
    centre = shape.points[shape.ids[rows]][:, None, :]
    neighbours = shape.knn[rows]
    patch = (shape.points[neighbours] - centre) / shape.kth[rows][:, None, None]
    draw_ids = shape.global_idx[draws, rows]
    valid = draw_ids >= 0
    global_sample = (shape.points[np.where(valid, draw_ids, 0)] - centre) / shape.dmax[rows][:, None, None]
    global_sample[~valid] = 0.0
    return Batch(
        patch=(patch @ frames).astype(np.float32),
        global_sample=(global_sample @ frames).astype(np.float32),
        normal=np.einsum("bj,bjk->bk", shape.normals[shape.ids[rows]], frames).astype(np.float32),
        neighbour_normals=(shape.normals[neighbours[:, :m]] @ frames).astype(np.float32),
        frames=frames,
    )
