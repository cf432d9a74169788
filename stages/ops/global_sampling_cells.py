"""Global sampling's grid cells and proposal envelopes (docs/method.md §2.4, "computing the draw"); the public
draw is ``stages.ops.global_sampling``.

Ids proposed from an envelope h >= g and accepted with probability g_j / h_j are independent draws from g / sum g,
and the first occurrences of such a stream are exactly the sequential draw without replacement. The envelope puts
on every point the bound of g (before U) over its grid cell (``Cells``: the cell's bounding box is no nearer the
query than its points), and mass 1 more on each member of the uniform set U, accepted there with probability
1 - g_j, so that U's members are accepted with density 1. About 75% of proposals are kept and only the proposed
ids' distances are computed: a row costs O(r + cells), not O(N), and a block of rows is computed together, element
by element (``draw_rows``). A row that has not finished after N proposals draws its remaining ids by exponential
keys (``global_sampling_keys.finish_by_keys``), which continues the same law. d_max is the exact maximum distance,
found among the points that can reach it (``FarthestPoint``).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stages.ops.global_sampling_keys import (
    FALLOFF,
    FLOOR,
    NO_INDEX,
    Streams,
    distances,
    draw_random_set,
    eq1_weights,
    finish_by_keys,
    first_occurrences,
    force_query,
    random_sets,
)

# Proposals a row may make, per point of the cloud, before it draws the rest by exponential keys: past N proposals
# the O(N) key pass costs no more than the proposals already made.
PROPOSAL_BUDGET = 1.0
# A row's first round makes this many times the proposals it expects to need, so that almost every row finishes in
# one round: the expected yield, from the midpoint of each cell's bounds on g, is within 4% of the true one on
# four synth shapes, and a second round costs its ~30 numpy calls whatever its size.
FIRST_ROUND_MARGIN = 1.08
# Grid cells per axis of the proposal envelope: 512 cells, about a few hundred non-empty on a surface.
CELLS_PER_AXIS = 8
# Bins per cell of the guide that finds a proposal's cell: more bins, fewer proposals in a bin with a cell boundary.
GUIDE_BINS = 8


class Cells:
    """The cloud cut into a grid of CELLS_PER_AXIS^3 cells, for proposals that follow g closely.

    Points are kept in cell order: position i holds point ``order[i]`` (``rank`` is the inverse), ``coords``
    (3, N) and its rows x, y, z are the points in that order, and each non-empty cell c is the slice
    start_c : start_c + count_c, with ``low`` / ``high`` (3, C) the bounding box of its points. No point of a cell
    is nearer a query than the box, so h_c = clip(1 - 1.5 d_box / dmax, 0.05, 1) bounds the g of every point of the
    cell from above. A row works on positions, not ids: the proposals of a row fall mostly in a few near cells,
    whose points are then neighbours in memory (2x faster than gathering by id).

    Args:
        coords: (3, N) float64, column i point i.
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
        """Upper and lower bounds of g over each cell, for B queries.

        Args:
            centres: (3, B) float64, column b query b. dmax: (B,) float32, their d_max.

        Returns:
            (B, C) float64 each: [b, c] query b's envelope h_c over cell c (from the box's nearest point), and its
            floor (from the box's farthest corner, no nearer than any point of the cell).
        """
        low, high = self.low[:, None, :], self.high[:, None, :]
        below, above = low - centres[:, :, None], centres[:, :, None] - high
        gap = np.maximum(np.maximum(below, above), 0.0)
        reach = np.maximum(np.abs(below), np.abs(above))
        scale = np.asarray(dmax, dtype=np.float64)[:, None]
        # A cloud of coincident points has dmax = 0 and every weight 1, as in ``eq1_weights``.
        near, far = (np.divide(np.sqrt((d * d).sum(axis=0)), scale, out=np.zeros(d.shape[1:]), where=scale > 0)
                     for d in (gap, reach))
        # Widened by a part in 1e9 so that rounding can never put a point's g above its cell's bound.
        return (np.minimum(np.clip(1.0 - FALLOFF * near, FLOOR, 1.0) * (1 + 1e-9), 1.0),
                np.clip(1.0 - FALLOFF * far, FLOOR, 1.0))


