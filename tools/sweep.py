"""Table 1 or Table 2 as a resumable sweep: games or navigation systems x critics x seeds.

On the sweep engine (src/sweep.py, launched through submitit, locally or as a SLURM array).

    python -m tools.sweep --games coinrun,caveflyer --variants baseline,dynamic,control --seeds 4 \\
        --steps 50000000 [--launcher local --jobs 2 | --launcher slurm --time MIN --partition P --gpus-per-task 1 ...]
        [--experiment NAME] [--name NAME] [--tracking-uri URI] [--out DIR] [overrides key=value ...]
    python -m tools.sweep --configs navigation_a3c.yaml,navigation_dynamic_a3c.yaml --seeds 3 --steps 6000000
    ... --collect       no training: the cells' status; the parent is marked FINISHED when all are

Cells: {games} x {variants} x {seeds} of the configs <game>_<variant>.yaml (Table 1), or {configs}
x {seeds} (Table 2's systems, any config by name), each `python -m src.train --config C seed=S
trainer.total_steps=N [overrides]`, all in one MLflow experiment (default `sweeps`) under one parent
run (tag kind=sweep). Children carry the tags variant, env, algo, seed and sweep (= the sweep key),
so the MLflow UI groups them by variant. Rerunning the same command skips finished cells and
resumes killed ones. Then `python -m tools.paper_table --sweep <parent run id>` writes the tables.
Exit 0 when every cell finished, 1 when some failed (each is reported with its exit code and
log), 128+N after signal N (the running cells are checkpointed; rerun to resume), 2 on bad
arguments; with --launcher slurm the command returns 0 once the job array is submitted.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from src import sweep
from src.cli import ArgumentParser
from src.config import load_config
from src.config.schema import GAMES, VARIANTS
from src.errors import ConfigError
from src.runtime.tracking import tracking_uri
from tools.cli import add_launcher_arguments, launcher_options, one_line_errors, require_positive

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _names(text: str, flag: str) -> list:
    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items or len(set(items)) != len(items):
        raise ConfigError(f"{flag} {text!r}: expected distinct comma-separated names")
    return items


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.sweep", description=__doc__.split("\n")[0])
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--games", help=f"comma-separated Procgen games of Table 1: {','.join(GAMES)}")
    what.add_argument("--configs", help="comma-separated config names (e.g. the navigation systems)")
    p.add_argument("--variants", default=",".join(VARIANTS), help="with --games: baseline,dynamic,control")
    p.add_argument("--seeds", type=int, default=1, help="seeds 0..S-1 per cell")
    p.add_argument("--steps", type=int, required=True, help="trainer.total_steps of every cell")
    p.add_argument("--experiment", default="sweeps", help="MLflow experiment of the parent and its children")
    p.add_argument("--name", default=None, help="the parent run's name")
    p.add_argument("--tracking-uri", default=None, help="MLflow store (default: the configs')")
    p.add_argument("--out", type=Path, default=None, help="logs and submitit folders (default outputs/sweep/<key>)")
    p.add_argument("--collect", action="store_true", help="only report the cells and finish the parent")
    add_launcher_arguments(p)
    p.add_argument("overrides", nargs="*", help="key=value overrides for every cell")
    args = p.parse_args(argv)
    require_positive(args, "steps", "seeds")
    if args.games is not None:
        args.game_list, args.variant_list = _names(args.games, "--games"), _names(args.variants, "--variants")
        bad = [g for g in args.game_list if g not in GAMES]
        if bad:
            raise ConfigError(f"--games: unknown {', '.join(bad)}; Table 1's games are {', '.join(GAMES)}")
        bad = [v for v in args.variant_list if v not in VARIANTS]
        if bad:
            raise ConfigError(f"--variants: unknown {', '.join(bad)}; expected some of {', '.join(VARIANTS)}")
    else:
        args.config_list = [c if c.endswith((".yaml", ".yml")) else f"{c}.yaml" for c in _names(args.configs, "--configs")]
    return args


def definition(args) -> sweep.Sweep:
    common = (f"trainer.total_steps={args.steps}", *args.overrides)
    if args.games is not None:
        cells = [sweep.Cell(f"{g}_{v}.yaml", (f"seed={s}", *common), (("game", g), ("variant", v), ("seed", s)))
                 for g in args.game_list for v in args.variant_list for s in range(args.seeds)]
        what = f"{'+'.join(args.game_list)} x {'+'.join(args.variant_list)}"
    else:
        cells = [sweep.Cell(c, (f"seed={s}", *common), (("config", Path(c).stem), ("seed", s)))
                 for c in args.config_list for s in range(args.seeds)]
        what = "+".join(Path(c).stem for c in args.config_list)
    uri = args.tracking_uri or tracking_uri(load_config(cells[0].config, list(cells[0].overrides)))
    params = {"games": args.games, "variants": args.variants if args.games else None, "configs": args.configs,
              "seeds": args.seeds, "steps": args.steps, "overrides": " ".join(args.overrides)}
    return sweep.Sweep("sweep", args.name or f"{what} x {args.seeds} seeds, {args.steps} steps", args.experiment,
                       uri, cells, out=args.out, params={k: v for k, v in params.items() if v is not None})


def report(d: sweep.Sweep, tracker, parent: str, failures: list, status: str | None) -> int:
    md = sweep.status_table(d, tracker, parent, failures)
    (d.out / "sweep.md").write_text(md)
    (d.out / "sweep.json").write_text(json.dumps({"parent_run_id": parent, "sweep_key": d.key,
                                                  "failures": failures}, indent=2, default=str))
    for name in ("sweep.md", "sweep.json"):
        tracker.client.log_artifact(parent, str(d.out / name))
    missing = tracker.finish(parent, status)
    print(md, end="")
    print(f"parent run {parent}: {len(d.cells) - len(missing)}/{len(d.cells)} cells finished"
          + (f"; missing {missing}" if missing else ""), file=sys.stderr)
    print(f"MLflow UI: mlflow ui --backend-store-uri {d.uri}, then http://127.0.0.1:5000/#/experiments/"
          f"{tracker.exp_id}/runs?workflowType=machine_learning", file=sys.stderr)
    if not missing:
        print(f"tables: python -m tools.paper_table --sweep {parent} --tracking-uri {d.uri}", file=sys.stderr)
    return 1 if missing else 0


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    slurm = launcher_options(args)
    d = definition(args)
    if args.collect:
        tracker, parent = sweep.open_sweep(d, create=False)
        if parent is None:
            raise ConfigError(f"no sweep with sweep_key={d.key} in experiment {d.experiment} of {d.uri}; "
                              "run it first (the same command without --collect)")
        return report(d, tracker, parent, [], None)
    done = sweep.run(d, args.launcher, args.jobs, slurm)
    if args.launcher == "slurm":
        print(done["parent"])
        return 0
    failures = [r for r in done["results"] if r["exit_code"] != 0]
    code = report(d, done["tracker"], done["parent"], failures, "KILLED" if done["signal"] else None)
    return 128 + done["signal"] if done["signal"] else code


if __name__ == "__main__":
    sys.exit(main())
