"""Normal-based point cloud denoising after Lu et al. 2020 (low-rank matrix approximation for geometry filtering):
filter the normals by a low-rank approximation of each neighbourhood's normal matrix, then move every point to
agree with the filtered normals (docs/method.md §11).

``denoise_points`` runs the whole filter (``filter_normals``, then ``update_positions``); ``feature_spread``,
``sharp_features`` and ``plane_distance`` measure the result against a clean cloud.

idx[i, j] = m means point m is the j-th nearest neighbour of point i (j = 0: i itself); there is no fill value
(k <= N). Normals need no consistent orientation: every quantity here is invariant under flipping any normal.

The normal matrix of point j is M_j = normals[idx[j]] (k,3). Its singular values, scaled by 1/sqrt(k), are
s = sqrt(eig(M_j^T M_j / k)) (s1^2 + s2^2 + s3^2 = 1): a flat patch has s ~ (1, e, e) with e the normal noise, a
patch across a sharp edge two large values. Weighted nuclear-norm shrinkage with weights inverse to the values,
s' = max(s - shrink^2 / s, 0), removes the small ones (noise) and keeps the large ones (the edge's two
directions). Row i of the shrunk matrix is P_j n_i with P_j = V diag(s'/s) V^T, and point i, which lies in the
matrices of every j it neighbours, takes the normalised sum of its estimates (sum_j P_j) n_i. A matrix across an
edge keeps rank 2, so noise within the span of the edge's two normals survives it; a normal-similarity weighted
mean over each neighbourhood (a bilateral step, the neighbours' normals flipped to the point's side) then removes
it without averaging across the edge (Lu et al. reach the same by stacking many similar patches into one matrix).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse

from stages.ops._checks import check_float_rows, check_points
from stages.ops.confidence import surface_distance
from stages.ops.knn import KnnIndex

# below this a singular value counts as zero (its direction carries no normal of the patch)
_TINY = 1e-12


class Denoised(NamedTuple):
    """A denoised cloud.

    points: (N, 3) float64, [i] point i's moved position.
    normals: (N, 3) float64 unit, [i] point i's filtered normal, the one its position agrees with.
    """

    points: np.ndarray
    normals: np.ndarray


def _check_idx(idx: np.ndarray, n: int, rows: int | None = None) -> np.ndarray:
    """``idx`` checked: (rows, k) integer ids into n points (rows None: n rows, one per point)."""
    idx = np.asarray(idx)
    rows = n if rows is None else rows
    if idx.ndim != 2 or idx.shape[0] != rows or idx.dtype.kind not in "iu":
        raise ValueError(f"idx must be an integer array ({'Q' if rows != n else n}, k); got {idx.dtype} {idx.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise ValueError(f"idx must hold point ids in [0, {n}); got values in [{idx.min()}, {idx.max()}]")
    return idx


def _gram(normals: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The Gram matrices of every point's normal matrix.

    Args:
        normals: (N, 3) float unit. idx: (Q, k) int neighbour ids.

    Returns:
        (Q, 3, 3) float64: [j] M_j^T M_j / k, M_j = normals[idx[j]].
    """
    rows = normals[idx]
    return np.einsum("nka,nkb->nab", rows, rows) / idx.shape[1]


def _shrink_operators(normals: np.ndarray, idx: np.ndarray, shrink: float) -> np.ndarray:
    """The shrinkage operators of every point's normal matrix (module docstring).

    Args:
        normals: (N, 3) float unit. idx: (N, k) int neighbour ids. shrink: as ``filter_normals``.

    Returns:
        (N, 3, 3) float64: [j] P_j = V diag(s'/s) V^T of M_j = normals[idx[j]].
    """
    eigenvalues, vectors = np.linalg.eigh(_gram(normals, idx))
    s = np.sqrt(np.clip(eigenvalues, 0.0, None))
    safe = np.where(s > _TINY, s, 1.0)
    ratio = np.where(s > _TINY, np.clip(s - shrink ** 2 / safe, 0.0, None) / safe, 0.0)
    return np.einsum("nam,nm,nbm->nab", vectors, ratio, vectors)


def _similarity(normals: np.ndarray, neighbour_normals: np.ndarray, sigma: float) -> np.ndarray:
    """Normal-similarity weights: 1 for parallel normals (either sign), e^(-1/sigma^2) at 90 degrees.

    Args:
        normals: (N, 3) float unit. neighbour_normals: (N, k, 3), [i, j] the normal of point i's j-th neighbour.
        sigma: float > 0.

    Returns:
        (N, k) float64: [i, j] w_ij = exp(-(1 - (n_i . n_j)^2) / sigma^2).
    """
    cos = np.einsum("na,nka->nk", normals, neighbour_normals)
    return np.exp(-(1.0 - cos ** 2) / sigma ** 2)


