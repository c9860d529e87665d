"""When does the dynamic critic help? A resumable regime-map sweep on the multi-scene benchmark.

    python -m tools.regime_map [--settings default,no_cue,...] [--critics baseline,dynamic]
        [--seeds 10] [--first-seed 0] [--steps 40960] [--launcher local --jobs 2 | --launcher slurm ...]
        [--name NAME] [--tracking-uri URI] [--out DIR] [--docs DIR] [overrides key=value ...]
    ... --init | --cell INDEX | --collect     as tools/variance_saturation.py
    ... --list                                the fixed grid, one setting a line
    ... --render docs/regime_map/regime_map.json   recompute a recorded map's comparisons and
                                              rewrite it and its .md and .png beside it (no store)
    ... --collect --previous docs/regime_map/regime_map.json   also count runs measured in another store
    ... --families measure --p-key p_signflip --log-ratio pred_error_auc   a pre-registered analysis:
                                              one Holm family per measure, on the exact sign-flip p,
                                              prediction errors as log-ratios (kept in the record)

The grid (src/analysis/regime.py's SETTINGS) is fixed before any run: each setting is a set of
overrides of the multi-scene knobs (docs/multiscene.md) on configs/multiscene_<critic>.yaml. A cell
is (setting, critic, seed), index = position in [(g, c, s) for g in settings for c in critics for s
in seeds]; the run is `python -m src.train --config multiscene_<critic>.yaml <setting's overrides>
seed=S trainer.total_steps=X [overrides]` on the sweep engine (src/sweep.py: one MLflow parent,
nested children, finished cells skipped, killed ones resumed from their checkpoint, local jobs or a
SLURM array). The measures, the paired comparison and the power statement are src/analysis/regime.py's.
Outputs: <out>/regime_map.{json,md,png} (--out, default outputs/regime_map/<sweep key>), logged to
the parent run; copied into --docs only when it is given (--docs docs/regime_map refreshes the
published files; without it nothing under docs/ is written). Each run records the parent run (store) it was measured in: --previous takes an
earlier regime_map.json of this sweep (another machine's store), or of another sweep with the same
--steps and overrides (e.g. without control), for the cells this store has not finished; it may be
given more than once (the first file that has a cell fills it). Exit 0 when every cell finished, 1
when some failed or are missing, 2 on bad arguments.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from src.analysis import regime
from src.analysis.outputs import publish
from src.errors import ConfigError
from src.cli import ArgumentParser
from tools.cli import (
    add_launcher_arguments,
    add_sweep_modes,
    one_line_errors,
    require_positive,
    run_sweep_modes,
    sweep_cells,
)

def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.regime_map", description=__doc__.split("\n")[0])
    p.add_argument("--settings", default=",".join(regime.SETTINGS), help="comma-separated names from --list")
    p.add_argument("--critics", default="baseline,dynamic", help="baseline first, then those compared with it")
    p.add_argument("--seeds", type=int, default=10, help="seeds F..F+S-1 per setting and critic")
    p.add_argument("--first-seed", type=int, default=0, help="F, the first seed (a replication takes new seeds)")
    p.add_argument("--steps", type=int, default=40960, help="trainer.total_steps of every run")
    p.add_argument("--name", default=None, help="parent run name (default regime_map)")
    p.add_argument("--tracking-uri", default=None, help="MLflow store (default: the config's)")
    p.add_argument("--out", type=Path, default=None, help="default outputs/regime_map/<sweep_key>")
    p.add_argument("--docs", type=Path, default=None, metavar="DIR",
                   help="also copy regime_map.{json,md,png} here (docs/regime_map refreshes the published files); "
                        "default: not copied, nothing under docs/ is written")
    p.add_argument("--families", choices=("table", "measure"), default="table",
                   help="the correction's families: the whole table (the map's), or one per measure")
    p.add_argument("--p-key", choices=("p_t", "p_signflip"), default="p_t",
                   help="the p the correction takes: the paired t-test's or the exact sign-flip test's")
    p.add_argument("--log-ratio", default="", help="comma-separated measures compared as ln a - ln b (e.g. "
                                                 "pred_error_auc,pred_error_final)")
    p.add_argument("--previous", type=Path, action="append", default=[],
                   help="a regime_map.json written from another store, of this sweep or of one with the same --steps "
                        "and overrides: its runs fill the cells (setting, critic, seed) this store has not "
                        "finished, each marked with the parent run it came from; repeatable (the first that has "
                        "a cell fills it)")
    add_launcher_arguments(p)
    mode = add_sweep_modes(p)
    mode.add_argument("--list", action="store_true", help="print the grid and exit")
    mode.add_argument("--render", type=Path, default=None, metavar="JSON",
                      help="recompute the comparisons of a recorded regime_map.json from its runs' measures with "
                           "today's statistics, and rewrite it and its .md and .png beside it; reads no store")
    p.add_argument("overrides", nargs="*", help="key=value overrides for every run")
    args = p.parse_args(argv)
    require_positive(args, "steps", "seeds", "jobs")
    args.grid = regime.grid_of(args.settings, args.critics, args.seeds, args.steps, args.overrides, args.first_seed)
    logs = [m for m in args.log_ratio.split(",") if m]
    if not set(logs) <= set(regime.MEASURES):
        raise ConfigError(f"--log-ratio {args.log_ratio!r}: comma-separated names from {', '.join(regime.MEASURES)}")
    args.analysis = ({"families": args.families, "p_key": args.p_key, "log_ratio": logs}
                     if (args.families, args.p_key, logs) != ("table", "p_t", []) else None)
    args.cells = sweep_cells(args, args.grid.cells)
    return args


def finish(args, tracker, parent: str, out: Path, failures: list, status: str | None = None) -> int:
    result = regime.collect(args.grid, tracker.client, tracker.children(parent, "FINISHED"), parent, args.previous,
                            args.analysis)
    result["failures"] = failures
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "regime_map.json", out / "regime_map.md", out / "regime_map.png"]
    files[0].write_text(json.dumps(result, indent=2))
    md = regime.markdown(result, failures)
    files[1].write_text(md)
    regime.plot(result, files[2])
    publish(files, tracker.client, parent, copy_to=args.docs)
    missing = tracker.finish(parent, status, elsewhere=args.elsewhere)
    print(md, end="")
    print(f"parent run {parent}: {len(args.cells) - len(missing)}/{len(args.cells)} cells finished"
          + (f"; missing {missing}" if missing else ""), file=sys.stderr)
    return 1 if missing else 0


def render(path: Path) -> int:
    """--render: the record's comparisons anew (src/analysis/regime.py's tabulate), written in place."""
    try:
        record = json.loads(path.read_text())
        result = regime.rerender(record)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"--render {path}: not a readable regime_map.json ({type(e).__name__}: {e})") from None
    path.write_text(json.dumps(result, indent=2))
    md = regime.markdown(result, result.get("failures", []))
    path.with_suffix(".md").write_text(md)
    regime.plot(result, path.with_suffix(".png"))
    print(md, end="")
    return 0


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.list:
        for name, (overrides, what) in regime.SETTINGS.items():
            print(f"{name}: {what} ({' '.join(overrides) or 'no overrides'})")
        return 0
    if args.render:
        return render(args.render)
    the_sweep = regime.sweep_definition(args.grid, args.name, args.tracking_uri, args.out)
    args.elsewhere = sorted(regime.previous_runs(args.previous, args.grid))  # not run here
    return run_sweep_modes(args, the_sweep, finish)


if __name__ == "__main__":
    sys.exit(main())
