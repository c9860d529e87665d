"""Ablate the dynamic critic's paper-silent choices: a resumable sweep on the multi-scene benchmark.

    python -m tools.ablation [--settings default,delayed_cue] [--variants default,alpha_gain_1,...]
        [--seeds 5] [--steps 40960] [--alpha-episodes 256] [--launcher local --jobs 2 | --launcher slurm ...]
        [--tracking-uri URI] [--out DIR] [overrides key=value ...]
    ... --init | --cell INDEX | --collect     as tools/regime_map.py
    ... --list                                the variants, one a line

The grid is fixed in src/analysis/ablation.py (VARIANTS, the first of --variants is the reference):
cell (setting, variant, seed), index = position in [(g, v, s) for g in settings for v in variants
for s in 0..seeds-1]; the run is `python -m src.train --config multiscene_dynamic.yaml <setting's
overrides> <variant's overrides> seed=S trainer.total_steps=X [overrides]` on the sweep engine
(src/sweep.py). The collect measures each run (its history and its final checkpoint's trained
alpha) and compares every variant with the first, paired by seed, adjusted over the table.
Outputs <out>/ablation.{json,md}, logged to the parent run. Exit 0 when every cell finished, 1 when
some failed or are missing, 2 on bad arguments.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from src import sweep
from src.analysis import ablation, regime
from src.analysis.outputs import publish
from src.cli import ArgumentParser
from src.config import load_config
from src.errors import ConfigError
from src.runtime.tracking import experiment_name, tracking_uri
from tools.cli import add_launcher_arguments, add_sweep_modes, one_line_errors, require_positive, run_sweep_modes, sweep_cells

KIND = "ablation"


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.ablation", description=__doc__.split("\n")[0])
    p.add_argument("--settings", default=",".join(ablation.SETTINGS), help="regime-map settings (tools.regime_map --list)")
    p.add_argument("--variants", default=",".join(ablation.VARIANTS), help="the reference first, then those compared")
    p.add_argument("--seeds", type=int, default=5, help="seeds 0..S-1 per setting and variant")
    p.add_argument("--steps", type=int, default=40960, help="trainer.total_steps of every run")
    p.add_argument("--alpha-episodes", type=int, default=256, help="fresh episodes per split for the trained alpha")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the collect's trained-alpha measure")
    p.add_argument("--tracking-uri", default=None, help="MLflow store (default: the config's)")
    p.add_argument("--out", type=Path, default=None, help="default outputs/ablation/<sweep_key>")
    add_launcher_arguments(p)
    mode = add_sweep_modes(p)
    mode.add_argument("--list", action="store_true", help="print the variants and exit")
    p.add_argument("overrides", nargs="*", help="key=value overrides for every run")
    args = p.parse_args(argv)
    args.setting_names = [s for s in args.settings.split(",") if s]
    if not args.setting_names or not set(args.setting_names) <= set(regime.SETTINGS) \
            or len(set(args.setting_names)) != len(args.setting_names):
        raise ConfigError(f"--settings {args.settings!r}: distinct names from {', '.join(regime.SETTINGS)}")
    args.variant_names = [v for v in args.variants.split(",") if v]
    if len(args.variant_names) < 2 or not set(args.variant_names) <= set(ablation.VARIANTS) \
            or len(set(args.variant_names)) != len(args.variant_names):
        raise ConfigError(f"--variants {args.variants!r}: two or more distinct names from {', '.join(ablation.VARIANTS)}")
    require_positive(args, "steps", "seeds", "jobs", "threads")
    if args.alpha_episodes < 0:
        raise ConfigError(f"--alpha-episodes must be >= 0, got {args.alpha_episodes}")
    args.grid = ablation.Grid(tuple(args.setting_names), tuple(args.variant_names), args.seeds, args.steps,
                              tuple(args.overrides))
    args.cells = sweep_cells(args, args.grid.cells)
    return args


def definition(args) -> "sweep.Sweep":
    """One cell per (setting, variant, seed), in the multi-scene experiment; nothing is created."""
    cfg = load_config("multiscene_dynamic.yaml", list(args.overrides))
    cells = [sweep.Cell("multiscene_dynamic.yaml", args.grid.overrides_of(g, v, s),
                        (("setting", g), ("variant_choice", v), ("seed", s))) for g, v, s in args.cells]
    params = {"settings": ",".join(args.setting_names), "variants": ",".join(args.variant_names),
              "seeds": args.seeds, "steps": args.steps, "overrides": " ".join(args.overrides)}
    return sweep.Sweep(KIND, "ablation", experiment_name(cfg), args.tracking_uri or tracking_uri(cfg), cells,
                       out=args.out or Path("outputs/ablation") / args.grid.key, params=params, key=args.grid.key)


def finish(args, tracker, parent: str, out: Path, failures: list, status: str | None = None) -> int:
    torch.set_num_threads(args.threads)  # one thread: torch's default pool spins on a shared 2-core machine
    result = ablation.collect(args.grid, tracker.client, tracker.children(parent, "FINISHED"), parent,
                              args.alpha_episodes)
    result["failures"] = failures
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "ablation.json", out / "ablation.md"]
    files[0].write_text(json.dumps(result, indent=2))
    md = ablation.markdown(result)
    files[1].write_text(md)
    publish(files, tracker.client, parent)
    missing = tracker.finish(parent, status)
    print(md, end="")
    print(f"parent run {parent}: {len(args.cells) - len(missing)}/{len(args.cells)} cells finished"
          + (f"; missing {missing}" if missing else ""), file=sys.stderr)
    return 1 if missing else 0


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.list:
        for name, (overrides, what) in ablation.VARIANTS.items():
            print(f"{name}: {what} ({' '.join(overrides) or 'no overrides'})")
        return 0
    return run_sweep_modes(args, definition(args), finish)


if __name__ == "__main__":
    sys.exit(main())