def _bilateral_mean(normals: np.ndarray, idx: np.ndarray, sigma: float) -> np.ndarray:
    """Each point's neighbours' normals, flipped to its side, averaged with ``_similarity`` weights.

    Args:
        normals: (N, 3) float unit. idx: (N, k) int neighbour ids, idx[i, 0] = i. sigma: float > 0.

    Returns:
        (N, 3) float64 unit: [i] point i's mean.
    """
    neighbour_normals = normals[idx]
    side = np.sign(np.einsum("na,nka->nk", normals, neighbour_normals))
    weights = _similarity(normals, neighbour_normals, sigma) * np.where(side == 0, 1.0, side)
    mean = np.einsum("nk,nka->na", weights, neighbour_normals)
    return mean / np.linalg.norm(mean, axis=1, keepdims=True)  # j = 0 is i itself: the sum never cancels


def filter_normals(normals: np.ndarray, idx: np.ndarray, *, shrink: float = 0.3, iterations: int = 2,
                   sigma: float = 0.35) -> np.ndarray:
    """Low-rank filtered normals, then the bilateral mean (module docstring), ``iterations`` times over the same
    neighbourhoods.

    Args:
        normals: (N, 3) float, nonzero rows (need not be unit or oriented): [i] point i's normal.
        idx: (N, k) int. idx[i, j] = m means point m is i's j-th neighbour (j = 0: i itself).
        shrink: float >= 0, default=0.3; a normalised singular value below ``shrink`` is removed (s' = 0 for
            s <= shrink), so 0 keeps every normal and 0.3 removes normal noise up to about 17 degrees.
        iterations: int >= 0, default=2.
        sigma: float > 0, default=0.35, the bilateral step's normal similarity (weight 1/e at 36 degrees, 3e-4 at
            90).

    Returns:
        (N, 3) float64 unit: [i] point i's filtered normal, on the same side as its input (a dot product >= 0).
    """
    normals = check_float_rows(normals, "normals")
    idx = _check_idx(idx, len(normals))
    if shrink < 0 or iterations < 0 or sigma <= 0:
        raise ValueError(f"shrink and iterations must be >= 0 and sigma > 0; got shrink={shrink}, "
                         f"iterations={iterations}, sigma={sigma}")
    current = _unit(normals)
    n, k = idx.shape
    # membership[i, j] = number of times point i is in idx[j] (once, unless idx repeats it)
    membership = scipy.sparse.csr_matrix((np.ones(n * k), (idx.ravel(), np.repeat(np.arange(n), k))), shape=(n, n))
    for _ in range(iterations):
        operators = _shrink_operators(current, idx, shrink).reshape(len(current), 9)
        # point i is a row of the matrix of every j with i in idx[j]: sum those matrices' operators
        summed = (membership @ operators).reshape(-1, 3, 3)
        estimate = np.einsum("nab,nb->na", summed, current)
        length = np.linalg.norm(estimate, axis=1, keepdims=True)
        # a row every matrix shrinks to nothing keeps its normal (the shrink removed all its patches' structure)
        current = np.where(length > _TINY, estimate / np.where(length > _TINY, length, 1.0), current)
        current = _bilateral_mean(current, idx, sigma)
    return current


def update_positions(points: np.ndarray, normals: np.ndarray, idx: np.ndarray, *, step: float = 0.5,
                     sigma: float = 0.35) -> np.ndarray:
    """One normal-based position step: each point moves toward the tangent planes of its neighbours and its own,

        p_i += step / (2 W_i) sum_j w_ij [((p_j - p_i) . n_j) n_j + ((p_j - p_i) . n_i) n_i],

    w_ij = exp(-(1 - (n_i . n_j)^2) / sigma^2), W_i = sum_j w_ij: a neighbour whose normal differs (across a sharp
    edge) barely pulls, so a point stays on its own side of the edge. The move is along normals only, so points
    do not drift within the surface.

    Args:
        points: (N, 3) float, [i] point i. normals: (N, 3) float unit, [i] its normal.
        idx: (N, k) int as in ``filter_normals``.
        step: float in (0, 1], default=0.5. sigma: float > 0, default=0.35 (w = 1/e at 36 degrees).

    Returns:
        (N, 3) float64: [i] point i's new position.
    """
    offsets = points[idx] - points[:, None, :]
    neighbour_normals = normals[idx]
    weights = _similarity(normals, neighbour_normals, sigma)
    # sum_j w_ij (o_ij . n_j) n_j, and n_i (sum_j w_ij o_ij) . n_i: no (N,k,3) product is formed twice
    along_theirs = np.einsum("nk,nka->na", weights * np.einsum("nka,nka->nk", offsets, neighbour_normals),
                             neighbour_normals)
    along_mine = np.einsum("na,na->n", np.einsum("nk,nka->na", weights, offsets), normals)[:, None] * normals
    return points + step * (along_theirs + along_mine) / (2 * weights.sum(axis=1, keepdims=True))


