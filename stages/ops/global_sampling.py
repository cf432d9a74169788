"""Global samples of a cloud per query point (seed eq. 1 as docs/method.md §2.4 resolves it), by rejection sampling.

In:  points (N, 3) float32/float64, the whole cloud; queries (Q,) integer point ids; r = r', the sample size
     (1200); keep L <= r, the ids kept per row (default r); draws D; seed, the shape's seed entropy.
Out: ``GlobalSample(idx, dmax, r_set)``:
     idx (D, Q, L) int32. idx[d, q, j] = i means point i was the j-th point drawn for query q in draw d
       (j = 0 drawn first): the first L of the r drawn, which are themselves the sequential draw's first L, so
       only they are drawn. Each row holds L distinct ids and always the query. When N < r a row is a random
       permutation of all N points (its first L), followed by -1 in slots N..L-1 (docs/method.md §2.4 pads with
       0, a real id; -1 cannot be).
     dmax (Q,) float32, d_max of each query: its distance to the farthest point of the cloud.
     r_set (D, Q, m) int32, m = int(r / 1.5). r_set[d, q, j] = i means point i is in the random set R of query q
       in draw d, so its weight was set to 1. All -1 when N < r (no weighted draw happens).

Per query and draw, with d_j = ||p_j - p_query|| and the weights
    g_j = clip(1 - 1.5 d_j / dmax, 0.05, 1), then g_j = 1 for j in R (m uniform distinct ids),
the r ids are drawn sequentially without replacement with probability proportional to g among the ids not yet
drawn, and the first L kept. If the query is not among them it replaces slot 0, so the ids a reader takes always
hold it (kept from a longer row, a prefix could miss a query drawn late). ``sampling_weights`` rebuilds g from
(points, query, dmax, R) bit for bit, for inspection, and ``random_set`` rebuilds R from the seed.

How (docs/method.md §2.4, "computing the draw"): ids proposed from an envelope h >= g and accepted with
probability g_j / h_j are independent draws from g / sum g, and the first occurrences of such a stream are exactly
the sequential draw without replacement. The envelope puts on every point the bound of g (before R) over its
grid cell (the cell's bounding box is no nearer the query than its points), and mass 1 more on each member of R,
accepted there with probability 1 - g_j, so that R's members are accepted with density 1. About 75% of
proposals are kept and only the proposed ids' distances are computed: a row costs O(r + cells), not O(N), and a
block of rows is computed together, element by element. A row that has not finished after N proposals draws its
remaining ids by exponential keys over the ids not yet drawn (key_j = E_j / g_j, the smallest in increasing
order: Efraimidis-Spirakis), which continues the same law.
There dmax is the exact maximum distance, found among the points that can reach it (points sorted by their
distance to the centroid; the triangle inequality rules out the rest). Clouds of fewer than KEYS_BELOW * r
points, where an O(N) row is cheap, are drawn by keys throughout, with dmax from the same full distances.

Randomness: query q's row in draw d reads its own stream alone (``query_rng(seed, d, queries[q])``: the shape's
PCG64DXSM stream from its own far-apart place), so a row never depends on the block size, on D, or on which other
queries are asked for (and a repeated query id repeats its row). A row's stream holds, in order, R's batch
(``draw_random_set``) and then the draw's variates: each round's masses and acceptance variates, or the keys'
exponentials. A thread moves one generator from row to row instead of seeding one per row (38 us a row).
"""
from __future__ import annotations

import os
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Annotated, Literal, NamedTuple

import numpy as np
from annotated_types import MinLen
from numpy.random import PCG64DXSM, SeedSequence
from scipy.special import digamma

from pipeline.interrupts import check_interrupted
from pipeline.validation import Count, NonNegativeFloat, NonNegativeInt, check, int_in
from stages.ops._checks import check_points

# -1 asks for one thread per core
_WORKERS = Literal[-1] | Count
_SEED_SEQUENCE = Annotated[tuple[NonNegativeInt, ...], MinLen(1)]

