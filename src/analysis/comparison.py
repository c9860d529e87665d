"""Comparing the critic variants (baseline / dynamic / control) across seeds and games from an MLflow
store (tools/compare_runs.py is its command line): each experiment (game) is a stratum of the
bootstrap, runs are grouped by their `variant` tag, only FINISHED runs count and earlier comparison
runs (tag kind=comparison) are skipped. The final returns (mean and IQM with 95% stratified-bootstrap
intervals, Agarwal et al. 2021), P(dynamic > baseline) and P(dynamic > control), per task Welch's
test of dynamic against each with Holm and Benjamini-Hochberg over the table, the learning
curves."""
from __future__ import annotations

import csv

import numpy as np

from src import stats
from src.analysis.outputs import save_figure
from src.runtime.runs import curve, search_all
from src.errors import ConfigError
from src.runtime.figures import subplots

CURVE = "charts/episode_return"
FINAL = {"train": "eval/train_levels/episode_return", "test": "eval/test_levels/episode_return"}
ORDER = ("baseline", "dynamic", "control")
PAIRS = (("dynamic", "baseline"), ("dynamic", "control"))
STAT_COLS = ("n_seeds", "mean", "mean_ci_low", "mean_ci_high", "iqm", "iqm_ci_low", "iqm_ci_high")


class Refusal(ConfigError):
    """A reason to stop before writing anything: printed as one 'error:' line, exit 2."""


def parse_tags(items) -> dict:
    """{key: value} from 'key=value' items."""
    tags = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise Refusal(f"bad --tag {item!r}: expected key=value")
        if "'" in value and '"' in value:
            raise Refusal(f"bad --tag {item!r}: a value cannot hold both kinds of quote")
        tags[key.strip()] = value
    return tags


def filter_string(tags: dict) -> str:
    """An MLflow search filter: FINISHED runs with every tag."""
    parts = ["attributes.status = 'FINISHED'"]
    for key, value in tags.items():
        q = '"' if "'" in value else "'"
        parts.append(f"tags.`{key}` = {q}{value}{q}")
    return " and ".join(parts)


def collect(client, experiments, tags) -> tuple[dict, dict, dict]:
    """runs[variant][task] = list of {run_id, train, test, train_fallback, curve}; plus the
    experiment ids and the number of matched runs without a variant tag."""
    runs, exp_ids, untagged = {}, {}, {}
    for name in experiments:
        exp = client.get_experiment_by_name(name)
        if exp is None:
            raise Refusal(f"no experiment named {name!r}")
        exp_ids[name] = exp.experiment_id
        matched = [r for r in search_all(client, [exp.experiment_id], filter_string(tags))
                   if r.info.status == "FINISHED" and r.data.tags.get("kind") != "comparison"]
        untagged[name] = sum("variant" not in r.data.tags for r in matched)
        for r in matched:
            if "variant" not in r.data.tags:
                continue
            m, rid = r.data.metrics, r.info.run_id
            rec = {"run_id": rid, "test": m.get(FINAL["test"], np.nan), "train": m.get(FINAL["train"], np.nan),
                   "train_fallback": FINAL["train"] not in m and CURVE in m, "curve": curve(client, rid, CURVE)}
            if rec["train_fallback"]:
                rec["train"] = m[CURVE]
            runs.setdefault(r.data.tags["variant"], {}).setdefault(name, []).append(rec)
    if not runs:
        filt = f" with tags {tags}" if tags else ""
        raise Refusal(f"no finished runs with a variant tag{filt} in experiment(s) {', '.join(experiments)}")
    return runs, exp_ids, untagged


def ordered(variants):
    """baseline, dynamic, control first, then any other variant by name."""
    return [v for v in ORDER if v in variants] + sorted(v for v in variants if v not in ORDER)


def split_scores(runs, variant, split) -> dict:
    """{task: the variant's finite final returns on `split`}."""
    per_task = {t: np.array([r[split] for r in rs], dtype=float) for t, rs in runs[variant].items()}
    return {t: v[np.isfinite(v)] for t, v in per_task.items()}


def summarize(runs, experiments, min_seeds, reps):
    """rows: per variant {split_col: value}; poi: [(label, {split: (p, lo, hi) | None})]."""
    rows, poi = {}, []
    for v in ordered(runs):
        row = {}
        for split in FINAL:
            s = split_scores(runs, v, split)
            n = min(len(s.get(t, ())) for t in experiments)
            row[f"{split}_n_seeds"] = n
            if n >= min_seeds:
                row[f"{split}_mean"], row[f"{split}_mean_ci_low"], row[f"{split}_mean_ci_high"] = \
                    stats.stratified_bootstrap(s, stats.mean_of_tasks, reps=reps)
                row[f"{split}_iqm"], row[f"{split}_iqm_ci_low"], row[f"{split}_iqm_ci_high"] = \
                    stats.stratified_bootstrap(s, stats.iqm_of_tasks, reps=reps)
        rows[v] = row
    for a, b in PAIRS:
        if a in runs and b in runs:
            cell = {}
            for split in FINAL:
                ok = all(rows[x][f"{split}_n_seeds"] >= min_seeds for x in (a, b))
                cell[split] = stats.probability_of_improvement_ci(
                    split_scores(runs, a, split), split_scores(runs, b, split), reps=reps) if ok else None
            poi.append((f"P({a} > {b})", cell))
    return rows, poi


