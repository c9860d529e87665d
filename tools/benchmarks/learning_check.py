"""The Procgen learning check (docs/procgen.md): cleanrl's ppo_procgen as the reference, beside this project's runs.

    python -m tools.benchmarks.learning_check setup [--venv DIR]
    python -m tools.benchmarks.learning_check cleanrl --seed S [--steps N] [--threads T] [--venv DIR] [--out DIR]
    python -m tools.benchmarks.learning_check figure [--tracking-uri URI] [--untrained FILE] [--out DIR]
    python -m tools.benchmarks.learning_check figure --record docs/procgen/learning_check.json [--out DIR]
    python -m tools.benchmarks.learning_check figure --merge docs/procgen/learning_check.json [--untrained FILE] [--out DIR]

`setup` makes the reference's own virtual environment (default outputs/learning_check/venv):
cleanrl 1.2.0 from PyPI (installed with --no-deps --ignore-requires-python: it declares Python
< 3.11 but ships cleanrl/ppo_procgen.py, which runs on 3.11), gym 0.23.1, tensorboard and the same
torch and Procgen builds as the project. cleanrl is a reference to compare with: nothing of it is
imported by the project.

`cleanrl` runs `python -m cleanrl.ppo_procgen` with its defaults (StarPilot, easy, unlimited
levels, 64 envs x 256 steps, fp32 on the CPU) for one seed in <out>/cleanrl/seed<S>/ and writes
its TensorBoard `charts/episodic_return` to returns.csv there, with the wall time in meta.json.
cleanrl cannot resume: an interrupted reference run starts again from scratch.

`figure` reads both sides: the reference's returns.csv files, and the project's runs of
configs/starpilot_cleanrl.yaml in MLflow (experiment `starpilot`, env.num_levels=0, easy mode,
64 envs x 256 steps; `charts/episode_return` and `charts/episodes` per update), and draws return against env steps, one
line per run, with the untrained level (`--untrained`: the JSON that `src.evaluate --untrained`
prints). Both sides are put on one footing: the training episodes that end within each update
(16,384 env steps) are averaged, as the project logs them. cleanrl logs at most one episode per env
step (the first to end, for its `break`), so its per-update means sample its episodes. The table
gives, per run, the mean of the update means over the last 10% of its env steps with a 95%
t-interval over those updates, the finished project runs' final evaluation on train and test
levels, and each run's wall time (a project run's: its updates' logging times, interruptions left
out, `active_seconds`). Outputs: <out>/learning_check.{png,md,json}; the JSON holds each run's
per-update curve, so `figure --record` redraws the same figure and table from it where the stores
are not (a fresh clone: the MLflow store is not in git). `figure --merge` draws a record's runs
together with the stores' (a missing store holds none): a stored run replaces the record's line of
the same label, a stored run the record lacks is added, and the untrained level is `--untrained`'s,
else the record's. Exit 0; 2 on bad arguments or nothing to plot.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from src.cli import ArgumentParser
from src.errors import ConfigError
from src.stats import mean_ci
from tools.cli import one_line_errors

ROOT = Path(__file__).resolve().parents[2]  # tools/<package>/this file
OUT = ROOT / "outputs" / "learning_check"
STEPS_PER_UPDATE = 64 * 256
REFERENCE = ["cleanrl==1.2.0"]
REFERENCE_DEPS = ["torch==2.13.0", "numpy<2", "gym==0.23.1", "tensorboard", "procgen-mirror"]
EXPORT = """import csv, glob, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
acc = EventAccumulator(glob.glob(sys.argv[1] + "/runs/*")[0], size_guidance={"scalars": 0}); acc.Reload()
with open(sys.argv[1] + "/returns.csv", "w", newline="") as f:
    w = csv.writer(f); w.writerow(["env_step", "episodic_return"])
    for e in acc.Scalars("charts/episodic_return"): w.writerow([e.step, e.value])
