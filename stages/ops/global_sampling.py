"""Global samples of a cloud per query point (seed eq. 1 as docs/method.md §2.4 resolves it), by rejection sampling.

``global_sample`` draws them; ``sampling_weights`` rebuilds a row's weights g from (points, query, dmax, U) bit for
bit, for inspection, and ``random_set`` rebuilds a row's uniform set U from the seed. The law, the streams and the
draw by keys are in ``global_sampling_keys``; the grid cells and proposal envelopes in ``global_sampling_cells``.

The law: per query and draw, with d_j = ||p_j - p_query|| and the weights
    g_j = clip(1 - 1.5 d_j / dmax, 0.05, 1), then g_j = 1 for j in U (m = int(r / 1.5) uniform distinct ids: the
    paper's random set, written R there),
the r ids are drawn sequentially without replacement with probability proportional to g among the ids not yet
drawn, and the first L kept. If the query is not among them it replaces slot 0, so the ids a reader takes always
hold it (kept from a longer row, a prefix could miss a query drawn late).

How (docs/method.md §2.4, "computing the draw"): ids are proposed from an envelope h >= g over grid cells and
accepted with probability g_j / h_j (``global_sampling_cells``): a row costs O(r + cells), not O(N). A row that
has not finished after N proposals draws its remaining ids by exponential keys over the ids not yet drawn, which
continues the same law. dmax is the exact maximum distance, found among the points that can reach it. Clouds of
fewer than KEYS_BELOW * r points, where an O(N) row is cheap, are drawn by keys throughout, with dmax from the same
full distances.

Randomness: query q's row in draw d reads its own stream alone (``query_rng(seed, d, queries[q])``: the shape's
PCG64DXSM stream from its own far-apart place), so a row never depends on the block size, on D, or on which other
queries are asked for (and a repeated query id repeats its row). A row's stream holds, in order, U's batch
(``draw_random_set``) and then the draw's variates: each round's masses and acceptance variates, or the keys'
exponentials. A thread moves one generator from row to row instead of seeding one per row (38 us a row).
"""
from __future__ import annotations

import os
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Literal, NamedTuple

import numpy as np

from pipeline.interrupts import check_interrupted
from pipeline.validation import Count, NonNegativeFloat, check, int_in
from stages.ops._checks import check_points
from stages.ops.global_sampling_cells import Cells, FarthestPoint, Scratch, draw_rows
from stages.ops.global_sampling_keys import (
    FALLOFF,
    FLOOR,
    JUMP,
    Streams,
    check_seed,
    distances,
    draw_by_keys,
    draw_random_set,
    eq1_weights,
    force_query,
    random_set_batch,
    random_set_size,
)

__all__ = ["DEFAULT_BLOCK", "FALLOFF", "FLOOR", "JUMP", "KEYS_BELOW", "MAX_MARKS", "GlobalSample", "draw_random_set",
           "global_sample", "query_rng", "random_set", "random_set_batch", "random_set_size", "sampling_weights"]

# -1 asks for one thread per core
_WORKERS = Literal[-1] | Count

# Queries per block a thread takes at a time: bounds the (block, N) distances of the keys and the (block, 64) ones
# of the dmax bound; it never changes a row. Proposals draw a block's rows together, so each numpy call covers
# ~100k proposals: on 2 threads blocks of 64 draw a row in 258 us against 336 for blocks of 16 on one thread
# (100k points, r = 1200), and two threads gain where per-row calls would fight over the GIL.
DEFAULT_BLOCK = 64
# A thread drawing proposals keeps (block, N) marks of 5 bytes each: blocks shrink on large clouds to keep them
# under MAX_MARKS (40 MB a thread).
MAX_MARKS = 8_000_000

# Clouds of fewer than KEYS_BELOW * r points draw by exponential keys over all N, a block of queries vectorised at
# a time. Proposals cost about the same per row whatever N is (about 300 us at r = 1200 on 2 cores), keys grow with
# N: measured on a torus at r = 1200, keys 350 against proposals 430 us a row at N = 5000, 310-410 against 280-300
# at 10k, 515 against 300 at 20k.
KEYS_BELOW = 8


