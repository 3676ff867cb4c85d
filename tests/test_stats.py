"""Bootstrap statistics of the benchmark protocol (pmp_agents.benchmark.stats)."""

import numpy as np
import pytest

from pmp_agents.benchmark.stats import (
    adjusted_variance,
    bootstrap_ci,
    expected_adjusted_variance,
    summarize,
)


def _loop_adjusted_variance(values, n_replicates, seed):
    """The paper's recipe, one replicate at a time, with the documented draw order."""
    rng = np.random.default_rng(seed)
    s = len(values)
    sizes = rng.integers(1, s + 1, size=n_replicates)
    indices = rng.integers(0, s, size=int(sizes.sum()))
    means, start = [], 0
    for n in sizes:
        sample = [values[i] for i in indices[start : start + n]]
        means.append(sum(sample) / n)
        start += n
    mu = sum(means) / len(means)
    return sum((m - mu) ** 2 for m in means) / len(means)  # ddof = 0


def _loop_ci(values, n_resamples, level, seed, chunk=1000):
    rng = np.random.default_rng(seed)
    s = len(values)
    means = []
    for start in range(0, n_resamples, chunk):
        idx = rng.integers(0, s, size=(min(chunk, n_resamples - start), s))
        means += [float(np.mean([values[i] for i in row])) for row in idx]
    a = (1 - level) / 2
    return np.quantile(means, a), np.quantile(means, 1 - a)


def test_adjusted_variance_matches_loop_implementation():
    values = np.random.default_rng(3).exponential(size=37)
    fast = adjusted_variance(values, n_replicates=300, rng=11)
    slow = _loop_adjusted_variance(list(values), 300, 11)
    assert fast == pytest.approx(slow, rel=1e-12)
    # whole trajectories are resampled: the columns of [S, K] see the same draws
    cols = np.stack([values, 2 * values + 1], axis=1)
    both = adjusted_variance(cols, n_replicates=300, rng=11)
    np.testing.assert_allclose(both, [slow, 4 * slow], rtol=1e-12)


def test_adjusted_variance_hand_computed_two_points():
    # values {0, 1}: n=1 gives mean 0 or 1 (var 1/4), n=2 gives 0, 1/2, 1 (var 1/8);
    # E[Var] = (1/4 + 1/8) / 2 = 0.1875 = sigma^2 * H_2 / 2 with sigma^2 = 1/4, H_2 = 3/2
    values = np.array([0.0, 1.0])
    assert expected_adjusted_variance(values) == pytest.approx(0.1875)
    est = adjusted_variance(values, n_replicates=200_000, rng=0)
    assert est == pytest.approx(0.1875, rel=0.01)


def test_adjusted_variance_is_not_the_variance_of_the_mean():
    # E = sigma^2 H_S / S: for S = 2000 about 8x sigma^2 / S (the paper's numbers are wider)
    values = np.random.default_rng(0).normal(size=2000)
    est = adjusted_variance(values, n_replicates=1000, rng=0)
    exact = expected_adjusted_variance(values)
    assert exact / (values.var() / 2000) == pytest.approx(8.18, abs=0.01)
    assert est == pytest.approx(exact, rel=0.25)  # heavy-tailed: n = 1 replicates dominate


def test_constant_and_single_trajectory():
    const = np.full((5, 3), 2.5)
    assert np.all(adjusted_variance(const, 100, 0) == 0.0)
    low, high = bootstrap_ci(const, 200, 0.95, 0)
    np.testing.assert_array_equal(low, 2.5)
    np.testing.assert_array_equal(high, 2.5)
    assert adjusted_variance(np.array([4.0]), 10, 0) == 0.0


def test_bootstrap_ci_matches_loop_and_normal_theory():
    values = np.random.default_rng(5).normal(1.0, 2.0, size=50)
    fast = bootstrap_ci(values, n_resamples=1500, level=0.9, rng=4)
    slow = _loop_ci(list(values), 1500, 0.9, 4)
    np.testing.assert_allclose(fast, slow, rtol=1e-12)
    big = np.random.default_rng(6).normal(size=2000)
    low, high = bootstrap_ci(big, n_resamples=10_000, level=0.95, rng=0)
    half = 1.96 * big.std() / np.sqrt(2000)
    assert (high - low) / 2 == pytest.approx(half, rel=0.05)
    assert low < big.mean() < high


def test_summarize_consistent_seeded_and_nonfinite():
    x = np.random.default_rng(1).normal(size=(40, 4))
    s = summarize(x, n_replicates=200, n_resamples=500, seed=7)
    np.testing.assert_allclose(s.mean, x.mean(0))
    np.testing.assert_allclose(s.adjusted_variance, adjusted_variance(x, 200, 7))
    low, high = bootstrap_ci(x, 500, 0.95, 8)
    np.testing.assert_allclose(s.ci_low, low)
    np.testing.assert_allclose(s.ci_high, high)
    again = summarize(x, n_replicates=200, n_resamples=500, seed=7)
    assert again == s
    other = summarize(x, n_replicates=200, n_resamples=500, seed=8)
    assert other.adjusted_variance != s.adjusted_variance
    # a diverged trajectory poisons only its column, reported as None + a count
    y = x.copy()
    y[3, 1] = np.nan
    t = summarize(y, n_replicates=200, n_resamples=500, seed=7)
    assert t.mean[1] is None and t.ci_low[1] is None and t.nonfinite == 1
    assert t.mean[0] == pytest.approx(s.mean[0]) and t.ci_high[2] == pytest.approx(s.ci_high[2])


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="shape"):
        adjusted_variance(np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="level"):
        bootstrap_ci(np.zeros(3), level=1.5)
    with pytest.raises(ValueError, match="n_replicates"):
        summarize(np.zeros(3), n_replicates=0)