"""


def setup(venv: Path) -> int:
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q"]
    subprocess.run([*pip, *REFERENCE_DEPS], check=True)
    subprocess.run([*pip, "--no-deps", "--ignore-requires-python", *REFERENCE], check=True)
    subprocess.run([str(venv / "bin" / "python"), "-c", "import cleanrl.ppo_procgen, procgen, gym, tensorboard"], check=True)
    print(f"reference venv ready: {venv}")
    return 0


def run_cleanrl(venv: Path, seed: int, steps: int, out: Path, threads: int = 0) -> int:
    python = venv / "bin" / "python"
    if not python.exists():
        raise ConfigError(f"no reference venv at {venv}: run `python -m tools.benchmarks.learning_check setup` first")
    folder = out / "cleanrl" / f"seed{seed}"
    if folder.exists():
        subprocess.run(["rm", "-rf", str(folder)], check=True)  # cleanrl cannot resume: a run starts afresh
    folder.mkdir(parents=True)
    start = time.time()
    with open(folder / "run.log", "w") as log:
        env = {**os.environ, **({"OMP_NUM_THREADS": str(threads)} if threads else {})}  # torch's threads, as trainer.torch_threads
        rc = subprocess.run([str(python), "-m", "cleanrl.ppo_procgen", "--seed", str(seed), "--total-timesteps",
                             str(steps), "--cuda", "False", "--env-id", "starpilot"], cwd=folder, stdout=log,
                            stderr=subprocess.STDOUT, env=env).returncode
    wall = time.time() - start
    if rc != 0:
        print(f"cleanrl seed {seed}: exit {rc}, log {folder / 'run.log'}", file=sys.stderr)
        return 1
    subprocess.run([str(python), "-c", EXPORT, str(folder)], check=True)
    (folder / "meta.json").write_text(json.dumps({"seed": seed, "steps": steps, "wall_seconds": wall, "threads": threads}))
    print(f"cleanrl seed {seed}: {steps} env steps in {wall / 60:.1f} min; {folder / 'returns.csv'}")
    return 0


def per_update(steps: np.ndarray, returns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mean return of the episodes that end within each update of 16,384 env steps, at the update's end."""
    update = np.ceil(steps / STEPS_PER_UPDATE).astype(int)
    keys = np.unique(update)
    return keys * STEPS_PER_UPDATE, np.array([returns[update == k].mean() for k in keys])


def last_tenth(x: np.ndarray, y: np.ndarray) -> tuple:
    """mean_ci over the update means in the last 10% of the run's env steps."""
    return mean_ci(y[x > 0.9 * x.max()]) if len(y) else (float("nan"),) * 3


def reference_lines(out: Path) -> list:
    lines = []
    for folder in sorted((out / "cleanrl").glob("seed*")):
        if not (folder / "returns.csv").exists():
            continue
        data = np.loadtxt(folder / "returns.csv", delimiter=",", skiprows=1, ndmin=2)
        meta = json.loads((folder / "meta.json").read_text())
        x, y = per_update(data[:, 0], data[:, 1])
        lines.append({"label": f"cleanrl ppo_procgen, seed {meta['seed']}", "x": x, "y": y, "reference": True,
                      "wall_seconds": meta["wall_seconds"],
                      "steps": int(x.max())})  # trained: its --total-timesteps // 16,384 updates, not the asked-for count
    return lines


def active_seconds(timestamps_ms) -> float:
    """A run's training time from the times its updates were logged: the sum of the intervals
    between consecutive updates, an interval over 3x the median (an interruption: the run stopped
    and resumed, or was paused) counted as the median. 0 for fewer than two updates."""
    t = np.sort(np.asarray(timestamps_ms, dtype=float)) / 1000
    if len(t) < 2:
        return 0.0
    gaps = np.diff(t)
    median = float(np.median(gaps))
    return float(np.where(gaps > 3 * median, median, gaps).sum())


