"""The pre-registered replication's analysis (docs/multiscene/replication_plan.md; tools/replication.py
is its command line), exactly as the plan fixed it before the runs:

  per hypothesis (setting, measure): the paired differences dynamic - baseline of the new seeds, a
  two-sided paired t-test (scipy.stats.ttest_rel), Holm over the hypotheses (family-wise 0.05);
  replicated = Holm p < 0.05 and the mean difference has the original's sign. Reported beside it,
  not deciding: the 95% t-interval, the sign-flip p (Monte Carlo, 200,000 resamples), the median
  difference, the pairs left out (a missing or failed run), and the pooled estimate over the
  original seeds and the new ones.
"""
from __future__ import annotations

import numpy as np
from scipy import stats as sps

from src import stats

HYPOTHESES = (("small_net", "return_auc"), ("delayed_cue", "return_auc"))  # the first plan's
LOG_RATIO = ("pred_error_auc", "pred_error_final")  # positive measures reported as ln-ratios beside


def differences(record: dict, setting: str, measure: str, log: bool = False) -> tuple[dict, int]:
    """{seed: dynamic - baseline} (`log`: ln dynamic - ln baseline) of a regime_map record's
    setting, and how many seeds lack a pair."""
    by = {c: {r["seed"]: r.get(measure) for r in record["runs"] if r["setting"] == setting and r["critic"] == c}
          for c in ("baseline", "dynamic")}
    seeds = set(by["baseline"]) | set(by["dynamic"])
    f = np.log if log else (lambda x: x)
    pairs = {s: f(by["dynamic"][s]) - f(by["baseline"][s]) for s in seeds
             if by["baseline"].get(s) is not None and by["dynamic"].get(s) is not None}
    return pairs, len(seeds) - len(pairs)


def analyse(original: dict, new: dict, hypotheses=HYPOTHESES) -> list:
    """The plan's test of each hypothesis (setting, measure): `new` = {setting: the replication's
    regime_map record}. Beside a positive measure (a prediction error), its log-ratio too."""
    rows = []
    for setting, measure in hypotheses:
        old, _ = differences(original, setting, measure)
        fresh, left_out = differences(new[setting], setting, measure)
        d = np.array([fresh[s] for s in sorted(fresh)])
        base = np.array([r[measure] for r in new[setting]["runs"] if r["setting"] == setting
                         and r["critic"] == "baseline" and r["seed"] in fresh])
        t = stats.paired_test(d)
        pooled = stats.paired_test(np.array(list(old.values()) + list(fresh.values())))
        rows.append({"setting": setting, "measure": measure, "pairs": len(d), "left_out": left_out,
                     "seeds": [min(fresh), max(fresh)] if fresh else [], "baseline_mean": float(base.mean()),
                     "original": stats.paired_test(np.array(list(old.values()))).as_dict(),
                     "p_ttest_rel": float(sps.ttest_rel(d, np.zeros_like(d)).pvalue) if len(d) > 1 else float("nan"),
                     **t.as_dict(), "pooled": pooled.as_dict()})
        logs, _ = differences(new[setting], setting, measure, log=True) if measure in LOG_RATIO else ({}, 0)
        if logs:
            rows[-1]["log_ratio"] = stats.paired_test(np.array([logs[s] for s in sorted(logs)])).as_dict()
    stats.adjust_family(rows, key="p_ttest_rel")
    for r in rows:
        r["replicated"] = bool(r["p_holm"] < 0.05 and np.sign(r["mean"]) == np.sign(r["original"]["mean"]))
    return rows


def markdown(rows: list) -> str:
    lines = ["| setting | measure | original (seeds 0-9): mean [95% t-interval] | new seeds | pairs (left out) | "
             "new: mean [95% t-interval] | median | t-test p | Holm p | sign-flip p | replicated | pooled: mean [95% t-interval] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        o, p = r["original"], r["pooled"]
        lines.append(
            f"| {r['setting']} | {r['measure']} | {o['mean']:+.3g} [{o['ci_low']:+.3g}, {o['ci_high']:+.3g}] | "
            f"{r['seeds'][0]}-{r['seeds'][1]} | {r['pairs']} ({r['left_out']}) | "
            f"{r['mean']:+.3g} [{r['ci_low']:+.3g}, {r['ci_high']:+.3g}] of the baseline's {r['baseline_mean']:.3g} | "
            f"{r['median']:+.3g} | {r['p_ttest_rel']:.3g} | {r['p_holm']:.3g} | {r['p_perm']:.3g} | "
            f"{'yes' if r['replicated'] else 'no'} | {p['mean']:+.3g} [{p['ci_low']:+.3g}, {p['ci_high']:+.3g}] (n={p['n']}) |")
    return "\n".join(lines) + "\n"