class GlobalSample(NamedTuple):
    """What ``global_sample`` draws: D draws of Q queries' rows of L ids.

    idx: (D, Q, L) int32. idx[d, q, j] = i means point i was the j-th point drawn for query q in draw d (j = 0
        drawn first): the first L of the r drawn, which are themselves the sequential draw's first L, so only they
        are drawn. Each row holds L distinct ids and always the query. When N < r a row is a random permutation of
        all N points (its first L), followed by -1 in slots N..L-1 (docs/method.md §2.4 pads with 0, a real id; -1
        cannot be).
    dmax: (Q,) float32, d_max of each query: its distance to the farthest point of the cloud.
    r_set: (D, Q, m) int32, m = int(r / 1.5). r_set[d, q, j] = i means point i is the j-th member of the uniform
        set U of query q in draw d, so its weight was set to 1. All -1 when N < r (no weighted draw happens).
    """

    idx: np.ndarray
    dmax: np.ndarray
    r_set: np.ndarray


def query_rng(seed: int | Sequence[int], draw: int, query: int) -> np.random.Generator:
    """A new generator at the start of one query's row in one draw: the shape's PCG64DXSM stream (seeded by
    ``SeedSequence(seed)``) advanced to the row's place, ((draw << 32) + query) * JUMP steps (mod 2^128).

    Args:
        seed: a non-negative int or a non-empty sequence of them (the shape's entropy).
        draw: the draw's index d, an int in [0, 2^32).
        query: the query's point id, an int in [0, 2^32).

    Returns:
        The generator, independent of any other.
    """
    entropy = check_seed(seed)
    check("draw", draw, int_in(0, 2 ** 32 - 1))
    check("query", query, int_in(0, 2 ** 32 - 1))
    return Streams(entropy).fresh(draw, query)


