"""Advantage variance against the number of training levels (paper App. B, Fig. 8): a resumable sweep.

    python -m tools.variance_saturation --config coinrun_baseline.yaml --levels 10,50,100,500,1000
        --steps 5000000 --seeds 3 [--launcher local --jobs 2 | --launcher slurm --partition P ...]
        [--levels-key env.num_levels] [--name NAME] [--tracking-uri URI] [--out DIR] [overrides key=value ...]
    ... --init          create the sweep's parent run only (then run cells anywhere)
    ... --cell INDEX    run one cell in this process, skipped if already finished
    ... --collect       no training: table, plot and JSON from the finished cells

A thin definition on the sweep engine (src/sweep.py, launched through submitit): a cell is
(levels L, seed S), index = position in [(L, S) for L in levels for S in 0..seeds-1], the run
    python -m src.train --config C <levels-key>=L seed=S trainer.total_steps=X
        diagnostics.advantage_variance=true [overrides] (+ the sweep's tags)
In MLflow the sweep is one parent run (tag kind=variance_saturation, sweep_key = a hash of the
config, levels, steps, seeds and overrides) in the children's experiment, each cell a nested child.
Rerunning skips finished cells and resumes killed ones from their checkpoint (src/sweep.py). A
failed child does not stop the sweep: its exit code and log (<out>/cell<index>.log) are reported;
<out>/cell<index>.pid holds a running child's process id. With --launcher slurm the cells go out
as one job array and the command returns; --collect afterwards makes the outputs.
At the end (and with --collect): the mean of diagnostics/advantage_variance over each finished run's
updates (E[psi^2] of the raw GAE advantages, in normalized-reward units; the paper averages over
the first 5M steps of baseline PPO), per cell and per level count (mean and 95% bootstrap CI over
seeds, src/stats.py); printed as a table, written to <out>/variance_saturation.{json,md,png} (variance
against level count, log x) and logged as artifacts of the parent. Exit 0 when every cell is
finished, 1 when some failed or are missing (after the plot of the finished ones), 2 on bad arguments.
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from src import sweep
from src.analysis.runs import metric_history
from src.errors import ConfigError
from tools.cli import (
    ArgumentParser,
    add_launcher_arguments,
    add_sweep_modes,
    one_line_errors,
    require_positive,
    run_sweep_modes,
    sweep_cells,
)

METRIC = "diagnostics/advantage_variance"
KIND = "variance_saturation"


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.variance_saturation", description=__doc__.split("\n")[0])
    p.add_argument("--config", required=True, help="config of every cell, e.g. coinrun_dynamic.yaml")
    p.add_argument("--levels", required=True, help="comma-separated level counts, e.g. 10,50,100")
    p.add_argument("--steps", type=int, required=True, help="trainer.total_steps of every cell")
    p.add_argument("--seeds", type=int, default=1, help="seeds 0..S-1 per level count")
    p.add_argument("--levels-key", default="env.num_levels", help="multiscene: env.multiscene.num_scenes")
    p.add_argument("--name", default=None, help="parent run name (default variance_saturation_<config>)")
    p.add_argument("--tracking-uri", default=None, help="MLflow store (default: the config's)")
    p.add_argument("--out", type=Path, default=None, help="default outputs/variance_saturation/<sweep_key>")
    add_launcher_arguments(p)
    add_sweep_modes(p)
    p.add_argument("overrides", nargs="*", help="key=value overrides for every cell")
    args = p.parse_args(argv)
    try:
        args.level_counts = [int(x) for x in args.levels.split(",")]
    except ValueError:
        raise ConfigError(f"--levels {args.levels!r}: expected comma-separated integers, e.g. 10,50,100") from None
    if not args.level_counts or min(args.level_counts) <= 0 or len(set(args.level_counts)) != len(args.level_counts):
        raise ConfigError(f"--levels {args.levels!r}: level counts must be distinct and > 0")
    require_positive(args, "steps", "seeds", "jobs")
    args.cells = sweep_cells(args, [(L, s) for L in args.level_counts for s in range(args.seeds)])
    return args


def definition(args) -> "sweep.Sweep":
    """The sweep: one cell per (levels, seed), in the config's experiment; nothing is created."""
    from src.config import load_config
    from src.runtime.tracking import experiment_name, tracking_uri

    cfg = load_config(args.config, args.overrides)
    key = hashlib.sha1(json.dumps([args.config, args.level_counts, args.steps, args.seeds, args.levels_key,
                                   sorted(args.overrides)]).encode()).hexdigest()[:16]
    cells = [sweep.Cell(args.config, (f"{args.levels_key}={L}", f"seed={seed}", f"trainer.total_steps={args.steps}",
                                      "diagnostics.advantage_variance=true", *args.overrides),
                        (("levels", L), ("seed", seed)))
             for L, seed in args.cells]
    params = {"config": args.config, "levels": args.levels, "steps": args.steps, "seeds": args.seeds,
              "levels_key": args.levels_key, "overrides": " ".join(args.overrides)}
    return sweep.Sweep(KIND, args.name or f"variance_saturation_{Path(args.config).stem}", experiment_name(cfg),
                       args.tracking_uri or tracking_uri(cfg), cells, out=args.out or Path("outputs/variance_saturation") / key,
                       params=params, key=key)


