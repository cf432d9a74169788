"""Global samples of a cloud per query point (seed eq. 1 as docs/method.md §2.4 resolves it), by rejection sampling.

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
drawn. If the query was not drawn it replaces slot 0. ``sampling_weights`` rebuilds g from (points, query, dmax, R)
bit for bit, for inspection.

How (docs/method.md §2.4, "computing the draw"): ids proposed from an envelope h >= g and accepted with
probability g_j / h_j are independent draws from g / sum g, and the first occurrences of such a stream are exactly
the sequential draw without replacement. The envelope puts mass 1 on each member of R and, on every other point,
the bound of g over its grid cell (the cell's bounding box is no nearer the query than its points), so about 80%
of proposals are kept and only the proposed ids' distances are computed: a row costs O(r + cells), not O(N). A
row that has not finished after N proposals draws its remaining ids by exponential keys over the ids not yet
drawn (key_j = E_j / g_j, the smallest in increasing order: Efraimidis-Spirakis), which continues the same law.
There dmax is the exact maximum distance, found among the points that can reach it (points sorted by their
distance to the centroid; the triangle inequality rules out the rest). Clouds of fewer than KEYS_BELOW * r
points, where an O(N) row is cheap, are drawn by keys throughout, with dmax from the same full distances.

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

# Queries per block a thread takes at a time: bounds the (block, N) distances of the keys and the (block, 64) ones
# of the dmax bound; it never changes a row.
DEFAULT_BLOCK = 16

# docs/method.md §2.4: weights fall by 1.5 per d_max, floored at 0.05; R holds int(r / 1.5) ids (§9.1).
FALLOFF = 1.5
FLOOR = 0.05

# Clouds of fewer than KEYS_BELOW * r points draw by exponential keys over all N, a block of queries vectorised at
# a time (version 1's way, whose rows these are bit for bit): at N = 20k, r = 1200 that is cheaper than proposals,
# which cost about the same per row whatever N is, and at 100k it costs 2.3 times as much
# (benchmarks/global_sampling.py).
KEYS_BELOW = 32
# Proposals a row may make, per point of the cloud, before it draws the rest by exponential keys: past N proposals
# the O(N) key pass costs no more than the proposals already made.
PROPOSAL_BUDGET = 1.0
# The share of the cells' proposals a typical row accepts (0.8 on synth's torus at 8 cells per axis): it sizes a
# row's first round of proposals, so that most rows need one round and a short second one.
CELL_ACCEPTANCE = 0.8
# Grid cells per axis of the proposal envelope: 512 cells, about a few hundred non-empty on a surface.
CELLS_PER_AXIS = 8
# Points nearest the top of the centroid order whose distances give each query a lower bound on its dmax.
BOUND_POINTS = 64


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


def random_set(seed: int | Sequence[int], draw: int, query: int, n: int, r: int) -> np.ndarray:
    """(m,) int64 R of one row, m = int(r / 1.5): the first draw of its generator, as ``global_sample`` makes it
    for a cloud of n >= r points (n < r draws no R: an empty array)."""
    check("n", n, Count)
    check("r", r, Count)
    if n < r:
        return np.empty(0, dtype=np.int64)
    return query_rng(seed, draw, query).choice(n, random_set_size(r), replace=False)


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
    thread task (never changes the result). workers: threads that draw blocks at once by keys, an int >= 1 or -1
    for one per core (never changes the result; rows drawn by proposals always run on one thread).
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
    by_proposals = n >= KEYS_BELOW * r
    # Only proposals need the cells and the pruned dmax; keys measure every point of the cloud anyway.
    cells, farthest = (_Cells(coords), _FarthestPoint(coords)) if by_proposals else (None, None)

    def fill_block(start: int) -> None:
        check_interrupted()  # an interrupted run stops within one block instead of finishing the cloud
        rows = slice(start, start + block)
        ids = queries[rows]
        if not by_proposals:
            dist = _distances(coords, coords[:, ids])
            dmax[rows] = dist.max(axis=1)
            if n < r:
                for draw in range(draws):
                    for row, query in enumerate(ids):
                        idx[draw, start + row, :n] = _rng(entropy, draw, query).permutation(n)
                return
            weights = _weights(dist, dmax[rows][:, None])
            for draw in range(draws):
                idx[draw, rows], r_set[draw, rows] = _draw_by_keys(weights, ids, r, m, entropy, draw)
            return
        dmax[rows] = farthest.distances(ids)
        scratch = _Scratch.blank(n)
        for draw in range(draws):
            for row, query in enumerate(ids):
                idx[draw, start + row], r_set[draw, start + row] = _draw_row(
                    cells, coords[:, query], int(query), dmax[start + row], r, m, _rng(entropy, draw, query),
                    scratch)

    # Blocks write disjoint rows and each row depends on its own generator alone, so threads cannot change a bit.
    # Proposals run as many small operations holding the GIL: two threads drew 850-900 us a row against 620 for one
    # (100k points, r = 1200), so only the keys' whole-cloud operations are shared between threads.
    threads = 1 if by_proposals else _thread_count(workers)
    with ThreadPoolExecutor(threads) as pool:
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
    weights = _weights(_distances(coords, coords[:, [query]]), np.asarray([[dmax]], dtype=np.float32))[0]
    weights[r_set[r_set >= 0]] = 1.0
    return weights


def _rng(entropy: list[int], draw: int, query: int) -> np.random.Generator:
    return np.random.default_rng([*entropy, int(draw), int(query)])


def _distances(coords: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(B, N) float64 distances from centres (3, B) to coords (3, N), one coordinate at a time.

    Coordinate-wise differences (not |p|^2 + |q|^2 - 2pq) so that any subset of points, a single query and a block
    give the same bits: a weight computed for a proposal equals the one ``sampling_weights`` rebuilds.
    """
    squared = (coords[0][None, :] - centres[0][:, None]) ** 2
    squared += (coords[1][None, :] - centres[1][:, None]) ** 2
    squared += (coords[2][None, :] - centres[2][:, None]) ** 2
    return np.sqrt(squared, out=squared)


