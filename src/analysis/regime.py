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
Per setting and measure: the paired difference (critic - baseline, paired by seed) with its 95%
t-interval, the paired t-test p and the exact sign-flip p (src/stats.py), the median difference,
P(critic > baseline) over (run, run) pairs, and the smallest paired difference the seeds could
detect (two-sided 5%, power 80%: 2.80 x sd / sqrt(n)), next to the paper's return effect (CoinRun
+18.2%, CaveFlyer +32.3%, in % of the baseline's mean). The family of one table is every test in it
(settings x compared critics x measures): each t-test p gets its Holm-adjusted p and its
Benjamini-Hochberg q over that family, and only a Holm p below 0.05 is a finding; a raw p below
0.05 that fails it is a lead. A pre-registered analysis may set, in its record's "analysis": one
family per measure instead of one per table (`families`), the p its correction takes (`p_key`:
the t-test's p_t or the exact sign-flip p_signflip) and the measures compared as log-ratios
(`log_ratio`: ln a - ln b, so that a difference of prediction errors is a ratio, exp of it).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from src import stats, sweep
from src.analysis.outputs import save_figure
from src.runtime.runs import curve
from src.config import load_config
from src.config.critics import CRITICS as CRITIC_TABLE
from src.errors import ConfigError
from src.runtime.figures import subplots
from src.runtime.tracking import experiment_name, tracking_uri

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
CRITICS = tuple(CRITIC_TABLE)  # configs/multiscene_<critic>.yaml for each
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


def grid_of(settings: str, critics: str, seeds: int, steps: int, overrides=(), first_seed: int = 0) -> Grid:
    """The grid of comma-separated --settings and --critics (distinct names; baseline first, then
    those compared with it), or a one-line ConfigError naming what is not allowed."""
    names = [s for s in settings.split(",") if s]
    unknown = [s for s in names if s not in SETTINGS]
    if unknown or not names or len(set(names)) != len(names):
        raise ConfigError(f"--settings {settings!r}: distinct names from {', '.join(SETTINGS)}")
    compared = [c for c in critics.split(",") if c]
    if (len(compared) < 2 or compared[0] != "baseline" or len(set(compared)) != len(compared)
            or not set(compared) <= set(CRITICS)):
        raise ConfigError(f"--critics {critics!r}: baseline first, then distinct ones of {', '.join(CRITICS[1:])}")
    if first_seed < 0:
        raise ConfigError(f"--first-seed must be >= 0, got {first_seed}")
    return Grid(tuple(names), tuple(compared), seeds, steps, tuple(overrides), first_seed)


SWEEP_KIND = "regime_map"


def sweep_definition(grid: Grid, name: str | None = None, uri: str | None = None, out: Path | None = None):
    """The regime map's sweep: one cell per (setting, critic, seed) of `grid`, in the multi-scene
    experiment (`uri`: its store, default the config's); nothing is created (the engine validates
    every cell's config before it starts any)."""
    cfg = load_config("multiscene_baseline.yaml", list(grid.overrides))
    cells = [sweep.Cell(f"multiscene_{critic}.yaml",
                        (*SETTINGS[g][0], f"seed={seed}", f"trainer.total_steps={grid.steps}", *grid.overrides),
                        (("setting", g), ("critic", critic), ("seed", seed)))
             for g, critic, seed in grid.cells]
    params = {"settings": ",".join(grid.settings), "critics": ",".join(grid.critics), "seeds": grid.seeds,
              "first_seed": grid.first_seed, "steps": grid.steps, "overrides": " ".join(grid.overrides)}
    return sweep.Sweep(SWEEP_KIND, name or "regime_map", experiment_name(cfg), uri or tracking_uri(cfg), cells,
                       out=out or Path("outputs/regime_map") / grid.key, params=params, key=grid.key)


def setting_of(cfg) -> str:
    """The SETTINGS name whose overrides give cfg's multi-scene env and model sections, else "other"."""
    want = (OmegaConf.to_container(cfg.env.multiscene), OmegaConf.to_container(cfg.model))
    for name, (overrides, _) in SETTINGS.items():
        ref = load_config(f"multiscene_{cfg.model.critic}.yaml", list(overrides))
        if (OmegaConf.to_container(ref.env.multiscene), OmegaConf.to_container(ref.model)) == want:
            return name
    return "other"


def run_measures(client, run) -> dict:
    """The MEASURES of one finished run (None where the run logged no such metric)."""
    out = {}
    for name, (metric, how, _) in MEASURES.items():
        values = curve(client, run.info.run_id, metric)[1]
        values = [v for v in values if np.isfinite(v)]
        out[name] = None if not values else float(np.mean(values) if how == "mean" else values[-1])
    return out


def compare(base: dict, other: dict, log: bool = False) -> dict:
    """`other` - `base` paired by seed ({seed: value}): the paired test (mean, 95% t-interval,
    median, t-test and sign-flip p), P(other > base) over all (run, run) pairs, and the smallest
    detectable paired difference. `log`: of ln other - ln base (positive values), a log-ratio."""
    seeds = sorted(s for s in base if s in other and base[s] is not None and other[s] is not None)
    if not seeds:
        return {"pairs": 0}
    b, o = np.array([base[s] for s in seeds]), np.array([other[s] for s in seeds])
    d = np.log(o) - np.log(b) if log else o - b
    t = stats.paired_test(d)
    sd = float(d.std(ddof=1)) if len(d) > 1 else float("nan")
    return {"pairs": len(seeds), "diff": t.mean, "ci_low": t.ci_low, "ci_high": t.ci_high, "median": t.median,
            "p_t": t.p_t, "p_signflip": t.p_perm, "base_mean": float(b.mean()),
            "p_greater": stats.probability_of_improvement(o, b), "detectable": Z_POWER * sd / np.sqrt(len(d)),
            "sd": sd, "coverage": stats.resampled_coverage(d), **({"log_ratio": True} if log else {})}


def comparisons(row: dict) -> list:
    """A setting's comparisons as (label, {measure: compare}): each critic - baseline, then
    dynamic - control and each oracle - dynamic where both ran."""
    return ([(f"{c} − baseline", per) for c, per in row["vs_baseline"].items()]
            + [(f"{c} − control", per) for c, per in row.get("vs_control", {}).items()]
            + [(f"{c} − dynamic", per) for c, per in row.get("vs_dynamic", {}).items()])


ANALYSIS = {"families": "table", "p_key": "p_t", "log_ratio": []}  # the map's; a plan may set its own


def tabulate(runs: list, settings, critics, analysis: dict | None = None) -> list:
    """Per setting, each critic after the first against the first, dynamic against control and
    each oracle against dynamic where both ran (compare); then Holm's p and Benjamini-Hochberg's q
    over each family (`analysis`, default ANALYSIS: one family, the table, on each test's p_t)."""
    a = {**ANALYSIS, **(analysis or {})}
    if a["families"] not in ("table", "measure") or a["p_key"] not in ("p_t", "p_signflip"):
        raise ConfigError(f"analysis {a}: families is table or measure, p_key p_t or p_signflip")
    pairs = [(c, critics[0], "vs_baseline") for c in critics[1:]]
    if {"dynamic", "control"} <= set(critics[1:]):
        pairs.append(("dynamic", "control", "vs_control"))
    if "dynamic" in critics[1:]:
        pairs += [(c, "dynamic", "vs_dynamic") for c in critics[1:] if CRITIC_TABLE[c].oracle]
    rows = []
    for g in settings:
        by = {c: {r["seed"]: r for r in runs if r["setting"] == g and r["critic"] == c} for c in critics}
        row = {"setting": g, "what": SETTINGS[g][1], "overrides": list(SETTINGS[g][0]), "vs_baseline": {}}
        for x, y, key in pairs:
            row.setdefault(key, {})[x] = {m: compare({s: r[m] for s, r in by[y].items()},
                                                     {s: r[m] for s, r in by[x].items()}, m in a["log_ratio"])
                                          for m in MEASURES}
        rows.append(row)
    tests = [(m, cmp) for row in rows for _, per in comparisons(row) for m, cmp in per.items() if cmp.get("pairs")]
    for family in ([None] if a["families"] == "table" else MEASURES):
        members = [cmp for m, cmp in tests if family in (None, m)]
        stats.adjust_family(members, key=a["p_key"])
        for cmp in members:  # what Holm's first threshold (0.05 / the family's size) can detect
            cmp["detectable_corrected"] = stats.detectable_difference(cmp.get("sd", float("nan")), cmp["pairs"],
                                                                      0.05 / len(members))
    return rows


def rerender(record: dict) -> dict:
    """A recorded regime_map.json with its comparisons computed anew from its runs' measures (with
    its own `analysis`, else the map's)."""
    return {**record, "settings": tabulate(record["runs"], [r["setting"] for r in record["settings"]],
                                           record["critics"], record.get("analysis"))}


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


def collect(grid: Grid, client, done: dict, parent: str, previous: list = (), analysis: dict | None = None) -> dict:
    """The sweep's record: per cell its run and MEASURES (finished children `done` = {cell: [run,
    ...]} of `parent` first, then the `previous` files), per setting each critic against the
    baseline, adjusted per `analysis` (tabulate; default: over the table)."""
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
    settings = tabulate(runs, grid.settings, grid.critics, analysis)
    return {"parent_run_id": parent, "key": grid.key, "steps": grid.steps, "seeds": grid.seeds,
            **({"analysis": {**ANALYSIS, **analysis}} if analysis else {}),
            "first_seed": grid.first_seed,
            "critics": list(grid.critics), "overrides": list(grid.overrides), "runs": runs, "settings": settings, "paper_return_effect": PAPER_RETURN_EFFECT}


COVERAGE_FLAG = 0.90  # a cell whose t-interval covers less than this for its own data's shape is flagged


def _fmt(c: dict) -> str:
    if not c.get("pairs"):
        return "n/a"
    cell = f"{c['diff']:+.3g} [{c['ci_low']:+.3g}, {c['ci_high']:+.3g}]"
    cell = f"**{cell}**" if c.get("p_holm", 1.0) < 0.05 else cell
    if c.get("coverage", 1.0) < COVERAGE_FLAG:  # NaN compares False: no flag
        cell += f" † (covers {c['coverage']:.2f}; sign-flip p {_p(c['p_signflip'])})"
    return cell


def _p(x) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.2g}" if x < 0.01 else f"{x:.3f}".rstrip("0").rstrip(".")


