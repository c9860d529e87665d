"""Train baseline / dynamic / control on the multi-scene benchmark over seeds; tabulate Eq. 5.

    python -m tools.multiscene_table [--seeds 5] [--total-steps N] [--tracking-uri URI]
        [--out outputs/multiscene] [--quick] [--launcher local --jobs 2 | --launcher slurm ...]
    ... --init | --cell INDEX | --collect     as tools/variance_saturation.py

For each seed and variant, a run of configs/multiscene_{variant}.yaml as a cell of a sweep on the
sweep engine (src/sweep.py: one MLflow parent in experiment 'multiscene', nested children,
finished cells skipped, killed ones resumed; cell index = 3 x seed + variant). Then, from MLflow:
  * multiscene_table.md / .csv: per variant, mean and 95% t-interval over seeds (src/analysis/multiscene.py)
    of the final return (last evaluation, train and test scenes) and of the variance terms of
    Eq. 5 at the last update (variance/prediction_error, minimal, total, residual, mc_stderr);
  * prediction_error.png: variance/prediction_error against env steps, per variant (mean over
    seeds, 95% CI band);
  * gmm.csv / gmm_aic.png: per run, GaussianMixture(1..10 components) fits to the true values
    V(s_0, M) of the train scenes (true_values/scene_values.csv), the AIC-best number of
    components against the designed env.multiscene.num_clusters, how far (in AIC) the designed
    number is from the best, and the BIC-best number; the AIC-best number for V_hat(s_0, M).
The files go to --out and, as artifacts, to the sweep's parent run (kind=multiscene_table).
--quick: a tiny budget for tests (2 updates, 24 scenes, few Monte Carlo rollouts, 1 GMM init).
"""
from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

from src import sweep
from src.analysis import multiscene
from src.analysis.outputs import publish
from src.config.schema import VARIANTS
from src.errors import ConfigError
from src.runtime.tracking import tracking_uri
from src.cli import ArgumentParser
from tools.cli import (
    add_launcher_arguments,
    add_sweep_modes,
    one_line_errors,
    require_positive,
    run_sweep_modes,
    sweep_cells,
)

EXPERIMENT = "multiscene"
QUICK = ["trainer.total_steps=256", "env.num_envs=8", "algo.num_steps=16", "algo.num_minibatches=2",
         "algo.update_epochs=1", "eval.every_n_updates=1", "eval.num_episodes=8", "eval.num_envs=8",
         "diagnostics.true_values_every_n_updates=1", "diagnostics.true_values_states=16",
         "diagnostics.true_values_final_states=16", "diagnostics.true_values_rollouts=2",
         "env.multiscene.num_scenes=24", "diagnostics.kl=false", "diagnostics.clusters=false",
         "diagnostics.advantage_variance=false"]


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.multiscene_table", description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 per variant")
    p.add_argument("--total-steps", type=int, default=None, help="env steps per run (default: the config's)")
    p.add_argument("--tracking-uri", default=None, help="default: $MLFLOW_TRACKING_URI or sqlite:///mlruns/mlflow.db")
    p.add_argument("--out", default="outputs/multiscene", help="folder of the table, figure and JSON")
    p.add_argument("--quick", action="store_true", help="tiny budget, for tests")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples of the curve bands")
    add_launcher_arguments(p)
    add_sweep_modes(p)
    args = p.parse_args(argv)
    require_positive(args, "seeds", "jobs", "reps")
    args.cells = sweep_cells(args, [(seed, variant) for seed in range(args.seeds) for variant in VARIANTS])
    return args


def definition(args) -> "sweep.Sweep":
    """One cell per (seed, variant); nothing is created."""
    steps = [f"trainer.total_steps={args.total_steps}"] if args.total_steps else []
    where = f"output_dir={Path(args.out) / 'checkpoints'}"
    cells = [sweep.Cell(f"multiscene_{variant}.yaml", (*(QUICK if args.quick else ()), f"seed={seed}", *steps, where),
                        (("variant", variant), ("seed", seed))) for seed, variant in args.cells]
    key = hashlib.sha1(json.dumps(["multiscene_table", args.seeds, args.total_steps, args.quick]).encode()).hexdigest()[:16]
    return sweep.Sweep("multiscene_table", "multiscene_table", EXPERIMENT, args.tracking_uri or tracking_uri(), cells,
                       out=Path(args.out) / "sweep" / key, key=key,
                       params={"seeds": args.seeds, "total_steps": args.total_steps, "quick": args.quick})


def finish(args, tracker, parent: str, out: Path, failures: list, status: str | None = None) -> int:
    """The table, figures and GMM fits of the finished cells, logged to the parent run."""
    done = tracker.children(parent, "FINISHED")
    runs = [{"variant": variant, "seed": seed, "run_id": done[i][0].info.run_id,
             "wall_s": (done[i][0].info.end_time - done[i][0].info.start_time) / 1000}
            for i, (seed, variant) in enumerate(args.cells) if i in done]
    if not runs:
        raise ConfigError(f"parent run {parent}: no finished cells to tabulate")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        multiscene.fetch(tracker.client, runs, Path(tmp))
    multiscene.fit_mixtures(runs, n_init=1 if args.quick else 3)
    table = multiscene.summarize(runs, args.reps)
    files = multiscene.plot(out, runs, args.reps) + [out / "multiscene_table.md", out / "multiscene_table.csv", out / "gmm.csv"]
    multiscene.write_csv(files[3], table)
    multiscene.write_gmm_csv(files[4], runs)
    wall = sum(r["wall_s"] for r in runs)
    md = multiscene.markdown(table, runs, args.seeds, args.quick, wall)
    files[2].write_text(md)
    tracker.client.log_metric(parent, "wall_seconds", wall)
    publish(files, tracker.client, parent)
    missing = tracker.finish(parent, status)
    print(md, end="")
    print(f"parent run {parent}: {len(runs)}/{len(args.cells)} cells tabulated"
          + (f"; missing {missing}" if missing else "") + f"; wrote {', '.join(str(f) for f in files)}",
          file=sys.stderr)
    return 1 if missing else 0


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    return run_sweep_modes(args, definition(args), finish)


if __name__ == "__main__":
    sys.exit(main())
