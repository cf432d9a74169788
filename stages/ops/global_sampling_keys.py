"""Global sampling's law, random streams and draw by exponential keys (docs/method.md §2.4); the public draw is
``stages.ops.global_sampling``.

The law: for a query with d_j = ||p_j - p_query|| and d_max, g_j = clip(1 - 1.5 d_j / d_max, 0.05, 1), then g_j = 1
for every j of the uniform set U (the paper's random set, written R there: m = int(r' / 1.5) distinct ids drawn
uniformly). ``eq1_weights`` computes g before U, ``draw_random_set`` draws U.

Streams: row (draw, query) reads the shape's PCG64DXSM stream from ((draw << 32) + query) * JUMP steps on
(``Streams``), so a row never depends on which other rows are drawn. The row's stream holds U's batch of doubles
first, then the draw's variates.

Keys: ``draw_by_keys`` draws a block of rows by exponential keys over all N points (key_j = E_j / g_j, the r
smallest in increasing order: Efraimidis-Spirakis), the sequential draw without replacement;
``finish_by_keys`` continues a row that proposals left short the same way.
"""
from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Annotated

import numpy as np
from annotated_types import MinLen
from numpy.random import PCG64DXSM, SeedSequence
from scipy.special import digamma

from pipeline.validation import NonNegativeInt, check

_SEED_SEQUENCE = Annotated[tuple[NonNegativeInt, ...], MinLen(1)]

# docs/method.md §2.4: weights fall by 1.5 per d_max, floored at 0.05; U holds int(r / 1.5) ids (§9.1).
FALLOFF = 1.5
FLOOR = 0.05

# Odd, about 2^128 / golden ratio: rows' streams start at its multiples (mod 2^128), spread over the whole period
# rather than at multiples of a power of two, where streams of an LCG are most alike.
JUMP = 0x9E3779B97F4A7C15F39CC0605CEDC835

NO_INDEX = np.iinfo(np.int32).max


def random_set_size(r: int) -> int:
    """The size m of the uniform set U for a sample of r ids.

    Args:
        r: r', the ids of a full draw, >= 1.

    Returns:
        m = int(r / 1.5) (800 for r = 1200).
    """
    return int(r / FALLOFF)


def check_seed(seed: int | Sequence[int]) -> list[int]:
    """The seed's entropy as a list of ints.

    Args:
        seed: a non-negative int or a non-empty sequence of them.

    Returns:
        [seed] or list(seed); ValueError for anything else.
    """
    if np.ndim(seed) == 0:
        return [check("seed", seed, NonNegativeInt)]
    return list(check("seed", tuple(seed), _SEED_SEQUENCE))


class Streams:
    """The random streams of one shape's rows: row (draw, query) reads the shape's PCG64DXSM stream from
    ((draw << 32) + query) * JUMP steps on.

    A thread keeps one generator and moves it to a row's place, after a number of doubles already taken from the
    row (``random`` takes one 64-bit step per double): about 5 us, where a new generator seeded per row takes 38.

    Args:
        entropy: the shape's seed entropy (``check_seed``), seeding ``SeedSequence``.
    """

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


def draw_random_set(rng: np.random.Generator, n: int, m: int, batch: int) -> np.ndarray:
    """The uniform set U of one row, from the generator at the row's start.

    U is the first m distinct of floor(u n) over the generator's first ``batch`` doubles u; if they hold fewer
    (``random_set_batch`` makes that rare), the first m distinct over the doubles from 2^64 steps on, ``batch`` at
    a time. The first m distinct values of an i.i.d. uniform stream are a uniform m-subset in uniform order, and
    whether a batch holds m of them does not depend on which, so either way U is uniform. The row's later draws
    start after the first batch.

    Args:
        rng: the row's generator at its start (``Streams.at(draw, query)``).
        n: N, the cloud's points, >= m.
        m: the size of U (``random_set_size``).
        batch: doubles taken first (``random_set_batch(n, m)``).

    Returns:
        (m,) int64: U[j] = i means point i is the j-th distinct id drawn, i in [0, n).
    """
    values = uniform_ids(rng.random(batch), n)
    first = first_occurrences(values, n)
    if np.count_nonzero(first) < m:
        rng.bit_generator.advance(1 << 64)
        values = np.empty(0, dtype=np.int64)
        first = np.empty(0, dtype=bool)
        while np.count_nonzero(first) < m:
            values = np.concatenate([values, uniform_ids(rng.random(batch), n)])
            first = first_occurrences(values, n)
    return values[first][:m]


