"""Is a refactor behaviour-preserving? Run four fixed small runs and compare their MLflow metric histories.

    python -m tools.behaviour_check --out histories.json [--runs multiscene,bossfight,a3c,savn] [--data-dir DIR]
    python -m tools.behaviour_check --compare before.json after.json

The runs (RUNS below), each `python -m src.train` in this checkout with one torch thread and a fixed
seed, into a throwaway MLflow store: a multi-scene dynamic-critic run with its true values, a
BossFight dynamic run under trainer.precision=auto (bf16 where native, else fp32: the precision is
recorded), and one-worker A3C and SAVN runs on navigation_small's scenes. Every metric's history
(step, value) is written, except the wall-clock ones (TIMING), which differ between any two runs.
--compare prints each run's metrics that differ (first differing step, the two values) and exits 0
when every history is bit-identical, 1 otherwise. To compare two commits, run --out in a worktree
of each (this file copied into the older one if it lacks it) on the same machine.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from src.runtime.runs import metric_history
from src.cli import ArgumentParser
from src.errors import ConfigError
from tools.cli import one_line_errors

SMALL_NAV = ("env.navigation.room_types=[kitchen]", "env.navigation.train_scenes=2", "env.navigation.val_scenes=1",
             "env.navigation.test_scenes=1", "env.navigation.targets={kitchen: [Bowl]}",
             "env.navigation.max_shortest_path=3")
RUNS = {  # name: (config, overrides)
    "multiscene": ("multiscene_dynamic.yaml", ("trainer.total_steps=8192", "eval.every_n_updates=2")),
    "bossfight": ("bossfight_dynamic.yaml", ("trainer.total_steps=2048", "env.num_envs=8", "algo.num_steps=64",
                                             "algo.num_minibatches=2", "algo.update_epochs=1", "trainer.precision=auto",
                                             "eval.every_n_updates=2", "eval.num_episodes=4", "eval.num_envs=4",
                                             "diagnostics.kl_envs=4", "diagnostics.figures_every_n_updates=0")),
    "a3c": ("navigation_small.yaml", ("algo.num_workers=1", "trainer.total_steps=2000", "algo.update_steps=500",
                                      "eval.every_n_updates=2", "eval.num_episodes=6", "eval.num_envs=2",
                                      "diagnostics.figures_every_n_updates=0")),
    "savn": ("navigation_dynamic_savn.yaml", (*SMALL_NAV, "algo.num_workers=1", "trainer.total_steps=1000",
                                              "algo.update_steps=250", "eval.every_n_updates=2",
                                              "eval.num_episodes=4", "eval.num_envs=2",
                                              "diagnostics.figures_every_n_updates=0")),
}
COMMON = ("seed=3", "trainer.torch_threads=1", "env.num_threads=1", "trainer.progress_bar=false")
TIMING = re.compile(r"(^system/|^time/|SPS|seconds|_s$|overhead|per_second|duration)")


def histories(uri: str) -> dict:
    """{metric: [[step, value], ...]} of the one run in this store, timing metrics left out."""
    import mlflow  # lazy: the parent process only starts the runs and compares JSON

    client = mlflow.MlflowClient(uri)
    runs = [r for e in client.search_experiments() for r in client.search_runs([e.experiment_id])]
    if len(runs) != 1:
        raise RuntimeError(f"expected one run in {uri}, found {len(runs)}")
    run = runs[0]
    out = {}
    for name in sorted(run.data.metrics):
        if not TIMING.search(name):
            out[name] = [[m.step, m.value] for m in metric_history(client, run.info.run_id, name)]
    return {"metrics": out, "params": {k: run.data.params[k] for k in ("trainer.precision",) if k in run.data.params},
            "status": run.info.status}


def record(names: list, data_dir: Path | None) -> dict:
    git = lambda *a: subprocess.run(["git", *a], capture_output=True, text=True).stdout.strip()  # noqa: E731
    changed = git("status", "--porcelain", "--untracked-files=no", "--", "src", "tools", "configs")
    out = {"commit": git("rev-parse", "HEAD") + ("+uncommitted" if changed else ""), "runs": {}}  # the code it ran
    for name in names:
        config, overrides = RUNS[name]
        with tempfile.TemporaryDirectory() as tmp:
            uri = f"sqlite:///{tmp}/mlflow.db"
            extra = [f"env.navigation.data_dir={data_dir}"] if data_dir and config.startswith("navigation") else []
            cmd = [sys.executable, "-m", "src.train", "--config", config, *overrides, *COMMON, *extra,
                   f"logger.tracking_uri={uri}", f"output_dir={tmp}/out"]
            start = time.time()
            proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONHASHSEED": "0"})
            if proc.returncode != 0:
                raise RuntimeError(f"{name}: exit {proc.returncode}: {proc.stderr[-2000:]}")
            out["runs"][name] = {**histories(uri), "wall_s": round(time.time() - start, 1), "command": cmd[3:-2]}
        print(f"{name}: {len(out['runs'][name]['metrics'])} metrics, {out['runs'][name]['wall_s']} s", file=sys.stderr)
    return out


def differences(a: dict, b: dict) -> list:
    """One line per run or metric whose history is not bit-identical."""
    lines = []
    for run in sorted(set(a["runs"]) | set(b["runs"])):
        if run not in a["runs"] or run not in b["runs"]:
            lines.append(f"{run}: only in {'the first' if run in a['runs'] else 'the second'}")
            continue
        ma, mb = a["runs"][run]["metrics"], b["runs"][run]["metrics"]
        for name in sorted(set(ma) | set(mb)):
            if name not in ma or name not in mb:
                lines.append(f"{run} {name}: only in {'the first' if name in ma else 'the second'}")
            elif ma[name] != mb[name]:
                first = next((i for i, (x, y) in enumerate(zip(ma[name], mb[name])) if x != y), min(len(ma[name]), len(mb[name])))
                at = lambda h: h[first] if first < len(h) else "(none)"  # noqa: E731
                lines.append(f"{run} {name}: differs at entry {first}: {at(ma[name])} vs {at(mb[name])} "
                             f"({len(ma[name])} vs {len(mb[name])} entries)")
    return lines


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.behaviour_check", description=__doc__.split("\n")[0])
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--out", type=Path, help="run the reference runs and write their histories here (JSON)")
    mode.add_argument("--compare", type=Path, nargs=2, metavar=("BEFORE", "AFTER"), help="compare two such files")
    p.add_argument("--runs", default=",".join(RUNS), help=f"comma-separated, of {', '.join(RUNS)}")
    p.add_argument("--data-dir", type=Path, default=None,
                   help="navigation scenes for the A3C and SAVN runs (default: the config's data_dir)")
    args = p.parse_args(argv)
    args.run_names = [r for r in args.runs.split(",") if r]
    if not args.run_names or any(r not in RUNS for r in args.run_names):
        raise ConfigError(f"--runs {args.runs!r}: comma-separated names of {', '.join(RUNS)}")
    return args


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.compare:
        try:
            a, b = (json.loads(p.read_text()) for p in args.compare)
        except (OSError, ValueError) as e:
            raise ConfigError(f"--compare: not a readable histories file ({e})") from None
        lines = differences(a, b)
        counts = {r: len(a["runs"][r]["metrics"]) for r in a["runs"]}
        print("\n".join(lines) if lines else f"bit-identical: {a.get('commit', '?')[:8]} and {b.get('commit', '?')[:8]}, "
              f"metrics per run {counts}, precision {[a['runs'][r]['params'] for r in a['runs'] if a['runs'][r]['params']]}")
        return 1 if lines else 0
    args.out.write_text(json.dumps(record(args.run_names, args.data_dir and args.data_dir.resolve())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
