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

import sys
from pathlib import Path

from src import stats
from src.analysis import comparison
from src.analysis.comparison import Refusal
from src.analysis.outputs import publish
from src.runtime.runs import open_store
from src.cli import ArgumentParser
from src.runtime.tracking import tool_run
from tools.cli import one_line_errors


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


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    experiments = list(dict.fromkeys(args.experiment))
    tags = comparison.parse_tags(args.tag)
    client = open_store(args.tracking_uri)
    runs, exp_ids, untagged = comparison.collect(client, experiments, tags)
    try:
        stats.require_seeds({v: {t: len(runs[v].get(t, [])) for t in experiments} for v in comparison.ordered(runs)},
                            args.min_seeds)
    except stats.TooFewSeeds as exc:
        raise Refusal(str(exc)) from None
    rows, poi = comparison.summarize(runs, experiments, args.min_seeds, args.reps)
    md = comparison.markdown(runs, rows, poi, experiments, tags, args.reps, args.min_seeds,
                             comparison.tests(runs, experiments, args.min_seeds))
    out = Path(args.out or Path("outputs/compare") / "+".join(experiments))
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "learning_curves.png", out / "final_returns.md", out / "final_returns.csv"]
    comparison.plot(files[0], runs, experiments, args.reps)
    files[1].write_text(md)
    comparison.write_csv(files[2], rows, poi)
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
