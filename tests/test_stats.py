import numpy as np
import pytest
from scipy.stats import t as t_dist, trim_mean, ttest_1samp, ttest_ind

from src import stats


def test_bootstrap_mean_ci_matches_normal_theory_on_a_large_sample():
    x = np.random.default_rng(1).normal(3.0, 2.0, 2000)
    point, lo, hi = stats.bootstrap_mean_ci(x, reps=2000)
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size)
    assert point == pytest.approx(x.mean())
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.15)
    assert (lo + hi) / 2 == pytest.approx(x.mean(), abs=0.15 * half)


def test_mean_ci_is_the_t_interval():
    x = np.array([0.3, -0.1, 0.4, 0.25, 0.05])
    point, lo, hi = stats.mean_ci(x)
    half = t_dist.ppf(0.975, 4) * x.std(ddof=1) / np.sqrt(5)
    assert point == pytest.approx(x.mean()) and (lo, hi) == pytest.approx((x.mean() - half, x.mean() + half))
    assert stats.mean_ci([2.0, 2.0, 2.0]) == (2.0, 2.0, 2.0)
    assert np.isnan(stats.mean_ci([1.0])[1])


@pytest.mark.parametrize("dist", ["normal", "t3"])
@pytest.mark.parametrize("n", [10, 5])
def test_coverage_at_the_seed_counts_we_run(dist, n):
    """Paired differences with a true mean of 0: the t-interval covers 0 in 93-97% of samples at
    n = 10 and n = 5 (normal and heavy-tailed t_3 differences); the percentile bootstrap it
    replaces covers less than 93%."""
    rng = np.random.default_rng(n)
    x = rng.normal(size=(3000, n)) if dist == "normal" else rng.standard_t(3, size=(3000, n))
    covers = [lo <= 0 <= hi for _, lo, hi in map(stats.mean_ci, x)]
    assert 0.93 <= np.mean(covers) <= 0.97
    old = [lo <= 0 <= hi for _, lo, hi in (stats.bootstrap_mean_ci(row, seed=i) for i, row in enumerate(x[:1500]))]
    assert np.mean(old) < 0.93


@pytest.mark.parametrize("dist, low, high", [("lognormal_1", 0.80, 0.88), ("lognormal_1.5", 0.66, 0.75),
                                              ("two_point", 0.86, 0.92)])
def test_the_t_interval_undercovers_skewed_data_at_10_seeds(dist, low, high):
    """What the t-interval's coverage is at n = 10 for skewed differences of true mean 0 (4,000
    samples): about 0.84 for lognormal sigma = 1, 0.70 for sigma = 1.5, 0.89 for a two-point
    mixture (4 with probability 0.2, else -1): below its nominal 0.95. Tables flag such cells by
    their own resampled coverage (resampled_coverage) and give the exact sign-flip p there."""
    rng = np.random.default_rng(10)
    if dist == "two_point":
        x = np.where(rng.random((4000, 10)) < 0.2, 4.0, -1.0)
    else:
        sigma = float(dist.split("_")[1])
        x = rng.lognormal(0, sigma, (4000, 10)) - np.exp(sigma ** 2 / 2)
    covers = [np.ptp(r) > 0 and (lambda m: m[1] <= 0 <= m[2])(stats.mean_ci(r)) for r in x]
    assert low <= np.mean(covers) <= high


def test_resampled_coverage_flags_skewed_samples_and_passes_normal_ones():
    rng = np.random.default_rng(4)
    skewed = [stats.resampled_coverage(rng.lognormal(0, 1.5, 10), reps=500) for _ in range(100)]
    normal = [stats.resampled_coverage(rng.normal(size=10), reps=500) for _ in range(100)]
    assert np.mean(np.array(skewed) < 0.90) > 0.5 and np.mean(np.array(normal) < 0.90) < 0.1
    assert np.isnan(stats.resampled_coverage([1.0, 2.0])) and np.isnan(stats.resampled_coverage([1.0] * 5))


def test_the_detectable_difference_has_the_power_it_claims():
    d = stats.detectable_difference(1.0, 10, alpha=0.05 / 9)
    assert d == pytest.approx(1.46, abs=0.01) and stats.detectable_difference(2.0, 10) == pytest.approx(2 * 0.996, abs=0.01)
    rng = np.random.default_rng(0)
    hits = np.mean([ttest_1samp(rng.normal(d, 1.0, 10), 0).pvalue < 0.05 / 9 for _ in range(4000)])
    assert 0.78 <= hits <= 0.82 and np.isnan(stats.detectable_difference(1.0, 1))
    few = stats.detectable_difference(1.0, 5, alpha=0.05 / 90)  # the ablation's 5 pairs under Holm over 90 tests
    hits = np.mean([ttest_1samp(rng.normal(few, 1.0, 5), 0).pvalue < 0.05 / 90 for _ in range(4000)])
    assert few == pytest.approx(5.5, abs=0.1) and 0.77 <= hits <= 0.83


