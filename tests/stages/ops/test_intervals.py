"""Seed spread and the two-way paired bootstrap on cases whose answer is known: a constant difference, the normal
approximation's half-width, a symmetric zero-mean difference, a shifted one; determinism and the shape checks."""
import numpy as np
import pytest

from stages.ops.intervals import paired_bootstrap, seed_mean_std


def test_seed_mean_std_is_numpys_mean_and_sample_std_over_the_seed_axis():
    values = np.arange(24, dtype=float).reshape(3, 2, 4) ** 1.5
    summary = seed_mean_std(values)
    np.testing.assert_allclose(summary.mean, np.mean(values, axis=0))
    np.testing.assert_allclose(summary.std, np.std(values, axis=0, ddof=1))
    assert summary.mean.shape == summary.std.shape == (2, 4)


def test_one_seed_has_its_values_as_mean_and_no_spread():
    summary = seed_mean_std(np.array([[1.5, 2.5, 3.5]]))
    np.testing.assert_array_equal(summary.mean, [1.5, 2.5, 3.5])
    assert np.isnan(summary.std).all() and summary.std.shape == (3,)


@pytest.mark.parametrize("seeds, shapes", [(1, 7), (3, 5)])
def test_a_constant_difference_has_a_degenerate_interval_at_it(seeds, shapes):
    rng = np.random.default_rng(1)
    b = rng.uniform(2, 20, size=(seeds, shapes))
    result = paired_bootstrap(b - 1.25, b, resamples=500)
    assert result.difference == pytest.approx(-1.25)
    assert result.low == pytest.approx(-1.25) and result.high == pytest.approx(-1.25)
    assert result.shown and result.level == 0.95


def test_one_seed_half_width_is_the_normal_approximations():
    # d iid N(0.3, 2^2) over H = 2000 shapes: the mean's 95% half-width is about 1.96 sd / sqrt(H) = 0.0877; with
    # 20000 resamples the percentile estimate's own noise is about 1%, the sample sd's about 1.6%
    sd, shapes = 2.0, 2000
    rng = np.random.default_rng(7)
    b = rng.uniform(5, 15, size=(1, shapes))
    d = rng.normal(0.3, sd, size=(1, shapes))
    result = paired_bootstrap(b + d, b, resamples=20_000, seed=3)
    expected = 1.96 * sd / np.sqrt(shapes)
    assert (result.high - result.low) / 2 == pytest.approx(expected, rel=0.1)
    assert result.difference == pytest.approx(d.mean())
    assert result.low < result.difference < result.high


def test_a_symmetric_zero_mean_difference_contains_zero_and_is_not_shown():
    # half the shapes 1 degree better, half 1 degree worse, in every seed: the resampled means are symmetric about 0
    d = np.tile(np.r_[np.ones(20), -np.ones(20)], (3, 1))
    b = np.full_like(d, 10.0)
    result = paired_bootstrap(b + d, b, resamples=4000)
    assert result.difference == pytest.approx(0.0)
    assert result.low < 0 < result.high and not result.shown
    assert result.low == pytest.approx(-result.high, rel=0.15)


def test_a_shifted_difference_excludes_zero_and_is_shown():
    rng = np.random.default_rng(5)
    d = 1.0 + rng.normal(0, 0.5, size=(2, 40))  # mean 1, standard error about 0.06
    result = paired_bootstrap(10 + d, np.full_like(d, 10.0))
    assert 0 < result.low < result.difference < result.high and result.shown


def test_seed_variation_widens_the_interval():
    # one seed shifted by 2 degrees: drawing seeds with replacement must carry that spread into the interval
    base = np.random.default_rng(2).normal(0.5, 0.3, size=(1, 50))
    steady = paired_bootstrap(np.vstack([base, base]) + 10, np.full((2, 50), 10.0))
    shifted = paired_bootstrap(np.vstack([base, base + 2]) + 10, np.full((2, 50), 10.0))
    assert shifted.high - shifted.low > 3 * (steady.high - steady.low)


def test_the_same_seed_gives_the_same_interval_and_another_seed_another():
    rng = np.random.default_rng(0)
    a, b = rng.normal(10, 1, size=(2, 30)), rng.normal(10, 1, size=(2, 30))
    first, again = paired_bootstrap(a, b, seed=11, resamples=2500), paired_bootstrap(a, b, seed=11, resamples=2500)
    assert first == again
    assert paired_bootstrap(a, b, seed=12, resamples=2500).low != first.low


@pytest.mark.parametrize("a, b, message", [
    (np.ones(5), np.ones(5), r"a must be a numeric \(S, H\) array with S, H >= 1; got float64 \(5,\)"),
    (np.ones((2, 0)), np.ones((2, 0)), r"a must be a numeric \(S, H\) array .*\(2, 0\)"),
    (np.ones((2, 3)), np.ones((2, 4)),
     r"a and b must pair seed by seed and shape by shape; got a \(2, 3\), b \(2, 4\)"),
    (np.ones((2, 3)), np.full((2, 3), np.nan), r"b must be finite; got 6 non-finite values"),
])
def test_bad_shapes_are_refused(a, b, message):
    with pytest.raises(ValueError, match=message):
        paired_bootstrap(a, b)


def test_bad_resamples_and_level_are_refused():
    with pytest.raises(ValueError, match=r"resamples must be an int >= 1; got 0"):
        paired_bootstrap(np.ones((1, 2)), np.ones((1, 2)), resamples=0)
    with pytest.raises(ValueError, match=r"level must be in \(0, 1\); got 1.5"):
        paired_bootstrap(np.ones((1, 2)), np.ones((1, 2)), level=1.5)
    with pytest.raises(ValueError, match=r"values must be \(S, \.\.\.\) with S >= 1 seeds; got shape \(0, 3\)"):
        seed_mean_std(np.ones((0, 3)))
