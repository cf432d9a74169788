"""Global sampling (docs/method.md §2.4): its law against exact enumeration and a slow sequential oracle, by each way
of computing the draw (proposals alone, exponential keys alone, and proposals finished by keys), its structure
(query included, distinct ids, -1 fill), the exact dmax, reproducibility, and the weights rebuilt for inspection."""
import itertools
from collections import Counter

import numpy as np
import pytest
from scipy import stats

from stages.ops import global_sampling, global_sampling_cells, global_sampling_keys
from stages.ops.global_sampling import (
    draw_random_set,
    global_sample,
    query_rng,
    random_set,
    random_set_batch,
    random_set_size,
    sampling_weights,
)

LINE = np.array([[x, 0.0, 0.0] for x in (0.0, 0.1, 0.3, 0.5, 0.8, 1.0)])


def _eq1_weights(points: np.ndarray, query: int) -> np.ndarray:
    d = np.linalg.norm(points - points[query], axis=1)
    return np.clip(1.0 - 1.5 * d / d.max(), 0.05, 1.0)


def _exact_law(points: np.ndarray, query: int, r: int, keep: int | None = None) -> dict[tuple, float]:
    """P(final ordered row) by enumerating every uniform set U (of r' = r's size) and every ordered sequential draw
    of its first ``keep`` ids (default r), then forcing the query into them."""
    n = len(points)
    law: Counter = Counter()
    subsets = list(itertools.combinations(range(n), random_set_size(r)))
    for subset in subsets:
        g = _eq1_weights(points, query)
        g[list(subset)] = 1.0
        for seq in itertools.permutations(range(n), keep or r):
            p, left = 1.0, g.sum()
            for j in seq:
                p *= g[j] / left
                left -= g[j]
            row = list(seq)
            if query not in row:
                row[0] = query
            law[tuple(row)] += p / len(subsets)
    return law


def _sequential_oracle(points: np.ndarray, query: int, r: int, rng: np.random.Generator) -> list[int]:
    """Slow reference: U uniform, then one weighted rng.choice at a time over the ids not yet drawn."""
    n = len(points)
    g = _eq1_weights(points, query)
    g[rng.choice(n, random_set_size(r), replace=False)] = 1.0
    drawn = []
    for _ in range(r):
        j = rng.choice(n, p=g / g.sum())
        drawn.append(j)
        g[j] = 0.0
    if query not in drawn:
        drawn[0] = query
    return drawn


# The three ways of computing a row: keys over all points (small clouds), proposals alone, and proposals finished
# by keys (the default budget on these small clouds often switches mid-row): (KEYS_BELOW, PROPOSAL_BUDGET).
WAYS = pytest.mark.parametrize(("keys_below", "budget"), [(1e9, 1.0), (0, 1e9), (0, 1.0)],
                               ids=["keys", "proposals", "proposals-then-keys"])


def _way(monkeypatch, keys_below, budget):
    monkeypatch.setattr(global_sampling, "KEYS_BELOW", keys_below)
    monkeypatch.setattr(global_sampling_cells, "PROPOSAL_BUDGET", budget)


@WAYS
@pytest.mark.parametrize(("r", "keep"), [(3, None), (4, 2)], ids=["whole-rows", "first-2-of-4"])
def test_ordered_rows_follow_the_exact_law(keys_below, budget, r, keep, monkeypatch):
    """Kept prefixes too: the first 2 of r' = 4 (U of 2 ids) with the query forced into them."""
    _way(monkeypatch, keys_below, budget)
    query, draws = 1, 12000
    law = _exact_law(LINE, query, r, keep)
    rows = global_sample(LINE, np.array([query]), r, keep=keep, draws=draws, seed=11).idx[:, 0]
    observed = Counter(map(tuple, rows.tolist()))
    assert set(observed) <= set(law)
    cells = sorted(law, key=law.get, reverse=True)
    expected = np.array([law[c] for c in cells]) * draws
    counts = np.array([observed[c] for c in cells], dtype=float)
    assert expected.min() >= 5  # every chi-square cell is well populated
    assert stats.chisquare(counts, expected).pvalue > 1e-3


