"""Few-seed statistics for comparing RL variants.

One sample of seeds (a mean, a paired difference): the t-interval and, for paired differences, the
t-test and the exact sign-flip (permutation) test, whose coverage and size hold at 5-10 seeds
(tests/test_stats.py simulates it; a percentile bootstrap of 10 values covers only about 90%).
A table of many tests: Holm's family-wise and Benjamini-Hochberg's false-discovery adjustments
(statsmodels). Aggregates over tasks (Agarwal et al. 2021, "Deep RL at the Edge of the Statistical
Precipice"; the `rliable` library): scores grouped by task (a game, one MLflow experiment),
``{task: 1-D array of per-run scores}``, with percentile intervals of a *stratified* bootstrap
(runs resampled within each task, never across tasks).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable, Mapping, Sequence

import numpy as np
from scipy import stats as sps
from statsmodels.stats.multitest import multipletests

Scores = Mapping[str, np.ndarray]


class TooFewSeeds(ValueError):
    """Some variant has fewer than `min_seeds` runs on some task; `short` lists (variant, task, n)."""

    def __init__(self, short: Sequence[tuple[str, str, int]], min_seeds: int):
        self.short, self.min_seeds = list(short), min_seeds
        parts = ", ".join(f"variant '{v}' has {n} seed{'s' if n != 1 else ''} on {t}"
                          for v, t, n in self.short)
        super().__init__(f"too few seeds: {parts}; at least {min_seeds} per variant and task are needed")


def require_seeds(counts: Mapping[str, Mapping[str, int]], min_seeds: int = 3) -> None:
    """Raise TooFewSeeds if any ``counts[variant][task]`` is below `min_seeds`."""
    short = [(v, t, int(n)) for v, per_task in counts.items() for t, n in per_task.items() if n < min_seeds]
    if short:
        raise TooFewSeeds(short, min_seeds)


def iqm(x) -> float:
    """Interquartile mean of the flattened scores: scipy.stats.trim_mean(x, 0.25)."""
    x = np.sort(np.ravel(np.asarray(x, dtype=float)))
    if x.size == 0:
        raise ValueError("iqm of an empty sample")
    cut = int(0.25 * x.size)
    return float(x[cut:x.size - cut].mean())


def _as_tasks(scores) -> dict[str, np.ndarray]:
    """A dict of 1-D float arrays; a bare array is one task named ''."""
    if not isinstance(scores, Mapping):
        scores = {"": scores}
    out = {t: np.ravel(np.asarray(v, dtype=float)) for t, v in scores.items()}
    empty = [t for t, v in out.items() if v.size == 0]
    if not out or empty:
        raise ValueError(f"no scores for task(s) {empty}" if empty else "no tasks")
    return out


def pooled(scores: Scores) -> np.ndarray:
    """All runs of all tasks in one flat array."""
    return np.concatenate([np.ravel(v) for v in scores.values()])


def mean_of_tasks(scores: Scores) -> float:
    """Mean over tasks of the per-task mean score (rliable's aggregate mean)."""
    return float(np.mean([np.mean(v) for v in scores.values()]))


def iqm_of_tasks(scores: Scores) -> float:
    """IQM of all runs of all tasks pooled (rliable's aggregate IQM)."""
    return iqm(pooled(scores))


def _resample(scores: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {t: v[rng.integers(0, v.size, v.size)] for t, v in scores.items()}


def _percentiles(samples: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.quantile(samples, [alpha / 2, 1 - alpha / 2], axis=0)
    return lo, hi


def stratified_bootstrap(scores, statistic: Callable[[Scores], float], reps: int = 2000,
                         alpha: float = 0.05, seed: int = 0) -> tuple[float, float, float]:
    """(point, low, high): `statistic` of the task dict and its (1-alpha) percentile bootstrap CI,
    resampling runs with replacement within each task."""
    scores = _as_tasks(scores)
    rng = np.random.default_rng(seed)
    boots = np.array([statistic(_resample(scores, rng)) for _ in range(reps)], dtype=float)
    lo, hi = _percentiles(boots, alpha)
    return float(statistic(scores)), float(lo), float(hi)


def _one_sample(x, what: str) -> np.ndarray:
    x = _as_tasks(x)
    if len(x) != 1:
        raise ValueError(f"{what} takes one task; use stratified_bootstrap for several")
    (x,) = x.values()
    return x


def mean_ci(x, alpha: float = 0.05, bounds: tuple | None = None) -> tuple[float, float, float]:
    """(mean, low, high): the mean of one sample (seeds) and its (1-alpha) Student t-interval
    (scipy.stats.ttest_1samp); NaN bounds for one value, (x, x) for identical values. `bounds`
    (lo, hi): a bounded measure's range (an accuracy, a count of bases), which the interval is
    clipped to (the mean cannot leave it, so neither may its interval)."""
    x = _one_sample(x, "mean_ci")
    if x.size < 2:
        return float(x.mean()), float("nan"), float("nan")
    if np.all(x == x[0]):
        return float(x[0]), float(x[0]), float(x[0])
    ci = sps.ttest_1samp(x, 0.0).confidence_interval(1 - alpha)
    low, high = float(ci.low), float(ci.high)
    if bounds is not None:
        low, high = max(low, bounds[0]), min(high, bounds[1])
    return float(x.mean()), low, high


def resampled_coverage(x, reps: int = 2000, alpha: float = 0.05, seed: int = 0) -> float:
    """How often mean_ci's interval covers the mean for data of this sample's own shape: the
    sample centred on its mean, resampled with replacement at its size `reps` times; the share of
    resamples whose t-interval covers 0. Near 1 - alpha for normal-like data, lower for skewed or
    two-point data at few seeds (tests/test_stats.py measures it). NaN below 3 values."""
    x = _one_sample(x, "resampled_coverage")
    if x.size < 3 or np.ptp(x) == 0:
        return float("nan")
    rng = np.random.default_rng(seed)
    r = (x - x.mean())[rng.integers(0, x.size, (reps, x.size))]
    sd = r.std(axis=1, ddof=1)
    half = sps.t.ppf(1 - alpha / 2, x.size - 1) * sd / np.sqrt(x.size)
    return float(np.mean((np.abs(r.mean(axis=1)) <= half) & (sd > 0)))


def detectable_difference(sd: float, n: int, alpha: float = 0.05, power: float = 0.8) -> float:
    """The smallest mean difference a two-sided one-sample t-test at level `alpha` detects with
    `power`, for n differences of standard deviation `sd` (the noncentral t, scipy.stats.nct)."""
    if n < 2 or not np.isfinite(sd):
        return float("nan")
    df, crit = n - 1, sps.t.ppf(1 - alpha / 2, n - 1)
    def reach(d):  # power at d >= 0 minus the target
        nc = d * np.sqrt(n)
        upper = sps.nct.sf(crit, df, nc) if d > 0 else alpha / 2
        lower = sps.nct.cdf(-crit, df, nc) if d > 0 else alpha / 2  # at most alpha / 2 for d >= 0
        # scipy's nct returns NaN far in a tail: the lower tail's share is then ~0, the upper's ~1
        return float(np.nan_to_num(upper, nan=1.0) + np.nan_to_num(lower, nan=0.0)) - power
    hi = 1.0
    while reach(hi) < 0 and hi < 1e6:
        hi *= 2
    from scipy.optimize import brentq  # noqa: PLC0415 (only here)
    return float(brentq(reach, 0.0, hi) * sd)


def bootstrap_mean_ci(x, reps: int = 2000, alpha: float = 0.05, seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high): percentile bootstrap of the mean. For large samples (hundreds of
    episodes); at a few seeds it is too narrow (mean_ci is the interval to use there)."""
    x = _one_sample(x, "bootstrap_mean_ci")
    rng = np.random.default_rng(seed)
    boots = x[rng.integers(0, x.size, (reps, x.size))].mean(axis=1)
    lo, hi = _percentiles(boots, alpha)
    return float(x.mean()), float(lo), float(hi)


@dataclass(frozen=True)
class Test:
    """One comparison of a and b: n (pairs; unpaired: the smaller group), the mean difference a - b
    with its (1-alpha) t-interval, the median difference (unpaired: of the medians), the two-sided
    t-test p (paired, or Welch's) and the two-sided permutation p (paired: sign flips; unpaired:
    label shuffles), exact while all patterns fit in `resamples`, Monte Carlo beyond."""
    n: int
    mean: float
    median: float
    ci_low: float
    ci_high: float
    p_t: float
    p_perm: float

    def as_dict(self) -> dict:
        return asdict(self)


def _mean_diff(x, y, axis=-1):
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


def paired_test(diffs, alpha: float = 0.05, resamples: int = 200_000, seed: int = 0) -> Test:
    """The paired test of H0: E[d] = 0 on the differences d = a - b (one per seed)."""
    d = _one_sample(diffs, "paired_test")
    mean, lo, hi = mean_ci(d, alpha)
    if d.size < 2:
        p_t = p_perm = float("nan")
    elif np.all(d == 0):
        p_t = p_perm = 1.0
    else:  # identical non-zero differences: no t-test (sd 0), the sign-flip test still holds
        p_t = float(sps.ttest_1samp(d, 0.0).pvalue) if np.ptp(d) > 0 else float("nan")
        p_perm = float(sps.permutation_test((d,), np.mean, permutation_type="samples", vectorized=True,
                                            n_resamples=resamples, alternative="two-sided", random_state=seed).pvalue)
    return Test(int(d.size), mean, float(np.median(d)), lo, hi, p_t, p_perm)


def unpaired_test(a, b, alpha: float = 0.05, resamples: int = 200_000, seed: int = 0) -> Test:
    """Two independent groups of seeds: Welch's t-test and interval of mean(a) - mean(b), and the
    label-permutation test of the same difference."""
    a, b = _one_sample(a, "unpaired_test"), _one_sample(b, "unpaired_test")
    mean, median, n = float(a.mean() - b.mean()), float(np.median(a) - np.median(b)), int(min(a.size, b.size))
    if n < 2 or (np.ptp(a) == 0 and np.ptp(b) == 0):
        return Test(n, mean, median, float("nan"), float("nan"), float("nan"), float("nan"))
    welch = sps.ttest_ind(a, b, equal_var=False)
    ci = welch.confidence_interval(1 - alpha)
    p_perm = sps.permutation_test((a, b), _mean_diff, permutation_type="independent", vectorized=True,
                                  n_resamples=resamples, alternative="two-sided", random_state=seed).pvalue
    return Test(n, mean, median, float(ci.low), float(ci.high), float(welch.pvalue), float(p_perm))


def adjust(pvalues: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """(Holm-adjusted p, Benjamini-Hochberg q) of one family of tests (statsmodels' multipletests);
    NaN p-values (too few pairs) stay NaN and do not count in the family."""
    p = np.asarray(pvalues, dtype=float)
    holm, bh = np.full(p.shape, np.nan), np.full(p.shape, np.nan)
    ok = np.isfinite(p)
    if ok.any():
        holm[ok] = multipletests(p[ok], method="holm")[1]
        bh[ok] = multipletests(p[ok], method="fdr_bh")[1]
    return holm, bh


def adjust_family(tests: list, key: str = "p_t") -> list:
    """Each test dict of one family gets "p_holm" and "q_bh" (adjust) from its `key`; returned."""
    holm, q = adjust([t[key] for t in tests])
    for t, h, qq in zip(tests, holm, q):
        t["p_holm"], t["q_bh"] = float(h), float(qq)
    return tests


def _p_greater(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) over all pairs, ties counting 1/2; x, y are (..., n) and (..., m)."""
    xx, yy = x[..., :, None], y[..., None, :]
    return (xx > yy).mean(axis=(-2, -1)) + 0.5 * (xx == yy).mean(axis=(-2, -1))


def _paired_tasks(x, y) -> tuple[dict, dict]:
    x, y = _as_tasks(x), _as_tasks(y)
    if set(x) != set(y):
        raise ValueError(f"x and y cover different tasks: {sorted(x)} vs {sorted(y)}")
    return x, y


def probability_of_improvement(x, y) -> float:
    """Average over tasks of P(X > Y): the share of (x-run, y-run) pairs with x > y, ties = 1/2."""
    x, y = _paired_tasks(x, y)
    return float(np.mean([_p_greater(x[t], y[t]) for t in x]))


def probability_of_improvement_ci(x, y, reps: int = 2000, alpha: float = 0.05,
                                  seed: int = 0) -> tuple[float, float, float]:
    """(P(X > Y), low, high): x and y runs resampled independently within each task."""
    x, y = _paired_tasks(x, y)
    rng = np.random.default_rng(seed)
    per_task = []
    for t in x:
        xb = x[t][rng.integers(0, x[t].size, (reps, x[t].size))]
        yb = y[t][rng.integers(0, y[t].size, (reps, y[t].size))]
        per_task.append(_p_greater(xb, yb))
    lo, hi = _percentiles(np.mean(per_task, axis=0), alpha)
    return probability_of_improvement(x, y), float(lo), float(hi)


def _clean_curve(steps, values) -> tuple[np.ndarray, np.ndarray]:
    """Sorted by step, finite values only, one value per step (the last one given)."""
    steps, values = np.asarray(steps, dtype=float), np.asarray(values, dtype=float)
    keep = np.isfinite(steps) & np.isfinite(values)
    steps, values = steps[keep], values[keep]
    if steps.size == 0:
        raise ValueError("a curve has no finite points")
    order = np.argsort(steps, kind="stable")
    steps, values = steps[order], values[order]
    last = np.append(steps[1:] != steps[:-1], True)
    return steps[last], values[last]


def curve_band(curves: Sequence[tuple[Sequence[float], Sequence[float]]], grid=100, reps: int = 2000,
               alpha: float = 0.05, seed: int = 0):
    """Mean over seeds of learning curves and its bootstrap CI, on a common grid.

    Each seed's (steps, values) is linearly interpolated, only inside its own step range; the grid
    (a number of points, or explicit steps) is restricted to where every seed has data.
    Returns (grid, mean, low, high) as arrays.
    """
    if not curves:
        raise ValueError("no curves")
    curves = [_clean_curve(s, v) for s, v in curves]
    start, end = max(s[0] for s, _ in curves), min(s[-1] for s, _ in curves)
    if start > end:
        raise ValueError("the curves' step ranges do not overlap")
    if np.isscalar(grid):
        grid = np.linspace(start, end, int(grid)) if end > start else np.array([start])
    else:
        grid = np.asarray(grid, dtype=float)
        grid = grid[(grid >= start) & (grid <= end)]
    values = np.stack([np.interp(grid, s, v) for s, v in curves])  # (seeds, grid)
    rng = np.random.default_rng(seed)
    n = len(curves)
    boots = values[rng.integers(0, n, (reps, n))].mean(axis=1)  # (reps, grid)
    lo, hi = _percentiles(boots, alpha)
    return grid, values.mean(axis=0), lo, hi


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson's score interval for a binomial proportion (95% by default): sound at 0 and n
    successes, where the normal approximation collapses to a point."""
    if n <= 0:
        raise ValueError("wilson_interval of no trials")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))
