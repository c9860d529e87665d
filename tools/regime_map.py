"""When does the dynamic critic help? A resumable regime-map sweep on the multi-scene benchmark.

    python -m tools.regime_map [--settings default,no_cue,...] [--critics baseline,dynamic]
        [--seeds 10] [--steps 40960] [--launcher local --jobs 2 | --launcher slurm ...]
        [--name NAME] [--tracking-uri URI] [--out DIR] [--docs DIR] [overrides key=value ...]
    ... --init | --cell INDEX | --collect     as tools/variance_saturation.py
    ... --list                                the fixed grid, one setting a line
    ... --collect --previous docs/regime_map/regime_map.json   also count runs measured in another store

The grid (SETTINGS below) is fixed before any run: each setting is a set of overrides of the
multi-scene knobs (docs/multiscene.md) on configs/multiscene_<critic>.yaml. A cell is (setting,
critic, seed), index = position in [(g, c, s) for g in settings for c in critics for s in seeds];
the run is `python -m src.train --config multiscene_<critic>.yaml <setting's overrides> seed=S
trainer.total_steps=X [overrides]` on the sweep engine (src/sweep.py: one MLflow parent, nested
children, finished cells skipped, killed ones resumed from their checkpoint, local jobs or a SLURM
array). Per run, from its MLflow history, what the paper claims the dynamic critic changes:
  return_auc       charts/episode_return averaged over training (the area under the curve)
  return_final     eval/train_levels/episode_return of the final evaluation
  pred_error_auc   variance/prediction_error = E[(V - V_hat)^2] averaged over its measurements
  pred_error_final its final measurement
  adv_var          diagnostics/advantage_variance = E[psi^2], averaged over the updates
  kl               diagnostics/kl_old_new, the mean KL between successive policies
Per setting, for each measure: the paired difference (critic - baseline, paired by seed) with a
95% bootstrap interval (src/stats.py), P(critic > baseline) over (run, run) pairs, and the power
statement: the smallest paired difference the seeds could detect (two-sided 5%, power 80%:
2.80 x sd / sqrt(n)), next to the paper's return effect (CoinRun +18.2%, CaveFlyer +32.3%, in %
of the baseline's mean). Outputs: <out>/regime_map.{json,md,png}, logged to the parent run and
copied to --docs (default docs/regime_map). Each run records the parent run (store) it was measured in:
--previous takes an earlier regime_map.json of this sweep (another machine's store), or of another
sweep with the same --steps and overrides (e.g. without control), for the cells this store has not
finished; it may be given more than once (the first file that has a cell fills it). Exit 0 when every cell finished, 1 when some failed
or are missing, 2 on bad arguments.
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from src import sweep
from src.analysis.outputs import publish, save_figure
from src.analysis.runs import curve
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

KIND = "regime_map"
# name -> (overrides, what it varies); fixed before the grid is run (issue 29: report every cell)
SETTINGS = {
    "default": ((), "the default setting: 3 clusters, gap 0.1, spread 0.015, cue at t=0, 64 scenes"),
    "clusters_2": (("env.multiscene.num_clusters=2",), "2 clusters"),
    "clusters_8": (("env.multiscene.num_clusters=8",), "8 clusters"),
    "wide_gap": (("env.multiscene.cluster_gap=0.3",), "clusters 3x further apart"),
    "spread": (("env.multiscene.cluster_std=0.05",), "the spread inside a cluster half the gap"),
    "no_cue": (("env.multiscene.cue=none",), "no cue: the rewards alone tell the scene"),
    "delayed_cue": (("env.multiscene.cue=delayed", "env.multiscene.cue_delay=4"), "the cue at t=4 only"),
    "noisy": (("env.multiscene.cue_noise=0.5", "env.multiscene.reward_noise=0.1"),
              "half the cues name a random cluster, noisy rewards"),
    "shared_goal": (("env.multiscene.goal_layout=shared",), "one goal for every cluster: only V depends on the scene"),
    "small_net": (("model.hidden_size=32",), "LSTM and heads of 32 units"),
    "scenes_16": (("env.multiscene.num_scenes=16",), "16 training scenes"),
    "scenes_512": (("env.multiscene.num_scenes=512",), "512 training scenes"),
}
CRITICS = ("baseline", "dynamic", "control")
MEASURES = {  # name: (metric, how the history is reduced, higher is better for the paper's claim)
    "return_auc": ("charts/episode_return", "mean", True),
    "return_final": ("eval/train_levels/episode_return", "last", True),
    "pred_error_auc": ("variance/prediction_error", "mean", False),
    "pred_error_final": ("variance/prediction_error", "last", False),
    "adv_var": ("diagnostics/advantage_variance", "mean", False),
    "kl": ("diagnostics/kl_old_new", "mean", False),
}
PAPER_RETURN_EFFECT = {"CoinRun": 0.182, "CaveFlyer": 0.323}
Z_POWER = 1.959964 + 0.841621  # two-sided 5% test, 80% power


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.regime_map", description=__doc__.split("\n")[0])
    p.add_argument("--settings", default=",".join(SETTINGS), help="comma-separated names from --list")
    p.add_argument("--critics", default="baseline,dynamic", help="baseline first, then those compared with it")
    p.add_argument("--seeds", type=int, default=10, help="seeds 0..S-1 per setting and critic")
    p.add_argument("--steps", type=int, default=40960, help="trainer.total_steps of every run")
    p.add_argument("--name", default=None, help="parent run name (default regime_map)")
    p.add_argument("--tracking-uri", default=None, help="MLflow store (default: the config's)")
    p.add_argument("--out", type=Path, default=None, help="default outputs/regime_map/<sweep_key>")
    p.add_argument("--docs", type=Path, default=Path("docs/regime_map"), help="where the figure and table are copied")
    p.add_argument("--previous", type=Path, action="append", default=[],
                   help="a regime_map.json written from another store, of this sweep or of one with the same --steps "
                        "and overrides: its runs fill the cells (setting, critic, seed) this store has not "
                        "finished, each marked with the parent run it came from; repeatable (the first that has "
                        "a cell fills it)")
    add_launcher_arguments(p)
    mode = add_sweep_modes(p)
    mode.add_argument("--list", action="store_true", help="print the grid and exit")
    p.add_argument("overrides", nargs="*", help="key=value overrides for every run")
    args = p.parse_args(argv)
    args.setting_names = [s for s in args.settings.split(",") if s]
    unknown = [s for s in args.setting_names if s not in SETTINGS]
    if unknown or not args.setting_names or len(set(args.setting_names)) != len(args.setting_names):
        raise ConfigError(f"--settings {args.settings!r}: distinct names from {', '.join(SETTINGS)}")
    args.critic_names = [c for c in args.critics.split(",") if c]
    if (len(args.critic_names) < 2 or args.critic_names[0] != "baseline" or len(set(args.critic_names)) !=
            len(args.critic_names) or not set(args.critic_names) <= set(CRITICS)):
        raise ConfigError(f"--critics {args.critics!r}: baseline first, then distinct ones of dynamic, control")
    require_positive(args, "steps", "seeds", "jobs")
    args.cells = sweep_cells(args, [(g, c, s) for g in args.setting_names for c in args.critic_names
                                    for s in range(args.seeds)])
    return args


def definition(args) -> "sweep.Sweep":
    """The sweep: one cell per (setting, critic, seed), in the multi-scene experiment; nothing is
    created (the engine validates every cell's config before it starts any)."""
    from src.config import load_config
    from src.runtime.tracking import experiment_name, tracking_uri

    cfg = load_config("multiscene_baseline.yaml", list(args.overrides))
    cells = [sweep.Cell(f"multiscene_{critic}.yaml",
                        (*SETTINGS[g][0], f"seed={seed}", f"trainer.total_steps={args.steps}", *args.overrides),
                        (("setting", g), ("critic", critic), ("seed", seed)))
             for g, critic, seed in args.cells]
    key = hashlib.sha1(json.dumps([args.setting_names, args.critic_names, args.seeds, args.steps,
                                   sorted(args.overrides)]).encode()).hexdigest()[:16]
    params = {"settings": ",".join(args.setting_names), "critics": ",".join(args.critic_names), "seeds": args.seeds,
              "steps": args.steps, "overrides": " ".join(args.overrides)}
    return sweep.Sweep(KIND, args.name or "regime_map", experiment_name(cfg), args.tracking_uri or tracking_uri(cfg),
                       cells, out=args.out or Path("outputs/regime_map") / key, params=params, key=key)


def run_measures(client, run) -> dict:
    """The MEASURES of one finished run (None where the run logged no such metric)."""
    out = {}
    for name, (metric, how, _) in MEASURES.items():
        values = curve(client, run.info.run_id, metric)[1]
        values = [v for v in values if np.isfinite(v)]
        out[name] = None if not values else float(np.mean(values) if how == "mean" else values[-1])
    return out


def compare(base: dict, other: dict, reps: int = 2000) -> dict:
    """Per measure, `other` - `base` paired by seed ({seed: value}): mean, 95% bootstrap interval,
    P(other > base) over all (run, run) pairs, and the smallest detectable paired difference."""
    from src import stats

    seeds = sorted(s for s in base if s in other and base[s] is not None and other[s] is not None)
    if not seeds:
        return {"pairs": 0}
    b, o = np.array([base[s] for s in seeds]), np.array([other[s] for s in seeds])
    d = o - b
    mean, lo, hi = stats.mean_ci(d, reps=reps)
    sd = float(d.std(ddof=1)) if len(d) > 1 else float("nan")
    return {"pairs": len(seeds), "diff": mean, "ci_low": lo, "ci_high": hi, "base_mean": float(b.mean()),
            "p_greater": stats.probability_of_improvement(o, b), "detectable": Z_POWER * sd / np.sqrt(len(d))}


def previous_runs(paths: list, args, key: str) -> dict:
    """{cell: record} from earlier collects' regime_map.json files (another store, e.g. another
    machine's, or another sweep of this grid, such as one without the control critic): their finished
    runs fill the cells of this sweep with the same (setting, critic, seed), each with the parent run
    it was measured in; the first file that has a cell fills it. Each earlier sweep must be this one
    (same key) or have run with the same --steps and overrides; a setting must have had the
    overrides it has now."""
    out = {}
    for path in reversed(paths):
        out.update(_previous_file(path, args, key))
    return out


def _previous_file(path: Path, args, key: str) -> dict:
    try:
        data = json.loads(path.read_text())
        runs, their_parent = list(data["runs"]), data["parent_run_id"]
        their_settings = {r["setting"]: list(r["overrides"]) for r in data.get("settings", [])}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"--previous {path}: not a readable regime_map.json ({e})") from None
    same_runs = data.get("steps") == args.steps and sorted(data.get("overrides", ())) == sorted(args.overrides)
    if data.get("key") != key and not ("overrides" in data and same_runs):
        raise ConfigError(f"--previous {path}: sweep key {data.get('key')}, this sweep's is {key}, and its runs "
                          f"were not made with the same --steps ({args.steps}) and overrides")
    index = {cell: i for i, cell in enumerate(args.cells)}
    out = {}
    for r in runs:
        cell = (r.get("setting"), r.get("critic"), r.get("seed"))
        if not r.get("run_id") or cell not in index:
            continue
        if cell[0] in their_settings and their_settings[cell[0]] != list(SETTINGS[cell[0]][0]):
            raise ConfigError(f"--previous {path}: setting {cell[0]} ran with {their_settings[cell[0]]}, "
                              f"this grid's is {list(SETTINGS[cell[0]][0])}")
        out[index[cell]] = {**r, "cell": index[cell], "parent_run_id": r.get("parent_run_id") or their_parent}
    return out


