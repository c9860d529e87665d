"""The paper's Table 1 (Procgen) and Table 2 (navigation) from a sweep's runs, next to the paper's own
numbers (paper_values.yaml, cited to its tables): the runs loaded from the sweep's parent, SAVN's
model selection where it is missing, the cells with their bootstrap intervals, and the Markdown,
CSV and figure of each table. The command line is tools/paper_table.py."""
from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

from src import stats
from src.analysis.comparison import tests_markdown
from src.analysis.outputs import save_figure
from src.runtime.runs import children_by_cell
from src.config.families import FAMILIES
from src.errors import ConfigError
from src.evaluate import select_best
from src.runtime.figures import subplots

PAPER = Path(__file__).resolve().parent / "paper_values.yaml"  # the paper's numbers
TRAIN, CURVE = "eval/train_levels/episode_return", "charts/episode_return"
ORDER = ("baseline", "dynamic", "control")
PREFIX = {"baseline": "", "dynamic": "Dynamic ", "control": "Control "}
ALGOS = {"a3c": "A3C", "a2c": "A2C", "ppo": "PPO", "savn": "SAVN"}
NAV = (("spl", 100.0), ("success", 100.0), ("total_reward", 1.0))  # metric, scale to the paper's units
SPLITS = ("val", "test")


def select_missing(client, runs: list, num_envs: int) -> list:
    """SAVN's model selection (src.evaluate.select_best) on every navigation run without best/*
    metrics, logged to the run; the runs with their metrics read again."""
    out = []
    for r in runs:
        family = FAMILIES.get(r["tags"].get("env_family"))  # None: a tag of no known family
        if family and "val" in family.splits and not any(k.startswith("best/") for k in r["metrics"]):
            folder = r["tags"].get("checkpoint_dir")
            if not folder:
                raise ConfigError(f"run {r['run_id']} has no checkpoint_dir tag to select a checkpoint from")
            print(f"selecting the best val checkpoint of run {r['run_id']} ({system(r['tags'])})", file=sys.stderr)
            select_best(Path(folder), None, num_envs, 50_000, uri=client.tracking_uri)
            r = {**r, "metrics": client.get_run(r["run_id"]).data.metrics}
        out.append(r)
    return out


def load_runs(client, parent: str) -> list:
    """The newest FINISHED child of each cell: {run_id, tags, params, metrics}."""
    try:
        run = client.get_run(parent)
    except Exception:
        raise ConfigError(f"--sweep {parent}: no such run in {client.tracking_uri}") from None
    if "sweep_key" not in run.data.tags:
        raise ConfigError(f"--sweep {parent}: run '{run.info.run_name}' is not a sweep's parent (no sweep_key tag)")
    newest = {cell: runs[0] for cell, runs in children_by_cell(client, run.info.experiment_id, parent, "FINISHED").items()}
    if not newest:
        raise ConfigError(f"--sweep {parent}: the sweep has no FINISHED runs yet")
    return [{"run_id": r.info.run_id, "tags": r.data.tags, "params": r.data.params, "metrics": r.data.metrics}
            for r in newest.values()]


def ci_cell(x: np.ndarray, reps: int, scale: float = 1.0) -> dict:
    x = np.asarray(x, dtype=float) * scale
    if x.size == 0:
        return {"n": 0}
    mean, lo, hi = stats.mean_ci(x)
    return {"n": int(x.size), "mean": mean, "ci_low": lo, "ci_high": hi, "iqm": stats.iqm(x)}


def fmt(c: dict) -> str:
    return "n/a" if not c.get("n") else f"{c['mean']:.2f} [{c['ci_low']:.2f}, {c['ci_high']:.2f}]"


def budget(runs: list) -> str:
    def values(key):
        return sorted({r["params"].get(key, "?") for r in runs}, key=str)
    return (f"{'/'.join(values('trainer.total_steps'))} env steps per run, {'/'.join(values('env.num_envs'))} envs, "
            f"{'/'.join(values('trainer.devices'))} device(s)")