class FarthestPoint:
    """Exact distance from a query to the farthest point of the cloud, without measuring every point.

    Points are sorted by their distance rho to the centroid. A point p can only be farther from q than a bound b if
    rho_p >= b - rho_q (triangle inequality), so only the outermost prefix passing that test is measured. b is the
    farthest of the outermost points of the cells, within a cell's diagonal of the maximum: on a 100k torus the
    prefix is 14% of the points, against 63% for b the farthest of the cloud's 64 outermost points (0.77 of the
    maximum on average). The maximum is the same float as a full scan's: the same formula, over a set holding the
    farthest point.

    Args:
        coords: (3, N) float64, column i point i. cells: the same cloud's ``Cells``.
    """

    def __init__(self, coords: np.ndarray, cells: Cells):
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
        """d_max of B queries.

        Args:
            ids: (B,) the queries' point ids.

        Returns:
            (B,) float64: [b] the distance from query b to the farthest point of the cloud.
        """
        centres = self.coords[:, ids]
        bound = distances(self.bound_points, centres).max(axis=1)
        rho_q = np.sqrt(((centres - self.centroid[:, None]) ** 2).sum(axis=0))
        # The margin covers rounding in rho and in the bound (a few ulp of the cloud's extent).
        threshold = bound - rho_q - 1e-9 * (bound + rho_q)
        # rho is decreasing: the candidates are the prefix with rho >= threshold
        counts = np.searchsorted(-self.rho, -threshold, side="right")
        return np.array([distances(self.outer[:, :count], centres[:, [b]]).max()
                         for b, count in enumerate(np.maximum(counts, 1))])


class Guide:
    """Each mass's cell, ``min(searchsorted(cumulative[row], mass, side="right"), C - 1)``, for many masses of a
    block's rows at once, without a binary search's unpredictable branches (they cost ~60 ns a mass on random
    masses), as a block-flat index row * C + cell.

    Each row's range [0, total) is cut into GUIDE_BINS * C equal bins, and each bin keeps how many of the row's
    inner boundaries (its first C - 1 cumulative masses: a mass at or past the last one belongs to the last cell)
    fall in earlier bins (lo) and in it or earlier (hi). A value's bin is the truncated product value *
    (bins / total), the same rounded product for masses and boundaries, so a mass in bin b has at least lo_b and at
    most hi_b boundaries at or below it: exact when the two agree, and otherwise counted by stepping over the few
    boundaries inside the bin.

    Args:
        cumulative: (B, C) float64, [b, c] row b's mass up to and including cell c: each row non-decreasing and
            positive at its end.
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
        """The cells of masses in their rows.

        Args:
            value: (P,) float64 masses in [0, total of their row). row: (P,) int64, each mass's row.

        Returns:
            (P,) int64: [p] the block-flat cell row[p] * C + cell of value[p].
        """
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


class Envelope:
    """The proposal envelopes of a block of B rows over C cells of N points: the cells' part of row b has mass
    ``cells_mass[b]``, its whole envelope ``total[b]`` = m + that.

    lower, bound, last, start (B * C,), flattened by row: each cell's mass interval [lower, lower + count h),
    its h, its last point's offset in the cell (count - 1) and its first position.

    Args:
        cells: the cloud's ``Cells``. bounds: (B, C) float64, [b, c] row b's h over cell c (``Cells.bounds``).
        m: the size of U.
    """

    def __init__(self, cells: Cells, bounds: np.ndarray, m: int):
        rows = len(bounds)
        mass_of_cell = bounds * cells.count
        cumulative = np.cumsum(mass_of_cell, axis=1)
        self.cells_mass = cumulative[:, -1]
        self.total = m + self.cells_mass
        self.lower, self.bound = (cumulative - mass_of_cell).ravel(), bounds.ravel()
        self.last, self.start = np.tile(cells.count - 1, rows), np.tile(cells.start, rows)
        self.guide = Guide(cumulative)

    def locate(self, mass: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse-CDF sampling of the cells' parts, each point of cell c holding mass h_c.

        Args:
            mass: (P,) float64 masses in [0, cells_mass) of their rows (a negative one gives a position to
                overwrite). row: (P,) int64, each mass's row.

        Returns:
            (P,) int64: [p] the position (``Cells`` order) at mass p; (P,) float64: its cell's h.
        """
        flat = self.guide.cell_of(mass, row)
        within = mass - self.lower.take(flat)
        cell_bound = self.bound.take(flat)
        within /= cell_bound
        # truncation takes a mass rounded just below its cell's interval to the cell's first point
        offset = np.minimum(within.astype(np.int64), self.last.take(flat))
        offset += self.start.take(flat)
        return offset, cell_bound


class Scratch(NamedTuple):
    """Marks of a block of B rows by (row, position), flattened to row * N + position (B * N,), blank again after
    each block: taken (bool, a row's points drawn in earlier rounds) and first (int32, a mark's first index among
    a round's accepted proposals, else NO_INDEX)."""

    taken: np.ndarray
    first: np.ndarray

    @classmethod
    def blank(cls, size: int) -> "Scratch":
        return cls(np.zeros(size, dtype=bool), np.full(size, NO_INDEX, dtype=np.int32))


