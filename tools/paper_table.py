"""The paper's tables from a sweep's runs in MLflow, next to the paper's own numbers.

    python -m tools.paper_table --sweep PARENT_RUN_ID [--select-best] [--tracking-uri URI] [--out DIR] [--reps 2000] [--no-log]

Reads the FINISHED children of a sweep (tools/sweep.py; the newest run of each cell) and writes,
for the Procgen runs, **Table 1**: per game and variant the final train-level return (the last
eval/train_levels/episode_return, else the last training charts/episode_return, marked †): seeds,
mean with its 95% bootstrap CI over seeds, IQM, next to the paper's PPO and Dynamic PPO scores;
P(dynamic > baseline) and P(dynamic > control) per game and aggregated over games (stratified
bootstrap, Agarwal et al. 2021; src/stats.py). For the navigation runs, **Table 2**: per system
(A3C, Dynamic A3C, ...) val and test SPL, success (both in %, as the paper) and total reward of
each run's best-val checkpoint (best/*, `python -m src.evaluate --best-of`, which --select-best
runs first on every navigation run that lacks it; else its final evaluation, marked), mean and 95% CI over seeds (one seed: its interval over episodes), next to
the paper's. Each table says its budget and how it differs
from the paper's setup (src/analysis/paper_values.yaml holds the paper's numbers, cited to its tables;
the tables' logic is src/analysis/paper_tables.py).
Outputs: <out>/table{1,2}.{md,csv,png} (default outputs/paper_table/<parent>), logged as artifacts
of the sweep's parent run unless --no-log; the Markdown is printed. Refusals: one `error:` line, exit 2.
"""

from __future__ import annotations

import sys
from pathlib import Path

from omegaconf import OmegaConf

from src.analysis.outputs import publish
from src.analysis.paper_tables import (PAPER, budget, load_runs, plot, select_missing, table1, table1_markdown, table2,
                                       table2_markdown, write_csv)
from src.runtime.runs import open_store
from src.cli import ArgumentParser
from src.config.families import FAMILIES
from src.errors import ConfigError
from tools.cli import one_line_errors


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.paper_table", description=__doc__.split("\n")[0])
    p.add_argument("--sweep", required=True, help="the sweep's parent run id (tools/sweep.py prints it)")
    p.add_argument("--tracking-uri", default=None, help="default: $MLFLOW_TRACKING_URI or sqlite:///mlruns/mlflow.db")
    p.add_argument("--out", type=Path, default=None, help="output folder (default outputs/paper_table/<sweep>)")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--no-log", action="store_true", help="do not log the tables to the parent run")
    p.add_argument("--select-best", action="store_true",
                   help="first run `python -m src.evaluate --best-of` on each navigation run that has no best/* yet")
    p.add_argument("--num-envs", type=int, default=20, help="eval envs of --select-best")
    return p.parse_args(argv)


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    client = open_store(args.tracking_uri)
    runs = load_runs(client, args.sweep)
    if args.select_best:
        runs = select_missing(client, runs, args.num_envs)
    paper = OmegaConf.to_container(OmegaConf.load(PAPER))
    out = args.out or Path("outputs/paper_table") / args.sweep
    files = []
    family = {id(r): FAMILIES.get(r["tags"].get("env_family")) for r in runs}  # None: a tag of no known family
    procgen = [r for r in runs if family[id(r)] and family[id(r)].procgen_game and "variant" in r["tags"]]  # Table 1
    nav = [r for r in runs if family[id(r)] and family[id(r)].success_metrics]  # Table 2: SAVN's success and SPL
    if not procgen and not nav:
        raise ConfigError(f"--sweep {args.sweep}: none of its {len(runs)} finished runs is a Procgen or navigation run")
    out.mkdir(parents=True, exist_ok=True)
    if procgen:
        t = table1(procgen, paper["table1"], args.reps)
        md = table1_markdown(t, procgen, paper["table1"])
        (out / "table1.md").write_text(md)
        write_csv(out / "table1.csv", t["rows"], "game")
        plot(out / "table1.png", t["rows"], "game", t["variants"], {"baseline": "baseline", "dynamic": "dynamic"},
             f"Final train-level return: {budget(procgen)} (paper: 200M steps)")
        files += [out / "table1.md", out / "table1.csv", out / "table1.png"]
        print(md)
    if nav:
        t = table2(nav, paper["table2"], args.reps)
        md = table2_markdown(t, nav, paper["table2"])
        (out / "table2.md").write_text(md)
        write_csv(out / "table2.csv", t["rows"], "system")
        plot(out / "table2.png", t["rows"], "system", ["test/success", "test/spl"],
             {"test/success": "success", "test/spl": "spl"}, f"Navigation, test scenes (%): {budget(nav)}")
        files += [out / "table2.md", out / "table2.csv", out / "table2.png"]
        print(md)
    if not args.no_log:
        publish(files, client, args.sweep, "paper_table")
    print(f"wrote {', '.join(map(str, files))}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