def denoise_points(points: np.ndarray, normals: np.ndarray, *, k: int = 32, rounds: int = 2,
                   normal_iterations: int = 2, shrink: float = 0.3, position_iterations: int = 20,
                   step: float = 0.5, sigma: float = 0.35) -> Denoised:
    """A cloud denoised by its normals.

    ``rounds`` times: the k nearest neighbours of the current points, the normals filtered over them
    (``filter_normals``), then ``position_iterations`` position steps (``update_positions``) with those normals.

    Args:
        points: (N, 3) float32/float64 finite, [i] point i. normals: (N, 3) float, [i] its normal, any orientation.
        k: int in [2, N], default=32, neighbours per point (itself included). On synth's 100k clouds at 1.2% noise
            the noise spans a 16-neighbourhood: k = 16 (10 steps) leaves 64% of the mean distance to the surface
            with ground-truth normals, k = 32 (20 steps) 24%, at about 2.5 times the time (block_steps100k).
        rounds, normal_iterations, position_iterations: int >= 0.
        shrink, step: as in the two steps. sigma: the normal similarity of both (the bilateral mean and the
            position weights).

    Returns:
        Denoised(points (N, 3) float64, normals (N, 3) float64 unit), as its docstring says.
    """
    points = check_points(points).astype(np.float64)
    normals = check_float_rows(normals, "normals")
    if len(normals) != len(points):
        raise ValueError(f"normals must have one row per point ({len(points)}, 3); got {normals.shape}")
    if not 2 <= k <= len(points):
        raise ValueError(f"k must be an int in [2, N = {len(points)}]; got {k}")
    if not 0 < step <= 1 or sigma <= 0:
        raise ValueError(f"step must be in (0, 1] and sigma > 0; got step={step}, sigma={sigma}")
    current = _unit(normals)
    for _ in range(rounds):
        idx = KnnIndex(points).query(np.arange(len(points)), k).idx
        current = filter_normals(current, idx, shrink=shrink, iterations=normal_iterations, sigma=sigma)
        for _ in range(position_iterations):
            points = update_positions(points, current, idx, step=step, sigma=sigma)
    return Denoised(points, current)


def feature_spread(normals: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """How far each neighbourhood's normals spread: about the squared normal noise (radians) on a smooth patch,
    min(f, 1 - f) on a 90-degree edge whose other side holds a fraction f of the neighbours.

    Args:
        normals: (N, 3) float, any orientation.
        idx: (Q, k) int. idx[q, j] = m means point m is query q's j-th neighbour (the queries may be any Q points,
            e.g. the clean points nearest to a noisy cloud's evaluation points).

    Returns:
        (Q,) float64: [q] the middle eigenvalue of M_q^T M_q / k, M_q = normals[idx[q]], in [0, 0.5].
    """
    normals = _unit(check_float_rows(normals, "normals"))
    idx = _check_idx(idx, len(normals), rows=len(np.asarray(idx)))
    return np.linalg.eigvalsh(_gram(normals, idx))[:, 1]


def sharp_features(normals: np.ndarray, idx: np.ndarray, *, threshold: float = 0.05) -> np.ndarray:
    """Where a neighbourhood holds a sharp feature.

    Args:
        normals, idx: as ``feature_spread``.
        threshold: float in (0, 0.5], default=0.05: a twentieth of the neighbours' normals at 90 degrees to the
            rest, or half of them across a 27-degree edge, or normals spread by about 13 degrees.

    Returns:
        (Q,) bool: [q] whether ``feature_spread`` of neighbourhood q is >= ``threshold``.
    """
    return feature_spread(normals, idx) >= threshold


def plane_distance(points: np.ndarray, clean_points: np.ndarray, clean_normals: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The distance of each point to the clean surface, as |(p - c) . n_c| to the tangent plane of its nearest
    clean point c. The plain distance to the nearest clean point would add the clean cloud's spacing (on a
    20k-point twin of the size of the noise).

    Args:
        points: (Q, 3) float. clean_points: (N, 3) float. clean_normals: (N, 3) float unit, [m] clean point m's.

    Returns:
        distance: (Q,) float64, [q] point q's distance.
        nearest: (Q,) int32. nearest[q] = m means clean point m is the nearest to point q.
    """
    match = surface_distance(points, clean_points)
    offsets = np.asarray(points, np.float64) - clean_points[match.nearest]
    return np.abs(np.einsum("qa,qa->q", offsets, clean_normals[match.nearest])), match.nearest


def _unit(vectors: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(vectors, axis=1, keepdims=True)
    if (length <= _TINY).any():
        raise ValueError(f"normals must be nonzero; row {int(np.flatnonzero(length.ravel() <= _TINY)[0])} is zero")
    return vectors / length