def table1(runs: list, paper: dict, reps: int) -> dict:
    """Per game and variant: the final train-level returns and their statistics; P(dynamic > x)."""
    scores, fallback = {}, 0
    for r in runs:
        value = r["metrics"].get(TRAIN)
        if value is None and CURVE in r["metrics"]:
            value, fallback = r["metrics"][CURVE], fallback + 1
        if value is not None and np.isfinite(value):
            scores.setdefault(r["tags"]["env"], {}).setdefault(r["tags"]["variant"], []).append(value)
    games = sorted(scores, key=lambda g: (list(paper["scores"]).index(g) if g in paper["scores"] else 99, g))
    variants = [v for v in ORDER if any(v in scores[g] for g in games)]
    rows = [{"game": g, **{v: ci_cell(np.array(scores[g].get(v, [])), reps) for v in variants},
             "paper": paper["scores"].get(g, {})} for g in games]
    poi = []
    for other in ("baseline", "control"):
        both = [g for g in games if scores[g].get("dynamic") and scores[g].get(other)]
        if not both:
            continue
        for task in both + ["all games"]:
            use = both if task == "all games" else [task]
            p, lo, hi = stats.probability_of_improvement_ci({g: np.array(scores[g]["dynamic"]) for g in use},
                                                             {g: np.array(scores[g][other]) for g in use}, reps=reps)
            poi.append({"comparison": f"P(dynamic > {other})", "game": task, "p": p, "ci_low": lo, "ci_high": hi})
    tests = [{"comparison": f"dynamic − {other}", "game": g,
              **stats.unpaired_test(scores[g]["dynamic"], scores[g][other]).as_dict()}
             for other in ("baseline", "control") for g in games if scores[g].get("dynamic") and scores[g].get(other)]
    return {"rows": rows, "variants": variants, "poi": poi, "tests": stats.adjust_family(tests), "fallback": fallback}


def table1_markdown(t: dict, runs: list, paper: dict) -> str:
    v = t["variants"]
    lines = ["# Table 1: final train-level return (Procgen)", "",
             f"**Ours:** {budget(runs)}, {len(runs)} runs; mean [95% t-interval over seeds] (n seeds). "
             f"**Paper:** {paper['setup']}. {paper['source']}. Budgets this far apart are not comparable.", "",
             "| game | " + " | ".join(f"{x} (ours)" for x in v) + " | PPO (paper) | Dynamic PPO (paper) |",
             "|---|" + "---|" * (len(v) + 2)]
    for row in t["rows"]:
        ours = [f"{fmt(row[x])} (n={row[x]['n']})" for x in v]
        lines.append(f"| {row['game']} | " + " | ".join(ours) + " | "
                     + " | ".join(str(row["paper"].get(k, "–")) for k in ("baseline", "dynamic")) + " |")
    if t["poi"]:
        lines += ["", "| comparison | game | P | 95% CI |", "|---|---|---|---|"]
        lines += [f"| {p['comparison']} | {p['game']} | {p['p']:.2f} | [{p['ci_low']:.2f}, {p['ci_high']:.2f}] |"
                  for p in t["poi"]]
    lines += tests_markdown(t.get("tests", []))
    if t["fallback"]:
        lines.append(f"\n† {t['fallback']} run(s) had no {TRAIN}: the last {CURVE} (training episodes) is used.")
    return "\n".join(lines) + "\n"


def system(tags: dict) -> str:
    return PREFIX.get(tags.get("variant", ""), tags.get("variant", "") + " ") + ALGOS.get(tags.get("algo", ""), tags.get("algo", "?"))


