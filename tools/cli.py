"""What every tool's command line shares (`python -m tools.NAME`) beside src/cli.py's parser (defaults
in --help, one-line usage errors): the project's ConfigError as one `error:` line with exit code 2
instead of a traceback, and the sweep launcher's options."""
from __future__ import annotations

import argparse
import functools
import sys

from src import sweep
from src.errors import ConfigError


def one_line_errors(main):
    """Decorate a tool's `main(argv) -> int`: a ConfigError (bad config, checkpoint, data file or
    tracking store) becomes `error: <message>` on stderr and exit code 2."""

    @functools.wraps(main)
    def wrapper(argv=None) -> int:
        try:
            return main(argv)
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2

    return wrapper


def require_positive(args, *names: str) -> None:
    """ConfigError naming the first option among `names` (attribute names) whose value is not > 0."""
    for name in names:
        if not getattr(args, name) > 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")


def sweep_cells(args, cells: list) -> list:
    """`cells`, after checking that --cell (if given) indexes one of them."""
    if getattr(args, "cell", None) is not None and not 0 <= args.cell < len(cells):
        raise ConfigError(f"--cell {args.cell}: this sweep has cells 0..{len(cells) - 1}")
    return cells


def add_launcher_arguments(p: argparse.ArgumentParser) -> None:
    """The sweep launcher's options (src/sweep.py, submitit): local processes or a SLURM job array."""
    g = p.add_argument_group("launcher (submitit)")
    g.add_argument("--launcher", choices=("local", "slurm"), default="local",
                   help="local: processes on this machine; slurm: a submitit job array")
    g.add_argument("--jobs", type=int, default=1, help="cells at a time (slurm: the array's parallelism)")
    g.add_argument("--partition", default=None, help="slurm partition")
    g.add_argument("--gpus-per-task", type=int, default=None, help="slurm GPUs per cell (default: submitit's)")
    g.add_argument("--cpus-per-task", type=int, default=None, help="slurm CPUs per cell (default: submitit's)")
    g.add_argument("--mem", default=None, help="slurm --mem, e.g. 32G")
    g.add_argument("--time", type=int, default=None, help="slurm: each job's time limit in minutes, required "
                   "(a cell that reaches it is checkpointed, requeued and resumed, up to 1,000 times)")
    g.add_argument("--account", default=None, help="slurm account to charge")
    g.add_argument("--qos", default=None, help="slurm quality of service")
    g.add_argument("--setup", action="append", default=None,
                   help="a shell line run before each cell on the node, e.g. 'source .venv/bin/activate'; repeatable")


def add_sweep_modes(p: argparse.ArgumentParser):
    """The modes of a sweep tool on src/sweep.py (run_sweep_modes): --init, --cell, --collect; the
    group is returned, for a tool's own modes (e.g. --list)."""
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--init", action="store_true", help="create the parent run and exit")
    mode.add_argument("--cell", type=int, default=None, help="run only this cell index")
    mode.add_argument("--collect", action="store_true", help="only collect, plot and log")
    return mode


def launcher_options(args) -> dict:
    """SlurmExecutor parameters from add_launcher_arguments' options (None: submitit's default)."""
    require_positive(args, "jobs")
    if args.launcher == "local" and any(getattr(args, k) is not None for k in SLURM_ONLY):
        given = [f"--{k.replace('_', '-')}" for k in SLURM_ONLY if getattr(args, k) is not None]
        raise ConfigError(f"{', '.join(given)} only apply to --launcher slurm")
    if args.launcher == "slurm" and args.time is None:
        raise ConfigError("--launcher slurm needs --time MINUTES, each job's time limit (at the limit a cell is "
                          "checkpointed and requeued, and resumes); it must fit the partition's MaxTime (sinfo -o %l)")
    if args.time is not None and args.time < 1:
        raise ConfigError(f"--time {args.time}: minutes, >= 1")
    return {k: getattr(args, k) for k in SLURM_ONLY}


SLURM_ONLY = ("partition", "gpus_per_task", "cpus_per_task", "mem", "time", "account", "qos", "setup")


def run_sweep_modes(args, definition, finish) -> int:
    """A sweep tool's modes on src/sweep.py: --init (the parent run only), --collect (no training),
    --cell (one cell here), else the whole sweep. `finish(args, tracker, parent, out, failures,
    status)` collects, writes and logs the outputs and returns the exit code. Cells in
    `args.elsewhere` (if set) were measured in another store and are not run."""
    if args.init or args.collect or args.cell is not None:
        tracker, parent = sweep.open_sweep(definition, create=args.init,
                                           only=args.cell if args.cell is not None and not args.collect else None)
        if parent is None:
            raise ConfigError(f"no sweep parent run with sweep_key={definition.key} in {definition.uri}; "
                              "run with --init first")
        if args.init:
            print(parent)
            return 0
        if args.collect:
            return finish(args, tracker, parent, definition.out, [])
    done = sweep.run(definition, args.launcher, args.jobs, launcher_options(args), only=args.cell,
                     elsewhere=getattr(args, "elsewhere", ()))
    failures = [r for r in done["results"] if r["exit_code"] != 0]
    if args.cell is not None:
        return 1 if failures else 0
    if args.launcher == "slurm":
        return 0
    code = finish(args, done["tracker"], done["parent"], definition.out, failures,
                  "KILLED" if done["signal"] else None)
    return 128 + done["signal"] if done["signal"] else code
