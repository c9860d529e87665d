"""Few-seed statistics for comparing RL variants (Agarwal et al. 2021, "Deep RL at the Edge of the
Statistical Precipice"; the `rliable` library).

Scores are grouped by task (a game, one MLflow experiment): ``{task: 1-D array of per-run scores}``.
Confidence intervals are percentile intervals of a *stratified* bootstrap: runs are resampled with
replacement independently within each task, never across tasks. Pure numpy.
"""
from __future__ import annotations

from typing import Callable, Mapping, Sequence

import numpy as np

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


def mean_ci(x, reps: int = 2000, alpha: float = 0.05, seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high) of one task's scores, percentile bootstrap of the mean."""
    x = _as_tasks(x)
    if len(x) != 1:
        raise ValueError("mean_ci takes one task; use stratified_bootstrap for several")
    (x,) = x.values()
    rng = np.random.default_rng(seed)
    boots = x[rng.integers(0, x.size, (reps, x.size))].mean(axis=1)
    lo, hi = _percentiles(boots, alpha)
    return float(x.mean()), float(lo), float(hi)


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
