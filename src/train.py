"""Train an agent (PPO on Procgen and multi-scene; A3C, SAVN or A2C on navigation): `python -m src.train --config coinrun_dynamic.yaml [key=value ...]`.

Resume an interrupted run in the same MLflow run, at the same env step:
`python -m src.train --resume PATH` (a checkpoint) or `--resume last --config NAME` (the newest
run of that config with a checkpoint); only `trainer.total_steps=N` may be overridden.

Exit codes: 0 done; 2 bad config, checkpoint or tracking store (nothing created or overwritten);
3 non-finite loss or gradient (run FAILED); 4 a DDP collective timed out or lost a rank (run
FAILED); 5 an A3C worker failed or died (run FAILED); 130/143 SIGINT/SIGTERM (checkpoint kept,
run KILLED).
`train(cfg)` and `resume(...)` are the library entry points, src/run/fit.py's, loaded on first use;
torch, Lightning and MLflow are imported only once the config is valid, so a bad command line
fails in a fraction of a second.
"""
from __future__ import annotations

import gc
import sys

from src.cli import ArgumentParser
from src.config import load_config
from src.config.families import FAMILIES
from src.config.schema import CONFIG_DIR
from src.errors import ConfigError
from src.runtime.tracking import DEFAULT_TRACKING_URI


def __getattr__(name: str):
    """`train` and `resume`, the library entry points, are src/run/fit.py's own, loaded on first use:
    torch, Lightning and MLflow load once the config is valid (one-line errors)."""
    if name in ("train", "resume"):
        from src.run import fit  # lazy: torch, Lightning and MLflow load once the config is valid

        return getattr(fit, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _epilog() -> str:
    """The config families in configs/ and where runs go, for --help."""
    names = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml") if not p.stem.endswith("base"))
    games = sorted({n.rsplit("_", 1)[0] for n in names if n.endswith(("_baseline", "_dynamic", "_control"))}
                   - {n for n, f in FAMILIES.items() if not f.procgen_game})
    variants = {f"{g}_{v}" for g in games for v in ("baseline", "dynamic", "control")}
    multi = sorted(n.split("_", 1)[1] for n in names if n.startswith("multiscene_"))
    others = [n for n in names if n not in variants and not n.startswith("multiscene_")]  # navigation, starpilot_cleanrl
    return (f"configs (configs/): <game>_{{baseline,dynamic,control}} for the Procgen games {', '.join(games)}; "
            f"multiscene_{{{','.join(multi)}}}; {', '.join(others)}. Runs are tracked in the MLflow store "
            f"logger.tracking_uri (default $MLFLOW_TRACKING_URI, else {DEFAULT_TRACKING_URI}), checkpoints under "
            "output_dir (default outputs/).")


def parse_args(argv=None):
    parser = ArgumentParser("python -m src.train", description=__doc__.splitlines()[0], epilog=_epilog())
    parser.add_argument("--config", help="a file in configs/ (e.g. coinrun_dynamic.yaml) or a path")
    parser.add_argument("--resume", metavar="PATH|last",
                        help="continue a run from a checkpoint, or 'last' with --config: its newest run's")
    parser.add_argument("--dry-run", action="store_true", help="print the config sections the run uses, parameters, "
                        "memory verdict, schedule and a time estimate; write nothing")
    parser.add_argument("--verbose", action="store_true", help="with --dry-run: the whole resolved config")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. trainer.total_steps=20000")
    args = parser.parse_intermixed_args(argv)  # overrides before or after the flags
    if args.config is None and args.resume is None:
        parser.error("one of --config or --resume is required")
    if args.dry_run and args.resume is not None:
        parser.error("--dry-run takes --config, not --resume")
    if args.verbose and not args.dry_run:
        parser.error("--verbose goes with --dry-run")
    return args


def main(argv=None, callbacks=()) -> int:
    """The CLI; a DDP rank other than zero that fails waits for rank zero to mark the run."""
    try:
        code = _main(argv, callbacks)
    except BaseException:
        _wait_for_rank_zero()
        raise
    if code != 0:
        _wait_for_rank_zero()
    return code


def _wait_for_rank_zero() -> None:
    if "lightning.pytorch" not in sys.modules:
        return  # failed before training was set up (e.g. a bad config): no DDP rank exists yet
    from src.runtime.distributed import wait_for_rank_zero  # lazy: Lightning is loaded by now (above)

    wait_for_rank_zero()


def _main(argv=None, callbacks=()) -> int:
    args = parse_args(argv)
    try:
        if args.dry_run:
            from src.run.dry_run import report  # lazy: the dry run builds the model (torch), a bad config must not

            text, refused = report(load_config(args.config, args.overrides), verbose=args.verbose)
            print(text, end="")
            if refused:
                print(f"error: {refused}", file=sys.stderr)
                return 2
            return 0
        if args.resume is None:
            cfg = load_config(args.config, args.overrides)
            from src.run.fit import train  # lazy, as __getattr__ above

            result = train(cfg, callbacks)
        else:
            from src.run.fit import resume  # lazy, as above

            result = resume(args.resume, args.config, args.overrides, callbacks)
    except ConfigError as exc:  # also CheckpointError and TrackingError
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        from src.run.fit import exit_code  # loaded by now: train() and resume() import it

        known = exit_code(exc)
        if known is None:
            raise
        print(known[1], file=sys.stderr)
        return known[0]
    except KeyboardInterrupt:  # a second Ctrl+C outside trainer.fit
        print("stopped: interrupted by a second SIGINT", file=sys.stderr)
        return 130
    from src.run.fit import finished_line, is_rank_zero  # loaded by now, as above

    if not is_rank_zero():
        return 0  # rank zero reports for the run
    print(finished_line(result), flush=True)  # also the last line of the run's train.log
    return 0


if __name__ == "__main__":
    code = main()
    # Everything is logged and closed by now. The interpreter's final cyclic garbage collection
    # over the envs, models and MLflow/Lightning objects took 1-10 s here; a signalled run should
    # exit at once (SLURM kills after its grace period), so that last collection is skipped.
    gc.freeze()
    sys.exit(code)