def draw_rows(cells: Cells, ids: np.ndarray, dmax: np.ndarray, bounds: np.ndarray, floors: np.ndarray, r: int,
              m: int, batch: int, streams: Streams, draw: int, scratch: Scratch) -> tuple[np.ndarray, np.ndarray]:
    """One draw for a block of B queries by proposals from the cells' envelope. Needs N >= r.

    Proposals come from an envelope of two parts. The cells' part puts mass h_c on each point of cell c and
    accepts point j with probability g_j / h_c, g before U; the U part puts mass 1 on each member of U and
    accepts it with probability 1 - g_j. A member of U is then accepted with density h_c g_j / h_c + (1 - g_j)
    = 1 and any other point with density g_j: accepted points are independent draws from g / sum g, U
    included. Each row draws its variates from its own stream (U, then each round's masses and acceptance
    variates), in the same order whatever the block holds; the arithmetic on them runs over the whole block at
    once, element by element, so a row never depends on the others.

    Args:
        cells: the cloud's ``Cells``.
        ids: (B,) the queries' point ids. dmax: (B,) float32, their d_max.
        bounds, floors: (B, C) float64, [b, c] the bounds of query b's g over cell c above and below
            (``Cells.bounds``).
        r: L, the ids kept per row. m: the size of U (it follows from r', which may exceed L).
        batch: U's first doubles (``random_set_batch``). streams: the shape's streams. draw: the draw's index d.
        scratch: the thread's marks for B rows, blank, left blank.

    Returns:
        (B, L) int64: [b, j] the j-th id of query b's draw (j = 0 first), the query forced in; (B, m) int64: each
        row's U.
    """
    n, rows = len(cells.x), len(ids)
    base = np.arange(rows) * n  # each row's offset in the scratch marks
    envelope = Envelope(cells, bounds, m)
    # The envelope's expected yield per proposal, each cell's g taken halfway between its bounds.
    expected = (m + 0.5 * (envelope.cells_mass + (floors * cells.count).sum(axis=1))) / envelope.total
    chunk = (FIRST_ROUND_MARGIN * r / expected).astype(np.int64) + 16
    # A row's stream: U's batch, then each round's masses and acceptance variates; round 1's in the same call.
    first_round = [streams.at(draw, query).random(batch + 2 * size)
                   for query, size in zip(ids.tolist(), chunk.tolist())]
    taken = batch + 2 * chunk
    u_sets, short = random_sets(np.stack([variates[:batch] for variates in first_round]), n, m, scratch.first)
    for row in np.flatnonzero(short):  # a batch short of m distinct ids (rare): U's second source
        u_sets[row] = draw_random_set(streams.at(draw, int(ids[row])), n, m, batch)
    u_slots = cells.rank.take(u_sets)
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
        # Masses below m fall in the U part, the rest in the cells' part, located for every proposal (cheaper
        # than splitting by a mask) and overwritten for the U part's few.
        slots, ratio = envelope.locate(mass - m, row_of)
        u_part = np.flatnonzero(mass < m)
        slots[u_part] = u_slots.ravel().take(mass.take(u_part).astype(np.int64) + row_of.take(u_part) * m)
        weight = proposal_weights(cells, slots, centres.take(row_of, axis=1), scale.take(row_of))
        np.divide(weight, ratio, out=ratio)
        ratio[u_part] = 1.0 - weight.take(u_part)
        kept = np.flatnonzero(np.concatenate(accepts) < ratio)
        accepted_row = row_of.take(kept)
        accepted = slots.take(kept)
        accepted += base.take(accepted_row)
        # First occurrences, in order, of the accepted points not drawn in earlier rounds: the sequential draw's
        # next ones.
        fresh = first_occurrences(accepted, len(scratch.first), scratch.first)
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
            finish_by_keys(cells.coords, centres[:, row], dmax[row], u_slots[row], chosen[row], count[row],
                           streams.at(draw, int(ids[row]), int(taken[row])))
        active = active[within_budget]
        # Enough proposals for the points still wanted at the row's rate so far, with a margin.
        done = np.take(count, active)
        chunk[active] = (1.25 * (r - done) * proposed[active] / np.maximum(done, 1)).astype(np.int64) + 16
    scratch.taken[(chosen[carried_over] + base[carried_over, None]).ravel()] = False
    return force_query(cells.order.take(chosen), ids), u_sets


def proposal_weights(cells: Cells, slots: np.ndarray, centre: np.ndarray,
                     scale: np.float64 | np.ndarray) -> np.ndarray:
    """g before U of proposed points, by ``distances``'s operations in the same order, so that ``eq1_weights``
    gives the same bits.

    Args:
        cells: the cloud's ``Cells``. slots: (P,) int64 positions (``Cells`` order).
        centre: (3,) or (3, P) float64, the query, or each proposal's query.
        scale: float64 d_max, one, or one per proposal (P,).

    Returns:
        (P,) float64: [p] the weight of the point at slots[p].
    """
    squared = cells.x.take(slots)
    squared -= centre[0]
    squared *= squared
    for axis, c in ((cells.y, centre[1]), (cells.z, centre[2])):
        term = axis.take(slots)
        term -= c
        term *= term
        squared += term
    return eq1_weights(np.sqrt(squared, out=squared), scale)
