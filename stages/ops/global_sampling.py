"""Global samples of a cloud per query point (seed eq. 1 as docs/method.md §2.4 resolves it), by exponential keys.

In:  points (N, 3) float32/float64, the whole cloud; queries (Q,) integer point ids; r = r', the sample size
     (1200); draws D; seed, the shape's seed entropy.
Out: ``GlobalSample(idx, dmax, r_set)``:
     idx (D, Q, r) int32. idx[d, q, j] = i means point i was the j-th point drawn for query q in draw d
       (j = 0 drawn first). Each row holds r distinct ids and always the query. When N < r a row is a random
       permutation of all N points followed by -1 in slots N..r-1 (docs/method.md §2.4 pads with 0, a real id; -1 cannot be).
     dmax (Q,) float32, d_max of each query: its distance to the farthest point of the cloud.
     r_set (D, Q, m) int32, m = int(r / 1.5). r_set[d, q, j] = i means point i is in the random set R of query q
       in draw d, so its weight was set to 1. All -1 when N < r (no weighted draw happens).

Per query and draw, with d_j = ||p_j - p_query|| and the weights
    g_j = clip(1 - 1.5 d_j / dmax, 0.05, 1), then g_j = 1 for j in R (m uniform distinct ids),
the r ids are drawn sequentially without replacement with probability proportional to g among the ids not yet
drawn. The draw uses exponential keys: key_j = E_j / g_j with E_j ~ Exp(1), the r smallest keys in increasing
order (Efraimidis-Spirakis); this has exactly the law of the sequential draw. If the query was not drawn it
replaces slot 0. ``sampling_weights`` rebuilds g from (points, query, dmax, R) bit for bit, for inspection.

Randomness: query q's row in draw d comes from ``query_rng(seed, d, queries[q])`` alone, so a row never depends
on the block size, on D, or on which other queries are asked for (and a repeated query id repeats its row).
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Annotated, Literal, NamedTuple

import numpy as np
from annotated_types import MinLen

from pipeline.interrupts import check_interrupted
from pipeline.validation import Count, NonNegativeFloat, NonNegativeInt, check, int_in
from stages.ops._checks import check_points

# -1 asks for one thread per core
_WORKERS = Literal[-1] | Count
_SEED_SEQUENCE = Annotated[tuple[NonNegativeInt, ...], MinLen(1)]

# Queries per vectorised block of distances and weights: two (block, N) float64 arrays, 13 MB each at block = 16
# and N = 100k. The draw itself runs row by row on 100k-element arrays, so wider blocks gain nothing.
DEFAULT_BLOCK = 16

# docs/method.md §2.4: weights fall by 1.5 per d_max, floored at 0.05; R holds int(r / 1.5) ids (§9.1).
FALLOFF = 1.5
FLOOR = 0.05


class GlobalSample(NamedTuple):
    """idx (D, Q, r) int32 drawn ids, -1 fill; dmax (Q,) float32; r_set (D, Q, m) int32 ids given weight 1."""

    idx: np.ndarray
    dmax: np.ndarray
    r_set: np.ndarray


def random_set_size(r: int) -> int:
    """m = int(r / 1.5), the size of the random set R for a sample of r ids (800 for r = 1200)."""
    return int(r / FALLOFF)


def query_rng(seed: int | Sequence[int], draw: int, query: int) -> np.random.Generator:
    """The generator behind one query's row in one draw: ``np.random.default_rng([*seed, draw, query])``.

    seed: a non-negative int or a non-empty sequence of them. draw, query: ints >= 0.
    """
    entropy = _check_seed(seed)
    check("draw", draw, NonNegativeInt)
    check("query", query, NonNegativeInt)
    return _rng(entropy, draw, query)


def global_sample(
    points: np.ndarray,
    queries: np.ndarray,
    r: int = 1200,
    *,
    draws: int = 1,
    seed: int | Sequence[int] = 0,
    block: int = DEFAULT_BLOCK,
    workers: int = -1,
) -> GlobalSample:
    """Draw D global samples of r distinct ids per query; see the module docstring for shapes and law.

    points: (N, 3) float, finite. queries: (Q,) integer ids in [0, N). r: int >= 1. draws: int >= 1.
    seed: a non-negative int or a sequence of them (the shape's entropy). block: int >= 1, queries per
    vectorised block (bounds memory to a few block * N floats, never changes the result). workers: threads
    that draw blocks at once, an int >= 1 or -1 for one per core (never changes the result).
    """
    points = check_points(points)
    n = len(points)
    queries = _check_ids("queries", queries, n)
    check("r", r, Count)
    check("draws", draws, Count)
    check("block", block, Count)
    check("workers", workers, _WORKERS)
    entropy = _check_seed(seed)
    m = random_set_size(r)
    idx = np.full((draws, len(queries), r), -1, dtype=np.int32)
    r_set = np.full((draws, len(queries), m), -1, dtype=np.int32)
    dmax = np.empty(len(queries), dtype=np.float32)
    coords = np.asarray(points, dtype=np.float64).T.copy()

    def fill_block(start: int) -> None:
        check_interrupted()  # an interrupted run stops within one block instead of finishing the cloud
        rows = slice(start, start + block)
        ids = queries[rows]
        dist = _distances(coords, coords[:, ids])
        dmax[rows] = dist.max(axis=1)
        if n < r:
            for draw in range(draws):
                for row, query in enumerate(ids):
                    idx[draw, start + row, :n] = _rng(entropy, draw, query).permutation(n)
            return
        weights = _weights(dist, dmax[rows])
        for draw in range(draws):
            idx[draw, rows], r_set[draw, rows] = _draw(weights, ids, r, m, entropy, draw)

    # Blocks write disjoint rows and each row depends on its own generator alone, so threads cannot change a bit;
    # the exponentials, divisions and partitions release the GIL.
    with ThreadPoolExecutor(_thread_count(workers)) as pool:
        list(pool.map(fill_block, range(0, len(queries), block)))
    return GlobalSample(idx, dmax, r_set)


def sampling_weights(points: np.ndarray, query: int, dmax: float, r_set: np.ndarray) -> np.ndarray:
    """The weights g (N,) float64 that one query's draw used, rebuilt from what ``global_sample`` returned.

    points: (N, 3) float, the cloud given to ``global_sample``. query: the query's point id. dmax: its float32
    dmax. r_set: (m,) integer, its R for one draw (-1 entries are ignored). g / g.sum() is the law of the first
    drawn id; later ids follow g renormalised over the ids not yet drawn.
    """
    points = check_points(points)
    check("query", query, int_in(0, len(points) - 1), f" (N = {len(points)})")
    r_set = _check_ids("r_set", r_set, len(points), allow_fill=True)
    check("dmax", dmax, NonNegativeFloat)
    coords = np.asarray(points, dtype=np.float64).T
    weights = _weights(_distances(coords, coords[:, [query]]), np.asarray([dmax], dtype=np.float32))[0]
    weights[r_set[r_set >= 0]] = 1.0
    return weights


def _rng(entropy: list[int], draw: int, query: int) -> np.random.Generator:
    return np.random.default_rng([*entropy, int(draw), int(query)])


def _distances(coords: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(B, N) float64 distances from centres (3, B) to coords (3, N), one coordinate at a time.

    Coordinate-wise differences (not |p|^2 + |q|^2 - 2pq) so that a single query and a block give the same bits.
    """
    squared = (coords[0][None, :] - centres[0][:, None]) ** 2
    squared += (coords[1][None, :] - centres[1][:, None]) ** 2
    squared += (coords[2][None, :] - centres[2][:, None]) ** 2
    return np.sqrt(squared, out=squared)


def _weights(dist: np.ndarray, dmax: np.ndarray) -> np.ndarray:
    """(B, N) float64 g before R. Divides by the float32 dmax that is returned, so that g can be rebuilt exactly."""
    scale = np.asarray(dmax, dtype=np.float64)
    # A cloud of coincident points has dmax = 0: every point sits at the query, so every weight is 1.
    ratio = np.divide(dist, scale[:, None], out=np.zeros_like(dist), where=scale[:, None] > 0)
    return np.clip(1.0 - FALLOFF * ratio, FLOOR, 1.0, out=ratio)


def _draw(
    weights: np.ndarray, ids: np.ndarray, r: int, m: int, entropy: list[int], draw: int
) -> tuple[np.ndarray, np.ndarray]:
    """One draw for a block: (B, r) ids in draw order with the query forced in, and (B, m) R sets."""
    n = weights.shape[1]
    chosen = np.empty((len(ids), r), dtype=np.int64)
    r_set = np.empty((len(ids), m), dtype=np.int64)
    stride = max(1, n // (8 * r))
    for row, query in enumerate(ids):
        rng = _rng(entropy, draw, query)
        r_set[row] = rng.choice(n, m, replace=False)
        exponential = rng.standard_exponential(n)
        keys = exponential / weights[row]
        # Members of R have weight 1, whatever their distance: their key is the bare exponential.
        keys[r_set[row]] = exponential[r_set[row]]
        chosen[row] = _smallest(keys, r, stride)
    absent = ~(chosen == ids[:, None]).any(axis=1)
    chosen[absent, 0] = ids[absent]
    return chosen, r_set


def _smallest(keys: np.ndarray, r: int, stride: int) -> np.ndarray:
    """Ids of the r smallest keys (N,), in increasing key order.

    The r-th smallest key of any subset of at least r keys bounds the row's r-th smallest from above, so only
    keys under that bound are partitioned: exact, and measured 1.2 -> 0.5 ms per row of 100k keys.
    """
    bound = np.partition(keys[::stride], r - 1)[r - 1]
    candidates = np.flatnonzero(keys <= bound)
    chosen = candidates[np.argpartition(keys[candidates], r - 1)[:r]]
    return chosen[np.argsort(keys[chosen])]


def _thread_count(workers: int) -> int:
    return (os.cpu_count() or 1) if workers == -1 else workers


def _check_ids(name: str, ids: np.ndarray, n: int, *, allow_fill: bool = False) -> np.ndarray:
    ids = np.asarray(ids)
    if ids.ndim != 1 or ids.dtype.kind not in "iu":
        raise ValueError(f"{name} must be integer ids (Q,); got {ids.dtype} {ids.shape}")
    low = -1 if allow_fill else 0
    if len(ids) and (ids.min() < low or ids.max() >= n):
        raise ValueError(f"{name} must be ids in [{low}, N); got values in [{ids.min()}, {ids.max()}] (N = {n})")
    return ids


def _check_seed(seed: int | Sequence[int]) -> list[int]:
    """The seed's entropy as a list of ints."""
    if np.ndim(seed) == 0:
        return [check("seed", seed, NonNegativeInt)]
    return list(check("seed", tuple(seed), _SEED_SEQUENCE))
