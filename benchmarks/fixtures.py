"""Data and a reference implementation that benchmarks measure with and tests check against: points on a sphere, a
synthetic training shape, and the per-point Hoppe BFS that ``orient_mst`` replaces. Tests import them from here, so
the benchmarks depend on the product only."""
from __future__ import annotations

from collections import deque

import numpy as np

from stages.ops.orient_mst import EDGE_EPSILON


def sphere_cloud(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float32 points uniform on the unit sphere."""
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def noisy_sphere_training_shape(n: int, k: int, r: int, q: int = 8, seed: int = 0):
    """A noisy sphere of n points as a training shape: q queries, their k nearest neighbours, one global draw of r
    points, random confidence weights (q,)."""
    from stages.ops.patches import ShapeArrays
    from stages.ops.pca import pca_frames
    from stages.training.stream import TrainingShape

    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    normals = points.astype(np.float32)
    points = (points + rng.normal(scale=0.01, size=points.shape)).astype(np.float32)
    ids = rng.choice(n, q, replace=False).astype(np.int32)
    dist = np.linalg.norm(points[ids][:, None] - points[None], axis=2)
    knn = np.argsort(dist, axis=1)[:, :k].astype(np.int32)
    radius = np.take_along_axis(dist, knn[:, -1:], axis=1)[:, 0].astype(np.float32)
    draws = np.stack([rng.choice(n, r, replace=False) for _ in range(q)])[None].astype(np.int32)
    arrays = ShapeArrays(points, normals, ids, knn, radius, pca_frames(points, knn, radius), draws,
                         dist.max(axis=1).astype(np.float32))
    return TrainingShape(arrays, rng.random(q).astype(np.float32))


def hoppe_loop(points: np.ndarray, normals: np.ndarray, k: int) -> np.ndarray:
    """Slow oracle of ``orient_mst``: the same graph and MST, then per component a queue-driven BFS from its top
    point."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components, minimum_spanning_tree
    from scipy.spatial import cKDTree

    n = len(points)
    unit = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    graph = {}
    for i, row in enumerate(cKDTree(points).query(points, k=k + 1)[1]):
        for j in row[1:]:
            graph[(min(i, j), max(i, j))] = 1.0 - abs(float(unit[i] @ unit[j])) + EDGE_EPSILON
    (rows, cols), costs = zip(*graph.keys()), list(graph.values())
    tree = minimum_spanning_tree(coo_matrix((costs, (rows, cols)), shape=(n, n))).tocoo()
    adjacency = [[] for _ in range(n)]
    for i, j in zip(tree.row, tree.col):
        adjacency[i].append(j)
        adjacency[j].append(i)
    labels = connected_components(tree, directed=False)[1]
    out = normals.astype(np.float64).copy()
    for label in np.unique(labels):
        members = np.flatnonzero(labels == label)
        top = max(members, key=lambda i: (points[i, 2], i))
        if out[top, 2] < 0:
            out[top] = -out[top]
        seen, queue = {top}, deque([top])
        while queue:
            parent = queue.popleft()
            for child in adjacency[parent]:
                if child not in seen:
                    seen.add(child)
                    if out[child] @ out[parent] < 0:
                        out[child] = -out[child]
                    queue.append(child)
    return out.astype(np.float32)
