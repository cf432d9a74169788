"""k nearest neighbours of query points in one cloud, sorted by distance, the query itself first.

``knn(points, queries, k)`` or ``KnnIndex(points).query(queries, k)`` -> ``Neighbours(idx, dist)``, each (Q, k).
Every slot holds a real neighbour because k <= N is required: there is no fill value.

The trees are built once per cloud by ``KnnIndex`` and reused by every query through it; queries run in row
blocks so that the backend's float64/int64 temporaries stay near block * k * 16 bytes. Id queries are visited in
the kd-tree's leaf order (``locality_order``): consecutive queries then walk the same branches and touch the same
points. On a quiet machine this is level with the given order (benchmarks/preprocess.py: op / bare cKDTree 1.00-1.06);
with other jobs on the cores it measured 20-35% faster. Each query's answer does not depend on the order, so the
result is the same array.
"""
from __future__ import annotations

import threading
from typing import NamedTuple

import numpy as np
from pykdtree.kdtree import KDTree
from scipy.spatial import cKDTree

from pipeline.validation import Count, check, int_in
from stages.ops._checks import check_points

# Row block of queries per backend call: at k = 700 the backend's temporaries are 4096 * 700 * 16 B = 46 MB.
DEFAULT_BLOCK = 4096

# Measured by benchmarks/knn_backends.py (reports/benchmarks/knn_backends.json): 100k points on a sphere, 5000 and
# 20000 id queries, 2 shared cores, four runs. pykdtree / cKDTree(workers=-1) time: 0.6-0.9 at k = 16, 0.8-1.25
# at k = 32, 1.05-1.65 at k = 64, 1.15-1.85 at k = 112, 4.8-7.6 at k = 700 (pykdtree keeps a sorted insertion
# list per query, which grows with k). So pykdtree only where it always won; from k = 32 up they tie or cKDTree wins.
PYKDTREE_MAX_K = 16


class Neighbours(NamedTuple):
    """The k nearest neighbours of Q queries.

    idx: (Q, k) int32. idx[q, j] = i means point i is the j-th nearest point to query q (j = 0 nearest); for id
        queries idx[q, 0] is the query's own id, even when a duplicate point also sits at distance 0.
    dist: (Q, k) float32. dist[q, j] is the Euclidean distance (not squared) from query q to idx[q, j],
        non-decreasing along each row; dist[:, -1] is the k-th neighbour distance, the patch radius of
        docs/method.md §2.3.
    """

    idx: np.ndarray
    dist: np.ndarray


def knn_backend(k: int) -> str:
    """The backend ``KnnIndex.query`` uses for k neighbours.

    Args:
        k: the neighbours per query.

    Returns:
        ``"pykdtree"`` for k <= PYKDTREE_MAX_K, else ``"scipy"``.
    """
    return "pykdtree" if k <= PYKDTREE_MAX_K else "scipy"