# Queries per block a thread takes at a time: bounds the (block, N) distances of the keys and the (block, 64) ones
# of the dmax bound; it never changes a row. Proposals draw a block's rows together, so each numpy call covers
# ~100k proposals: on 2 threads blocks of 64 drew a row in 258 us against 336 for blocks of 16 on one thread
# (100k points, r = 1200), which is also why two threads now gain where per-row calls fought over the GIL.
DEFAULT_BLOCK = 64
# A thread drawing proposals keeps (block, N) marks of 5 bytes each: blocks shrink on large clouds to keep them
# under MAX_MARKS (40 MB a thread).
MAX_MARKS = 8_000_000

# docs/method.md §2.4: weights fall by 1.5 per d_max, floored at 0.05; R holds int(r / 1.5) ids (§9.1).
FALLOFF = 1.5
FLOOR = 0.05

# Clouds of fewer than KEYS_BELOW * r points draw by exponential keys over all N, a block of queries vectorised at
# a time (version 1's way, whose rows these are bit for bit). Proposals cost about the same per row whatever N is
# (about 300 us at r = 1200 on 2 cores), keys grow with N: measured on a torus at r = 1200, keys 350 against
# proposals 430 us a row at N = 5000, 310-410 against 280-300 at 10k, 515 against 300 at 20k.
KEYS_BELOW = 8
# Proposals a row may make, per point of the cloud, before it draws the rest by exponential keys: past N proposals
# the O(N) key pass costs no more than the proposals already made.
PROPOSAL_BUDGET = 1.0
# A row's first round makes this many times the proposals it expects to need, so that almost every row finishes in
# one round: the expected yield, from the midpoint of each cell's bounds on g, was within 4% of the true one on
# four synth shapes, and a second round costs its ~30 numpy calls whatever its size.
FIRST_ROUND_MARGIN = 1.08
# Grid cells per axis of the proposal envelope: 512 cells, about a few hundred non-empty on a surface.
CELLS_PER_AXIS = 8
# Bins per cell of the guide that finds a proposal's cell: more bins, fewer proposals in a bin with a cell boundary.
GUIDE_BINS = 8


class GlobalSample(NamedTuple):
    """idx (D, Q, r) int32 drawn ids, -1 fill; dmax (Q,) float32; r_set (D, Q, m) int32 ids given weight 1."""

    idx: np.ndarray
    dmax: np.ndarray
    r_set: np.ndarray


def random_set_size(r: int) -> int:
    """m = int(r / 1.5), the size of the random set R for a sample of r ids (800 for r = 1200)."""
    return int(r / FALLOFF)


def query_rng(seed: int | Sequence[int], draw: int, query: int) -> np.random.Generator:
    """A new generator at the start of one query's row in one draw: the shape's PCG64DXSM stream (seeded by
    ``SeedSequence(seed)``) advanced to the row's place, ((draw << 32) + query) * JUMP steps (mod 2^128).

    seed: a non-negative int or a non-empty sequence of them. draw: an int in [0, 2^32). query: an int in [0, 2^32).
    """
    entropy = _check_seed(seed)
    check("draw", draw, int_in(0, 2 ** 32 - 1))
    check("query", query, int_in(0, 2 ** 32 - 1))
    return _Streams(entropy).fresh(draw, query)


def random_set(seed: int | Sequence[int], draw: int, query: int, n: int, r: int) -> np.ndarray:
    """(m,) int64 R of one row, m = int(r / 1.5), as ``global_sample`` makes it for a cloud of n >= r points (n < r
    draws no R: an empty array): ``draw_random_set`` on the row's stream."""
    check("n", n, Count)
    check("r", r, Count)
    if n < r:
        return np.empty(0, dtype=np.int64)
    m = random_set_size(r)
    return draw_random_set(query_rng(seed, draw, query), n, m, random_set_batch(n, m))


def draw_random_set(rng: np.random.Generator, n: int, m: int, batch: int) -> np.ndarray:
    """(m,) int64 distinct ids uniform over [0, n) (n >= m), from the generator at a row's start: the first m
    distinct of floor(u n) over its first ``batch`` doubles u; if they hold fewer (``random_set_batch`` makes that
    rare), the first m distinct over the doubles from 2^64 steps on, ``batch`` at a time. The first m distinct
    values of an i.i.d. uniform stream are a uniform m-subset in uniform order, and whether a batch holds m of
    them does not depend on which, so either way R is uniform. The row's later draws start after the first batch."""
    values = _uniform_ids(rng.random(batch), n)
    first = _first_occurrences(values, n)
    if np.count_nonzero(first) < m:
        rng.bit_generator.advance(1 << 64)
        values = np.empty(0, dtype=np.int64)
        first = np.empty(0, dtype=bool)
        while np.count_nonzero(first) < m:
            values = np.concatenate([values, _uniform_ids(rng.random(batch), n)])
            first = _first_occurrences(values, n)
    return values[first][:m]