def test_a_bounded_measures_interval_stays_inside_its_bounds():
    mean, low, high = stats.mean_ci([1.0, 1.0, 0.9, 1.0, 0.7], bounds=(0.0, 1.0))
    assert high == 1.0 and low < mean < high and stats.mean_ci([1.0, 1.0, 0.9, 1.0, 0.7])[2] > 1.0


def test_the_sign_flip_test_is_exact_at_10_pairs_and_holds_its_size():
    d = np.array([0.5, 0.2, 0.9, 0.1, 0.3, 0.7, 0.4, 0.6, 0.8, 1.0])
    t = stats.paired_test(d)
    assert t.p_perm == pytest.approx(2 / 2 ** 10)  # all positive: the most extreme of 1,024 patterns
    assert t.p_t == pytest.approx(ttest_1samp(d, 0).pvalue) and t.median == pytest.approx(0.55)
    flipped = d * np.array([1, -1] + [1] * 8)  # sum 4.8 of 5.5: hand count of patterns at least as extreme
    signs = np.array(np.meshgrid(*[[-1, 1]] * 10)).reshape(10, -1).T
    extreme = np.mean(np.abs(signs @ d) >= abs(flipped.sum()) - 1e-12)
    assert stats.paired_test(flipped).p_perm == pytest.approx(extreme)
    rng = np.random.default_rng(3)
    rejections = np.mean([stats.paired_test(rng.standard_t(3, 10)).p_perm < 0.05 for _ in range(400)])
    assert rejections <= 0.05 + 3 * np.sqrt(0.05 * 0.95 / 400)
    assert np.isnan(stats.paired_test([0.3]).p_t) and stats.paired_test([0.0, 0.0]).p_perm == 1.0


def test_holm_and_benjamini_hochberg_by_hand():
    p = [0.01, 0.04, 0.03, float("nan"), 0.005]
    holm, bh = stats.adjust(p)
    # Holm over the 4 finite p: sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1, running maximum
    assert holm[[4, 0, 2, 1]] == pytest.approx([0.02, 0.03, 0.06, 0.06]) and np.isnan(holm[3])
    # BH: p * 4 / rank, running minimum from the top: 0.04, 0.04, 0.02, 0.02
    assert bh[[1, 2, 0, 4]] == pytest.approx([0.04, 0.04, 0.02, 0.02]) and np.isnan(bh[3])


def test_stratified_bootstrap_one_task_matches_normal_theory():
    x = np.random.default_rng(2).normal(0.0, 1.0, 1000)
    point, lo, hi = stats.stratified_bootstrap({"a": x}, stats.mean_of_tasks, reps=1000)
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size)
    assert point == pytest.approx(x.mean())
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.15)


def test_iqm_hand_case_and_scipy():
    assert stats.iqm(np.arange(1, 9)) == pytest.approx(4.5)
    assert stats.iqm([[1, 2], [3, 4]]) == pytest.approx(2.5)
    for n in (1, 3, 5, 7, 10, 13):
        x = np.random.default_rng(n).normal(size=n)
        assert stats.iqm(x) == pytest.approx(trim_mean(x, 0.25))


def test_probability_of_improvement_hand_cases():
    assert stats.probability_of_improvement([5, 6, 7], [1, 2, 3]) == 1.0
    assert stats.probability_of_improvement([1, 2, 3], [5, 6, 7]) == 0.0
    assert stats.probability_of_improvement([1, 2, 3], [1, 2, 3]) == pytest.approx(0.5)
    # pairs (1,0)>, (1,2)<, (3,0)>, (3,2)> -> 3/4; with a tie (2,2) -> 1/2 of a pair
    assert stats.probability_of_improvement([1, 3], [0, 2]) == pytest.approx(0.75)
    assert stats.probability_of_improvement([2, 3], [2, 4]) == pytest.approx((0.5 + 0 + 1 + 0) / 4)
    # averaged over tasks
    assert stats.probability_of_improvement({"a": [5, 6], "b": [0, 0]},
                                            {"a": [1, 2], "b": [1, 1]}) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        stats.probability_of_improvement({"a": [1]}, {"b": [1]})


