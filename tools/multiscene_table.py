"""Train baseline / dynamic / control on the multi-scene benchmark over seeds; tabulate Eq. 5.

    python -m tools.multiscene_table [--seeds 5] [--total-steps N] [--tracking-uri URI]
        [--out outputs/multiscene] [--quick] [--launcher local --jobs 2 | --launcher slurm ...]
    ... --init | --cell INDEX | --collect     as tools/variance_saturation.py

For each seed and variant, a run of configs/multiscene_{variant}.yaml as a cell of a sweep on the
sweep engine (src/sweep.py: one MLflow parent in experiment 'multiscene', nested children,
finished cells skipped, killed ones resumed; cell index = 3 x seed + variant). Then, from MLflow:
  * multiscene_table.md / .csv: per variant, mean and 95% bootstrap CI over seeds (src/stats.py)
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

import csv
import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from src import stats, sweep
from src.analysis.mixtures import information_criteria, mixture_fits
from src.analysis.outputs import publish, save_figure
from src.analysis.runs import curve
from src.config.schema import VARIANTS
from src.errors import ConfigError
from src.runtime.tracking import tracking_uri
from tools.cli import (
    ArgumentParser,
    add_launcher_arguments,
    add_sweep_modes,
    one_line_errors,
    require_positive,
    run_sweep_modes,
    sweep_cells,
)

EXPERIMENT = "multiscene"
COLUMNS = [("return_train", "eval/train_levels/episode_return", "return (train scenes)"),
           ("return_test", "eval/test_levels/episode_return", "return (test scenes)"),
           ("prediction_error", "variance/prediction_error", "prediction error E[(V-V̂)²]"),
           ("minimal", "variance/minimal", "minimal E[(Q-V)²]"),
           ("total", "variance/total", "total E[(Q-V̂)²]"),
           ("residual", "variance/residual", "residual"),
           ("mc_stderr", "variance/mc_stderr", "MC stderr")]
QUICK = ["trainer.total_steps=256", "env.num_envs=8", "algo.num_steps=16", "algo.num_minibatches=2",
         "algo.update_epochs=1", "eval.every_n_updates=1", "eval.num_episodes=8", "eval.num_envs=8",
         "diagnostics.true_values_every_n_updates=1", "diagnostics.true_values_states=16",
         "diagnostics.true_values_final_states=16", "diagnostics.true_values_rollouts=2",
         "env.multiscene.num_scenes=24", "diagnostics.kl=false", "diagnostics.clusters=false",
         "diagnostics.advantage_variance=false"]
MAX_COMPONENTS = 10


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.multiscene_table", description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 per variant")
    p.add_argument("--total-steps", type=int, default=None, help="env steps per run (default: the config's)")
    p.add_argument("--tracking-uri", default=None, help="default: $MLFLOW_TRACKING_URI or sqlite:///mlruns/mlflow.db")
    p.add_argument("--out", default="outputs/multiscene", help="folder of the table, figure and JSON")
    p.add_argument("--quick", action="store_true", help="tiny budget, for tests")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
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


def fetch(client, runs: list, tmp: Path) -> None:
    """Adds final metrics, the prediction-error curve and the scene values to each run record."""
    for r in runs:
        run = client.get_run(r["run_id"])
        r["designed_clusters"] = int(run.data.params["env.multiscene.num_clusters"])
        r["final"] = {key: run.data.metrics.get(metric, np.nan) for key, metric, _ in COLUMNS}
        r["curve"] = curve(client, r["run_id"], "variance/prediction_error")
        path = client.download_artifacts(r["run_id"], "true_values/scene_values.csv", str(tmp / r["run_id"]))
        rows = list(csv.DictReader(open(path)))
        r["true_values"] = np.array([float(x["true_value"]) for x in rows])
        r["v_hat"] = np.array([float(x["v_hat"]) for x in rows])


def gmm_scores(values: np.ndarray, max_components: int = MAX_COMPONENTS, n_init: int = 3) -> tuple[list, list]:
    """(AIC, BIC) of 1-D GaussianMixture fits with 1..max_components components (src/analysis/mixtures.py)."""
    x = np.asarray(values, dtype=float).reshape(-1, 1)
    return information_criteria(x, mixture_fits(x, range(1, min(max_components, len(x)) + 1), n_init=n_init))


def summarize(runs: list, reps: int) -> dict:
    table = {}
    for v in VARIANTS:
        mine = [r for r in runs if r["variant"] == v]
        row = {"n_seeds": len(mine)}
        for key, _, _ in COLUMNS:
            x = np.array([r["final"][key] for r in mine], dtype=float)
            x = x[np.isfinite(x)]
            row[key] = stats.mean_ci(x, reps=reps) if x.size else (np.nan, np.nan, np.nan)
        table[v] = row
    return table


def fmt(cell, digits: int = 3) -> str:
    point, lo, hi = cell
    if not np.isfinite(point):
        return "n/a"
    return f"{point:.{digits}f} ± {(hi - lo) / 2:.{digits}f}"


def markdown(table: dict, runs: list, args, wall: float) -> str:
    designed = runs[0]["designed_clusters"]
    lines = [f"# Multi-scene benchmark: {args.seeds} seed(s) per variant", "",
             "Mean ± half-width of the 95% bootstrap CI over seeds. Returns: last evaluation (undiscounted). "
             "Variance terms (Eq. 5, raw reward units): Monte Carlo true values at the last update.", "",
             "| variant | n | " + " | ".join(label for _, _, label in COLUMNS) + " |",
             "|---|---|" + "---|" * len(COLUMNS)]
    for v, row in table.items():
        lines.append(f"| {v} | {row['n_seeds']} | " + " | ".join(
            fmt(row[key], 2 if key.startswith("return") else 3) for key, _, _ in COLUMNS) + " |")
    lines += ["", f"## GMM fits to V(s_0, M) across the train scenes (AIC over 1..{MAX_COMPONENTS}; designed: "
              f"{designed} clusters)", "",
              f"| variant | true V: AIC-best components per seed | true V: AIC({designed}) - min AIC | "
              "true V: BIC-best | critic V̂: AIC-best |", "|---|---|---|---|---|"]
    for v in VARIANTS:
        mine = [r for r in runs if r["variant"] == v]
        lines.append(f"| {v} | {', '.join(str(r['gmm_true']) for r in mine)} | "
                     f"{', '.join(f'{_delta_aic(r):.1f}' for r in mine)} | "
                     f"{', '.join(str(int(np.argmin(r['bic_true'])) + 1) for r in mine)} | "
                     f"{', '.join(str(r['gmm_vhat']) for r in mine)} |")
    found = [r["gmm_true"] for r in runs]
    lines += ["", f"- True values: the AIC picks the designed {designed} clusters in "
              f"{sum(k == designed for k in found)} of {len(found)} runs (median {int(np.median(found))}); "
              f"{designed} is within 2 AIC units of the best in {sum(_delta_aic(r) <= 2 for r in runs)} of "
              f"{len(runs)}; the BIC picks {designed} in "
              f"{sum(int(np.argmin(r['bic_true'])) + 1 == designed for r in runs)} of {len(runs)}.",
              f"- Training time: {wall / 60:.1f} min summed over {len(runs)} runs"
              f"{' (--quick)' if args.quick else ''}."]
    return "\n".join(lines) + "\n"


def _delta_aic(r: dict) -> float:
    """AIC of the designed number of components minus the best AIC (true values)."""
    k = r["designed_clusters"]
    return r["aic_true"][k - 1] - min(r["aic_true"]) if k <= len(r["aic_true"]) else float("nan")


def write_csv(path: Path, table: dict) -> None:
    header = ["variant", "n_seeds"] + [f"{k}_{s}" for k, _, _ in COLUMNS for s in ("mean", "ci_low", "ci_high")]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for v, row in table.items():
            w.writerow([v, row["n_seeds"]] + [f"{x:.6g}" for k, _, _ in COLUMNS for x in row[k]])


def write_gmm_csv(path: Path, runs: list) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        n = range(1, MAX_COMPONENTS + 1)
        w.writerow(["variant", "seed", "run_id", "values", "designed_clusters", "best_components", "best_bic"]
                   + [f"aic_{k}" for k in n] + [f"bic_{k}" for k in n])
        for r in runs:
            for name in ("true", "vhat"):
                aic, bic = r[f"aic_{name}"], r[f"bic_{name}"]
                w.writerow([r["variant"], r["seed"], r["run_id"], "v_hat" if name == "vhat" else name,
                            r["designed_clusters"], int(np.argmin(aic)) + 1, int(np.argmin(bic)) + 1]
                           + [f"{a:.4f}" for a in aic] + [f"{b:.4f}" for b in bic])


def plot(out: Path, runs: list, reps: int) -> list:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for i, v in enumerate(VARIANTS):
        curves = [r["curve"] for r in runs if r["variant"] == v and r["curve"][0]]
        if not curves:
            continue
        grid, mean, lo, hi = stats.curve_band(curves, grid=100, reps=reps)
        ax.plot(grid, mean, color=f"C{i}", label=f"{v} (n={len(curves)})")
        ax.fill_between(grid, lo, hi, color=f"C{i}", alpha=0.2, linewidth=0)
    ax.set(xlabel="env steps", ylabel="prediction error E[(V - V̂)²]", yscale="log",
           title="Multi-scene benchmark: critic prediction error (Eq. 5)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, out / "prediction_error.png")

    fig, axes = plt.subplots(1, len(VARIANTS), figsize=(4 * len(VARIANTS), 3.2), sharey=True)
    for ax, v in zip(axes, VARIANTS):
        for r in (r for r in runs if r["variant"] == v):
            ax.plot(np.arange(1, len(r["aic_true"]) + 1), np.array(r["aic_true"]) / len(r["true_values"]),
                    marker="o", ms=3, label=f"seed {r['seed']}")
        ax.axvline(runs[0]["designed_clusters"], color="gray", ls=":")
        ax.set(title=v, xlabel="GMM components")
        ax.legend(fontsize=7)
    axes[0].set_ylabel("AIC / N (true V(s0, M))")
    save_figure(fig, out / "gmm_aic.png")
    return [out / "prediction_error.png", out / "gmm_aic.png"]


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
        fetch(tracker.client, runs, Path(tmp))
    for r in runs:
        n_init = 1 if args.quick else 3
        r["aic_true"], r["bic_true"] = gmm_scores(r["true_values"], n_init=n_init)
        r["aic_vhat"], r["bic_vhat"] = gmm_scores(r["v_hat"], n_init=n_init)
        r["gmm_true"], r["gmm_vhat"] = int(np.argmin(r["aic_true"])) + 1, int(np.argmin(r["aic_vhat"])) + 1
    table = summarize(runs, args.reps)
    files = plot(out, runs, args.reps) + [out / "multiscene_table.md", out / "multiscene_table.csv", out / "gmm.csv"]
    write_csv(files[3], table)
    write_gmm_csv(files[4], runs)
    wall = sum(r["wall_s"] for r in runs)
    md = markdown(table, runs, args, wall)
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