def random_set_batch(n: int, m: int) -> int:
    """Doubles R takes first for m distinct ids of n: the expected count, n (H_n - H_{n-m}), with a margin of 4
    standard deviations of the repeats and 16, so that one batch almost always holds m distinct ids."""
    expected = n * (digamma(n + 1) - digamma(n - m + 1))
    return int(expected + 4 * np.sqrt(expected - m + 1) + 16)


def _uniform_ids(u: np.ndarray, n: int) -> np.ndarray:
    """floor(u n) of doubles u in [0, 1): u < 1 and n < 2^53, so the product rounds below n (the minimum only
    documents it)."""
    return np.minimum((u * n).astype(np.int64), n - 1)


def _random_sets(u: np.ndarray, n: int, m: int, marks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R of B rows from their batches of doubles u (B, batch): (B, m) int64, each row's first m distinct ids as
    ``draw_random_set`` takes them, and (B,) bool, the rows whose batch holds fewer (their R left -1). marks:
    (>= B * n,) int32 scratch holding NO_INDEX, left so."""
    rows, batch = u.shape
    if m == 0:
        return np.empty((rows, 0), dtype=np.int64), np.zeros(rows, dtype=bool)
    values = _uniform_ids(u, n)
    fresh = _first_occurrences((values + (np.arange(rows) * n)[:, None]).ravel(), rows * n, marks).reshape(rows, batch)
    enough = fresh.sum(axis=1) >= m
    r_sets = np.full((rows, m), -1, dtype=np.int64)
    r_sets[enough] = values[enough][(fresh & (np.cumsum(fresh, axis=1) <= m))[enough]].reshape(-1, m)
    return r_sets, ~enough


def _first_occurrences(values: np.ndarray, size: int, marks: np.ndarray | None = None) -> np.ndarray:
    """(P,) bool: whether each of ``values`` (P,), ints in [0, size), is its value's first occurrence. marks:
    (>= size,) int32 scratch holding NO_INDEX, left so (a new one when None)."""
    if marks is None:
        marks = np.full(size, NO_INDEX, dtype=np.int32)
    index = np.arange(len(values), dtype=np.int32)
    np.minimum.at(marks, values, index)
    first = marks.take(values) == index
    marks[values] = NO_INDEX
    return first


def _force_query(chosen: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Rows chosen (B, L) of queries ids (B,) with the query in slot 0 where a row does not hold it (in place)."""
    absent = ~(chosen == ids[:, None]).any(axis=1)
    chosen[absent, 0] = ids[absent]
    return chosen


def global_sample(
    points: np.ndarray,
    queries: np.ndarray,
    r: int = 1200,
    *,
    keep: int | None = None,
    draws: int = 1,
    seed: int | Sequence[int] = 0,
    block: int = DEFAULT_BLOCK,
    workers: int = -1,
) -> GlobalSample:
    """Draw D global samples of r distinct ids per query, the first ``keep`` of each kept; see the module docstring
    for shapes and law.

    points: (N, 3) float, finite. queries: (Q,) integer ids in [0, N). r: int >= 1. keep: int in [1, r], or None
    for r (a smaller keep draws the same law's first ids, not the bits of a longer row's prefix). draws: int >= 1.
    seed: a non-negative int or a sequence of them (the shape's entropy). block: int >= 1, queries per
    thread task (never changes the result; proposals use fewer on clouds past MAX_MARKS / block points).
    workers: threads that draw blocks at once, an int >= 1 or -1 for one per core (never changes the result).
    """
    points = check_points(points)
    n = len(points)
    queries = _check_ids("queries", queries, n)
    check("r", r, Count)
    width = r if keep is None else check("keep", keep, int_in(1, r), f" (r = {r})")
    check("draws", draws, Count)
    check("block", block, Count)
    check("workers", workers, _WORKERS)
    streams = _Streams(_check_seed(seed))
    m = random_set_size(r)
    batch = random_set_batch(n, m) if n >= r else 0
    idx = np.full((draws, len(queries), width), -1, dtype=np.int32)
    r_set = np.full((draws, len(queries), m), -1, dtype=np.int32)
    dmax = np.empty(len(queries), dtype=np.float32)
    coords = np.asarray(points, dtype=np.float64).T.copy()
    by_proposals = n >= max(KEYS_BELOW * r, r)
    # Only proposals need the cells and the pruned dmax; keys measure every point of the cloud anyway.
    cells = _Cells(coords) if by_proposals else None
    farthest = _FarthestPoint(coords, cells) if by_proposals else None
    step = max(1, min(block, MAX_MARKS // n)) if by_proposals else block

    def fill_block(start: int) -> None:
        check_interrupted()  # an interrupted run stops within one block instead of finishing the cloud
        rows = slice(start, start + step)
        ids = queries[rows]
        if not by_proposals:
            dist = _distances(coords, coords[:, ids])
            dmax[rows] = dist.max(axis=1)
            if n < r:
                for draw in range(draws):
                    kept = np.stack([streams.at(draw, query).permutation(n)[:width] for query in ids])
                    idx[draw, rows, :kept.shape[1]] = _force_query(kept, ids)
                return
            weights = _weights(dist, dmax[rows][:, None])
            for draw in range(draws):
                idx[draw, rows], r_set[draw, rows] = _draw_by_keys(weights, ids, width, m, batch, streams, draw)
            return
        dmax[rows] = farthest.distances(ids)
        bounds, floors = cells.bounds(coords[:, ids], dmax[rows])
        if not hasattr(per_thread, "scratch"):
            per_thread.scratch = _Scratch.blank(min(step, len(queries)) * n)
        for draw in range(draws):
            idx[draw, rows], r_set[draw, rows] = _draw_rows(cells, ids, dmax[rows], bounds, floors, width, m,
                                                            batch, streams, draw, per_thread.scratch)

    # Blocks write disjoint rows and each row depends on its own stream alone, so threads cannot change a bit.
    threads = _thread_count(workers)
    per_thread = threading.local()  # each thread reuses its block's scratch marks (B * N)
    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(fill_block, range(0, len(queries), step)))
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


# Odd, about 2^128 / golden ratio: rows' streams start at its multiples (mod 2^128), spread over the whole period
# rather than at multiples of a power of two, where streams of an LCG are most alike.
JUMP = 0x9E3779B97F4A7C15F39CC0605CEDC835


class _Streams:
    """The random streams of one shape's rows: row (draw, query) reads the shape's PCG64DXSM stream from
    ((draw << 32) + query) * JUMP steps on. A thread keeps one generator and moves it to a row's place, after a
    number of doubles already taken from the row (``random`` takes one 64-bit step per double): about 5 us, where
    a new generator seeded per row took 38."""

    def __init__(self, entropy: list[int]):
        self.start = PCG64DXSM(SeedSequence(entropy)).state
        self._local = threading.local()

    def at(self, draw: int, query: int, taken: int = 0) -> np.random.Generator:
        """This thread's generator, at row (draw, query)'s stream after ``taken`` doubles."""
        if not hasattr(self._local, "rng"):
            self._local.rng = np.random.Generator(PCG64DXSM())
        return self._move(self._local.rng, draw, query, taken)

    def fresh(self, draw: int, query: int) -> np.random.Generator:
        """A generator of its own at the start of row (draw, query)'s stream."""
        return self._move(np.random.Generator(PCG64DXSM()), draw, query, 0)

    def _move(self, rng: np.random.Generator, draw: int, query: int, taken: int) -> np.random.Generator:
        rng.bit_generator.state = self.start
        rng.bit_generator.advance((((int(draw) << 32) + int(query)) * JUMP + taken) % (1 << 128))
        return rng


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
    # 1 - FALLOFF * ratio in place (the same bits): proposals call this on ~100k distances a block
    ratio *= -FALLOFF
    ratio += 1.0
    return np.clip(ratio, FLOOR, 1.0, out=ratio)


class _FarthestPoint:
    """Exact distance from a query to the farthest point of the cloud, without measuring every point.

    coords (3, N) float64; cells: the same cloud's ``_Cells``. Points are sorted by their distance rho to the
    centroid. A point p can only be farther from q than a bound b if rho_p >= b - rho_q (triangle inequality), so
    only the outermost prefix passing that test is measured. b is the farthest of the outermost points of the cells,
    within a cell's diagonal of the maximum: on a 100k torus the prefix is 14% of the points, against 63% when b was
    the farthest of the cloud's 64 outermost points (0.77 of the maximum on average). The maximum is the same float
    as a full scan's: the same formula, over a set holding the farthest point.
    """

    def __init__(self, coords: np.ndarray, cells: _Cells):
        centroid = coords.mean(axis=1)
        rho = np.sqrt(((coords - centroid[:, None]) ** 2).sum(axis=0))
        order = np.argsort(-rho, kind="stable")
        self.coords, self.centroid = coords, centroid
        self.outer = np.ascontiguousarray(coords[:, order])
        self.rho = rho[order]
        # each cell's outermost point: the one of its points that comes first in the rho order
        place = np.empty_like(order)
        place[order] = np.arange(len(order))
        self.bound_points = np.ascontiguousarray(self.outer[:, np.minimum.reduceat(place[cells.order], cells.start)])

    def distances(self, ids: np.ndarray) -> np.ndarray:
        """(B,) float64 dmax of the query ids (B,)."""
        centres = self.coords[:, ids]
        bound = _distances(self.bound_points, centres).max(axis=1)
        rho_q = np.sqrt(((centres - self.centroid[:, None]) ** 2).sum(axis=0))
        # The margin covers rounding in rho and in the bound (a few ulp of the cloud's extent).
        threshold = bound - rho_q - 1e-9 * (bound + rho_q)
        # rho is decreasing: the candidates are the prefix with rho >= threshold
        counts = np.searchsorted(-self.rho, -threshold, side="right")
        return np.array([_distances(self.outer[:, :count], centres[:, [b]]).max()
                         for b, count in enumerate(np.maximum(counts, 1))])


NO_INDEX = np.iinfo(np.int32).max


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
        # a stable argsort of keys of 16 bits or fewer is a radix sort
        self.order = np.argsort(cell.astype(np.min_scalar_type(CELLS_PER_AXIS ** 3)), kind="stable")
        self.rank = np.empty_like(self.order)
        self.rank[self.order] = np.arange(len(self.order))
        _, self.start, self.count = np.unique(cell[self.order], return_index=True, return_counts=True)
        self.coords = np.ascontiguousarray(coords[:, self.order])
        self.x, self.y, self.z = self.coords
        self.low = np.minimum.reduceat(self.coords, self.start, axis=1)
        self.high = np.maximum.reduceat(self.coords, self.start, axis=1)

    def bounds(self, centres: np.ndarray, dmax: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Upper and lower bounds of g over each cell, (B, C) float64 each, for B queries at centres (3, B) with
        float32 d_max (B,): row b is query b's envelope h_c (from the box's nearest point) and floor (from its
        farthest corner, no nearer than any point of the cell)."""
        low, high = self.low[:, None, :], self.high[:, None, :]
        below, above = low - centres[:, :, None], centres[:, :, None] - high
        gap = np.maximum(np.maximum(below, above), 0.0)
        reach = np.maximum(np.abs(below), np.abs(above))
        scale = np.asarray(dmax, dtype=np.float64)[:, None]
        # A cloud of coincident points has dmax = 0 and every weight 1, as in ``_weights``.
        near, far = (np.divide(np.sqrt((d * d).sum(axis=0)), scale, out=np.zeros(d.shape[1:]), where=scale > 0)
                     for d in (gap, reach))
        # Widened by a part in 1e9 so that rounding can never put a point's g above its cell's bound.
        return (np.minimum(np.clip(1.0 - FALLOFF * near, FLOOR, 1.0) * (1 + 1e-9), 1.0),
                np.clip(1.0 - FALLOFF * far, FLOOR, 1.0))


class _Guide:
    """Each mass's cell, ``min(searchsorted(cumulative[row], mass, side="right"), C - 1)``, for many masses of a
    block's rows at once, without a binary search's unpredictable branches (they cost ~60 ns a mass on random
    masses), as a block-flat index row * C + cell.

    cumulative (B, C) float64, each row non-decreasing and positive at its end. Each row's range [0, total) is
    cut into GUIDE_BINS * C equal bins, and each bin keeps how many of the row's inner boundaries (its first C - 1
    cumulative masses: a mass at or past the last one belongs to the last cell) fall in earlier bins (lo) and in
    it or earlier (hi). A value's bin is the truncated product value * (bins / total), the same rounded product
    for masses and boundaries, so a mass in bin b has at least lo_b and at most hi_b boundaries at or below it:
    exact when the two agree, and otherwise counted by stepping over the few boundaries inside the bin.
    """

    def __init__(self, cumulative: np.ndarray):
        rows, cells = cumulative.shape
        self.cumulative, self.cells, self.bins = cumulative.ravel(), cells, GUIDE_BINS * cells
        self.scale = self.bins / cumulative[:, -1]
        rows_ = np.arange(rows)[:, None]
        bins = self._bin(cumulative[:, :-1], np.broadcast_to(rows_, (rows, cells - 1)))
        # below[row * bins + b] + row: the cells of earlier rows and the row's boundaries in bins before b
        self.below = np.concatenate([[0], np.cumsum(np.bincount(bins.ravel(), minlength=rows * self.bins))])

    def _bin(self, value: np.ndarray, row: np.ndarray) -> np.ndarray:
        """The block-flat bin row * bins + b of values and their rows (same shape)."""
        scaled = value * self.scale.take(row)
        return np.clip(scaled.astype(np.int64), 0, self.bins - 1) + row * self.bins

    def cell_of(self, value: np.ndarray, row: np.ndarray) -> np.ndarray:
        """(P,) int64 block-flat cells row * C + cell of values (P,) in rows (P,)."""
        flat_bin = self._bin(value, row)
        lo = self.below.take(flat_bin)
        ambiguous = np.flatnonzero(self.below.take(flat_bin + 1) > lo)
        cell, end = lo[ambiguous], self.below.take(flat_bin[ambiguous] + 1)
        # the i-th inner boundary of the block, counted over rows, is cumulative[k] with k = i + its row
        target, shift = value[ambiguous], row.take(ambiguous)
        pending = np.arange(len(ambiguous))
        # Within a bin, boundaries are sorted: step past each one at or below the value.
        while len(pending):
            step = cell[pending] < end[pending]
            step[step] = self.cumulative.take(cell[pending][step] + shift[pending][step]) <= target[pending][step]
            pending = pending[step]
            cell[pending] += 1
        lo[ambiguous] = cell
        lo += row
        return lo


class _Envelope:
    """The proposal envelopes of a block of B rows over C cells of N points, from each row's cell bounds h
    (B, C): the cells' part of row b has mass ``cells_mass[b]``, its whole envelope ``total[b]`` = m + that.

    lower, bound, last, start (B * C,), flattened by row: each cell's mass interval [lower, lower + count h),
    its h, its last point's offset in the cell (count - 1) and its first position.
    """

    def __init__(self, cells: _Cells, bounds: np.ndarray, m: int):
        rows = len(bounds)
        mass_of_cell = bounds * cells.count
        cumulative = np.cumsum(mass_of_cell, axis=1)
        self.cells_mass = cumulative[:, -1]
        self.total = m + self.cells_mass
        self.lower, self.bound = (cumulative - mass_of_cell).ravel(), bounds.ravel()
        self.last, self.start = np.tile(cells.count - 1, rows), np.tile(cells.start, rows)
        self.guide = _Guide(cumulative)

    def locate(self, mass: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (P,) at masses (P,) in [0, cells_mass) of the cells' parts of rows (P,), and their cells'
        bounds (P,): inverse-CDF sampling with each point of cell c holding mass h_c. A negative mass gives a
        position to overwrite."""
        flat = self.guide.cell_of(mass, row)
        within = mass - self.lower.take(flat)
        cell_bound = self.bound.take(flat)
        within /= cell_bound
        # truncation takes a mass rounded just below its cell's interval to the cell's first point
        offset = np.minimum(within.astype(np.int64), self.last.take(flat))
        offset += self.start.take(flat)
        return offset, cell_bound


class _Scratch(NamedTuple):
    """Marks of a block of B rows by (row, position), flattened to row * N + position (B * N,), blank again after
    each block: taken (bool, a row's points drawn in earlier rounds) and first (int32, a mark's first index among
    a round's accepted proposals, else NO_INDEX)."""

    taken: np.ndarray
    first: np.ndarray

    @classmethod
    def blank(cls, size: int) -> "_Scratch":
        return cls(np.zeros(size, dtype=bool), np.full(size, NO_INDEX, dtype=np.int32))


def _draw_rows(cells: _Cells, ids: np.ndarray, dmax: np.ndarray, bounds: np.ndarray, floors: np.ndarray, r: int,
               m: int, batch: int, streams: _Streams, draw: int,
               scratch: _Scratch) -> tuple[np.ndarray, np.ndarray]:
    """One draw for a block of B queries ids (B,) with float32 d_max (B,), each cell's bounds on g above and below
    ``bounds`` and ``floors`` (B, C), R's batch of doubles and each row's stream in ``draw``: the first r ids
    (B, r) of each row's draw, in order, with the query forced in, and the (B, m) R sets (m follows from r', which
    may exceed r). Needs N >= r.

    Proposals come from an envelope of two parts. The cells' part puts mass h_c on each point of cell c and
    accepts point j with probability g_j / h_c, g before R; the R part puts mass 1 on each member of R and
    accepts it with probability 1 - g_j. A member of R is then accepted with density h_c g_j / h_c + (1 - g_j)
    = 1 and any other point with density g_j: accepted points are independent draws from g / sum g, R
    included. Each row draws its variates from its own stream (R, then each round's masses and acceptance
    variates), in the same order whatever the block holds; the arithmetic on them runs over the whole block at
    once, element by element, so a row never depends on the others.
    """
    n, rows = len(cells.x), len(ids)
    base = np.arange(rows) * n  # each row's offset in the scratch marks
    envelope = _Envelope(cells, bounds, m)
    # The envelope's expected yield per proposal, each cell's g taken halfway between its bounds.
    expected = (m + 0.5 * (envelope.cells_mass + (floors * cells.count).sum(axis=1))) / envelope.total
    chunk = (FIRST_ROUND_MARGIN * r / expected).astype(np.int64) + 16
    # A row's stream: R's batch, then each round's masses and acceptance variates; round 1's in the same call.
    first_round = [streams.at(draw, query).random(batch + 2 * size)
                   for query, size in zip(ids.tolist(), chunk.tolist())]
    taken = batch + 2 * chunk
    r_sets, short = _random_sets(np.stack([variates[:batch] for variates in first_round]), n, m, scratch.first)
    for row in np.flatnonzero(short):  # a batch short of m distinct ids (rare): R's second source
        r_sets[row] = draw_random_set(streams.at(draw, int(ids[row])), n, m, batch)
    r_slots = cells.rank.take(r_sets)
    centres, scale = cells.coords[:, cells.rank.take(ids)], dmax.astype(np.float64)
    chosen = np.empty((rows, r), dtype=np.int64)
    count, proposed = [0] * rows, np.zeros(rows, dtype=np.int64)
    active, carried_over = np.arange(rows), np.zeros(rows, dtype=bool)
    while len(active):
        masses, accepts = [], []
        for row in active.tolist():
            # each proposal's mass, then its acceptance variate
            if first_round:
                variates = first_round[row][batch:]
            else:
                variates = streams.at(draw, int(ids[row]), int(taken[row])).random(2 * chunk[row])
                taken[row] += 2 * chunk[row]
            masses.append(variates[:chunk[row]] * envelope.total[row])
            accepts.append(variates[chunk[row]:])
        first_round = None
        row_of = np.repeat(active, chunk[active])
        mass = np.concatenate(masses)
        # Masses below m fall in the R part, the rest in the cells' part, located for every proposal (cheaper
        # than splitting by a mask) and overwritten for the R part's few.
        slots, ratio = envelope.locate(mass - m, row_of)
        r_part = np.flatnonzero(mass < m)
        slots[r_part] = r_slots.ravel().take(mass.take(r_part).astype(np.int64) + row_of.take(r_part) * m)
        weight = _proposal_weights(cells, slots, centres.take(row_of, axis=1), scale.take(row_of))
        np.divide(weight, ratio, out=ratio)
        ratio[r_part] = 1.0 - weight.take(r_part)
        kept = np.flatnonzero(np.concatenate(accepts) < ratio)
        accepted_row = row_of.take(kept)
        accepted = slots.take(kept)
        accepted += base.take(accepted_row)
        # First occurrences, in order, of the accepted points not drawn before: the sequential draw's next ones.
        fresh = _first_occurrences(accepted, len(scratch.first), scratch.first)
        if carried_over.any():
            fresh &= ~scratch.taken.take(accepted)
        fresh_marks = accepted[fresh]
        # Rows follow each other in the round's order: each row's fresh points are one slice.
        per_row = np.bincount(accepted_row[fresh], minlength=rows)
        ends = np.cumsum(per_row).tolist()
        for row, found, end in zip(active.tolist(), per_row[active].tolist(), np.take(ends, active).tolist()):
            take = min(found, r - count[row])
            mine = fresh_marks[end - found:end - found + take]
            chosen[row, count[row]:count[row] + take] = mine - base[row]
            count[row] += take
            if count[row] < r:  # a row going on remembers what it drew, for its next round's duplicates
                scratch.taken[mine] = carried_over[row] = True
        proposed[active] += chunk[active]
        active = active[np.take(count, active) < r]
        within_budget = proposed[active] < PROPOSAL_BUDGET * n
        for row in active[~within_budget]:
            _finish_by_keys(cells, centres[:, row], dmax[row], r_slots[row], chosen[row], count[row],
                            streams.at(draw, int(ids[row]), int(taken[row])))
        active = active[within_budget]
        # Enough proposals for the points still wanted at the row's rate so far, with a margin.
        done = np.take(count, active)
        chunk[active] = (1.25 * (r - done) * proposed[active] / np.maximum(done, 1)).astype(np.int64) + 16
    scratch.taken[(chosen[carried_over] + base[carried_over, None]).ravel()] = False
    return _force_query(cells.order.take(chosen), ids), r_sets


def _finish_by_keys(cells: _Cells, centre: np.ndarray, dmax: np.float32, r_slots: np.ndarray, chosen: np.ndarray,
                    count: int, rng: np.random.Generator) -> None:
    """Draw the positions chosen[count:] (r,) of a row, a query at centre (3,) whose R sits at positions r_slots
    (m,), by exponential keys over the points it has not drawn: the same law continued."""
    n, r = len(cells.x), len(chosen)
    weights = _weights(_distances(cells.coords, centre[:, None]), np.asarray([[dmax]]))[0]
    weights[r_slots] = 1.0
    keys = rng.standard_exponential(n) / weights
    keys[chosen[:count]] = np.inf
    chosen[count:] = _smallest(keys, r - count, max(1, n // (8 * r)))


def _proposal_weights(cells: _Cells, slots: np.ndarray, centre: np.ndarray,
                      scale: np.float64 | np.ndarray) -> np.ndarray:
    """(P,) float64 g before R of the points at positions ``slots`` (P,) for queries at centre (3,) or (3, P)
    with dmax ``scale`` (a float64, or one per proposal (P,)): the distance by ``_distances``'s operations in the
    same order, so ``_weights`` gives the same bits."""
    squared = cells.x.take(slots)
    squared -= centre[0]
    squared *= squared
    for axis, c in ((cells.y, centre[1]), (cells.z, centre[2])):
        term = axis.take(slots)
        term -= c
        term *= term
        squared += term
    return _weights(np.sqrt(squared, out=squared), scale)


def _draw_by_keys(weights: np.ndarray, ids: np.ndarray, r: int, m: int, batch: int, streams: _Streams,
                  draw: int) -> tuple[np.ndarray, np.ndarray]:
    """One draw for a block of B queries by exponential keys over all N points: the first r ids (B, r) of each
    row's draw, in order, with the query forced in, and the (B, m) R sets. weights (B, N): g before R."""
    n = weights.shape[1]
    chosen = np.empty((len(ids), r), dtype=np.int64)
    r_set = np.empty((len(ids), m), dtype=np.int64)
    stride = max(1, n // (8 * r))
    for row, query in enumerate(ids):
        r_set[row] = draw_random_set(streams.at(draw, query), n, m, batch)
        exponential = streams.at(draw, query, batch).standard_exponential(n)
        keys = exponential / weights[row]
        # Members of R have weight 1, whatever their distance: their key is the bare exponential.
        keys[r_set[row]] = exponential[r_set[row]]
        chosen[row] = _smallest(keys, r, stride)
    return _force_query(chosen, ids), r_set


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
