"""Advantage variance against the number of training levels (paper App. B, Fig. 8): a resumable sweep.

    python -m tools.variance_saturation --config coinrun_baseline.yaml --levels 10,50,100,500,1000
        --steps 5000000 --seeds 3 [--launcher local --jobs 2 | --launcher slurm --time MIN --partition P ...]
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
the first 5M steps of baseline PPO), per cell and per level count (mean and 95% t-interval over
seeds, src/analysis/saturation.py); printed as a table, written to <out>/variance_saturation.{json,md,png} (variance
against level count, log x) and logged as artifacts of the parent. Exit 0 when every cell is
finished, 1 when some failed or are missing (after the plot of the finished ones), 2 on bad arguments.
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

from src import sweep
from src.analysis import saturation
from src.analysis.outputs import publish
from src.config import load_config
from src.errors import ConfigError
from src.runtime.tracking import experiment_name, tracking_uri
from src.cli import ArgumentParser
from tools.cli import (
    add_launcher_arguments,
    add_sweep_modes,
    one_line_errors,
    require_positive,
    run_sweep_modes,
    sweep_cells,
)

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


def finish(args, tracker, parent: str, out: Path, failures: list, status: str | None = None) -> int:
    result = saturation.collect(tracker.client, tracker.children(parent, "FINISHED"), args.cells, parent,
                                args.config, args.steps)
    result["failures"] = failures
    files = [out / "variance_saturation.json", out / "variance_saturation.md", out / "variance_saturation.png"]
    files[0].write_text(json.dumps(result, indent=2))
    md = saturation.markdown(result, failures)
    files[1].write_text(md)
    saturation.plot(result, files[2], f"{Path(args.config).stem}: {args.steps} env steps per run, {args.seeds} seed(s)")
    publish(files, tracker.client, parent)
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