def table2(runs: list, paper: dict, reps: int) -> dict:
    """Per system and split: SPL, success and reward of each run's model-selected checkpoint
    (best/<split>/*, from `python -m src.evaluate --best-of`), else of its final evaluation
    (eval/<split>/*, counted in `fallback`). Over seeds: mean and t-interval; one seed: its own
    95% interval over the episodes (the logged <key>_ci_low/high), marked `episodes`."""
    by, fallback = {}, set()
    for r in runs:
        by.setdefault(system(r["tags"]), []).append(r)
    order = sorted(by, key=lambda s: (list(paper["scores"]).index(s) if s in paper["scores"] else 99, s))
    rows = []
    for s in order:
        row = {"system": s, "paper": paper["scores"].get(s, {})}
        for split in SPLITS:
            for metric, scale in NAV:
                values, lows, highs = [], [], []
                for r in by[s]:
                    m = r["metrics"]
                    key = f"best/{split}/{metric}" if f"best/{split}/{metric}" in m else f"eval/{split}/{metric}"
                    if key not in m:
                        continue
                    if key.startswith("eval/"):
                        fallback.add(r["run_id"])
                    values.append(m[key])
                    lows.append(m.get(f"{key}_ci_low"))
                    highs.append(m.get(f"{key}_ci_high"))
                cell = ci_cell(np.array(values), reps, scale)
                if len(values) == 1 and lows[0] is not None and highs[0] is not None:
                    cell.update(ci_low=lows[0] * scale, ci_high=highs[0] * scale, over="episodes")
                row[f"{split}/{metric}"] = cell
        rows.append(row)
    return {"rows": rows, "fallback": len(fallback)}


def table2_markdown(t: dict, runs: list, paper: dict) -> str:
    head = [f"{split} {m}" for split in SPLITS for m, _ in NAV]
    lines = ["# Table 2: visual navigation", "",
             f"**Ours:** {budget(runs)}, {len(runs)} runs; SPL and success in %, each run's checkpoint with the best "
             f"val success (src.evaluate --best-of), mean [95% t-interval over seeds] (n seeds; with one seed, ‡: "
             f"the run's 95% interval over its episodes). **Paper:** {paper['setup']}. {paper['source']}.", "",
             "| system | " + " | ".join(head) + " | paper SPL | paper success | paper reward |",
             "|---|" + "---|" * (len(head) + 3)]
    for row in t["rows"]:
        cells = [row[h.replace(" ", "/")] for h in head]
        ours = [f"{fmt(c)} (n={c['n']}{'‡' if c.get('over') == 'episodes' else ''})" for c in cells]
        lines.append(f"| {row['system']} | " + " | ".join(ours) + " | "
                     + " | ".join(str(row["paper"].get(m, "–")) for m, _ in NAV) + " |")
    if t["fallback"]:
        lines.append(f"\n† {t['fallback']} run(s) had no best/* metrics (no `src.evaluate --best-of`): their final "
                     "evaluation (eval/<split>/*) is used.")
    return "\n".join(lines) + "\n"


def write_csv(path: Path, rows: list, key: str) -> None:
    flat = []
    for row in rows:
        for name, cell in row.items():
            if isinstance(cell, dict) and "n" in cell:
                flat.append({key: row[key], "column": name, **cell})
        for name, value in row["paper"].items():
            flat.append({key: row[key], "column": f"paper/{name}", "n": "", "mean": value})
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, [key, "column", "n", "mean", "ci_low", "ci_high", "iqm", "over"], restval="")
        w.writeheader()
        w.writerows(flat)


def plot(path: Path, rows: list, key: str, columns: list, paper_cols: dict, title: str) -> None:
    """Grouped bars of our means with CI whiskers; the paper's values as black ticks."""
    fig, ax = subplots(figsize=(max(5.0, 1.3 * len(rows) * max(1, len(columns)) * 0.5 + 2), 3.8))
    width = 0.8 / max(1, len(columns))
    for j, col in enumerate(columns):
        xs = [i + (j - (len(columns) - 1) / 2) * width for i in range(len(rows))]
        cells = [row[col] for row in rows]
        m = np.array([c.get("mean", np.nan) for c in cells])
        err = np.array([[c["mean"] - c["ci_low"], c["ci_high"] - c["mean"]] if c.get("n") else [0, 0] for c in cells]).T
        ax.bar(xs, m, width, yerr=err, capsize=2, color=f"C{j}", label=f"{col} (ours)")
        if col in paper_cols:
            ys = [row["paper"].get(paper_cols[col], np.nan) for row in rows]
            ax.scatter(xs, ys, marker="_", s=300, color="black", zorder=3,
                       label="paper" if j == min(i for i, c in enumerate(columns) if c in paper_cols) else None)
    ax.set_xticks(range(len(rows)), [row[key] for row in rows], rotation=30 if len(rows) > 4 else 0)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    save_figure(fig, path)
