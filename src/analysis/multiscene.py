"""The multi-scene benchmark's table (tools/multiscene_table.py is its command line): per variant the
final return and the variance terms of Eq. 5 over seeds, the prediction-error curves, and GMM/AIC
fits to the true scene values V(s_0, M) against the designed number of clusters."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from src import stats
from src.analysis.mixtures import information_criteria, mixture_fits
from src.analysis.outputs import save_figure
from src.runtime.runs import curve
from src.config.schema import VARIANTS
from src.runtime.figures import subplots

COLUMNS = [("return_train", "eval/train_levels/episode_return", "return (train scenes)"),
           ("return_test", "eval/test_levels/episode_return", "return (test scenes)"),
           ("prediction_error", "variance/prediction_error", "prediction error E[(V-V̂)²]"),
           ("minimal", "variance/minimal", "minimal E[(Q-V)²]"),
           ("total", "variance/total", "total E[(Q-V̂)²]"),
           ("residual", "variance/residual", "residual"),
           ("mc_stderr", "variance/mc_stderr", "MC stderr")]
MAX_COMPONENTS = 10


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
    """Per variant, the mean and 95% t-interval over seeds of each column's final value."""
    table = {}
    for v in VARIANTS:
        mine = [r for r in runs if r["variant"] == v]
        row = {"n_seeds": len(mine)}
        for key, _, _ in COLUMNS:
            x = np.array([r["final"][key] for r in mine], dtype=float)
            x = x[np.isfinite(x)]
            row[key] = stats.mean_ci(x) if x.size else (np.nan, np.nan, np.nan)
        table[v] = row
    return table


def fmt(cell, digits: int = 3) -> str:
    """(point, low, high) as 'point ± half-width'."""
    point, lo, hi = cell
    if not np.isfinite(point):
        return "n/a"
    return f"{point:.{digits}f} ± {(hi - lo) / 2:.{digits}f}"


def fit_mixtures(runs: list, n_init: int = 3) -> None:
    """Adds to each run record the AIC and BIC of 1..MAX_COMPONENTS GMM fits to its true values and
    to its V_hat, and the AIC-best numbers of components (gmm_true, gmm_vhat)."""
    for r in runs:
        r["aic_true"], r["bic_true"] = gmm_scores(r["true_values"], n_init=n_init)
        r["aic_vhat"], r["bic_vhat"] = gmm_scores(r["v_hat"], n_init=n_init)
        r["gmm_true"], r["gmm_vhat"] = int(np.argmin(r["aic_true"])) + 1, int(np.argmin(r["aic_vhat"])) + 1


def markdown(table: dict, runs: list, seeds: int, quick: bool, wall: float) -> str:
    """The table (mean ± half-width of the 95% CI per variant), the GMM fits per seed, a summary of
    how often the AIC and BIC find the designed number of clusters, and the summed training time."""
    designed = runs[0]["designed_clusters"]
    lines = [f"# Multi-scene benchmark: {seeds} seed(s) per variant", "",
             "Mean ± half-width of the 95% t-interval over seeds. Returns: last evaluation (undiscounted). "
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
              f"{' (--quick)' if quick else ''}."]
    return "\n".join(lines) + "\n"


def _delta_aic(r: dict) -> float:
    """AIC of the designed number of components minus the best AIC (true values)."""
    k = r["designed_clusters"]
    return r["aic_true"][k - 1] - min(r["aic_true"]) if k <= len(r["aic_true"]) else float("nan")


def write_csv(path: Path, table: dict) -> None:
    """summarize's table, one row per variant."""
    header = ["variant", "n_seeds"] + [f"{k}_{s}" for k, _, _ in COLUMNS for s in ("mean", "ci_low", "ci_high")]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for v, row in table.items():
            w.writerow([v, row["n_seeds"]] + [f"{x:.6g}" for k, _, _ in COLUMNS for x in row[k]])


def write_gmm_csv(path: Path, runs: list) -> None:
    """Per run and value kind (true, v_hat), the AIC and BIC of every number of components."""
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
    """prediction_error.png (per variant, mean and band over seeds) and gmm_aic.png (AIC per
    component count, per run); returns their paths."""
    fig, ax = subplots(figsize=(6.5, 4))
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

    fig, axes = subplots(1, len(VARIANTS), figsize=(4 * len(VARIANTS), 3.2), sharey=True)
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
