"""The regime map's mechanism check (tools/regime_mechanism.py is its command line): does the dynamic
critic work the way the paper says, alpha tracking the scene's cluster (Eq. 8-9)?

  curves    charts/episode_return, variance/prediction_error, diagnostics/advantage_variance and
            diagnostics/kl_old_new against env steps: mean and 95% bootstrap band over seeds per
            critic (src/stats.curve_band)
  alpha     from each dynamic run's final checkpoint (its checkpoint_dir tag), on fresh episodes of
            the train and test scenes, alpha itself from the cue on, no weighting: each cluster's
            mean alpha, argmax alpha's accuracy under the best basis -> cluster map beside the
            largest cluster's share, the NMI of argmax alpha and the cluster, the clusters with a
            basis of their own (src/analysis/trained_alpha.py). The primary measure; a run without
            a checkpoint is listed as such.
  clusters  from each dynamic run's diagnostics/per_level/contribution_final.csv (rho_i, the share
            of basis i in the scene's value over its episodes, per training scene; a scene's
            cluster is its index mod K, src/envs/multiscene.py): each cluster's mean rho, the basis
            it leans on most and that basis' share (1/N_b: no preference, 1: one basis), how many
            clusters have a basis no other cluster leans on most, and the final confusion delta
            (1: alpha uniform, 1/N_b: one basis). The table is weighted by confusion and, in runs
            older than its window (diagnostics.contribution_window_updates), averaged over the
            whole run: secondary to the alpha measure. Bases are numbered per run, so runs are not
            averaged basis by basis, only by these summaries.
"""
from __future__ import annotations

import csv
import tempfile
from pathlib import Path

import numpy as np

from src import stats
from src.analysis import regime, trained_alpha
from src.analysis.outputs import save_figure
from src.runtime.runs import curve, metric_history
from src.config import load_config
from src.errors import ConfigError
from src.runtime.figures import subplots

CURVES = {"charts/episode_return": "training episode return", "variance/prediction_error": "E[(V - V_hat)^2]",
          "diagnostics/advantage_variance": "E[psi^2]", "diagnostics/kl_old_new": "KL(old || new)"}


def cluster_summary(rows: list, num_clusters: int) -> dict:
    """From a contribution table's rows ({level_seed, episodes, rho_0..}): per cluster the mean rho
    per basis, the basis it leans on most and that basis' share of the row."""
    keys = sorted((k for k in rows[0] if k.startswith("rho_")), key=lambda k: int(k[4:]))
    rho = np.array([[float(r[k]) for k in keys] for r in rows])
    cluster = np.array([int(r["level_seed"]) for r in rows]) % num_clusters
    means = np.array([rho[cluster == k].mean(axis=0) if (cluster == k).any() else np.full(len(keys), np.nan)
                      for k in range(num_clusters)])
    shares = means / means.sum(axis=1, keepdims=True)
    top = [int(np.nanargmax(s)) for s in shares]
    own = sum(top.count(b) == 1 for b in top)
    return {"rho": means.tolist(), "top_basis": top, "top_share": [float(s[b]) for s, b in zip(shares, top)],
            "clusters_with_own_basis": own, "num_bases": len(keys)}


def checkpoint_of(run) -> Path | None:
    """A run's last.ckpt from its checkpoint_dir tag, if it is still there."""
    folder = run.data.tags.get("checkpoint_dir")
    path = Path(folder) / "last.ckpt" if folder else None
    return path if path is not None and path.exists() else None


def gather(client, done: dict, grid: regime.Grid, names: list, alpha_episodes: int = 256) -> dict:
    """{setting: {critic: [run record]}} of `names` from a regime-map sweep's finished children
    `done` ({cell: [run, ...]}): the CURVES and the regime-map measures, and for dynamic runs the
    trained-alpha measure of their final checkpoint (None without one; `alpha_episodes` = 0: not
    measured), the cluster summary of their final contribution table and the final confusion. A
    critic with no finished runs (e.g. the dynamic cells rerun alone, for their checkpoints) has
    an empty list; a setting without dynamic runs is an error."""
    out = {g: {c: [] for c in grid.critics} for g in names}
    clusters = {g: load_config("multiscene_dynamic.yaml", list(regime.SETTINGS[g][0])).env.multiscene.num_clusters
                for g in names}
    with tempfile.TemporaryDirectory() as tmp:
        for i, (g, critic, seed) in enumerate(grid.cells):
            if g not in out or i not in done:
                continue
            run = done[i][0]
            rec = {"seed": seed, "run_id": run.info.run_id, "curves": {}, "measures": regime.run_measures(client, run)}
            for metric in CURVES:
                rec["curves"][metric] = curve(client, run.info.run_id, metric)
            if critic == "dynamic":
                ckpt = checkpoint_of(run) if alpha_episodes else None
                rec["alpha"] = ckpt and trained_alpha.measure_checkpoint(ckpt, alpha_episodes, seed=seed)
                path = client.download_artifacts(run.info.run_id, "diagnostics/per_level/contribution_final.csv",
                                                 f"{tmp}/{i}")
                with open(path) as f:
                    rows = list(csv.DictReader(f))
                rec["clusters"] = cluster_summary(rows, clusters[g])
                confusion = metric_history(client, run.info.run_id, "diagnostics/confusion")
                rec["final_confusion"] = confusion[-1].value if confusion else None
            out[g][critic].append(rec)
    for g, by in out.items():  # the other critics' curves are context: a store of dynamic runs alone will do
        if not by.get("dynamic"):
            raise ConfigError(f"setting {g}: no finished dynamic runs in the sweep")
    return out