def random_set(seed: int | Sequence[int], draw: int, query: int, n: int, r: int) -> np.ndarray:
    """The uniform set U of one row, as ``global_sample`` makes it: ``draw_random_set`` on the row's stream.

    Args:
        seed: the shape's entropy, as given to ``global_sample``. draw: the draw's index d. query: the query's
            point id.
        n: N, the cloud's points, >= 1. r: r', the ids of a full draw, >= 1.

    Returns:
        (m,) int64, m = int(r / 1.5): [j] the j-th member of U, a point id; empty when n < r (no U is drawn).
    """
    check("n", n, Count)
    check("r", r, Count)
    if n < r:
        return np.empty(0, dtype=np.int64)
    m = random_set_size(r)
    return draw_random_set(query_rng(seed, draw, query), n, m, random_set_batch(n, m))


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
    """Draw D global samples of r distinct ids per query by eq. 1, the first L = ``keep`` of each kept (the law:
    the module docstring).

    Args:
        points: (N, 3) float32 or float64, finite, the whole cloud; row i point i.
        queries: (Q,) integer point ids in [0, N); row q of each draw is query q's.
        r: r', the ids of a full draw (1200), >= 1; it sets m = int(r / 1.5).
        keep: L in [1, r], or None for r (a smaller keep draws the same law's first ids, not the bits of a longer
            row's prefix).
        draws: D >= 1.
        seed: a non-negative int or a sequence of them (the shape's entropy).
        block: queries per thread task, >= 1 (never changes the result; proposals use fewer on clouds past
            MAX_MARKS / block points).
        workers: threads that draw blocks at once, an int >= 1 or -1 for one per core (never changes the result).

    Returns:
        GlobalSample(idx (D, Q, L) int32, dmax (Q,) float32, r_set (D, Q, m) int32), as its docstring says.
    """
    points = check_points(points)
    n = len(points)
    queries = _check_ids("queries", queries, n)
    check("r", r, Count)
    width = r if keep is None else check("keep", keep, int_in(1, r), f" (r = {r})")
    check("draws", draws, Count)
    check("block", block, Count)
    check("workers", workers, _WORKERS)
    streams = Streams(check_seed(seed))
    m = random_set_size(r)
    batch = random_set_batch(n, m) if n >= r else 0
    idx = np.full((draws, len(queries), width), -1, dtype=np.int32)
    r_set = np.full((draws, len(queries), m), -1, dtype=np.int32)
    dmax = np.empty(len(queries), dtype=np.float32)
    coords = np.asarray(points, dtype=np.float64).T.copy()
    by_proposals = n >= max(KEYS_BELOW * r, r)
    # Only proposals need the cells and the pruned dmax; keys measure every point of the cloud anyway.
    cells = Cells(coords) if by_proposals else None
    farthest = FarthestPoint(coords, cells) if by_proposals else None
    step = max(1, min(block, MAX_MARKS // n)) if by_proposals else block

    def fill_block(start: int) -> None:
        check_interrupted()  # an interrupted run stops within one block instead of finishing the cloud
        rows = slice(start, start + step)
        ids = queries[rows]
        if not by_proposals:
            dist = distances(coords, coords[:, ids])
            dmax[rows] = dist.max(axis=1)
            if n < r:
                for draw in range(draws):
                    kept = np.stack([streams.at(draw, query).permutation(n)[:width] for query in ids])
                    idx[draw, rows, :kept.shape[1]] = force_query(kept, ids)
                return
            g = eq1_weights(dist, dmax[rows][:, None])
            for draw in range(draws):
                idx[draw, rows], r_set[draw, rows] = draw_by_keys(g, ids, width, m, batch, streams, draw)
            return
        dmax[rows] = farthest.distances(ids)
        bounds, floors = cells.bounds(coords[:, ids], dmax[rows])
        if not hasattr(per_thread, "scratch"):
            per_thread.scratch = Scratch.blank(min(step, len(queries)) * n)
        for draw in range(draws):
            idx[draw, rows], r_set[draw, rows] = draw_rows(cells, ids, dmax[rows], bounds, floors, width, m,
                                                           batch, streams, draw, per_thread.scratch)

    # Blocks write disjoint rows and each row depends on its own stream alone, so threads cannot change a bit.
    threads = (os.cpu_count() or 1) if workers == -1 else workers
    per_thread = threading.local()  # each thread reuses its block's scratch marks (B * N)
    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(fill_block, range(0, len(queries), step)))
    return GlobalSample(idx, dmax, r_set)


def sampling_weights(points: np.ndarray, query: int, dmax: float, r_set: np.ndarray) -> np.ndarray:
    """The weights g that one query's draw used, rebuilt from what ``global_sample`` returned.

    Args:
        points: (N, 3) float, the cloud given to ``global_sample``.
        query: the query's point id.
        dmax: its float32 d_max.
        r_set: (m,) integer, its uniform set U for one draw (-1 entries are ignored).

    Returns:
        (N,) float64: [i] point i's weight. g / g.sum() is the law of the first drawn id; later ids follow g
        renormalised over the ids not yet drawn.
    """
    points = check_points(points)
    check("query", query, int_in(0, len(points) - 1), f" (N = {len(points)})")
    r_set = _check_ids("r_set", r_set, len(points), allow_fill=True)
    check("dmax", dmax, NonNegativeFloat)
    coords = np.asarray(points, dtype=np.float64).T
    g = eq1_weights(distances(coords, coords[:, [query]]), np.asarray([[dmax]], dtype=np.float32))[0]
    g[r_set[r_set >= 0]] = 1.0
    return g


def _check_ids(name: str, ids: np.ndarray, n: int, *, allow_fill: bool = False) -> np.ndarray:
    ids = np.asarray(ids)
    if ids.ndim != 1 or ids.dtype.kind not in "iu":
        raise ValueError(f"{name} must be integer ids (Q,); got {ids.dtype} {ids.shape}")
    low = -1 if allow_fill else 0
    if len(ids) and (ids.min() < low or ids.max() >= n):
        raise ValueError(f"{name} must be ids in [{low}, N); got values in [{ids.min()}, {ids.max()}] (N = {n})")
    return ids