def _weights(dist: np.ndarray, dmax: np.ndarray) -> np.ndarray:
    """float64 g before R of distances dist (any shape) to queries of float32 dmax (broadcast against dist: (P,) for
    (P,) distances, (1, 1) for one query's (1, N)). Divides by the float32 dmax that is returned, so that g can be
    rebuilt exactly."""
    scale = np.broadcast_to(np.asarray(dmax, dtype=np.float64), dist.shape)
    # A cloud of coincident points has dmax = 0: every point sits at the query, so every weight is 1.
    ratio = np.divide(dist, scale, out=np.zeros_like(dist), where=scale > 0)
    return np.clip(1.0 - FALLOFF * ratio, FLOOR, 1.0, out=ratio)


class _FarthestPoint:
    """Exact distance from a query to the farthest point of the cloud, without measuring every point.

    coords (3, N) float64. Points are sorted by their distance rho to the centroid. A point p can only be farther
    from q than a bound b if rho_p >= b - rho_q (triangle inequality), so with b the farthest of the BOUND_POINTS
    outermost points, only the outermost prefix passing that test is measured. The maximum is the same float as a
    full scan's: the same formula, over a set holding the farthest point.
    """

    def __init__(self, coords: np.ndarray):
        centroid = coords.mean(axis=1)
        rho = np.sqrt(((coords - centroid[:, None]) ** 2).sum(axis=0))
        order = np.argsort(-rho, kind="stable")
        self.coords, self.centroid = coords, centroid
        self.outer = np.ascontiguousarray(coords[:, order])
        self.rho = rho[order]

    def distances(self, ids: np.ndarray) -> np.ndarray:
        """(B,) float64 dmax of the query ids (B,)."""
        centres = self.coords[:, ids]
        bound = _distances(self.outer[:, :BOUND_POINTS], centres).max(axis=1)
        rho_q = np.sqrt(((centres - self.centroid[:, None]) ** 2).sum(axis=0))
        # The margin covers rounding in rho and in the bound (a few ulp of the cloud's extent).
        threshold = bound - rho_q - 1e-9 * (bound + rho_q)
        # rho is decreasing: the candidates are the prefix with rho >= threshold
        counts = np.searchsorted(-self.rho, -threshold, side="right")
        return np.array([_distances(self.outer[:, :count], centres[:, [b]]).max()
                         for b, count in enumerate(np.maximum(counts, 1))])


