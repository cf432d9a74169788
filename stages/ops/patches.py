"""Training and inference batches assembled from one shape's cached arrays by index gathers (docs/method.md §2.3-2.5).

A shape's arrays (``ShapeArrays``, loaded whole) give samples (row q, draw d); a ``Batch`` holds B of them.

``PatchSource`` holds shapes' arrays as torch tensors on one device (the CUDA device in training, so that a batch is
a few index operations there), every shape's ids offset into the concatenation, so a batch of samples from any mix
of shapes is one set of gathers: each point a 16-byte item (x, y, z, 0), one gather moving the batch's B x L
points, its subtraction of the query writing them channel-first (3, B, L), where the division and the frame product
are passes over contiguous rows, and a last pass writing (B, L, 3). ``assemble`` is one shape's batch as NumPy
arrays.

The bits are NumPy's float32 ``(p - p_q) / kth @ frames`` on OpenBLAS, the reference the tests emulate: the
subtraction and division are IEEE float32 ops; a product of M >= 2 rows with a frame is BLAS sgemm's, per
output entry fma(x2, f2k, fma(x1, f1k, fma(x0, f0k, +0))), which torch's ``addcmul`` computes as one fused
multiply-add per term in its FMA-capable CPU kernels (AVX2 here; ATEN_CPU_CAPABILITY=default has none, and the bits
then differ by an ulp) and, as nvcc contracts it, on CUDA (not checked on a GPU); the target normal, and the
neighbour normals at M = 1 (sgemv), are summed without fusion, ((0 + x0 f0k) + x1 f1k) + x2 f2k, as ``np.einsum``
does. Every op is elementwise, so the bits depend on neither the thread count nor the batch's make-up, and on the
torch build (in the train and predict keys) rather than on NumPy's BLAS. tests/stages/ops/test_patches.py checks
them against an exactly rounded emulation.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from pipeline.validation import check, int_in


@dataclass(frozen=True)
class ShapeArrays:
    """One shape's cached arrays, checked against each other's shapes.

    points: (N, 3) float32, row i point i.
    normals: (N, 3) float32, row i point i's GT normal (or its CND-corrected target).
    ids: (Q,) int32, ids[q] the point id of query q.
    knn: (Q, K) int32. knn[q, j] = i means point i is the j-th nearest neighbour of query q (j = 0 the query).
    kth: (Q,) float32, kth[q] the distance to query q's K-th neighbour.
    frames: (Q, 3, 3) float32, frames[q] query q's PCA frame U (columns the principal directions).
    global_idx: (D, Q, R) int32. global_idx[d, q, j] = i means point i is the j-th of query q's eq. 1 draw d; -1 fill
        where N < R.
    dmax: (Q,) float32, dmax[q] query q's distance to the farthest point.
    """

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
    """B samples' network inputs, in the patch frame: NumPy from ``assemble``, torch tensors on the source's device
    from ``PatchSource.batch``. For sample b of (query q, draw d), with p_q = points[ids[q]]:

    patch: (B, K, 3) float32. patch[b, j] = (points[knn[q, j]] - p_q) / kth[q] @ frames[q]: the query at the origin,
        in the unit ball.
    global_sample: (B, R, 3) float32. global_sample[b, j] = (points[global_idx[d, q, j]] - p_q) / dmax[q] @
        frames[q]; -1 slots are zeros.
    normal: (B, 3) float32, normals[ids[q]] @ frames[q], the target in the patch frame.
    neighbour_normals: (B, M, 3) float32, [b, j] normals[knn[q, j]] @ frames[q].
    frames: (B, 3, 3) float32, frames[q]: a prediction n' maps back to the world frame as n' @ frames[q].T.
    """

    patch: np.ndarray
    global_sample: np.ndarray
    normal: np.ndarray
    neighbour_normals: np.ndarray
    frames: np.ndarray


class PatchSource:
    """Shapes' arrays as torch tensors on one device; ``batch`` assembles samples of any of them. Memory: a copy of
    every array, the index arrays int32.

    Args:
        shapes: one or more ShapeArrays of one K and one R; shape s is index s of ``batch``.
        device: the torch device the tensors live on.
    """

    def __init__(self, shapes: Sequence[ShapeArrays], device="cpu"):
        import torch

        if not shapes:
            raise ValueError("a PatchSource needs at least one shape")
        k = {s.knn.shape[1] for s in shapes}
        r = {s.global_idx.shape[2] for s in shapes}
        if len(k) != 1 or len(r) != 1:
            raise ValueError(f"shapes must share K and R; got K in {sorted(k)}, R in {sorted(r)}")
        self.k, self.r = k.pop(), r.pop()
        self.queries = np.array([len(s.ids) for s in shapes], dtype=np.int64)
        self.draws = np.array([s.global_idx.shape[0] for s in shapes], dtype=np.int64)
        self.query_offset = np.concatenate([[0], np.cumsum(self.queries)[:-1]])
        self.draw_offset = np.concatenate([[0], np.cumsum(self.draws * self.queries)[:-1]])
        # a shape with fewer points than R has -1 slots (all its rows do; docs/method.md §2.4)
        self.padded = np.array([bool((s.global_idx < 0).any()) for s in shapes])
        point_offset = np.concatenate([[0], np.cumsum([len(s.points) for s in shapes])[:-1]]).astype(np.int32)

        def put(parts, dtype):
            return torch.from_numpy(np.concatenate(parts).astype(dtype, copy=False)).to(device)

        def quads(parts):
            """Rows as 16-byte items, which one gather moves twice as fast as three 4-byte gathers.

            Args:
                parts: (N_s, 3) float32 arrays.

            Returns:
                (sum N_s,) complex128 on the device: [i] row i's 3 floats and a zero.
            """
            rows = np.zeros((sum(len(p) for p in parts), 4), dtype=np.float32)
            rows[:, :3] = np.concatenate(parts)
            return torch.from_numpy(rows.view(np.complex128)[:, 0]).to(device)

        self.device = torch.device(device)
        self.points = quads([s.points for s in shapes])
        self.normals = quads([s.normals for s in shapes])
        self.ids = put([s.ids.astype(np.int64) + o for s, o in zip(shapes, point_offset)], np.int64)
        self.knn = put([s.knn + o for s, o in zip(shapes, point_offset)], np.int32)
        self.kth = put([s.kth for s in shapes], np.float32)
        self.dmax = put([s.dmax for s in shapes], np.float32)
        self.frames = put([s.frames for s in shapes], np.float32)
        self.global_idx = put([np.where(s.global_idx >= 0, s.global_idx + o, -1).reshape(-1, self.r)
                               for s, o in zip(shapes, point_offset)], np.int32)

    def batch(self, shape: np.ndarray, rows: np.ndarray, draws: np.ndarray, m: int) -> Batch:
        """B samples as tensors on the device.

        Args:
            shape: (B,) int, [b] sample b's shape (its index in ``shapes``).
            rows: (B,) int, [b] sample b's query row q in that shape, in [0, Q).
            draws: (B,) int, [b] its draw d, in [0, D).
            m: neighbour normals per sample, in [1, K].

        Returns:
            Batch, as its docstring says, M = m.
        """
        import torch

        shape, rows, draws = (np.asarray(a, dtype=np.int64) for a in (shape, rows, draws))
        if not shape.shape == rows.shape == draws.shape or rows.ndim != 1:
            raise ValueError(f"shape, rows and draws must be equal-length 1-D; got {shape.shape}, {rows.shape} "
                             f"and {draws.shape}")
        if len(shape) and (shape.min() < 0 or shape.max() >= len(self.queries)):
            raise ValueError(f"shape must be in [0, {len(self.queries)}); got [{shape.min()}, {shape.max()}]")
        for name, values, limit, letter in (("rows", rows, self.queries, "Q"), ("draws", draws, self.draws, "D")):
            bad = (values < 0) | (values >= limit[shape])
            if bad.any():
                b = int(np.flatnonzero(bad)[0])
                raise ValueError(f"{name} must be in [0, {letter}={limit[shape[b]]}) of shape {shape[b]}; "
                                 f"got {values[b]}")
        check("m", m, int_in(1, self.k), f" (K = {self.k})")
        q = torch.from_numpy(self.query_offset[shape] + rows).to(self.device)
        drawn = torch.from_numpy(self.draw_offset[shape] + draws * self.queries[shape] + rows).to(self.device)
        frames = self.frames.index_select(0, q)
        ids = self.ids.index_select(0, q)[:, None]
        centre = _gather(self.points, ids)
        neighbours = self.knn.index_select(0, q)
        patch = _gather(self.points, neighbours, centre).div_(self.kth.index_select(0, q)[:, None])
        draw_ids = self.global_idx.index_select(0, drawn)
        if self.padded[shape].any():
            valid = draw_ids >= 0
            sample = _gather(self.points, draw_ids.clamp(min=0), centre)
            sample.masked_fill_(~valid, 0.0)
        else:
            sample = _gather(self.points, draw_ids, centre)
        sample.div_(self.dmax.index_select(0, q)[:, None])
        close = _gather(self.normals, neighbours[:, :m])
        return Batch(patch=_turn(patch, frames), global_sample=_turn(sample, frames),
                     normal=_turn(_gather(self.normals, ids), frames, fused=False)[:, 0],
                     neighbour_normals=_turn(close, frames, fused=m > 1), frames=frames)


def patch_ranks(k: int, reach: int) -> np.ndarray:
    """The neighbour ranks of a K-point patch that reaches to its query's ``reach`` x K nearest points: the nearest
    K - K // 2 whole, then K // 2 spread evenly over the ranks after them up to reach x K - 1, so that the network sees
    the surface near the query at full density and, sparser, as far as a wide PCA would (docs/method.md §2.3).

    Args:
        k: K, points per patch, >= 2. reach: >= 1; 1 gives the K nearest, ranks 0..K-1.

    Returns:
        (K,) int64, strictly increasing: [j] the rank (0 the query) of patch row j among the query's neighbours.
    """
    check("k", k, int_in(2, None))
    check("reach", reach, int_in(1, None))
    near = k - k // 2
    far = np.round(np.linspace(near, reach * k - 1, k - near)).astype(np.int64)
    return np.concatenate([np.arange(near, dtype=np.int64), far])


def _gather(quads, idx, centre=None):
    """Points gathered channel-first, so that the passes after it run over contiguous rows.

    Args:
        quads: (N,) ``PatchSource`` quads, item i point i. idx: (B, L) int ids. centre: (3, B, 1) float32 or None.

    Returns:
        (3, B, L) float32: [a, b, j] coordinate a of point idx[b, j], minus centre[a, b] if given.
    """
    import torch

    rows = quads.index_select(0, idx.reshape(-1)).view(torch.float32).view(*idx.shape, 4)[..., :3].permute(2, 0, 1)
    out = torch.empty(rows.shape, dtype=torch.float32, device=quads.device)
    return torch.sub(rows, centre, out=out) if centre is not None else out.copy_(rows)


def _turn(x, frames, fused=True):
    """Rows turned into their frames, rounded as BLAS rounds it: fused, sgemm's
    fma(x2, f2k, fma(x1, f1k, fma(x0, f0k, +0))); else ((0 + x0 f0k) + x1 f1k) + x2 f2k (np.einsum, sgemv).
    Both start from +0, so an all-zero row turns to +0, not -0 (the +0 is added in the last pass).

    Args:
        x: (3, B, L) float32, [a, b, j] coordinate a of row j of sample b. frames: (B, 3, 3) float32.
        fused: the sgemm rounding (True) or the sgemv one.

    Returns:
        (B, L, 3) float32 contiguous: [b, j] x[:, b, j] @ frames[b].
    """
    import torch

    f = frames.permute(1, 2, 0).unsqueeze(3)  # (j, k, B, 1)
    total = x[0] * f[0]
    for j in (1, 2):
        if fused:
            total.addcmul_(x[j], f[j])
        else:
            total += x[j] * f[j]
    out = torch.empty((*x.shape[1:], 3), dtype=torch.float32, device=x.device)
    if x.device.type == "cpu":  # NumPy's strided writes run about twice as fast as torch's here
        for k in range(3):
            np.add(total[k].numpy(), np.float32(0), out=out.numpy()[..., k])
    else:
        torch.add(total.permute(1, 2, 0), 0.0, out=out)
    return out


def assemble(shape: ShapeArrays, rows: np.ndarray, draws: np.ndarray, m: int) -> Batch:
    """A batch of one shape's samples as NumPy arrays. A caller assembling many batches keeps one ``PatchSource``
    instead (this copies the shape's arrays).

    Args:
        shape: the shape's arrays.
        rows: (B,) int, [b] sample b's query row q, in [0, Q). draws: (B,) int, [b] its draw d, in [0, D).
        m: neighbour normals per sample, in [1, K].

    Returns:
        Batch, as its docstring says, M = m.
    """
    rows = np.asarray(rows, dtype=np.int64)
    draws = np.asarray(draws, dtype=np.int64)
    if rows.shape != draws.shape or rows.ndim != 1:
        raise ValueError(f"rows and draws must be equal-length 1-D; got {rows.shape} and {draws.shape}")
    if len(rows) and (rows.min() < 0 or rows.max() >= len(shape.ids)):
        raise ValueError(f"rows must be in [0, Q={len(shape.ids)}); got [{rows.min()}, {rows.max()}]")
    if len(draws) and (draws.min() < 0 or draws.max() >= shape.global_idx.shape[0]):
        raise ValueError(f"draws must be in [0, D={shape.global_idx.shape[0]}); got [{draws.min()}, {draws.max()}]")
    batch = PatchSource([shape]).batch(np.zeros_like(rows), rows, draws, m)
    return Batch(*(t.numpy() for t in batch))
