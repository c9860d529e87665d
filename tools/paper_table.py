"""The paper's tables from a sweep's runs in MLflow, next to the paper's own numbers.

    python -m tools.paper_table --sweep PARENT_RUN_ID [--select-best] [--tracking-uri URI] [--out DIR] [--reps 2000] [--no-log]

Reads the FINISHED children of a sweep (tools/sweep.py; the newest run of each cell) and writes,
for the Procgen runs, **Table 1**: per game and variant the final train-level return (the last
eval/train_levels/episode_return, else the last training charts/episode_return, marked †): seeds,
mean with its 95% bootstrap CI over seeds, IQM, next to the paper's PPO and Dynamic PPO scores;
P(dynamic > baseline) and P(dynamic > control) per game and aggregated over games (stratified
bootstrap, Agarwal et al. 2021; src/stats.py). For the navigation runs, **Table 2**: per system
(A3C, Dynamic A3C, ...) val and test SPL, success (both in %, as the paper) and total reward of
each run's best-val checkpoint (best/*, `python -m src.evaluate --best-of`, which --select-best
runs first on every navigation run that lacks it; else its final evaluation, marked), mean and 95% CI over seeds (one seed: its interval over episodes), next to
the paper's. Each table says its budget and how it differs
from the paper's setup (tools/paper_values.yaml holds the paper's numbers, cited to its tables).
Outputs: <out>/table{1,2}.{md,csv,png} (default outputs/paper_table/<parent>), logged as artifacts
of the sweep's parent run unless --no-log; the Markdown is printed. Refusals: one `error:` line, exit 2.
"""
from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from src.analysis.outputs import publish, save_figure
from src import stats
from src.analysis.runs import children_by_cell
from src.errors import ConfigError
from tools.cli import ArgumentParser, one_line_errors

PAPER = Path(__file__).resolve().parent / "paper_values.yaml"
TRAIN, CURVE = "eval/train_levels/episode_return", "charts/episode_return"
ORDER = ("baseline", "dynamic", "control")
PREFIX = {"baseline": "", "dynamic": "Dynamic ", "control": "Control "}
ALGOS = {"a3c": "A3C", "a2c": "A2C", "ppo": "PPO", "savn": "SAVN"}
NAV = (("spl", 100.0), ("success", 100.0), ("total_reward", 1.0))  # metric, scale to the paper's units
SPLITS = ("val", "test")


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.paper_table", description=__doc__.split("\n")[0])
    p.add_argument("--sweep", required=True, help="the sweep's parent run id (tools/sweep.py prints it)")
    p.add_argument("--tracking-uri", default=None, help="default: $MLFLOW_TRACKING_URI or sqlite:///mlruns/mlflow.db")
    p.add_argument("--out", type=Path, default=None, help="output folder (default outputs/paper_table/<sweep>)")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--no-log", action="store_true", help="do not log the tables to the parent run")
    p.add_argument("--select-best", action="store_true",
                   help="first run `python -m src.evaluate --best-of` on each navigation run that has no best/* yet")
    p.add_argument("--num-envs", type=int, default=20, help="eval envs of --select-best")
    return p.parse_args(argv)


def select_missing(client, runs: list, num_envs: int) -> list:
    """SAVN's model selection (src.evaluate.select_best) on every navigation run without best/*
    metrics, logged to the run; the runs with their metrics read again."""
    from src.evaluate import select_best

    out = []
    for r in runs:
        if r["tags"].get("env_family") == "navigation" and not any(k.startswith("best/") for k in r["metrics"]):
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
    mean, lo, hi = stats.mean_ci(x, reps=reps)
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
    return {"rows": rows, "variants": variants, "poi": poi, "fallback": fallback}


def table1_markdown(t: dict, runs: list, paper: dict) -> str:
    v = t["variants"]
    lines = ["# Table 1: final train-level return (Procgen)", "",
             f"**Ours:** {budget(runs)}, {len(runs)} runs; mean [95% bootstrap CI over seeds] (n seeds). "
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
    if t["fallback"]:
        lines.append(f"\n† {t['fallback']} run(s) had no {TRAIN}: the last {CURVE} (training episodes) is used.")
    return "\n".join(lines) + "\n"


def system(tags: dict) -> str:
    return PREFIX.get(tags.get("variant", ""), tags.get("variant", "") + " ") + ALGOS.get(tags.get("algo", ""), tags.get("algo", "?"))


def table2(runs: list, paper: dict, reps: int) -> dict:
    """Per system and split: SPL, success and reward of each run's model-selected checkpoint
    (best/<split>/*, from `python -m src.evaluate --best-of`), else of its final evaluation
    (eval/<split>/*, counted in `fallback`). Over seeds: mean and bootstrap CI; one seed: its own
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
             f"val success (src.evaluate --best-of), mean [95% bootstrap CI over seeds] (n seeds; with one seed, ‡: "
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
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(rows) * max(1, len(columns)) * 0.5 + 2), 3.8))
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


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    from tools.compare_runs import open_client

    client = open_client(args.tracking_uri)
    runs = load_runs(client, args.sweep)
    if args.select_best:
        runs = select_missing(client, runs, args.num_envs)
    paper = OmegaConf.to_container(OmegaConf.load(PAPER))
    out = args.out or Path("outputs/paper_table") / args.sweep
    files = []
    procgen = [r for r in runs if r["tags"].get("env_family") == "procgen" and "variant" in r["tags"]]
    nav = [r for r in runs if r["tags"].get("env_family") == "navigation"]
    if not procgen and not nav:
        raise ConfigError(f"--sweep {args.sweep}: none of its {len(runs)} finished runs is a Procgen or navigation run")
    out.mkdir(parents=True, exist_ok=True)
    if procgen:
        t = table1(procgen, paper["table1"], args.reps)
        md = table1_markdown(t, procgen, paper["table1"])
        (out / "table1.md").write_text(md)
        write_csv(out / "table1.csv", t["rows"], "game")
        plot(out / "table1.png", t["rows"], "game", t["variants"], {"baseline": "baseline", "dynamic": "dynamic"},
             f"Final train-level return: {budget(procgen)} (paper: 200M steps)")
        files += [out / "table1.md", out / "table1.csv", out / "table1.png"]
        print(md)
    if nav:
        t = table2(nav, paper["table2"], args.reps)
        md = table2_markdown(t, nav, paper["table2"])
        (out / "table2.md").write_text(md)
        write_csv(out / "table2.csv", t["rows"], "system")
        plot(out / "table2.png", t["rows"], "system", ["test/success", "test/spl"],
             {"test/success": "success", "test/spl": "spl"}, f"Navigation, test scenes (%): {budget(nav)}")
        files += [out / "table2.md", out / "table2.csv", out / "table2.png"]
        print(md)
    if not args.no_log:
        publish(files, client, args.sweep, "paper_table")
    print(f"wrote {', '.join(map(str, files))}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