def random_set_batch(n: int, m: int) -> int:
    """The doubles U takes first for m distinct ids of n.

    Args:
        n: N, the cloud's points. m: the size of U, <= n.

    Returns:
        The expected count of doubles for m distinct ids, n (H_n - H_{n-m}), with a margin of 4 standard deviations
        of the repeats and 16, so that one batch almost always holds m distinct ids.
    """
    expected = n * (digamma(n + 1) - digamma(n - m + 1))
    return int(expected + 4 * np.sqrt(expected - m + 1) + 16)


def uniform_ids(u: np.ndarray, n: int) -> np.ndarray:
    """Ids floor(u n) of doubles u in [0, 1).

    Args:
        u: doubles in [0, 1), any shape. n: N, < 2^53.

    Returns:
        int64 of u's shape, in [0, n): u < 1 and n < 2^53, so the product rounds below n (the minimum only
        documents it).
    """
    return np.minimum((u * n).astype(np.int64), n - 1)


def random_sets(u: np.ndarray, n: int, m: int, marks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """U of B rows at once from their first batches of doubles, as ``draw_random_set`` takes them.

    Args:
        u: (B, batch) float64, row b's first ``batch`` doubles.
        n: N, the cloud's points. m: the size of U.
        marks: (>= B * n,) int32 scratch holding NO_INDEX, left so.

    Returns:
        (B, m) int64: row b's U, its first m distinct ids (-1 where the batch holds fewer); (B,) bool: the rows whose
        batch holds fewer than m distinct ids (to draw from their second source).
    """
    rows, batch = u.shape
    if m == 0:
        return np.empty((rows, 0), dtype=np.int64), np.zeros(rows, dtype=bool)
    values = uniform_ids(u, n)
    fresh = first_occurrences((values + (np.arange(rows) * n)[:, None]).ravel(), rows * n, marks).reshape(rows, batch)
    enough = fresh.sum(axis=1) >= m
    u_sets = np.full((rows, m), -1, dtype=np.int64)
    u_sets[enough] = values[enough][(fresh & (np.cumsum(fresh, axis=1) <= m))[enough]].reshape(-1, m)
    return u_sets, ~enough


def first_occurrences(values: np.ndarray, size: int, marks: np.ndarray | None = None) -> np.ndarray:
    """Which values are their value's first occurrence.

    Args:
        values: (P,) ints in [0, size).
        size: the range of the values.
        marks: (>= size,) int32 scratch holding NO_INDEX, left so (a new one when None).

    Returns:
        (P,) bool: first[p] is whether values[p] occurs nowhere in values[:p].
    """
    if marks is None:
        marks = np.full(size, NO_INDEX, dtype=np.int32)
    index = np.arange(len(values), dtype=np.int32)
    np.minimum.at(marks, values, index)
    first = marks.take(values) == index
    marks[values] = NO_INDEX
    return first


def force_query(chosen: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Rows with the query in slot 0 where a row does not hold it (in place).

    Args:
        chosen: (B, L) int ids, row b query b's drawn ids. ids: (B,) the queries' point ids.

    Returns:
        chosen, each row now holding its query.
    """
    absent = ~(chosen == ids[:, None]).any(axis=1)
    chosen[absent, 0] = ids[absent]
    return chosen


def distances(coords: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Distances from B centres to N points, one coordinate at a time.

    Coordinate-wise differences (not |p|^2 + |q|^2 - 2pq) so that any subset of points, a single query and a block
    give the same bits: a weight computed for a proposal equals the one ``sampling_weights`` rebuilds.

    Args:
        coords: (3, N) float64, column i point i. centres: (3, B) float64, column b centre b.

    Returns:
        (B, N) float64: [b, i] the distance from centre b to point i.
    """
    squared = (coords[0][None, :] - centres[0][:, None]) ** 2
    squared += (coords[1][None, :] - centres[1][:, None]) ** 2
    squared += (coords[2][None, :] - centres[2][:, None]) ** 2
    return np.sqrt(squared, out=squared)


def eq1_weights(dist: np.ndarray, dmax: np.ndarray) -> np.ndarray:
    """Eq. 1's weights g before U.

    Divides by the float32 dmax that ``global_sample`` returns, so that g can be rebuilt exactly.

    Args:
        dist: float64 distances to queries, any shape.
        dmax: the queries' float32 d_max, broadcast against dist: (P,) for (P,) distances, (1, 1) for one query's
            (1, N).

    Returns:
        float64 of dist's shape: clip(1 - 1.5 dist / dmax, 0.05, 1), 1 where dmax = 0.
    """
    scale = np.broadcast_to(np.asarray(dmax, dtype=np.float64), dist.shape)
    # A cloud of coincident points has dmax = 0: every point sits at the query, so every weight is 1.
    ratio = np.divide(dist, scale, out=np.zeros_like(dist), where=scale > 0)
    # 1 - FALLOFF * ratio in place (the same bits): proposals call this on ~100k distances a block
    ratio *= -FALLOFF
    ratio += 1.0
    return np.clip(ratio, FLOOR, 1.0, out=ratio)


def draw_by_keys(g: np.ndarray, ids: np.ndarray, r: int, m: int, batch: int, streams: Streams,
                 draw: int) -> tuple[np.ndarray, np.ndarray]:
    """One draw for a block of B queries by exponential keys over all N points.

    Args:
        g: (B, N) float64, [b, i] point i's weight g before U for query b.
        ids: (B,) the queries' point ids.
        r: L, the ids kept per row. m: the size of U. batch: U's first doubles (``random_set_batch``).
        streams: the shape's streams. draw: the draw's index d.

    Returns:
        (B, L) int64: [b, j] the j-th id of query b's draw (j = 0 first), the query forced in; (B, m) int64: each
        row's U.
    """
    n = g.shape[1]
    chosen = np.empty((len(ids), r), dtype=np.int64)
    u_set = np.empty((len(ids), m), dtype=np.int64)
    stride = max(1, n // (8 * r))
    for row, query in enumerate(ids):
        u_set[row] = draw_random_set(streams.at(draw, query), n, m, batch)
        exponential = streams.at(draw, query, batch).standard_exponential(n)
        keys = exponential / g[row]
        # Members of U have weight 1, whatever their distance: their key is the bare exponential.
        keys[u_set[row]] = exponential[u_set[row]]
        chosen[row] = smallest(keys, r, stride)
    return force_query(chosen, ids), u_set


def finish_by_keys(coords: np.ndarray, centre: np.ndarray, dmax: np.float32, u_slots: np.ndarray,
                   chosen: np.ndarray, count: int, rng: np.random.Generator) -> None:
    """Draw the rest of a row by exponential keys over the points it has not drawn: the same law continued.

    Args:
        coords: (3, N) float64, the points by position (``Cells`` order).
        centre: (3,) float64, the query. dmax: its float32 d_max.
        u_slots: (m,) positions of the row's U.
        chosen: (L,) int64 positions, the first ``count`` drawn; the rest are written here, in draw order.
        count: the positions drawn so far.
        rng: the row's generator, past the variates it took.
    """
    n, r = coords.shape[1], len(chosen)
    g = eq1_weights(distances(coords, centre[:, None]), np.asarray([[dmax]]))[0]
    g[u_slots] = 1.0
    keys = rng.standard_exponential(n) / g
    keys[chosen[:count]] = np.inf
    chosen[count:] = smallest(keys, r - count, max(1, n // (8 * r)))


def smallest(keys: np.ndarray, r: int, stride: int) -> np.ndarray:
    """Ids of the r smallest keys, in increasing key order.

    The r-th smallest key of any subset of at least r keys bounds the row's r-th smallest from above, so only
    keys under that bound are partitioned: exact, and 0.5 ms per row of 100k keys against 1.2 for a partition of
    all of them.

    Args:
        keys: (N,) float64. r: how many, <= N. stride: the subset is keys[::stride], which must hold r or more.

    Returns:
        (r,) int64: [j] the index of the j-th smallest key.
    """
    bound = np.partition(keys[::stride], r - 1)[r - 1]
    candidates = np.flatnonzero(keys <= bound)
    chosen = candidates[np.argpartition(keys[candidates], r - 1)[:r]]
    return chosen[np.argsort(keys[chosen])]