@WAYS
def test_inclusion_frequencies_match_the_sequential_oracle(keys_below, budget, monkeypatch):
    _way(monkeypatch, keys_below, budget)
    rng = np.random.default_rng(5)
    points = rng.random((30, 3))
    query, r, trials = 7, 6, 4000
    ours = global_sample(points, np.array([query]), r, draws=trials, seed=3).idx[:, 0]
    oracle = np.array([_sequential_oracle(points, query, r, rng) for _ in range(trials)])
    a = np.bincount(ours.ravel(), minlength=30).astype(float)
    b = np.bincount(oracle.ravel(), minlength=30).astype(float)
    assert a[query] == b[query] == trials
    others = np.arange(30) != query
    pooled = (a + b)[others] / (2 * trials)
    z2 = (a - b)[others] ** 2 / (2 * trials * pooled * (1 - pooled))
    # Each row holds r - 1 other ids, one linear constraint on the 29 differences.
    assert stats.chi2.sf(z2.sum(), df=others.sum() - 1) > 1e-3


def _structure_cases():
    for n, r in itertools.product((5, 50, 400), (1, 2, 7, 50, 64)):
        yield n, r


@pytest.mark.parametrize(("n", "r"), list(_structure_cases()))
def test_rows_hold_the_query_distinct_ids_and_fill_only_past_n(n, r):
    rng = np.random.default_rng(n + r)
    points = rng.random((n, 3)).astype(np.float32)
    queries = rng.permutation(n)[:9]
    out = global_sample(points, queries, r, draws=2, seed=n, block=4)
    m = random_set_size(r)
    assert out.idx.dtype == out.r_set.dtype == np.int32 and out.dmax.dtype == np.float32
    assert out.idx.shape == (2, len(queries), r) and out.r_set.shape == (2, len(queries), m)
    want_dmax = np.linalg.norm(points[None].astype(np.float64) - points[queries, None], axis=-1).max(axis=1)
    np.testing.assert_allclose(out.dmax, want_dmax, rtol=1e-6)
    for d, q in itertools.product(range(2), range(len(queries))):
        row, r_set = out.idx[d, q], out.r_set[d, q]
        real = row[row >= 0]
        assert queries[q] in real
        assert len(set(real)) == len(real) == min(n, r)
        assert (real < n).all()
        # -1 fills exactly the slots past N, so a padded slot never reads as a point.
        np.testing.assert_array_equal(row < 0, np.arange(r) >= n)
        if n < r:
            assert sorted(real) == list(range(n))
            assert (r_set == -1).all()
        else:
            assert len(set(r_set)) == m and ((r_set >= 0) & (r_set < n)).all()
            if queries[q] not in row[1:]:
                assert row[0] == queries[q]


@pytest.mark.parametrize(("n", "r", "keep"), list(itertools.product((5, 50, 400), (7, 64), (1, 3, 6))))
def test_kept_rows_are_prefixes_holding_the_query_with_r_primes_random_set(n, r, keep):
    """keep ids of an r'-draw: distinct, the query among them, -1 past N only, U as large as r' makes it."""
    rng = np.random.default_rng(n * r + keep)
    points = rng.random((n, 3))
    queries = rng.permutation(n)[:9]
    out = global_sample(points, queries, r, keep=keep, draws=2, seed=n, block=4)
    assert out.idx.shape == (2, len(queries), keep) and out.r_set.shape == (2, len(queries), random_set_size(r))
    for d, q in itertools.product(range(2), range(len(queries))):
        row = out.idx[d, q]
        real = row[row >= 0]
        assert queries[q] in real and len(set(real)) == len(real) == min(n, keep)
        np.testing.assert_array_equal(row < 0, np.arange(keep) >= n)
        assert (out.r_set[d, q] >= 0).all() == (n >= r)


@WAYS
def test_rows_do_not_depend_on_block_threads_draw_count_or_other_queries(keys_below, budget, monkeypatch):
    _way(monkeypatch, keys_below, budget)
    points = np.random.default_rng(0).random((300, 3))
    queries = np.array([4, 99, 17, 250, 3, 0, 299])
    whole = global_sample(points, queries, 40, draws=3, seed=(8, 2), block=16, workers=1)
    for block, workers in ((1, 3), (3, 2), (5, 1), (2, -1)):
        part = global_sample(points, queries, 40, draws=3, seed=(8, 2), block=block, workers=workers)
        np.testing.assert_array_equal(part.idx, whole.idx)
        np.testing.assert_array_equal(part.r_set, whole.r_set)
    single = global_sample(points, queries[2:4], 40, draws=1, seed=(8, 2))
    np.testing.assert_array_equal(single.idx[0], whole.idx[0, 2:4])
    assert not np.array_equal(global_sample(points, queries, 40, seed=(8, 3)).idx[0], whole.idx[0])
    assert not np.array_equal(whole.idx[0], whole.idx[1])