def project_lines(uri: str) -> list:
    # lazy: mlflow loads in seconds; setup and cleanrl need none
    from src.runtime.runs import curve, metric_history, open_store, search_all

    client = open_store(uri)
    exp = client.get_experiment_by_name("starpilot")
    if exp is None:
        return []
    runs = search_all(client, [exp.experiment_id], "params.`env.num_levels` = '0' and params.`env.distribution_mode` = "
                      "'easy' and params.`env.num_envs` = '64' and params.`algo.num_steps` = '256'",  # not a tiny check's run
                      order_by=["attributes.start_time ASC"])
    lines = []
    for run in runs:
        p = run.data.params
        x, y = curve(client, run.info.run_id, "charts/episode_return")
        agent = "LSTM (RL²) " + p["model.critic"] if p["model.recurrent"] == "True" else "feed-forward"
        m, done = run.data.metrics, run.info.status == "FINISHED"  # a run in progress has no final evaluation yet
        updates = metric_history(client, run.info.run_id, "charts/env_steps")
        lines.append({"label": f"project {agent}, seed {p['seed']}", "x": np.array(x), "y": np.array(y),
                      "reference": False, "run_id": run.info.run_id, "status": run.info.status,
                      "wall_seconds": active_seconds([u.timestamp for u in updates]),
                      "steps": int(m.get("charts/env_steps", 0)),
                      "eval_train": m.get("eval/train_levels/episode_return") if done else None,
                      "eval_test": m.get("eval/test_levels/episode_return") if done else None})
    return lines


def stored_lines(uri: str, untrained: Path | None, out: Path) -> tuple[list, float | None]:
    """Both sides' lines from their stores (the reference's returns.csv, the project's MLflow runs) and the untrained level."""
    lines = reference_lines(out) + project_lines(uri)
    if not lines:
        raise ConfigError(f"nothing to plot: no reference returns under {out / 'cleanrl'} and no starpilot_cleanrl "
                          f"runs in {uri}")
    return lines, None if untrained is None else stored_level(untrained)


def merged_lines(record: Path, uri: str, untrained: Path | None, out: Path) -> tuple[list, float | None]:
    """A record's lines with the stores' on top (`figure --merge`): in the record's order, a stored
    run in place of the record's line of its label (the newest, if the store has several), then the
    stored runs the record lacks."""
    kept, level = recorded_lines(record)
    from src.runtime.tracking import store_exists  # lazy, as project_lines' imports

    stored = reference_lines(out) + (project_lines(uri) if store_exists(uri) else [])
    by_label = {line["label"]: line for line in stored}  # start-time order: the newest of a label wins
    lines = [by_label.pop(line["label"], line) for line in kept] + list(by_label.values())
    fresh = sorted({line["label"] for line in stored})
    print(f"from the stores ({uri}, {out / 'cleanrl'}): {len(fresh)} run(s){': ' if fresh else ''}{'; '.join(fresh)}; "
          f"from {record}: {len(lines) - len(fresh)}")
    if untrained is not None:
        level = stored_level(untrained)
    return lines, level


def stored_level(untrained: Path) -> float:
    """The train-levels return in the JSON that `src.evaluate --untrained` printed."""
    metrics = json.loads(untrained.read_text())["metrics"]
    return next(v for k, v in metrics.items() if k.endswith("train_levels/episode_return"))


def recorded_lines(record: Path) -> tuple[list, float | None]:
    """The lines and untrained level of a learning_check.json that `figure` wrote (its per-update curves included)."""
    try:
        data = json.loads(record.read_text())
        lines = [r | {"x": np.asarray(r["x"]), "y": np.asarray(r["y"], dtype=float)} for r in data["runs"]]
        for r in lines:  # what the figure and table read of each run
            r["label"], r["reference"], r["steps"], r["wall_seconds"]  # noqa: B018
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"--record {record}: not a learning_check.json with per-update curves "
                          f"(runs[].x and runs[].y, with label, reference, steps, wall_seconds), as `figure` "
                          f"writes it ({type(e).__name__}: {e})") from None
    if not lines:
        raise ConfigError(f"--record {record}: it holds no runs")
    return lines, data.get("untrained")