def collect(args, tracker, parent: str, key: str) -> dict:
    done = tracker.children(parent, "FINISHED")
    earlier = previous_runs(args.previous, args, key)
    runs = []
    for i, (g, critic, seed) in enumerate(args.cells):
        run = done[i][0] if i in done else None
        if run is None and i in earlier:
            runs.append(earlier[i])
            continue
        runs.append({"cell": i, "setting": g, "critic": critic, "seed": seed, "run_id": run and run.info.run_id,
                     "parent_run_id": run and parent,
                     "wall_s": run and run.info.end_time and (run.info.end_time - run.info.start_time) / 1000,
                     **({k: None for k in MEASURES} if run is None else run_measures(tracker.client, run))})
    settings = []
    for g in args.setting_names:
        by = {c: {r["seed"]: r for r in runs if r["setting"] == g and r["critic"] == c} for c in args.critic_names}
        row = {"setting": g, "what": SETTINGS[g][1], "overrides": list(SETTINGS[g][0]), "vs_baseline": {}}
        for c in args.critic_names[1:]:
            row["vs_baseline"][c] = {m: compare({s: r[m] for s, r in by["baseline"].items()},
                                                {s: r[m] for s, r in by[c].items()}) for m in MEASURES}
        settings.append(row)
    return {"parent_run_id": parent, "key": key, "steps": args.steps, "seeds": args.seeds, "critics": args.critic_names,
            "overrides": list(args.overrides),
            "runs": runs, "settings": settings, "paper_return_effect": PAPER_RETURN_EFFECT}