def test_weights_rebuild_the_draw_bit_for_bit(monkeypatch):
    monkeypatch.setattr(global_sampling, "KEYS_BELOW", 1e9)  # rows by keys, replayed below
    points = np.random.default_rng(1).random((500, 3)).astype(np.float32)
    queries, r, seed = np.array([10, 321]), 60, 4
    out = global_sample(points, queries, r, draws=2, seed=seed)
    m = random_set_size(r)
    for d, q in itertools.product(range(2), range(2)):
        g = sampling_weights(points, int(queries[q]), out.dmax[q], out.r_set[d, q])
        closed = _eq1_weights(points.astype(np.float64), queries[q])
        off_r = np.setdiff1d(np.arange(500), out.r_set[d, q])
        np.testing.assert_allclose(g[off_r], closed[off_r], rtol=1e-6)
        assert (g[out.r_set[d, q]] == 1).all() and g[queries[q]] == 1
        # U replays from the public generator: the first batch it draws.
        rng, batch = query_rng(seed, d, queries[q]), random_set_batch(500, m)
        np.testing.assert_array_equal(draw_random_set(rng, 500, m, batch), out.r_set[d, q])
        np.testing.assert_array_equal(random_set(seed, d, int(queries[q]), 500, r), out.r_set[d, q])
        # Rows drawn by keys replay as Exp(1) keys over g, in order, from the doubles after U's batch.
        rng = query_rng(seed, d, queries[q])
        rng.random(batch)
        keys = rng.standard_exponential(500) / g
        want = np.argsort(keys)[:r]
        if queries[q] not in want:
            want[0] = queries[q]
        np.testing.assert_array_equal(out.idx[d, q], want)


@pytest.mark.parametrize("batch", [None, 1, 4], ids=["one-batch", "second-source-one-at-a-time", "sometimes-short"])
def test_the_random_set_is_a_uniform_subset_in_uniform_order(batch):
    """U's law (every ordered m-subset equally likely), also where the first batch is short and U comes from the
    second source (always with batches of 1 double, about 60% of rows with 4)."""
    n, m, trials = 6, 3, 12000
    batch = batch or random_set_batch(n, m)
    streams = global_sampling_keys.Streams([3])
    rows = np.array([draw_random_set(streams.fresh(0, t), n, m, batch) for t in range(trials)])
    assert all(len(set(row)) == m for row in rows.tolist()) and rows.min() >= 0 and rows.max() < n
    ordered = Counter(map(tuple, rows.tolist()))
    cells = list(itertools.permutations(range(n), m))  # 120 ordered triples, each 1/120
    counts = np.array([ordered[c] for c in cells], dtype=float)
    assert stats.chisquare(counts).pvalue > 1e-3


@WAYS
@pytest.mark.parametrize("batch", [None, 930], ids=["batch", "short-batches"])
def test_random_set_rebuilds_every_rows_uniform_set(keys_below, budget, batch, monkeypatch):
    """The U a block draws (vectorised over its rows, or row by row) is the one ``random_set`` rebuilds, also for
    rows whose first batch was short (930 doubles, the expected count for 800 ids of 3000: about half the rows)."""
    _way(monkeypatch, keys_below, budget)
    if batch is not None:
        monkeypatch.setattr(global_sampling, "random_set_batch", lambda n, m: batch)
    points = np.random.default_rng(6).random((3000, 3))
    queries = np.arange(0, 3000, 150)
    out = global_sample(points, queries, 1200, keep=50, draws=2, seed=(5, 1), block=8)
    for d, q in itertools.product(range(2), range(len(queries))):
        np.testing.assert_array_equal(random_set((5, 1), d, int(queries[q]), 3000, 1200), out.r_set[d, q])


