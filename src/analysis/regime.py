"""The regime map's library (tools/regime_map.py is its command line): the fixed grid of multi-scene
settings, the per-run measures of what the paper claims the dynamic critic changes, the paired
comparison with its power statement, earlier records filling cells, and the table and figure.

Measures, per run, from its MLflow history:
  return_auc       charts/episode_return averaged over training (the area under the curve)
  return_final     eval/train_levels/episode_return of the final evaluation
  pred_error_auc   variance/prediction_error = E[(V - V_hat)^2] averaged over its measurements
  pred_error_final its final measurement
  adv_var          diagnostics/advantage_variance = E[psi^2], averaged over the updates
  kl               diagnostics/kl_old_new, the mean KL between successive policies
Per setting and measure: the paired difference (critic - baseline, paired by seed) with a 95%
bootstrap interval (src/stats.py), P(critic > baseline) over (run, run) pairs, and the smallest
paired difference the seeds could detect (two-sided 5%, power 80%: 2.80 x sd / sqrt(n)), next to
the paper's return effect (CoinRun +18.2%, CaveFlyer +32.3%, in % of the baseline's mean).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from src import stats
from src.analysis.outputs import save_figure
from src.analysis.runs import curve
from src.errors import ConfigError
from src.runtime.figures import subplots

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


@dataclass(frozen=True)
class Grid:
    """Which settings, critics (baseline first), seeds first_seed..first_seed+seeds-1, steps a run
    and overrides of every run; a cell is (setting, critic, seed), in this order."""
    settings: tuple
    critics: tuple
    seeds: int
    steps: int
    overrides: tuple = ()
    first_seed: int = 0

    @property
    def seed_list(self) -> list:
        return list(range(self.first_seed, self.first_seed + self.seeds))

    @property
    def cells(self) -> list:
        return [(g, c, s) for g in self.settings for c in self.critics for s in self.seed_list]

    @property
    def key(self) -> str:
        """The sweep's key (its parent run's sweep_key tag); a grid from seed 0 keeps the key it had
        before first_seed existed, so earlier stores still name their sweeps."""
        spec = [list(self.settings), list(self.critics), self.seeds, self.steps, sorted(self.overrides)]
        return hashlib.sha1(json.dumps(spec + ([self.first_seed] if self.first_seed else [])).encode()).hexdigest()[:16]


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
    seeds = sorted(s for s in base if s in other and base[s] is not None and other[s] is not None)
    if not seeds:
        return {"pairs": 0}
    b, o = np.array([base[s] for s in seeds]), np.array([other[s] for s in seeds])
    d = o - b
    mean, lo, hi = stats.mean_ci(d, reps=reps)
    sd = float(d.std(ddof=1)) if len(d) > 1 else float("nan")
    return {"pairs": len(seeds), "diff": mean, "ci_low": lo, "ci_high": hi, "base_mean": float(b.mean()),
            "p_greater": stats.probability_of_improvement(o, b), "detectable": Z_POWER * sd / np.sqrt(len(d))}


def previous_runs(paths: list, grid: Grid) -> dict:
    """{cell: record} from earlier collects' regime_map.json files (another store, e.g. another
    machine's, or another sweep of this grid, such as one without the control critic): their finished
    runs fill the cells of this sweep with the same (setting, critic, seed), each with the parent run
    it was measured in; the first file that has a cell fills it. Each earlier sweep must be this one
    (same key) or have run with the same --steps and overrides; a setting must have had the
    overrides it has now."""
    out = {}
    for path in reversed(paths):
        out.update(_previous_file(path, grid))
    return out


def _previous_file(path: Path, grid: Grid) -> dict:
    try:
        data = json.loads(path.read_text())
        runs, their_parent = list(data["runs"]), data["parent_run_id"]
        their_settings = {r["setting"]: list(r["overrides"]) for r in data.get("settings", [])}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"--previous {path}: not a readable regime_map.json ({e})") from None
    same_runs = data.get("steps") == grid.steps and sorted(data.get("overrides", ())) == sorted(grid.overrides)
    if data.get("key") != grid.key and not ("overrides" in data and same_runs):
        raise ConfigError(f"--previous {path}: sweep key {data.get('key')}, this sweep's is {grid.key}, and its runs "
                          f"were not made with the same --steps ({grid.steps}) and overrides")
    index = {cell: i for i, cell in enumerate(grid.cells)}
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


def collect(grid: Grid, client, done: dict, parent: str, previous: list = ()) -> dict:
    """The sweep's record: per cell its run and MEASURES (finished children `done` = {cell: [run,
    ...]} of `parent` first, then the `previous` files), per setting each critic against the
    baseline (compare)."""
    earlier = previous_runs(list(previous), grid)
    runs = []
    for i, (g, critic, seed) in enumerate(grid.cells):
        run = done[i][0] if i in done else None
        if run is None and i in earlier:
            runs.append(earlier[i])
            continue
        runs.append({"cell": i, "setting": g, "critic": critic, "seed": seed, "run_id": run and run.info.run_id,
                     "parent_run_id": run and parent,
                     "wall_s": run and run.info.end_time and (run.info.end_time - run.info.start_time) / 1000,
                     **({k: None for k in MEASURES} if run is None else run_measures(client, run))})
    settings = []
    for g in grid.settings:
        by = {c: {r["seed"]: r for r in runs if r["setting"] == g and r["critic"] == c} for c in grid.critics}
        row = {"setting": g, "what": SETTINGS[g][1], "overrides": list(SETTINGS[g][0]), "vs_baseline": {}}
        for c in grid.critics[1:]:
            row["vs_baseline"][c] = {m: compare({s: r[m] for s, r in by["baseline"].items()},
                                                {s: r[m] for s, r in by[c].items()}) for m in MEASURES}
        settings.append(row)
    return {"parent_run_id": parent, "key": grid.key, "steps": grid.steps, "seeds": grid.seeds,
            "first_seed": grid.first_seed,
            "critics": list(grid.critics), "overrides": list(grid.overrides), "runs": runs, "settings": settings, "paper_return_effect": PAPER_RETURN_EFFECT}


def _fmt(c: dict) -> str:
    if not c.get("pairs"):
        return "n/a"
    return f"{c['diff']:+.3g} [{c['ci_low']:+.3g}, {c['ci_high']:+.3g}]"


def markdown(result: dict, failures: list) -> str:
    """The table: per setting and compared critic, each measure's paired difference, P(critic >
    baseline) and the detectable return difference; the settings; where the runs were measured."""
    critics = result["critics"][1:]
    head = ("| setting | critic | pairs | " + " | ".join(MEASURES)
            + " | P(critic > baseline), return AUC | detectable return AUC difference |")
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
    names = [r["setting"] for r in result["settings"]]
    fig, axes = subplots(1, len(MEASURES), figsize=(3 * len(MEASURES), 0.35 * len(names) + 1.6), sharey=True)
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
    fig.suptitle(f"critic - baseline, paired by seed ({result['seeds']} seeds, {result['steps']} env steps a run)",
                 fontsize=9)
    save_figure(fig, path)