def family_summary(result: dict) -> tuple[list, str]:
    """The table's tests as (setting, critic, measure, comparison), and one line per family (the
    table, or each measure: the record's analysis): its size, the raw p below 0.05 (t-test and sign
    flip), how many chance alone gives, the smallest q, and what survives Holm."""
    tests = [(row["setting"], label, m, cmp) for row in result["settings"] for label, per in comparisons(row)
             for m, cmp in per.items() if cmp.get("pairs")]
    if not tests:
        return tests, "No tests."
    a = {**ANALYSIS, **result.get("analysis", {})}
    families = [("Family", tests)] if a["families"] == "table" else \
        [(f"Family {m}", [t for t in tests if t[2] == m]) for m in MEASURES if any(t[2] == m for t in tests)]
    lines = []
    for name, family in families:
        finite = [t[3]["p_t"] for t in family if np.isfinite(t[3]["p_t"])]
        found = [t for t in family if t[3].get("p_holm", 1.0) < 0.05]
        lines.append(f"{name}: {len(family)} tests. Raw p < 0.05: {sum(p < 0.05 for p in finite)} by the t-test, "
                     f"{sum(t[3]['p_signflip'] < 0.05 for t in family)} by the sign flip; chance alone gives about "
                     f"{0.05 * len(family):.1f}. Smallest Benjamini-Hochberg q: {_p(min(t[3]['q_bh'] for t in family))}. "
                     f"Surviving Holm (family-wise 5%, on {a['p_key']}): {len(found)}"
                     + (" (" + "; ".join(f"{g} {c} {m}" for g, c, m, _ in found) + ")." if found else "."))
    return tests, "\n\n".join(lines)


