"""Normal orientation: Hoppe's minimum-spanning-tree propagation and sign correction by a field (docs/method.md §5).

Every function here only chooses a sign per row: each output row is the input row or its negation, with the input's
length (float32).

``orient_mst`` (Hoppe et al. 1992; docs/method.md §5.2): the symmetric kNN graph of the points (edge i-j when j is among
the k nearest neighbours of i or i among those of j) with edge cost 1 - |n_i . n_j| + EDGE_EPSILON, its minimum
spanning forest, and per connected component a seed at its highest point (largest z, ties to the largest index)
whose normal is turned to n_z > 0. Each normal is then flipped when it points against its tree parent's, the parent
already oriented. Hoppe also adds the Euclidean MST edges to the graph; we use the kNN graph alone, so a k too small
for the sampling splits a surface into components that are oriented independently (CGAL's docs suggest k = 18).

``orient_through_cloud`` orients normals known only at some points of a cloud (the evaluation points) over the
graph of the whole cloud: the other points carry ``bridge`` normals (e.g. PCA's), so the tree follows the surface at
the cloud's own spacing instead of jumping across the gaps of a sparse subset (on synth's cup, clean: 117 -> 9
degrees oriented RMSE for PCA normals at 5000 of 100k points).
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import (
    breadth_first_order,
    connected_components,
    minimum_spanning_tree,
)

from pipeline.validation import check, int_in
from stages.ops._checks import check_float_rows, check_points
from stages.ops.knn import KnnIndex

__all__ = ["EDGE_EPSILON", "graph_neighbours", "orient_mst", "orient_through_cloud", "sign_correct"]

# Added to every edge cost: sparse graph routines treat a stored 0 as "no edge", so two exactly parallel normals
# (cost 0) would otherwise drop out of the graph and could split a component. 1e-9 is far below any cost
# difference that matters in float64, so the tree is the one the exact costs give whenever it is unique.
EDGE_EPSILON = 1e-9


def graph_neighbours(points: np.ndarray, k: int) -> np.ndarray:
    """The MST's graph: every point's k nearest neighbours, reusable by calls of ``orient_mst`` on the same points.

    Args:
        points: (N, 3) float32 or float64, finite; the cloud, N >= 2.
        k: neighbours per point, itself excluded, an int in [1, N - 1].

    Returns:
        (N, k) int32: row i holds the ids of point i's k nearest neighbours, nearest first.
    """
    points = check_points(points)
    n = points.shape[0]
    check("k", k, int_in(1, n - 1), f" (N = {n})")
    # Column 0 of an id query is the point itself, so columns 1..k are the k neighbours proper.
    return KnnIndex(points).query(np.arange(n, dtype=np.int64), int(k) + 1).idx[:, 1:]


def orient_through_cloud(cloud: np.ndarray, ids: np.ndarray, normals: np.ndarray, bridge: np.ndarray,
                         k: int = 10, *, neighbours: np.ndarray | None = None) -> np.ndarray:
    """Orient normals known at some points of a cloud by ``orient_mst`` over the whole cloud.

    Args:
        cloud: (N, 3) float, finite; every point of the cloud.
        ids: (P,) distinct integer ids in [0, N); normals[p] belongs to cloud[ids[p]].
        normals: (P, 3) float, finite, no zero rows; the normals to orient, any sign.
        bridge: (N, 3) float, finite, no zero rows; unoriented normals of every cloud point (e.g. PCA's), carried
            by the points that are not in ``ids``.
        k: neighbours per point in the graph.
        neighbours: (N, k) ``graph_neighbours(cloud, k)`` when already computed.

    Returns:
        (P, 3) float32: row p is normals[p] or -normals[p].
    """
    bridge = _check_normals(bridge, check_points(cloud).shape[0])
    ids = np.asarray(ids)
    if ids.ndim != 1 or ids.dtype.kind not in "iu" or len(np.unique(ids)) != len(ids):
        raise ValueError(f"ids must be distinct integer point ids (P,); got {ids.dtype} {ids.shape}")
    normals = _check_normals(normals, len(ids))
    full = bridge.astype(np.float64)
    full[ids] = normals
    return orient_mst(cloud, full, k, neighbours=neighbours)[ids]


def orient_mst(points: np.ndarray, normals: np.ndarray, k: int = 10, *,
               neighbours: np.ndarray | None = None) -> np.ndarray:
    """Consistently orient unoriented normals by propagation along a minimum spanning tree.

    Args:
        points: (N, 3) float32 or float64, finite; the cloud, N >= 2.
        normals: (N, 3) float, finite, no zero rows; normals[i] belongs to points[i], any sign and length.
        k: neighbours per point in the graph (the point itself not counted), an int in [1, N - 1].
        neighbours: (N, k) ``graph_neighbours(points, k)`` when already computed.

    Returns:
        (N, 3) float32: normals[i] or -normals[i]. In every connected component of the kNN graph the highest
        point's normal has n_z > 0 (unless its n_z is exactly 0, when it is kept), and along every tree edge the
        child's normal makes a non-negative dot product with its parent's.
    """
    points = check_points(points)
    normals = _check_normals(normals, points.shape[0])
    n = points.shape[0]
    if neighbours is None:
        neighbours = graph_neighbours(points, k)
    elif neighbours.shape != (n, k):
        raise ValueError(f"neighbours must be graph_neighbours(points, k), shape ({n}, {k}); got {neighbours.shape}")
    unit = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    rows = np.repeat(np.arange(n), k)
    cols = neighbours.ravel().astype(np.int64)
    cost = 1.0 - np.abs(np.einsum("ij,ij->i", unit[rows], unit[cols])) + EDGE_EPSILON
    directed = coo_matrix((cost, (rows, cols)), shape=(n, n)).tocsr()
    # Symmetrise with the maximum, not a sum: an edge found from both ends would otherwise count its cost twice.
    # Both directions carry the same cost, so the maximum is that cost.
    forest = minimum_spanning_tree(directed.maximum(directed.T)).tocoo()

    labels = connected_components(forest, directed=False)[1]
    seeds = _highest_per_component(points[:, 2], labels)
    parent = _tree_parents(forest, seeds, n)

    # flip[i]: whether i's normal must turn relative to its parent's (final) orientation. For a seed the "parent"
    # is the +z direction; for every other point it is its tree parent's raw normal.
    is_seed = parent == n
    safe_parent = np.where(is_seed, 0, parent)
    flip = np.where(is_seed, unit[:, 2] < 0, np.einsum("ij,ij->i", unit, unit[safe_parent]) < 0)
    signs = np.where(_path_parity(parent, flip), -1.0, 1.0)
    return (normals * signs[:, None]).astype(np.float32)


def sign_correct(normals: np.ndarray, field: np.ndarray) -> np.ndarray:
    """Take only the sign from a field: sign(field[i] . normals[i]) * normals[i] (docs/method.md §5.1, "seed use").

    Args:
        normals: (N, 3) float, finite; the normals whose directions are kept.
        field: (N, 3) float, finite; field[i] is an oriented direction at point i (e.g. a gradient field's normal).

    Returns:
        (N, 3) float32: normals[i] where field[i] . normals[i] >= 0, else -normals[i]; a zero dot product (a zero
        row in either, or perpendicular rows) keeps the row's sign.
    """
    normals = check_float_rows(normals, "normals")
    field = check_float_rows(field, "field")
    if field.shape != normals.shape:
        raise ValueError(f"field must have the shape of normals {normals.shape}; got {field.shape}")
    dots = np.einsum("ij,ij->i", normals, field)
    return np.where((dots < 0)[:, None], -normals, normals).astype(np.float32)


def _check_normals(normals: np.ndarray, n: int) -> np.ndarray:
    normals = check_float_rows(normals, "normals")
    if normals.shape[0] != n:
        raise ValueError(f"normals must have one row per point (N = {n}, 3); got {normals.shape}")
    zero = np.flatnonzero(~normals.any(axis=1))
    if zero.size:
        raise ValueError(
            f"normals must have non-zero rows (an edge cost needs a direction); row {int(zero[0])} is zero "
            f"({zero.size} zero rows in all)"
        )
    return normals


def _highest_per_component(z: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(C,) ids, C the number of components: per component label, the point of largest z (ties: the largest id)."""
    # lexsort is stable and sorts by label, then z, then (implicitly) id: each label's run ends at its seed.
    order = np.lexsort((z, labels))
    sorted_labels = labels[order]
    last = np.r_[sorted_labels[1:] != sorted_labels[:-1], True]
    return order[last]


def _tree_parents(forest, seeds: np.ndarray, n: int) -> np.ndarray:
    """(N,) int64 parent of every point in the forest rooted at the seeds; a seed's parent is N.

    A virtual node N joined to every seed turns the forest into one tree, so a single breadth-first search from it
    roots every component at its own seed, instead of one search per component.
    """
    rows = np.concatenate([forest.row, seeds])
    cols = np.concatenate([forest.col, np.full(seeds.shape[0], n)])
    weights = np.concatenate([forest.data, np.ones(seeds.shape[0])])
    tree = coo_matrix((weights, (rows, cols)), shape=(n + 1, n + 1)).tocsr()
    _, predecessors = breadth_first_order(tree, n, directed=False, return_predecessors=True)
    return predecessors[:n].astype(np.int64)


def _path_parity(parent: np.ndarray, flip: np.ndarray) -> np.ndarray:
    """(N,) bool: the XOR of ``flip`` over each point's path up to the virtual root N (the point included).

    This is what flipping children in BFS order computes: a point ends negated iff an odd number of the steps on
    its path to the seed turned it. Pointer doubling gets it in ceil(log2(depth)) vectorised rounds instead of a
    Python loop over points: acc[i] holds the parity from i up to, but excluding, anc[i]; each round appends the
    segment of anc[i] and jumps anc[i] to its own ancestor. The root is its own ancestor with parity 0.
    """
    n = parent.shape[0]
    anc = np.append(parent, n)
    acc = np.append(flip, False)
    while (anc[:n] != n).any():
        acc = acc ^ acc[anc]
        anc = anc[anc]
    return acc[:n]
