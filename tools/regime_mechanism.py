"""The regime map's mechanism check: learning curves of the compared critics and what alpha does per cluster.

    python -m tools.regime_mechanism --settings no_cue[,default,...] [--critics baseline,dynamic]
        [--grid the map's --settings] [--seeds 10] [--steps 40960] [--tracking-uri URI] [--docs DIR]
        [overrides key=value ...]

It reads the finished cells of tools/regime_map.py's sweep (the same --critics, --seeds, --steps
and overrides name the same sweep) and, per setting, checks whether the dynamic critic works the
way the paper says (alpha tracks the scene's cluster, Eq. 8-9):
  curves    charts/episode_return, variance/prediction_error, diagnostics/advantage_variance and
            diagnostics/kl_old_new against env steps: mean and 95% bootstrap band over seeds per
            critic (src/stats.curve_band)
  clusters  from each dynamic run's diagnostics/per_level/contribution_final.csv (rho_i, the share
            of basis i in the scene's value over its episodes, per training scene; a scene's
            cluster is its index mod K, src/envs/multiscene.py): each cluster's mean rho, the basis
            it leans on most and that basis' share (1/N_b: no preference, 1: one basis), how many
            clusters have a basis no other cluster leans on most, and the final confusion delta
            (1: alpha uniform, 1/N_b: one basis). Bases are numbered per run, so runs are not averaged
            basis by basis, only by these summaries.
Outputs <docs>/mechanism_<setting>.{md,json,png} (default docs/regime_map). Exit 0; 2 on bad
arguments or when the sweep or a setting's runs are missing.
"""
from __future__ import annotations

import csv
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from src.analysis.outputs import save_figure
from src.analysis.runs import curve, metric_history
from src.errors import ConfigError
from src.config import load_config
from tools import regime_map as rm
from tools.cli import ArgumentParser, one_line_errors

CURVES = {"charts/episode_return": "training episode return", "variance/prediction_error": "E[(V - V_hat)^2]",
          "diagnostics/advantage_variance": "E[psi^2]", "diagnostics/kl_old_new": "KL(old || new)"}


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.regime_mechanism", description=__doc__.split("\n")[0])
    p.add_argument("--settings", required=True, help="comma-separated settings of the regime map (its --list)")
    p.add_argument("--grid", default=",".join(rm.SETTINGS), help="the regime map's --settings (they name its sweep)")
    p.add_argument("--critics", default="baseline,dynamic", help="the regime map's --critics")
    p.add_argument("--seeds", type=int, default=10, help="the regime map's --seeds")
    p.add_argument("--steps", type=int, default=40960, help="the regime map's --steps")
    p.add_argument("--tracking-uri", default=None, help="the regime map's MLflow store (default: the config's)")
    p.add_argument("--docs", type=Path, default=Path("docs/regime_map"), help="where the outputs are written")
    p.add_argument("--reps", type=int, default=1000, help="bootstrap resamples of the curve bands")
    p.add_argument("overrides", nargs="*", help="the regime map's overrides (they name its sweep)")
    args = p.parse_args(argv)
    names = [s for s in args.settings.split(",") if s]
    bad = [s for s in names if s not in rm.SETTINGS]
    if bad or not names or not set(names) <= set(args.grid.split(",")):
        raise ConfigError(f"--settings {args.settings!r}: names from --grid ({args.grid})")
    argv_map = ["--settings", args.grid, "--critics", args.critics, "--seeds", str(args.seeds), "--steps", str(args.steps), *args.overrides]
    if args.tracking_uri:
        argv_map += ["--tracking-uri", args.tracking_uri]
    return args, names, rm.parse_args(argv_map)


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


def gather(args, names, map_args) -> dict:
    """{setting: {critic: [run record]}} from the regime map's sweep in its store."""
    import mlflow

    from src import sweep

    tracker, parent = sweep.open_sweep(rm.definition(map_args), create=False)
    if parent is None:
        raise ConfigError(f"no regime-map sweep with these --critics/--seeds/--steps/overrides in "
                          f"{rm.definition(map_args).uri}")
    done = tracker.children(parent, "FINISHED")
    client: mlflow.MlflowClient = tracker.client
    out = {g: {c: [] for c in map_args.critic_names} for g in names}
    with tempfile.TemporaryDirectory() as tmp:
        for i, (g, critic, seed) in enumerate(map_args.cells):
            if g not in out or i not in done:
                continue
            run = done[i][0]
            rec = {"seed": seed, "run_id": run.info.run_id, "curves": {}}
            for metric in CURVES:
                rec["curves"][metric] = curve(client, run.info.run_id, metric)
            if critic == "dynamic":
                path = client.download_artifacts(run.info.run_id, "diagnostics/per_level/contribution_final.csv",
                                                 f"{tmp}/{i}")
                with open(path) as f:
                    rows = list(csv.DictReader(f))
                k = load_config("multiscene_dynamic.yaml", list(rm.SETTINGS[g][0])).env.multiscene.num_clusters
                rec["clusters"] = cluster_summary(rows, k)
                confusion = metric_history(client, run.info.run_id, "diagnostics/confusion")
                rec["final_confusion"] = confusion[-1].value if confusion else None
            out[g][critic].append(rec)
    for g, by in out.items():
        if not all(by.values()):
            raise ConfigError(f"setting {g}: no finished runs of {[c for c, r in by.items() if not r]} in the sweep")
    return out


def summarize(g: str, by: dict, reps: int) -> dict:
    from src import stats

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
    return {"setting": g, "what": rm.SETTINGS[g][1], "curves": curves,
            "dynamic_runs": [{"seed": r["seed"], "run_id": r["run_id"], "final_confusion": r.get("final_confusion"),
                              **r.get("clusters", {})} for r in dyn],
            "own_basis_counts": [c["clusters_with_own_basis"] for c in clusters],
            "num_clusters": len(clusters[0]["top_basis"]) if clusters else None}


def markdown(s: dict) -> str:
    k = s["num_clusters"]
    lines = [f"# Mechanism check: {s['setting']} ({s['what']})", "",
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


def plot(s: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(CURVES), figsize=(4 * len(CURVES), 3.4))
    for ax, (metric, label) in zip(axes, CURVES.items()):
        for i, (critic, c) in enumerate(s["curves"][metric].items()):
            ax.plot(c["grid"], c["mean"], color=f"C{i}", label=f"{critic} (n={c['n']})")
            ax.fill_between(c["grid"], c["low"], c["high"], color=f"C{i}", alpha=0.25, linewidth=0)
        ax.set(title=label, xlabel="env steps")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{s['setting']}: {s['what']} (mean and 95% bootstrap band over seeds)", fontsize=9)
    save_figure(fig, path, dpi=110)


@one_line_errors
def main(argv=None) -> int:
    from src.runtime.quiet import quiet_third_party

    args, names, map_args = parse_args(argv)
    quiet_third_party()
    runs = gather(args, names, map_args)
    args.docs.mkdir(parents=True, exist_ok=True)
    for g in names:
        s = summarize(g, runs[g], args.reps)
        (args.docs / f"mechanism_{g}.json").write_text(json.dumps(s, indent=1))
        md = markdown(s)
        (args.docs / f"mechanism_{g}.md").write_text(md)
        plot(s, args.docs / f"mechanism_{g}.png")
        print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