def markdown(result: dict, failures: list) -> str:
    """The table: per setting and comparison, each measure's paired difference (bold: it survives
    Holm over the table), P(a > b) and the detectable return difference; the family's summary and
    its leads; the settings; where the runs were measured."""
    head = ("| setting | comparison | pairs | " + " | ".join(MEASURES)
            + " | P(a > b), return AUC | detectable return AUC difference |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for row in result["settings"]:
        for c, cmp in comparisons(row):
            auc = cmp["return_auc"]
            p = f"{auc['p_greater']:.2f}" if auc.get("pairs") else "n/a"
            det = (f"{auc['detectable']:.3g} ({100 * auc['detectable'] / abs(auc['base_mean']):.0f}% of b)"
                   if auc.get("pairs", 0) > 1 and auc["base_mean"] else "n/a")
            cols = [row["setting"], c, str(auc.get("pairs", 0)), *(_fmt(cmp[m]) for m in MEASURES), p, det]
            lines.append("| " + " | ".join(cols) + " |")
    tests, summary = family_summary(result)
    a = {**ANALYSIS, **result.get("analysis", {})}
    over = "the whole table" if a["families"] == "table" else "its measure's family"
    test = "paired t-test" if a["p_key"] == "p_t" else "exact sign-flip test"
    logs = (f" {', '.join(a['log_ratio'])}: ln a − ln b (exp of it is the ratio a / b)." if a["log_ratio"] else "")
    lines += ["", f"Differences a − b are paired by seed: mean and 95% t-interval; bold: its {test} "
              f"survives Holm's correction over {over}.{logs} †: the t-interval covers less than "
              f"{COVERAGE_FLAG:.2f} for data of that cell's own shape (its centred differences resampled), so its "
              "exact sign-flip p is given beside it. The paper's return effects: "
              + ", ".join(f"{k} {100 * v:+.1f}%" for k, v in PAPER_RETURN_EFFECT.items()) + ".", "", summary]
    leads = sorted((t for t in tests if min(t[3]["p_t"], t[3]["p_signflip"]) < 0.05), key=lambda t: t[3]["p_t"])
    if leads:
        lines += ["", "Raw p below 0.05 (leads, unless Holm's p is below 0.05 too):", "",
                  "| setting | comparison | measure | mean [95% t-interval] | median | t-test p | sign-flip p | Holm p | BH q |",
                  "|---|---|---|---|---|---|---|---|---|"]
        lines += [f"| {g} | {c} | {m} | {_fmt(t)} | {t['median']:+.3g} | {_p(t['p_t'])} | {_p(t['p_signflip'])} | "
                  f"{_p(t['p_holm'])} | {_p(t['q_bh'])} |" for g, c, m, t in leads]
    lines += ["", "| setting | what it varies | overrides |", "|---|---|---|"]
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
    per setting (95% t-interval; a filled marker: it survives Holm over the table), one colour per
    compared critic."""
    names = [r["setting"] for r in result["settings"]]
    fig, axes = subplots(1, len(MEASURES), figsize=(3 * len(MEASURES), 0.35 * len(names) + 1.6), sharey=True)
    for ax, m in zip(axes, MEASURES):
        for k, c in enumerate(result["critics"][1:]):
            for i, row in enumerate(result["settings"]):
                cmp = row["vs_baseline"][c][m]
                if not cmp.get("pairs") or not cmp["base_mean"]:
                    continue
                y = i + 0.2 * k
                if cmp.get("log_ratio"):  # ln a - ln b: 100 (a / b - 1) %
                    x, lo, hi = (100 * np.expm1(cmp[v]) for v in ("diff", "ci_low", "ci_high"))
                else:
                    scale = 100 / abs(cmp["base_mean"])
                    x, lo, hi = (cmp[v] * scale for v in ("diff", "ci_low", "ci_high"))
                ax.errorbar(x, y, xerr=[[x - lo], [hi - x]],
                            fmt="o", ms=4, capsize=2, color=f"C{k}", label=c if i == 0 else None,
                            mfc=f"C{k}" if cmp.get("p_holm", 1.0) < 0.05 else "white")
        ax.axvline(0, color="gray", lw=0.8)
        ax.set_title(m + (" (higher: better)" if MEASURES[m][2] else " (lower: better)"), fontsize=8)
        ax.set_xlabel("% of baseline", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_yticks(range(len(names)), names, fontsize=8)
    axes[0].set_ylim(len(names) - 0.5, -0.5)  # the first setting on top, none on the frame
    axes[0].legend(fontsize=7)
    fig.suptitle(f"critic - baseline, paired by seed ({result['seeds']} seeds, {result['steps']} env steps a run; "
                 "95% t-intervals, filled: survives Holm over the table)",
                 fontsize=9)
    save_figure(fig, path)