def same_as(runs: dict, record: dict) -> dict:
    """Are `runs` (gather's) the runs of a recorded regime map (its regime_map.json) run again? Each
    run's regime-map measures against the recorded run of the same setting, critic and seed:
    {compared, identical, max_abs_diff, missing (not in the record)}."""
    recorded = {(r["setting"], r["critic"], r["seed"]): r for r in record["runs"]}
    compared = identical = 0
    worst, missing = 0.0, []
    for g, by in runs.items():
        for critic, recs in by.items():
            for rec in recs:
                old = recorded.get((g, critic, rec["seed"]))
                if old is None:
                    missing.append((g, critic, rec["seed"]))
                    continue
                pairs = [(rec["measures"][m], old.get(m)) for m in regime.MEASURES]
                diffs = [abs(a - b) for a, b in pairs if a is not None and b is not None]
                compared += 1
                identical += all(a == b for a, b in pairs)
                worst = max([worst, *diffs])
    return {"compared": compared, "identical": identical, "max_abs_diff": worst, "missing": missing}


def summarize(g: str, by: dict, reps: int) -> dict:
    """A setting's curves (mean and 95% bootstrap band over seeds per critic) and its dynamic runs'
    cluster summaries."""
    curves = {}
    for metric in CURVES:
        curves[metric] = {}
        for critic, recs in by.items():
            series = [r["curves"][metric] for r in recs if r["curves"][metric][0]]
            if series:
                grid, mean, lo, hi = stats.curve_band(series, grid=100, reps=reps)
                curves[metric][critic] = {"n": len(series), "grid": list(map(float, grid)), "mean": list(map(float, mean)),
                                          "low": list(map(float, lo)), "high": list(map(float, hi))}
    dyn = by.get("dynamic", [])
    clusters = [r["clusters"] for r in dyn if "clusters" in r]
    return {"setting": g, "what": regime.SETTINGS[g][1], "curves": curves,
            "dynamic_runs": [{"seed": r["seed"], "run_id": r["run_id"], "final_confusion": r.get("final_confusion"),
                              "alpha": r.get("alpha"), **r.get("clusters", {})} for r in dyn],
            "own_basis_counts": [c["clusters_with_own_basis"] for c in clusters],
            "num_clusters": len(clusters[0]["top_basis"]) if clusters else None}