def figure(lines: list, level: float | None, out: Path) -> int:
    from src.runtime.figures import subplots  # lazy: matplotlib, for the figure only

    fig, ax = subplots(figsize=(8, 4.5))
    for line in lines:
        ax.plot(line["x"], line["y"], ls="--" if line["reference"] else "-", label=line["label"])
    if level is not None:
        ax.axhline(level, color="grey", ls=":", label=f"untrained ({level:.2f})")
    ax.set(xlabel="env steps", ylabel="training episode return (mean per update)",
           title="StarPilot (easy, unlimited levels): this project against cleanrl's ppo_procgen")
    ax.legend(fontsize=7)
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "learning_check.png", dpi=120, bbox_inches="tight")
    rows = ["| run | env steps | return, last 10% of training (95% t-interval over updates) | final eval, train levels | final eval, test levels | wall time |",
            "|---|---|---|---|---|---|"]
    records = []
    for line in lines:
        mean, lo, hi = last_tenth(line["x"], line["y"])
        fmt = lambda v: "—" if v is None else f"{v:.2f}"  # noqa: E731
        n = int((line["x"] > 0.9 * line["x"].max()).sum()) if len(line["x"]) else 0
        interval = f"[{lo:.2f}, {hi:.2f}] ({n} updates)" if np.isfinite(lo) else f"(no interval: {n} update)"
        unfinished = " (unfinished)" if line.get("status", "FINISHED") != "FINISHED" else ""  # references have none
        rows.append(f"| {line['label']} | {line['steps']:,}{unfinished} | {mean:.2f} {interval} | "
                    f"{fmt(line.get('eval_train'))} | {fmt(line.get('eval_test'))} | {line['wall_seconds'] / 3600:.1f} h |")
        records.append(line | {"x": line["x"].tolist(), "y": line["y"].tolist(), "last_tenth": [mean, lo, hi]})
    text = "\n".join(rows) + "\n" + (f"\nUntrained (initial weights, train levels): {level:.2f}\n" if level is not None else "")
    (out / "learning_check.md").write_text(text)
    (out / "learning_check.json").write_text(json.dumps({"untrained": level, "runs": records}, indent=1, default=float))
    print(text + f"\nfigure: {out / 'learning_check.png'}")
    return 0


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.benchmarks.learning_check", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True, help="setup, cleanrl or figure")
    s = sub.add_parser("setup", help="the reference's own venv")
    s.add_argument("--venv", type=Path, default=OUT / "venv", help="where the reference's venv goes")
    c = sub.add_parser("cleanrl", help="one reference run (not resumable)")
    c.add_argument("--seed", type=int, required=True, help="cleanrl's --seed")
    c.add_argument("--steps", type=int, default=500_000, help="cleanrl's --total-timesteps")
    c.add_argument("--venv", type=Path, default=OUT / "venv", help="the reference's venv (setup)")
    c.add_argument("--out", type=Path, default=OUT, help="runs go to OUT/cleanrl/seed<S>/")
    c.add_argument("--threads", type=int, default=0, help="torch threads of the reference (OMP_NUM_THREADS; 0: torch's default)")
    f = sub.add_parser("figure", help="the figure and table from both sides' stored runs")
    f.add_argument("--tracking-uri", default="sqlite:///mlruns/mlflow.db", help="the project's MLflow store")
    f.add_argument("--untrained", type=Path, default=None, help="the JSON `src.evaluate --untrained` printed")
    f.add_argument("--out", type=Path, default=OUT, help="reads OUT/cleanrl/, writes OUT/learning_check.{png,md,json}")
    f.add_argument("--record", type=Path, default=None,
                   help="redraw from a learning_check.json that figure wrote (docs/procgen/ has one), not from the stores")
    f.add_argument("--merge", type=Path, default=None,
                   help="a learning_check.json whose runs join the stores' (a stored run replaces the record's of its label)")
    args = p.parse_args(argv)
    if getattr(args, "steps", 1) <= 0 or getattr(args, "seed", 0) < 0:
        p.error("--steps must be > 0 and --seed >= 0")
    if getattr(args, "record", None) is not None and args.untrained is not None:
        p.error("--record redraws with the record's own untrained level: give --record or --untrained, not both")
    if getattr(args, "record", None) is not None and args.merge is not None:
        p.error("--record redraws a record alone, --merge adds the stores' runs to one: give one of them")
    return args


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.command == "setup":
        return setup(args.venv)
    if args.command == "cleanrl":
        return run_cleanrl(args.venv, args.seed, args.steps, args.out, args.threads)
    if args.record is not None:
        return figure(*recorded_lines(args.record), args.out)
    if args.merge is not None:
        return figure(*merged_lines(args.merge, args.tracking_uri, args.untrained, args.out), args.out)
    return figure(*stored_lines(args.tracking_uri, args.untrained, args.out), args.out)


if __name__ == "__main__":
    sys.exit(main())