def test_probability_of_improvement_ci():
    p, lo, hi = stats.probability_of_improvement_ci({"a": [5, 6, 7]}, {"a": [1, 2, 3]}, reps=300)
    assert (p, lo, hi) == (1.0, 1.0, 1.0)
    rng = np.random.default_rng(0)
    x, y = rng.normal(0.5, 1, 10), rng.normal(0, 1, 10)
    p, lo, hi = stats.probability_of_improvement_ci(x, y, reps=500)
    assert 0 <= lo < p < hi <= 1


def test_stratified_resampling_never_mixes_tasks():
    scores = {"low": np.array([0.0, 1.0, 2.0]), "high": np.array([100.0, 101.0, 102.0, 103.0])}
    seen = []

    def statistic(d):
        assert set(d) == {"low", "high"}
        assert d["low"].size == 3 and d["high"].size == 4
        assert np.all(d["low"] <= 2) and np.all(d["high"] >= 100)
        seen.append(1)
        return float(np.mean(d["high"]) - np.mean(d["low"]))

    point, lo, hi = stats.stratified_bootstrap(scores, statistic, reps=300)
    assert len(seen) == 301
    assert point == pytest.approx(101.5 - 1.0)
    assert 98 <= lo <= point <= hi <= 103
    # the aggregate mean is the mean of task means, not of pooled runs
    assert stats.mean_of_tasks(scores) == pytest.approx((1.0 + 101.5) / 2)
    assert stats.iqm_of_tasks(scores) == pytest.approx(trim_mean(stats.pooled(scores), 0.25))


def test_bootstrap_is_seeded():
    x = {"a": np.arange(10.0)}
    assert stats.stratified_bootstrap(x, stats.mean_of_tasks, reps=200, seed=3) == \
        stats.stratified_bootstrap(x, stats.mean_of_tasks, reps=200, seed=3)


def test_curve_band_hand_curves():
    # seed 1: y = x on [0, 10]; seed 2: y = x + 2 on [2, 12], unsorted with a repeated step
    curves = [([0, 5, 10], [0, 5, 10]), ([12, 2, 7, 7], [14, 4, 0, 9])]
    grid, mean, lo, hi = stats.curve_band(curves, grid=5, reps=300)
    np.testing.assert_allclose(grid, [2, 4, 6, 8, 10])  # only where both seeds have data
    np.testing.assert_allclose(mean, grid + 1)  # mean of x and x + 2 (last value kept at step 7)
    assert np.all(lo <= mean) and np.all(mean <= hi)
    np.testing.assert_allclose(lo, grid, atol=1e-9)  # bootstrap of two seeds spans both curves
    np.testing.assert_allclose(hi, grid + 2, atol=1e-9)
    grid, mean, _, _ = stats.curve_band(curves, grid=np.array([0, 3, 11]), reps=50)
    np.testing.assert_allclose(grid, [3])
    np.testing.assert_allclose(mean, [4])
    grid, mean, lo, hi = stats.curve_band([([0, 1], [1, 1]), ([0, 1], [1, 1])], grid=3, reps=50)
    np.testing.assert_allclose([mean, lo, hi], np.ones((3, 3)))
    with pytest.raises(ValueError):
        stats.curve_band([([0, 1], [0, 1]), ([2, 3], [0, 1])])


def test_too_few_seeds():
    stats.require_seeds({"baseline": {"coinrun": 3}, "dynamic": {"coinrun": 5}}, min_seeds=3)
    with pytest.raises(stats.TooFewSeeds) as err:
        stats.require_seeds({"baseline": {"coinrun": 3}, "dynamic": {"coinrun": 2}}, min_seeds=3)
    msg = str(err.value)
    assert "dynamic" in msg and "2 seeds" in msg and "at least 3" in msg and "baseline" not in msg
    assert err.value.short == [("dynamic", "coinrun", 2)] and err.value.min_seeds == 3
    assert isinstance(err.value, ValueError)


def test_unpaired_test_is_welch_and_an_exact_label_permutation():
    a, b = np.array([3.0, 4.0, 5.0]), np.array([0.0, 1.0, 2.0])
    t = stats.unpaired_test(a, b)
    assert t.mean == 3.0 and t.n == 3 and t.p_t == pytest.approx(ttest_ind(a, b, equal_var=False).pvalue)
    assert t.p_perm == pytest.approx(2 / 20)  # of the 20 splits of 6 values into 3 + 3, only these two reach |3|
    ci = ttest_ind(a, b, equal_var=False).confidence_interval()
    assert (t.ci_low, t.ci_high) == pytest.approx((ci.low, ci.high))
    assert np.isnan(stats.unpaired_test([1.0], [2.0, 3.0]).p_t)
