"""The regime map's mechanism check: learning curves of the compared critics and what alpha does per cluster.

    python -m tools.regime_mechanism [--settings no_cue,default,...] [--critics baseline,dynamic]
        [--grid the map's --settings] [--seeds 10] [--first-seed 0] [--steps 40960] [--alpha-episodes 256]
        [--tracking-uri URI] [--out DIR] [--docs DIR] [--same-as regime_map.json] [overrides key=value ...]

It reads the finished cells of tools/regime_map.py's sweep (the same --critics, --seeds, --steps
and overrides name the same sweep) and, per setting, checks whether the dynamic critic works the
way the paper says (alpha tracks the scene's cluster, Eq. 8-9): the curves, the trained alpha of
each dynamic run's final checkpoint on fresh episodes (src/analysis/trained_alpha.py; a run whose
checkpoint is gone is listed as such) and the contribution tables' cluster summaries
(src/analysis/mechanism.py). --settings defaults to the whole --grid. --same-as checks that the
runs are a recorded map's runs run again (for their checkpoints): each run's regime-map measures
against the recorded run of the same setting, critic and seed.
Outputs <out>/mechanism_<setting>.{md,json,png} and the trained alpha of every setting,
<out>/mechanism_alpha.md (--out, default outputs/regime_mechanism/<the map's sweep key>), copied
into --docs only when it is given (--docs docs/regime_map refreshes the published files; without it
nothing under docs/ is written). Exit 0; 2 on bad arguments or when the sweep or a setting's runs
are missing (the same --grid, --critics, --seeds, --first-seed, --steps and overrides as the map's
run name its sweep).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from src import sweep
from src.analysis import mechanism, regime
from src.analysis.outputs import publish
from src.cli import ArgumentParser
from src.errors import ConfigError
from src.runtime.quiet import quiet_third_party
from tools.cli import one_line_errors, require_positive


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.regime_mechanism", description=__doc__.split("\n")[0])
    p.add_argument("--settings", default=None, help="comma-separated settings of the regime map (its --list); "
                                                    "default: all of --grid")
    p.add_argument("--grid", default=",".join(regime.SETTINGS), help="the regime map's --settings (they name its sweep)")
    p.add_argument("--critics", default="baseline,dynamic", help="the regime map's --critics")
    p.add_argument("--seeds", type=int, default=10, help="the regime map's --seeds")
    p.add_argument("--first-seed", type=int, default=0, help="the regime map's --first-seed")
    p.add_argument("--alpha-episodes", type=int, default=256,
                   help="fresh episodes per split for the trained-alpha measure (0: skip it)")
    p.add_argument("--steps", type=int, default=40960, help="the regime map's --steps")
    p.add_argument("--tracking-uri", default=None, help="the regime map's MLflow store (default: the config's)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="where the outputs are written (default outputs/regime_mechanism/<the map's sweep key>)")
    p.add_argument("--docs", type=Path, default=None, metavar="DIR",
                   help="also copy the outputs here (docs/regime_map refreshes the published files); "
                        "default: not copied, nothing under docs/ is written")
    p.add_argument("--reps", type=int, default=1000, help="bootstrap resamples of the curve bands")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the trained-alpha measure")
    p.add_argument("--same-as", type=Path, default=None,
                   help="a recorded regime_map.json: check that these runs are its runs run again (their measures)")
    p.add_argument("overrides", nargs="*", help="the regime map's overrides (they name its sweep)")
    args = p.parse_args(argv)
    names = [s for s in (args.settings or args.grid).split(",") if s]
    bad = [s for s in names if s not in regime.SETTINGS]
    if bad or not names or not set(names) <= set(args.grid.split(",")):
        raise ConfigError(f"--settings {args.settings!r}: names from --grid ({args.grid})")
    require_positive(args, "threads")
    args.record = None
    if args.same_as is not None:
        try:
            args.record = json.loads(args.same_as.read_text())
            args.record["runs"][0]["setting"]
        except (OSError, ValueError, KeyError, IndexError, TypeError) as e:
            raise ConfigError(f"--same-as {args.same_as}: not a readable regime_map.json ({type(e).__name__})") from None
    if args.alpha_episodes < 0:
        raise ConfigError(f"--alpha-episodes must be >= 0, got {args.alpha_episodes}")
    require_positive(args, "seeds", "steps")
    grid = regime.grid_of(args.grid, args.critics, args.seeds, args.steps, args.overrides, args.first_seed)
    return args, names, grid


def finished_runs(grid: "regime.Grid", uri: str | None) -> tuple:
    """The regime map sweep's client and its finished children ({cell: [run, ...]})."""
    definition = regime.sweep_definition(grid, uri=uri)
    tracker, parent = sweep.open_sweep(definition, create=False)
    if parent is None:
        raise ConfigError(f"no regime-map sweep with these --critics/--seeds/--steps/overrides in {definition.uri}")
    return tracker.client, tracker.children(parent, "FINISHED")


@one_line_errors
def main(argv=None) -> int:
    args, names, grid = parse_args(argv)
    quiet_third_party()
    torch.set_num_threads(args.threads)  # one thread: torch's default pool spins on a shared 2-core machine
    runs = mechanism.gather(*finished_runs(grid, args.tracking_uri), grid, names, args.alpha_episodes)
    out = args.out or Path("outputs/regime_mechanism") / grid.key
    out.mkdir(parents=True, exist_ok=True)
    summaries, files = [], []
    for g in names:
        s = mechanism.summarize(g, runs[g], args.reps)
        summaries.append(s)
        (out / f"mechanism_{g}.json").write_text(json.dumps(s, indent=1))
        md = mechanism.markdown(s)
        (out / f"mechanism_{g}.md").write_text(md)
        mechanism.plot(s, out / f"mechanism_{g}.png")
        files += [out / f"mechanism_{g}.{ext}" for ext in ("json", "md", "png")]
        print(md)
    overview = mechanism.alpha_overview(summaries)
    if args.same_as:
        check = mechanism.same_as(runs, args.record)
        overview += (f"\nThe same runs as {args.same_as.name}: {check['identical']} of {check['compared']} runs have "
                     f"identical regime-map measures (largest difference {check['max_abs_diff']:.3g})"
                     + (f"; not in it: {check['missing']}" if check["missing"] else "") + ".\n")
    (out / "mechanism_alpha.md").write_text(overview)
    publish([*files, out / "mechanism_alpha.md"], copy_to=args.docs)
    print(overview)
    return 0


if __name__ == "__main__":
    sys.exit(main())
