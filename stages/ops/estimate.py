"""Classical normals of a whole cloud: PCA or n-jet over each point's k nearest neighbours, for ``normals estimate``
and the orientation stage's unoriented input.

Queries are processed in blocks of neighbouring points (the kd-tree's leaf order), one block per thread at a time:
each thread runs its block's kNN and then its normals, so both cores stay busy through the whole job (the tree
query and numpy's gathers and matmuls release the GIL), memory stays bounded, and a progress callback can follow
large clouds. The blocks' order never changes a normal.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from stages.ops.baselines import jet_coefficient_count, jet_normals, pca_normals
from stages.ops.knn import KnnIndex

# Rows per block: measured 2000 / 5000 / 10000 on a 100k cloud at k = 112; small blocks keep the gathered
# neighbourhoods in cache and let the threads' kNN and numpy phases overlap.
BLOCK = 2000


def estimate_normals(points: np.ndarray, method: str = "pca", k: int = 112, degree: int = 2,
                     on_block=None) -> np.ndarray:
    """(N,3) float32 unit normals of points (N,3) by ``pca`` or ``jet`` over each point's k nearest neighbours
    (itself included). ``on_block(done)`` is called after each block of queries."""
    if method not in ("pca", "jet"):
        raise ValueError(f"method must be 'pca' or 'jet'; got {method!r}")
    lowest = 3 if method == "pca" else jet_coefficient_count(degree)
    if not lowest <= k <= len(points):
        raise ValueError(f"k must be in [{lowest}, N={len(points)}] for {method}; got {k}")
    index = KnnIndex(points)
    order = index.locality_order(np.arange(len(points), dtype=np.int32)).astype(np.int32)
    normals = np.empty((len(points), 3), dtype=np.float32)

    def block_normals(ids: np.ndarray) -> int:
        idx = index.query(ids, k, block=len(ids), workers=1).idx
        normals[ids] = (pca_normals(index.points, idx, k) if method == "pca"
                        else jet_normals(index.points, idx, k, degree=degree))
        return len(ids)

    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        for done in pool.map(block_normals, [order[s:s + BLOCK] for s in range(0, len(order), BLOCK)]):
            if on_block is not None:
                on_block(done)
    return normals