def tests(runs, experiments, min_seeds) -> list:
    """Per pair of PAIRS, split and task with at least `min_seeds` runs on both sides: the unpaired
    test of the final returns (src/stats.py), one family adjusted together (Holm, BH)."""
    out = []
    for a, b in PAIRS:
        if a not in runs or b not in runs:
            continue
        for split in FINAL:
            sa, sb = split_scores(runs, a, split), split_scores(runs, b, split)
            for task in experiments:
                x, y = sa.get(task, np.array([])), sb.get(task, np.array([]))
                if min(x.size, y.size) >= max(min_seeds, 2):
                    out.append({"comparison": f"{a} − {b}, {split}", "game": task,
                                **stats.unpaired_test(x, y).as_dict()})
    return stats.adjust_family(out)


def tests_markdown(tests: list) -> list:
    """The lines of a table's tests (one family): mean difference with Welch's 95% interval, the
    Welch and label-permutation p, Holm's p and Benjamini-Hochberg's q; the finding rule."""
    if not tests:
        return []
    lines = ["", f"Tests (one family of {len(tests)}: Welch's t-test per task and comparison, Holm and "
             "Benjamini-Hochberg over the family; a finding needs Holm p < 0.05, a raw p < 0.05 alone is a lead):", "",
             "| comparison | task | n | mean difference [95% interval] | Welch p | permutation p | Holm p | BH q |",
             "|---|---|---|---|---|---|---|---|"]
    for t in tests:
        cell = f"{t['mean']:+.3g} [{t['ci_low']:+.3g}, {t['ci_high']:+.3g}]"
        cell = f"**{cell}**" if t["p_holm"] < 0.05 else cell
        lines.append(f"| {t['comparison']} | {t['game']} | {t['n']} | {cell} | {t['p_t']:.3g} | {t['p_perm']:.3g} | "
                     f"{t['p_holm']:.3g} | {t['q_bh']:.3g} |")
    return lines


def fmt(point, lo, hi) -> str:
    """'point ± half-width [low, high]'."""
    return f"{point:.2f} ± {(hi - lo) / 2:.2f} [{lo:.2f}, {hi:.2f}]"


def markdown(runs, rows, poi, experiments, tags, reps: int, min_seeds: int, family: list = ()) -> str:
    """The final-return table, the probabilities of improvement, the tests (`family`, from tests)
    and the notes (fallbacks, n/a, strata)."""
    fallback = {v: sum(r["train_fallback"] for rs in runs[v].values() for r in rs) for v in rows}
    lines = [f"# Final returns: {', '.join(experiments)}", "",
             f"95% stratified-bootstrap CIs over seeds ({reps} resamples); IQM = interquartile mean "
             "(Agarwal et al. 2021)." + (f" Runs with tags {tags}." if tags else ""), "",
             "| variant | n_seeds | train mean | train IQM | test mean | test IQM |",
             "|---|---|---|---|---|---|"]
    for v, row in rows.items():
        cells = [f"{v}{' †' if fallback[v] else ''}",
                 " / ".join(str(row[f"{s}_n_seeds"]) for s in FINAL)]
        for split in FINAL:
            for stat in ("mean", "iqm"):
                key = f"{split}_{stat}"
                cells.append(fmt(row[key], row[f"{key}_ci_low"], row[f"{key}_ci_high"]) if key in row else "n/a")
        lines.append("| " + " | ".join(cells) + " |")
    if poi:
        lines += ["", "## Probability of improvement", "", "| comparison | train levels | test levels |",
                  "|---|---|---|"]
        for label, cell in poi:
            lines.append(f"| {label} | " + " | ".join(
                "n/a" if cell[s] is None else "{:.2f} [{:.2f}, {:.2f}]".format(*cell[s]) for s in FINAL) + " |")
    lines += tests_markdown(list(family))
    notes = ["n_seeds is train / test, the fewest runs on any one task."]
    if any(fallback.values()):
        notes.append("† " + ", ".join(f"{v}: {n} run(s)" for v, n in fallback.items() if n) + f" had no {FINAL['train']};"
                     f" their train column uses the last {CURVE} (training episodes).")
    if any(row[f"{s}_n_seeds"] < min_seeds for row in rows.values() for s in FINAL):
        notes.append(f"n/a: fewer than {min_seeds} runs with that metric.")
    if len(experiments) > 1:
        notes.append("Several tasks: mean = mean of per-task means, IQM over all runs pooled; raw, unnormalized returns.")
    return "\n".join(lines + [""] + [f"- {n}" for n in notes]) + "\n"


def write_csv(path, rows, poi) -> None:
    """Rows of row_type "variant" and "probability_of_improvement" (its CI in the *_mean columns)."""
    header = ["row_type", "variant"] + [f"{s}_{c}" for s in FINAL for c in STAT_COLS]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, header, restval="")
        w.writeheader()
        for v, row in rows.items():
            w.writerow({"row_type": "variant", "variant": v, **row})
        for label, cell in poi:
            out = {"row_type": "probability_of_improvement", "variant": label}
            for s in FINAL:
                if cell[s] is not None:
                    out[f"{s}_mean"], out[f"{s}_mean_ci_low"], out[f"{s}_mean_ci_high"] = cell[s]
            w.writerow(out)


def plot(path, runs, experiments, reps) -> None:
    """Per experiment, each variant's mean training return over seeds with its 95% band."""
    fig, axes = subplots(1, len(experiments), figsize=(5.5 * len(experiments), 4), squeeze=False)
    for ax, task in zip(axes[0], experiments):
        for i, v in enumerate(ordered(runs)):
            curves = [r["curve"] for r in runs[v].get(task, []) if r["curve"][0]]
            if not curves:
                continue
            grid, mean, lo, hi = stats.curve_band(curves, grid=200, reps=reps)
            ax.plot(grid, mean, color=f"C{i}", label=f"{v} (n={len(curves)})")
            ax.fill_between(grid, lo, hi, color=f"C{i}", alpha=0.25, linewidth=0)
        ax.set(title=task, xlabel="env steps", ylabel="training episode return")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    save_figure(fig, path)