def collect(args, tracker, parent: str) -> dict:
    from src import stats

    done = tracker.children(parent, "FINISHED")
    cells = []
    for i, (L, seed) in enumerate(args.cells):
        if i not in done:
            cells.append({"cell": i, "levels": L, "seed": seed, "run_id": None, "mean_advantage_variance": None})
            continue
        run = done[i][0]
        hist = metric_history(tracker.client, run.info.run_id, METRIC)
        mean = float(np.mean([m.value for m in hist])) if hist else None
        cells.append({"cell": i, "levels": L, "seed": seed, "run_id": run.info.run_id, "updates": len(hist),
                      "mean_advantage_variance": mean})
    per_level = []
    for L in args.level_counts:
        x = np.array([c["mean_advantage_variance"] for c in cells
                      if c["levels"] == L and c["mean_advantage_variance"] is not None], dtype=float)
        row = {"levels": L, "seeds": int(x.size)}
        if x.size:
            row["mean"], row["ci_low"], row["ci_high"] = stats.mean_ci(x, reps=2000)
        per_level.append(row)
    return {"parent_run_id": parent, "config": args.config, "steps": args.steps, "cells": cells,
            "per_level": per_level}


def plot(result: dict, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    pts = [(c["levels"], c["mean_advantage_variance"]) for c in result["cells"] if c["mean_advantage_variance"]]
    if pts:
        ax.scatter(*zip(*pts), s=14, color="gray", alpha=0.7, label="one seed")
    rows = [r for r in result["per_level"] if r["seeds"]]
    if rows:
        L = np.array([r["levels"] for r in rows])
        m = np.array([r["mean"] for r in rows])
        ax.errorbar(L, m, yerr=[m - [r["ci_low"] for r in rows], [r["ci_high"] for r in rows] - m], marker="o",
                    capsize=3, label="mean over seeds (95% CI)")
    ys = [v for _, v in pts]
    log_y = bool(ys) and min(ys) > 0 and max(ys) / min(ys) > 100  # values orders of magnitude apart
    ax.set(xscale="log", yscale="log" if log_y else "linear", xlabel="training levels",
           ylabel="mean E[psi^2] over the run", title=title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def markdown(result: dict, failures: list) -> str:
    lines = ["| levels | seed | mean advantage variance | updates | run |", "|---|---|---|---|---|"]
    for c in result["cells"]:
        v = c["mean_advantage_variance"]
        lines.append(f"| {c['levels']} | {c['seed']} | {'missing' if v is None else f'{v:.4g}'} | "
                     f"{c.get('updates', '')} | {c['run_id'] or ''} |")
    lines += ["", "| levels | seeds | mean | 95% CI |", "|---|---|---|---|"]
    for r in result["per_level"]:
        lines.append(f"| {r['levels']} | {r['seeds']} | " + (f"{r['mean']:.4g} | [{r['ci_low']:.4g}, {r['ci_high']:.4g}] |"
                                                            if r["seeds"] else "n/a | |"))
    for f in failures:
        lines.append(f"\nfailed: cell {f['cell']} (levels={f['levels']} seed={f['seed']}) exit {f['exit_code']}, "
                     f"log {f['log']}")
    return "\n".join(lines) + "\n"


def finish(args, tracker, parent: str, out: Path, failures: list, status: str | None = None) -> int:
    result = collect(args, tracker, parent)
    result["failures"] = failures
    files = [out / "variance_saturation.json", out / "variance_saturation.md", out / "variance_saturation.png"]
    files[0].write_text(json.dumps(result, indent=2))
    md = markdown(result, failures)
    files[1].write_text(md)
    plot(result, files[2], f"{Path(args.config).stem}: {args.steps} env steps per run, {args.seeds} seed(s)")
    for f in files:
        tracker.client.log_artifact(parent, str(f))
    missing = tracker.finish(parent, status)
    print(md, end="")
    print(f"parent run {parent}: {len(args.cells) - len(missing)}/{len(args.cells)} cells finished"
          + (f"; missing {missing}" if missing else ""), file=sys.stderr)
    return 1 if missing else 0


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    return run_sweep_modes(args, definition(args), finish)


if __name__ == "__main__":
    sys.exit(main())