def test_a_rows_stream_continues_where_its_doubles_left_off():
    """A thread's generator moved to a row after k doubles is the row's own generator after k doubles; rows differ."""
    streams = global_sampling_keys.Streams([4, 2])
    whole = streams.fresh(1, 77).random(40)
    np.testing.assert_array_equal(streams.at(1, 77, 25).random(15), whole[25:])
    np.testing.assert_array_equal(query_rng((4, 2), 1, 77).random(40), whole)
    assert not np.array_equal(streams.fresh(1, 78).random(40), whole)
    assert not np.array_equal(streams.fresh(0, 77).random(40), whole)


def _clouds():
    rng = np.random.default_rng(7)
    sphere = rng.normal(size=(3000, 3))
    yield "uniform", rng.random((4000, 3))
    yield "sphere", sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    yield "plane", np.c_[rng.random((2000, 2)), np.zeros(2000)]
    yield "line", np.c_[rng.random(500), np.zeros((500, 2))]
    yield "duplicates", np.repeat(rng.random((300, 3)), 4, axis=0).astype(np.float32)
    yield "clustered", np.r_[rng.normal(0, 0.01, (2000, 3)), rng.normal(5, 0.01, (20, 3))]


@pytest.mark.parametrize(("name", "points"), list(_clouds()), ids=[name for name, _ in _clouds()])
def test_dmax_is_the_full_scans_maximum_bit_for_bit(name, points):
    queries = np.random.default_rng(1).choice(len(points), 60, replace=False)
    out = global_sample(points, queries, 8)
    coords = np.asarray(points, dtype=np.float64)
    squared = sum((coords[None, :, a] - coords[queries, None, a]) ** 2 for a in range(3))
    np.testing.assert_array_equal(out.dmax, np.sqrt(squared).max(axis=1).astype(np.float32))


@pytest.mark.parametrize(("name", "points"), list(_clouds()), ids=[name for name, _ in _clouds()])
def test_cell_bounds_cover_every_weight_and_proposals_weigh_as_rebuilt(name, points):
    """The envelope's premise (h_c >= g_j for every point of cell c) and the proposal weights' bits."""
    coords = np.asarray(points, dtype=np.float64).T.copy()
    cells = global_sampling_cells.Cells(coords)
    cell_of = np.repeat(np.arange(len(cells.count)), cells.count)  # by position
    for query in np.random.default_rng(2).choice(len(points), 12, replace=False):
        dmax = global_sample(points, np.array([query]), 4).dmax[0]
        g = sampling_weights(points, int(query), dmax, np.array([-1]))[cells.order]
        upper, lower = cells.bounds(coords[:, [query]], np.array([dmax]))
        assert (upper[0, cell_of] >= g).all() and (lower[0, cell_of] <= g).all()
        slots = np.arange(len(points))
        np.testing.assert_array_equal(
            global_sampling_cells.proposal_weights(cells, slots, coords[:, query], np.float64(dmax)), g)