def _fmt(c: dict) -> str:
    if not c.get("pairs"):
        return "n/a"
    return f"{c['diff']:+.3g} [{c['ci_low']:+.3g}, {c['ci_high']:+.3g}]"


def markdown(result: dict, failures: list) -> str:
    critics = result["critics"][1:]
    head = "| setting | critic | pairs | " + " | ".join(MEASURES) + " | P(critic > baseline), return AUC | detectable return AUC difference |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for row in result["settings"]:
        for c in critics:
            cmp = row["vs_baseline"][c]
            auc = cmp["return_auc"]
            p = f"{auc['p_greater']:.2f}" if auc.get("pairs") else "n/a"
            det = (f"{auc['detectable']:.3g} ({100 * auc['detectable'] / abs(auc['base_mean']):.0f}% of baseline)"
                   if auc.get("pairs", 0) > 1 and auc["base_mean"] else "n/a")
            cols = [row["setting"], c, str(auc.get("pairs", 0)), *(_fmt(cmp[m]) for m in MEASURES), p, det]
            lines.append("| " + " | ".join(cols) + " |")
    lines += ["", "Differences are critic - baseline, paired by seed (mean and 95% bootstrap interval). The paper's "
              "return effects: " + ", ".join(f"{k} {100 * v:+.1f}%" for k, v in PAPER_RETURN_EFFECT.items()) + ".",
              "", "| setting | what it varies | overrides |", "|---|---|---|"]
    lines += [f"| {r['setting']} | {r['what']} | {' '.join(r['overrides']) or '(none)'} |" for r in result["settings"]]
    sources = {}
    for r in result["runs"]:
        if r.get("run_id"):
            sources[r["parent_run_id"]] = sources.get(r["parent_run_id"], 0) + 1
    lines += ["", f"Runs finished: {sum(sources.values())} of {len(result['runs'])}; by the parent run (store) "
              "they were measured in: " + (", ".join(f"{p} {n}" for p, n in sources.items()) or "none") + "."]
    for f in failures:
        lines.append(f"\nfailed: cell {f['cell']} exit {f['exit_code']}, log {f['log']}")
    return "\n".join(lines) + "\n"