class KnnIndex:
    """One cloud's kd-trees, each built on first use and reused by later queries.

    Args:
        points: (N, 3) float32 or float64, finite; row i point i. Stored as a float64 copy so that both backends
            rank neighbours by the same float64 distances.
    """

    def __init__(self, points: np.ndarray):
        self.points = np.ascontiguousarray(check_points(points), dtype=np.float64)
        self._trees: dict[str, KDTree | cKDTree] = {}
        self._leaf_rank: np.ndarray | None = None
        self._lock = threading.Lock()

    @property
    def n(self) -> int:
        """N, the number of points in the cloud."""
        return len(self.points)

    def query(self, queries: np.ndarray, k: int, *, block: int = DEFAULT_BLOCK, workers: int = -1) -> Neighbours:
        """The k nearest neighbours of each query, sorted by distance.

        Args:
            queries: (Q,) integer point ids in [0, N), or (Q, 3) float finite positions; row q query q.
            k: int in [1, N]; an id query counts as its own first neighbour.
            block: int >= 1, query rows per backend call (bounds memory, never changes the result).
            workers: threads of a scipy query (-1: every core); pykdtree always uses every OpenMP thread.

        Returns:
            Neighbours(idx (Q, k) int32, dist (Q, k) float32), as its docstring says.
        """
        check("k", k, int_in(1, self.n), f" (N = {self.n})")
        check("block", block, Count)
        ids, positions = self._check_queries(queries)
        backend = knn_backend(k)
        tree = self._tree(backend)
        idx = np.empty((len(positions), k), dtype=np.int32)
        dist = np.empty((len(positions), k), dtype=np.float32)
        order = self.locality_order(ids) if ids is not None and backend == "scipy" else np.arange(len(positions))
        kwargs = {"workers": workers} if backend == "scipy" else {}
        for start in range(0, len(positions), block):
            rows = order[start:start + block]
            block_dist, block_idx = tree.query(positions[rows], k=k, **kwargs)
            block_idx = np.asarray(block_idx, dtype=np.int32).reshape(-1, k)
            if ids is not None:
                _put_query_first(block_idx, ids[rows])
            idx[rows] = block_idx
            dist[rows] = np.asarray(block_dist).reshape(-1, k)
        return Neighbours(idx, dist)

    def locality_order(self, ids: np.ndarray) -> np.ndarray:
        """An order of id queries by the points' places in the scipy tree's leaves.

        Args:
            ids: (Q,) point ids.

        Returns:
            (Q,) int64: order[j] = q means ids[q] is the j-th in leaf order.
        """
        if self._leaf_rank is None:
            self._leaf_rank = np.empty(self.n, dtype=np.int64)
            self._leaf_rank[self._tree("scipy").indices] = np.arange(self.n)
        return np.argsort(self._leaf_rank[ids], kind="stable")

    def _tree(self, backend: str) -> KDTree | cKDTree:
        with self._lock:  # threads may share one index; build each tree once
            if backend not in self._trees:
                self._trees[backend] = KDTree(self.points) if backend == "pykdtree" else cKDTree(self.points)
            return self._trees[backend]

    def _check_queries(self, queries: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
        queries = np.asarray(queries)
        if queries.ndim == 1 and queries.dtype.kind in "iu":
            if len(queries) and (queries.min() < 0 or queries.max() >= self.n):
                raise ValueError(
                    f"queries must be point ids in [0, N); got values in [{queries.min()}, {queries.max()}] "
                    f"(N = {self.n})"
                )
            return queries, self.points[queries]
        if queries.ndim == 2 and queries.shape[1] == 3 and queries.dtype.kind == "f":
            bad = np.count_nonzero(~np.isfinite(queries))
            if bad:
                raise ValueError(f"queries must be finite; got {bad} non-finite values")
            return None, np.ascontiguousarray(queries, dtype=np.float64)
        raise ValueError(
            f"queries must be integer ids (Q,) or float positions (Q, 3); got {queries.dtype} {queries.shape}"
        )


def knn(points: np.ndarray, queries: np.ndarray, k: int, *, block: int = DEFAULT_BLOCK) -> Neighbours:
    """The k nearest neighbours of each query in points: ``KnnIndex(points).query(queries, k, block=block)``.

    Build a ``KnnIndex`` yourself to query one cloud several times without rebuilding its tree.

    Args:
        points: (N, 3) float32 or float64, finite. queries: (Q,) point ids or (Q, 3) positions. k: in [1, N].
        block: query rows per backend call.

    Returns:
        Neighbours(idx (Q, k) int32, dist (Q, k) float32).
    """
    return KnnIndex(points).query(queries, k, block=block)


def _put_query_first(idx: np.ndarray, ids: np.ndarray) -> None:
    """Make idx[:, 0] the query id in place; rows stay sorted because the query's own distance is 0.

    A tree returns duplicates at distance 0 in any order. Where the query is in the row at slot j > 0, slots 0..j
    all hold distance 0, so swapping slots 0 and j keeps the order. Where more than k - 1 duplicates pushed the
    query out of the row, every slot holds distance 0: shift the row right by one, dropping the last slot.

    Args:
        idx: (B, k) int32 neighbour ids, rows sorted by distance. ids: (B,) the rows' query ids.
    """
    # Only rows whose first slot is not the query need a look; on a cloud without duplicates there are none.
    rows = np.flatnonzero(idx[:, 0] != ids)
    hit = idx[rows] == ids[rows, None]
    found = hit.any(axis=1)
    swap = rows[found]
    idx[swap, hit[found].argmax(axis=1)] = idx[swap, 0]
    idx[swap, 0] = ids[swap]
    missing = rows[~found]
    idx[missing, 1:] = idx[missing, :-1]
    idx[missing, 0] = ids[missing]
