"""Classical normals of a whole cloud: PCA or n-jet over each point's k nearest neighbours, for ``normals estimate``
and the orientation stage's unoriented input.

The kNN of every point comes one of two ways, and both give the same neighbour sets (up to ties at the k-th
distance), so the same normals:

- clouds with N * k <= ``ONE_SHOT_ENTRIES``: one nanoflann query of all points (point-cloud-utils, every core),
  with the queries in Morton order so that consecutive ones touch the same tree branches and points. On
  armadillo100k at k = 112 this kNN, tree build included, took 0.85 of the CPU time of the cKDTree blocks below;
  the normals then run in row blocks on every core.
- larger clouds: blocks of neighbouring queries (the cKDTree's leaf order), one block per thread at a time: each
  thread runs its block's kNN (``KnnIndex``) and then its normals, so both cores stay busy through the whole job
  and memory stays bounded whatever N is. point-cloud-utils builds its tree anew on every call, so it cannot be
  asked block by block without rebuilding the tree each time.

Either way a progress callback follows the row blocks, and their order never changes a normal.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

from stages.ops.baselines import jet_coefficient_count, jet_normals, pca_normals, planeless_neighbourhoods
from stages.ops.knn import KnnIndex

# Rows per block: measured 2000 / 5000 / 10000 on a 100k cloud at k = 112; small blocks keep the gathered
# neighbourhoods in cache and let the threads' kNN and numpy phases overlap.
BLOCK = 2000

# Neighbour entries N * k up to which the kNN is one nanoflann call: point-cloud-utils returns int64 ids and
# float64 distances for all of them at once, 16 bytes an entry, so at most 256 MiB (N = 149796 at k = 112).
ONE_SHOT_ENTRIES = 1 << 24


class CheckedNormals(NamedTuple):
    """Normals and where they mean nothing.

    normals: (N, 3) float32, as ``estimate_normals``: [i] point i's unit normal.
    planeless: (N,) bool. planeless[i] is True where point i's neighbourhood has no plane
        (``planeless_neighbourhoods``), so normals[i] is arbitrary.
    """

    normals: np.ndarray
    planeless: np.ndarray


def estimate_normals(points: np.ndarray, method: str = "pca", k: int = 112, degree: int = 2,
                     on_block=None) -> np.ndarray:
    """Unit normals of a whole cloud by PCA or n-jet over each point's k nearest neighbours (itself included).

    Args:
        points: (N, 3) float32 or float64, finite.
        method: ``pca`` or ``jet``.
        k: neighbours per point, in [3, N] for pca, [jet_coefficient_count(degree), N] for jet.
        degree: the jet's degree (jet only).
        on_block: None, or called as on_block(done) after each block of points with its row count.

    Returns:
        (N, 3) float32: [i] point i's unit normal, unoriented, largest-magnitude component positive.
    """
    return _estimate(points, method, k, degree, on_block, None)


def estimate_normals_checked(points: np.ndarray, method: str = "pca", k: int = 112, degree: int = 2,
                             on_block=None) -> CheckedNormals:
    """``estimate_normals`` and which points' neighbourhoods have no plane, from the same neighbour sets.

    Args:
        points, method, k, degree, on_block: as ``estimate_normals``.

    Returns:
        CheckedNormals(normals (N, 3) float32, planeless (N,) bool), as its docstring says.
    """
    planeless = np.empty(len(points), dtype=bool)
    return CheckedNormals(_estimate(points, method, k, degree, on_block, planeless), planeless)


def _estimate(points: np.ndarray, method: str, k: int, degree: int, on_block, planeless: np.ndarray | None):
    """``estimate_normals``'s normals (N, 3) float32; ``planeless`` (N,) bool, where given, set for every point."""
    if method not in ("pca", "jet"):
        raise ValueError(f"method must be 'pca' or 'jet'; got {method!r}")
    lowest = 3 if method == "pca" else jet_coefficient_count(degree)
    if not lowest <= k <= len(points):
        raise ValueError(f"k must be in [{lowest}, N={len(points)}] for {method}; got {k}")
    index = KnnIndex(points)
    normals = np.empty((len(points), 3), dtype=np.float32)

    def fit(ids: np.ndarray, idx: np.ndarray) -> int:
        normals[ids] = (pca_normals(index.points, idx, k) if method == "pca"
                        else jet_normals(index.points, idx, k, degree=degree))
        if planeless is not None:
            planeless[ids] = planeless_neighbourhoods(index.points, idx, k)
        return len(ids)

    if index.n * k <= ONE_SHOT_ENTRIES:
        order, idx = nanoflann_knn(index.points, k)

        def block(start: int) -> int:
            return fit(order[start:start + BLOCK], idx[start:start + BLOCK].astype(np.int32))
    else:
        order = index.locality_order(np.arange(index.n, dtype=np.int32)).astype(np.int32)

        def block(start: int) -> int:
            ids = order[start:start + BLOCK]
            return fit(ids, index.query(ids, k, block=len(ids), workers=1).idx)

    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        for done in pool.map(block, range(0, index.n, BLOCK)):
            if on_block is not None:
                on_block(done)
    return normals


def nanoflann_knn(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest neighbours of every point, by one exact nanoflann query (point-cloud-utils) on every core.

    Distances are float64, as cKDTree's, so each row holds the same set as ``KnnIndex.query`` up to points tied at
    the k-th distance; tied points may come in another order, and a duplicate of a point may come before it.
    Neither changes a PCA or jet normal beyond float32 rounding (a duplicate has the query's own coordinates). The
    ``knn`` stage, whose rows are stored and must keep cKDTree's exact order, never uses this.

    Args:
        points: (N, 3) float64, C-contiguous, finite. k: in [1, N].

    Returns:
        order: (N,) int64, the point ids in Morton order.
        idx: (N, k) int64. idx[i, j] is the id of the j-th nearest point to point order[i] (j = 0 nearest).
    """
    import point_cloud_utils as pcu  # imported here: its start-up is a quarter of a second

    # Morton order of a 1024^3 grid over the bounding cube: consecutive queries are neighbours in space, which
    # makes this query 1.3x faster than in the file's own order on armadillo100k (whose rows are shuffled).
    low = points.min(axis=0)
    span = float((points.max(axis=0) - low).max()) or 1.0
    cells = ((points - low) * (1023 / span)).astype(np.int64)
    order = np.argsort(pcu.morton_encode(cells, num_threads=1), kind="stable")
    _, idx = pcu.k_nearest_neighbors(points[order], points, k, squared_distances=True,
                                     num_threads=os.cpu_count() or 1)
    return order, idx.reshape(len(points), k)  # k = 1 comes back as (N,)