def markdown(s: dict) -> str:
    """Per dynamic run the clusters with a basis of their own, the top shares and the final
    confusion; the curves' final values."""
    k = s["num_clusters"]
    lines = [f"# Mechanism check: {s['setting']} ({s['what']})", ""] + alpha_markdown(s["dynamic_runs"], k) + [
             "", "## The run's contribution table (secondary: weighted by confusion, over the table's window)", "",
             "Per dynamic run: how many of the K clusters lean most on a basis no other cluster leans on most, "
             "the share of that basis in each cluster's value (1/N_b: no preference), and the final confusion δ "
             "(1: α uniform, 1/N_b: one basis).", "",
             f"| seed | clusters with their own basis (of {k}) | top share per cluster | final δ |", "|---|---|---|---|"]
    for r in s["dynamic_runs"]:
        shares = ", ".join(f"{x:.2f}" for x in r.get("top_share", []))
        conf = f"{r['final_confusion']:.3f}" if r.get("final_confusion") is not None else "n/a"
        lines.append(f"| {r['seed']} | {r.get('clusters_with_own_basis', 'n/a')} | {shares} | {conf} |")
    counts = s["own_basis_counts"]
    if counts:
        lines += ["", f"Clusters with a basis of their own: mean {np.mean(counts):.2f} of {k} over {len(counts)} runs "
                  f"(all {k} in {sum(c == k for c in counts)} runs)."]
    lines += ["", "Final values of the curves (mean over seeds, last point of the band):", "",
              "| measure | " + " | ".join(s["curves"][next(iter(CURVES))]) + " |",
              "|---|" + "---|" * len(s["curves"][next(iter(CURVES))])]
    for metric, label in CURVES.items():
        cells = [f"{c['mean'][-1]:.4g} [{c['low'][-1]:.4g}, {c['high'][-1]:.4g}] (n={c['n']})"
                 for c in s["curves"][metric].values()]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def alpha_markdown(runs: list, k) -> list:
    """The trained-alpha table: per dynamic run and split, argmax alpha's accuracy against the
    largest cluster's share, the NMI, the clusters with their own basis and each cluster's top
    alpha; then the means over the runs measured."""
    lines = ["## The trained alpha (final checkpoint, fresh episodes, from the cue on)", "",
             f"| seed | split | steps | accuracy | largest cluster's share | NMI | clusters with their own basis (of {k}) "
             "| top basis: mean α, per cluster |", "|---|---|---|---|---|---|---|---|"]
    measured = [r for r in runs if r.get("alpha")]
    for r in runs:
        if not r.get("alpha"):
            lines.append(f"| {r['seed']} | – | no checkpoint | | | | | |")
            continue
        for split in ("train", "test"):
            a = r["alpha"][split]
            tops = ", ".join(f"{b}: {x:.2f}" for b, x in zip(a["top_basis"], a["top_alpha"]))
            lines.append(f"| {r['seed']} | {split} | {a['steps']} | {a['accuracy']:.2f} | {a['largest_share']:.2f} | "
                         f"{a['nmi']:.2f} | {a['own_basis']} | {tops} |")
    if measured:
        for split in ("train", "test"):
            get = lambda key: np.array([r["alpha"][split][key] for r in measured], dtype=float)  # noqa: E731
            lines.append(f"\n{split}, mean over {len(measured)} runs: accuracy {get('accuracy').mean():.2f} against "
                         f"{get('largest_share').mean():.2f} for the largest cluster, NMI {get('nmi').mean():.2f}, "
                         f"clusters with their own basis {get('own_basis').mean():.2f} of {k} "
                         f"(all {k} in {int((get('own_basis') == k).sum())} runs).")
    return lines


def alpha_overview(summaries: list) -> str:
    """One row per setting: the trained-alpha measures averaged over its measured dynamic runs, and
    how many runs have 0, 1, ..., K clusters with a basis of their own (train scenes)."""
    lines = ["# The trained α per setting", "",
             "Each dynamic run's final checkpoint on fresh episodes, α from the cue on, no weighting "
             "(src/analysis/trained_alpha.py); means over the runs measured, train / test scenes. The last column "
             "counts the runs by how many of the K clusters have a basis of their own (train scenes): 0 / 1 / ... / K.",
             "",
             "| setting | runs measured | accuracy | largest cluster's share | NMI | clusters with their own basis "
             "| runs by clusters with their own basis |",
             "|---|---|---|---|---|---|---|"]
    for s in summaries:
        runs = [r["alpha"] for r in s["dynamic_runs"] if r.get("alpha")]
        if not runs:
            lines.append(f"| {s['setting']} | 0 of {len(s['dynamic_runs'])} | | | | | |")
            continue
        cell = lambda key: " / ".join(f"{np.mean([r[sp][key] for r in runs]):.2f}" for sp in ("train", "test"))  # noqa: E731
        counts = np.bincount([int(r["train"]["own_basis"]) for r in runs], minlength=s["num_clusters"] + 1)
        lines.append(f"| {s['setting']} | {len(runs)} of {len(s['dynamic_runs'])} | {cell('accuracy')} | "
                     f"{cell('largest_share')} | {cell('nmi')} | {cell('own_basis')} of {s['num_clusters']} | "
                     f"{' / '.join(str(c) for c in counts)} |")
    return "\n".join(lines) + "\n"


def plot(s: dict, path: Path) -> None:
    """One panel per curve: each critic's mean and band over env steps."""
    fig, axes = subplots(1, len(CURVES), figsize=(4 * len(CURVES), 3.4))
    for ax, (metric, label) in zip(axes, CURVES.items()):
        for i, (critic, c) in enumerate(s["curves"][metric].items()):
            ax.plot(c["grid"], c["mean"], color=f"C{i}", label=f"{critic} (n={c['n']})")
            ax.fill_between(c["grid"], c["low"], c["high"], color=f"C{i}", alpha=0.25, linewidth=0)
        ax.set(title=label, xlabel="env steps")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{s['setting']}: {s['what']} (mean and 95% bootstrap band over seeds)", fontsize=9)
    save_figure(fig, path, dpi=110)