@pytest.mark.parametrize("seed", range(6))
def test_the_guide_finds_each_masss_cell_as_a_binary_search_does(seed):
    """Cells from the guide table against searchsorted on each row, masses on cell boundaries and at the total
    included; rows of many tiny cells in one bin need several steps past boundaries."""
    rng = np.random.default_rng(seed)
    rows, cells = int(rng.integers(1, 6)), int(rng.integers(1, 80))
    mass = rng.choice([0.05, 0.05 * 7, 1.0, 40.0], size=(rows, cells)) * rng.integers(1, 50, (rows, cells))
    mass[:, : cells // 2] = 0.05  # a run of tiny cells shares bins
    cumulative = np.cumsum(mass, axis=1)
    row = rng.integers(0, rows, 2000)
    value = rng.random(2000) * cumulative[row, -1]
    on_boundary = np.arange(300)
    value[on_boundary] = cumulative[row[on_boundary], rng.integers(0, cells, 300)]
    value[300:320] = cumulative[row[300:320], -1]
    want = np.minimum([np.searchsorted(cumulative[b], v, side="right") for b, v in zip(row, value)], cells - 1)
    got = global_sampling_cells.Guide(cumulative).cell_of(value, row)
    np.testing.assert_array_equal(got, row * cells + want)


def test_a_large_cloud_draws_by_proposals_within_the_budget(monkeypatch):
    """At N >> r the rows finish by proposals: forbidding the keys (an exception in their place) changes nothing."""
    points = np.random.default_rng(3).random((20000, 3))
    queries = np.arange(0, 20000, 997)
    want = global_sample(points, queries, 50, draws=2, seed=9)

    def no_keys(*args):
        raise AssertionError("the key pass ran")

    monkeypatch.setattr(global_sampling_keys, "smallest", no_keys)
    got = global_sample(points, queries, 50, draws=2, seed=9)
    np.testing.assert_array_equal(got.idx, want.idx)


def test_far_points_get_the_floor_and_coincident_clouds_weigh_one():
    g = sampling_weights(LINE, 0, 1.0, np.array([-1, -1]))
    np.testing.assert_allclose(g, [1.0, 0.85, 0.55, 0.25, 0.05, 0.05])
    assert random_set_size(1200) == 800
    same = np.zeros((20, 3))
    out = global_sample(same, np.array([3]), 8)
    assert out.dmax[0] == 0 and len(set(out.idx[0, 0])) == 8 and 3 in out.idx[0, 0]
    np.testing.assert_array_equal(sampling_weights(same, 3, 0.0, out.r_set[0, 0]), np.ones(20))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"points": np.zeros((5, 2))}, r"points must be float32 or float64 \(N, 3\); got float64 \(5, 2\)"),
        ({"points": np.full((5, 3), np.nan)}, r"points must be finite; got 15 non-finite values"),
        ({"queries": np.array([0.0])}, r"queries must be integer ids \(Q,\); got float64 \(1,\)"),
        ({"queries": np.zeros((1, 1), dtype=int)}, r"queries must be integer ids \(Q,\); got int64 \(1, 1\)"),
        ({"queries": np.array([0, 5])}, r"queries must be ids in \[0, N\); got values in \[0, 5\] \(N = 5\)"),
        ({"queries": np.array([-1])}, r"queries must be ids in \[0, N\); got values in \[-1, -1\] \(N = 5\)"),
        ({"r": 0}, r"r must be >= 1; got 0"),
        ({"r": 3.0}, r"r must be an int; got 3\.0"),
        ({"keep": 0}, r"keep must be >= 1; got 0 \(r = 3\)"),
        ({"keep": 4}, r"keep must be <= 3; got 4 \(r = 3\)"),
        ({"draws": 0}, r"draws must be >= 1; got 0"),
        ({"block": 0}, r"block must be >= 1; got 0"),
        ({"workers": 0}, r"workers must be -1 or >= 1; got 0"),
        ({"seed": -1}, r"seed must be >= 0; got -1"),
        ({"seed": (1, -2)}, r"seed\.1 must be >= 0; got -2"),
        ({"seed": ()}, r"seed must be a tuple of at least 1 items; got \(\)"),
        ({"seed": 1.5}, r"seed must be an int; got 1\.5"),
    ],
)
def test_bad_sampling_arguments_are_refused(kwargs, match):
    args = {"points": np.random.default_rng(0).random((5, 3)), "queries": np.array([1]), "r": 3} | kwargs
    with pytest.raises(ValueError, match=match):
        global_sample(**args)


@pytest.mark.parametrize(
    ("seed", "draw", "query", "match"),
    [
        (-3, 0, 0, r"seed must be >= 0; got -3"),
        (1, -1, 0, r"draw must be >= 0; got -1"),
        (1, 0, 2.0, r"query must be an int; got 2\.0"),
    ],
)
def test_bad_generator_arguments_are_refused(seed, draw, query, match):
    with pytest.raises(ValueError, match=match):
        query_rng(seed, draw, query)


@pytest.mark.parametrize(
    ("query", "dmax", "r_set", "match"),
    [
        (5, 1.0, np.array([0]), r"query must be <= 4; got 5 \(N = 5\)"),
        (1.0, 1.0, np.array([0]), r"query must be an int; got 1\.0 \(N = 5\)"),
        (1, -1.0, np.array([0]), r"dmax must be >= 0; got -1\.0"),
        (1, np.nan, np.array([0]), r"dmax must be finite; got nan"),
        (1, 1.0, np.array([-2]), r"r_set must be ids in \[-1, N\); got values in \[-2, -2\] \(N = 5\)"),
        (1, 1.0, np.array([[0]]), r"r_set must be integer ids \(Q,\); got int64 \(1, 1\)"),
    ],
)
def test_bad_weight_arguments_are_refused(query, dmax, r_set, match):
    with pytest.raises(ValueError, match=match):
        sampling_weights(LINE[:5], query, dmax, r_set)
