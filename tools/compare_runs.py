"""Compare the critic variants (baseline / dynamic / control) across seeds from the MLflow store.

    python tools/compare_runs.py --experiment coinrun [--experiment caveflyer ...]
        [--tag key=value ...] [--tracking-uri URI] [--out DIR] [--min-seeds 3] [--reps 2000] [--no-log]

Each experiment (game) is a task, i.e. a stratum of the bootstrap; runs are grouped by their
`variant` tag. Only FINISHED runs count, and earlier comparison runs (tag kind=comparison) are
skipped. Writes to --out (default outputs/compare/<experiments>):
  * learning_curves.png: per experiment, the mean charts/episode_return over seeds per variant
    with a shaded 95% stratified-bootstrap CI, against env steps;
  * final_returns.md / .csv: per variant, the final train-level and test-level returns (last
    eval/{train,test}_levels/episode_return of each run): n_seeds, mean, IQM, with CIs; and
    P(dynamic > baseline), P(dynamic > control). CSV rows have row_type "variant" or
    "probability_of_improvement" (the probability and its CI sit in the *_mean columns).
Then logs the three files to a new run "compare" (tag kind=comparison) in the first experiment,
unless --no-log, and prints the Markdown. Refusals print one "error:" line and exit 2.
"""
from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

from src.analysis.outputs import publish, save_figure
from src import stats
from src.analysis.runs import curve, open_store, search_all
from src.errors import ConfigError
from src.runtime.tracking import tool_run
from tools.cli import ArgumentParser, one_line_errors

CURVE = "charts/episode_return"
FINAL = {"train": "eval/train_levels/episode_return", "test": "eval/test_levels/episode_return"}
ORDER = ("baseline", "dynamic", "control")
PAIRS = (("dynamic", "baseline"), ("dynamic", "control"))
STAT_COLS = ("n_seeds", "mean", "mean_ci_low", "mean_ci_high", "iqm", "iqm_ci_low", "iqm_ci_high")


class Refusal(ConfigError):
    """A reason to stop before writing anything: printed as one 'error:' line, exit 2."""


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.compare_runs", description=__doc__.split("\n")[0])
    p.add_argument("--experiment", action="append", required=True, help="experiment (game); repeatable")
    p.add_argument("--tag", action="append", default=[], help="only runs with tag key=value; repeatable")
    p.add_argument("--tracking-uri", default=None, help="default: $MLFLOW_TRACKING_URI or sqlite:///mlruns/mlflow.db")
    p.add_argument("--out", default=None, help="output folder (default outputs/compare/<experiments>)")
    p.add_argument("--min-seeds", type=int, default=3, help="variants with fewer finished seeds are listed, not compared")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--no-log", action="store_true", help="do not log a comparison run to MLflow")
    return p.parse_args(argv)


def parse_tags(items) -> dict:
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
    parts = ["attributes.status = 'FINISHED'"]
    for key, value in tags.items():
        q = '"' if "'" in value else "'"
        parts.append(f"tags.`{key}` = {q}{value}{q}")
    return " and ".join(parts)


def open_client(uri: str | None):
    if uri is None:
        from src.runtime.tracking import tracking_uri
        uri = tracking_uri()
    return open_store(uri)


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
    return [v for v in ORDER if v in variants] + sorted(v for v in variants if v not in ORDER)


def split_scores(runs, variant, split) -> dict:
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


def fmt(point, lo, hi) -> str:
    return f"{point:.2f} ± {(hi - lo) / 2:.2f} [{lo:.2f}, {hi:.2f}]"


def markdown(runs, rows, poi, experiments, tags, args) -> str:
    fallback = {v: sum(r["train_fallback"] for rs in runs[v].values() for r in rs) for v in rows}
    lines = [f"# Final returns: {', '.join(experiments)}", "",
             f"95% stratified-bootstrap CIs over seeds ({args.reps} resamples); IQM = interquartile mean "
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
    notes = ["n_seeds is train / test, the fewest runs on any one task."]
    if any(fallback.values()):
        notes.append("† " + ", ".join(f"{v}: {n} run(s)" for v, n in fallback.items() if n) + f" had no {FINAL['train']};"
                     f" their train column uses the last {CURVE} (training episodes).")
    if any(row[f"{s}_n_seeds"] < args.min_seeds for row in rows.values() for s in FINAL):
        notes.append(f"n/a: fewer than {args.min_seeds} runs with that metric.")
    if len(experiments) > 1:
        notes.append("Several tasks: mean = mean of per-task means, IQM over all runs pooled; raw, unnormalized returns.")
    return "\n".join(lines + [""] + [f"- {n}" for n in notes]) + "\n"


def write_csv(path, rows, poi) -> None:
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
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(experiments), figsize=(5.5 * len(experiments), 4), squeeze=False)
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


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    experiments = list(dict.fromkeys(args.experiment))
    tags = parse_tags(args.tag)
    client = open_client(args.tracking_uri)
    runs, exp_ids, untagged = collect(client, experiments, tags)
    try:
        stats.require_seeds({v: {t: len(runs[v].get(t, [])) for t in experiments} for v in ordered(runs)},
                            args.min_seeds)
    except stats.TooFewSeeds as exc:
        raise Refusal(str(exc)) from None
    rows, poi = summarize(runs, experiments, args.min_seeds, args.reps)
    md = markdown(runs, rows, poi, experiments, tags, args)
    out = Path(args.out or Path("outputs/compare") / "+".join(experiments))
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "learning_curves.png", out / "final_returns.md", out / "final_returns.csv"]
    plot(files[0], runs, experiments, args.reps)
    files[1].write_text(md)
    write_csv(files[2], rows, poi)
    print(md, end="")
    if not args.no_log:
        run_tags = {"kind": "comparison", "experiments": ",".join(experiments),
                    "filter": ",".join(f"{k}={v}" for k, v in tags.items())}
        with tool_run(client.tracking_uri, experiments[0], "compare", run_tags) as (client, rid):
            for key, value in (("min_seeds", args.min_seeds), ("reps", args.reps),
                               ("runs", sum(len(rs) for per in runs.values() for rs in per.values()))):
                client.log_param(rid, key, value)
            publish(files, client, rid)
        print(f"logged comparison run {rid} in experiment {experiments[0]}", file=sys.stderr)
    if sum(untagged.values()):
        print(f"note: ignored {sum(untagged.values())} run(s) without a variant tag", file=sys.stderr)
    print(f"wrote {', '.join(str(f) for f in files)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