NO_POSITION = np.iinfo(np.int64).max


class _Cells:
    """The cloud cut into a grid of CELLS_PER_AXIS^3 cells, for proposals that follow g closely.

    coords (3, N) float64. Points are kept in cell order: position i holds point ``order[i]`` (``rank`` is the
    inverse), ``coords`` (3, N) and its rows x, y, z are the points in that order, and each non-empty cell c is
    the slice start_c : start_c + count_c, with ``low`` / ``high`` (3, C) the bounding box of its points. No point
    of a cell is nearer a query than the box, so h_c = clip(1 - 1.5 d_box / dmax, 0.05, 1) bounds the g of every
    point of the cell from above. A row works on positions, not ids: the proposals of a row fall mostly in a few
    near cells, whose points are then neighbours in memory (measured 2x faster than gathering by id).
    """

    def __init__(self, coords: np.ndarray):
        low, high = coords.min(axis=1), coords.max(axis=1)
        extent = np.where(high > low, high - low, 1.0)
        axes = np.minimum(((coords - low[:, None]) / extent[:, None] * CELLS_PER_AXIS).astype(np.int64),
                          CELLS_PER_AXIS - 1)
        cell = (axes[0] * CELLS_PER_AXIS + axes[1]) * CELLS_PER_AXIS + axes[2]
        self.order = np.argsort(cell, kind="stable")
        self.rank = np.empty_like(self.order)
        self.rank[self.order] = np.arange(len(self.order))
        _, self.start, self.count = np.unique(cell[self.order], return_index=True, return_counts=True)
        self.coords = np.ascontiguousarray(coords[:, self.order])
        self.x, self.y, self.z = self.coords
        self.low = np.minimum.reduceat(self.coords, self.start, axis=1)
        self.high = np.maximum.reduceat(self.coords, self.start, axis=1)

    def locate(self, mass: np.ndarray, cumulative: np.ndarray, lower: np.ndarray,
               bound: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (P,) at masses (P,) in [0, total) of the envelope, and their cells' bounds (P,): inverse-CDF
        sampling with each point of cell c holding mass h_c. cumulative, lower (C,): each cell's mass interval
        [lower_c, cumulative_c); bound (C,): h_c."""
        cell = np.searchsorted(cumulative, mass, side="right")
        np.minimum(cell, len(cumulative) - 1, out=cell)  # a mass rounded onto the total
        within = mass - lower.take(cell)
        cell_bound = bound.take(cell)
        within /= cell_bound
        # truncation takes a mass rounded just below its cell's interval to the cell's first point
        offset = np.minimum(within.astype(np.int64), self.count.take(cell) - 1)
        return self.start.take(cell) + offset, cell_bound

    def bounds(self, centre: np.ndarray, dmax: np.float64) -> np.ndarray:
        """(C,) float64 upper bounds h_c of g over each cell for a query at centre (3,) with d_max ``dmax``."""
        gap = np.maximum(np.maximum(self.low - centre[:, None], centre[:, None] - self.high), 0.0)
        if dmax == 0:
            return np.ones(len(self.count))
        near = np.sqrt((gap * gap).sum(axis=0)) / dmax
        # Widened by a part in 1e9 so that rounding can never put a point's g above its cell's bound.
        return np.minimum(np.clip(1.0 - FALLOFF * near, FLOOR, 1.0) * (1 + 1e-9), 1.0)


class _Scratch(NamedTuple):
    """A thread's (N,) marks by position, blank again after each row: in_r (bool, the row's R), taken (bool, the
    points drawn so far) and first (int64, a position's first index among a round's accepted ones, else
    NO_POSITION)."""

    in_r: np.ndarray
    taken: np.ndarray
    first: np.ndarray

    @classmethod
    def blank(cls, n: int) -> "_Scratch":
        return cls(np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), np.full(n, NO_POSITION, dtype=np.int64))


def _draw_row(cells: _Cells, centre: np.ndarray, query: int, dmax: np.float32, r: int, m: int,
              rng: np.random.Generator, scratch: _Scratch) -> tuple[np.ndarray, np.ndarray]:
    """One row of the query at centre (3,): (r,) ids in draw order with the query forced in, and its (m,) R.
    Needs N >= r.

    Proposals come from the envelope h: mass 1 on each member of R (accepted as proposed, g = 1 there) and mass
    h_c on each point of cell c (accepted with probability g_j / h_c; a member of R proposed this way is
    refused, the first part covers it). Accepted points are then independent draws from g / sum g.
    """
    n = len(cells.x)
    scale = np.float64(dmax)
    r_set = rng.choice(n, m, replace=False)
    r_slots = cells.rank.take(r_set)
    scratch.in_r[r_slots] = True
    bound = cells.bounds(centre, scale)
    mass_of_cell = cells.count * bound
    cumulative = np.cumsum(mass_of_cell)
    lower = cumulative - mass_of_cell
    total = m + cumulative[-1]
    chosen = np.empty(r, dtype=np.int64)
    count = proposed = 0
    chunk = int(r * total / (m + CELL_ACCEPTANCE * (total - m))) + 16
    while count < r and proposed < PROPOSAL_BUDGET * n:
        mass = rng.random(chunk) * total
        in_cells = mass >= m
        slots = np.empty(chunk, dtype=np.int64)
        slots[~in_cells] = r_slots[mass[~in_cells].astype(np.int64)]
        slots[in_cells], cell_bound = cells.locate(mass[in_cells] - m, cumulative, lower, bound)
        accept = rng.random(chunk)
        ratio = np.ones(chunk)
        ratio[in_cells] = _proposal_weights(cells, slots[in_cells], centre, scale) / cell_bound
        ratio[in_cells & scratch.in_r[slots]] = 0.0
        accepted = slots[accept < ratio]
        # First occurrences, in order, of the accepted points not drawn before: the sequential draw's next ones.
        index = np.arange(len(accepted))
        np.minimum.at(scratch.first, accepted, index)
        fresh = accepted[(scratch.first[accepted] == index) & ~scratch.taken[accepted]][:r - count]
        scratch.first[accepted] = NO_POSITION
        chosen[count:count + len(fresh)] = fresh
        scratch.taken[fresh] = True
        count += len(fresh)
        proposed += chunk
        # Enough proposals for the points still wanted at the row's rate so far, with a margin.
        chunk = int(1.25 * (r - count) * proposed / max(count, 1)) + 16
    if count < r:
        weights = _weights(_distances(cells.coords, centre[:, None]), np.asarray([[dmax]]))[0]
        weights[scratch.in_r] = 1.0
        keys = rng.standard_exponential(n) / weights
        keys[scratch.taken] = np.inf
        chosen[count:] = _smallest(keys, r - count, max(1, n // (8 * r)))
    scratch.in_r[r_slots] = False
    scratch.taken[chosen] = False
    chosen = cells.order.take(chosen)
    if query not in chosen:
        chosen[0] = query
    return chosen, r_set


def _proposal_weights(cells: _Cells, slots: np.ndarray, centre: np.ndarray, scale: np.float64) -> np.ndarray:
    """(P,) float64 g before R of the points at positions ``slots`` (P,) for a query at centre (3,) with dmax
    ``scale``: the distance by ``_distances``'s operations in the same order, so ``_weights`` gives the same bits."""
    squared = cells.x.take(slots)
    squared -= centre[0]
    squared *= squared
    for axis, c in ((cells.y, centre[1]), (cells.z, centre[2])):
        term = axis.take(slots)
        term -= c
        term *= term
        squared += term
    return _weights(np.sqrt(squared, out=squared), scale)


def _draw_by_keys(weights: np.ndarray, ids: np.ndarray, r: int, m: int, entropy: list[int],
                  draw: int) -> tuple[np.ndarray, np.ndarray]:
    """One draw for a block of B queries by exponential keys over all N points: (B, r) ids in draw order with the
    query forced in, and the (B, m) R sets. weights (B, N): g before R."""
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