def plot(result: dict, path: Path) -> None:
    """Small multiples: one panel per measure, the paired difference in % of the baseline's mean
    per setting (95% interval), one colour per compared critic."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["setting"] for r in result["settings"]]
    fig, axes = plt.subplots(1, len(MEASURES), figsize=(3 * len(MEASURES), 0.35 * len(names) + 1.6), sharey=True)
    for ax, m in zip(axes, MEASURES):
        for k, c in enumerate(result["critics"][1:]):
            for i, row in enumerate(result["settings"]):
                cmp = row["vs_baseline"][c][m]
                if not cmp.get("pairs") or not cmp["base_mean"]:
                    continue
                scale = 100 / abs(cmp["base_mean"])
                y = i + 0.2 * k
                ax.errorbar(cmp["diff"] * scale, y, xerr=[[(cmp["diff"] - cmp["ci_low"]) * scale],
                                                          [(cmp["ci_high"] - cmp["diff"]) * scale]],
                            fmt="o", ms=3, capsize=2, color=f"C{k}", label=c if i == 0 else None)
        ax.axvline(0, color="gray", lw=0.8)
        ax.set_title(m + (" (higher: better)" if MEASURES[m][2] else " (lower: better)"), fontsize=8)
        ax.set_xlabel("% of baseline", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_yticks(range(len(names)), names, fontsize=8)
    axes[0].set_ylim(len(names) - 0.5, -0.5)  # the first setting on top, none on the frame
    axes[0].legend(fontsize=7)
    fig.suptitle(f"critic - baseline, paired by seed ({result['seeds']} seeds, {result['steps']} env steps a run)", fontsize=9)
    save_figure(fig, path)


def finish(args, tracker, parent: str, out: Path, failures: list, status: str | None = None) -> int:
    result = collect(args, tracker, parent, tracker.client.get_run(parent).data.tags["sweep_key"])
    result["failures"] = failures
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "regime_map.json", out / "regime_map.md", out / "regime_map.png"]
    files[0].write_text(json.dumps(result, indent=2))
    md = markdown(result, failures)
    files[1].write_text(md)
    plot(result, files[2])
    publish(files, tracker.client, parent, copy_to=args.docs)
    missing = tracker.finish(parent, status, elsewhere=args.elsewhere)
    print(md, end="")
    print(f"parent run {parent}: {len(args.cells) - len(missing)}/{len(args.cells)} cells finished"
          + (f"; missing {missing}" if missing else ""), file=sys.stderr)
    return 1 if missing else 0


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.list:
        for name, (overrides, what) in SETTINGS.items():
            print(f"{name}: {what} ({' '.join(overrides) or 'no overrides'})")
        return 0
    the_sweep = definition(args)
    args.elsewhere = sorted(previous_runs(args.previous, args, the_sweep.key))  # not run here
    return run_sweep_modes(args, the_sweep, finish)


if __name__ == "__main__":
    sys.exit(main())
