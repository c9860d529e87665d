"""Train an agent (PPO on Procgen and multi-scene; A3C, SAVN or A2C on navigation): `python -m src.train --config coinrun_dynamic.yaml [key=value ...]`.

Resume an interrupted run in the same MLflow run, at the same env step:
`python -m src.train --resume PATH` (a checkpoint) or `--resume last --config NAME` (the newest
run of that config with a checkpoint); only `trainer.total_steps=N` may be overridden.

Exit codes: 0 done; 2 bad config, checkpoint or tracking store (nothing created or overwritten);
3 non-finite loss or gradient (run FAILED); 4 a DDP collective timed out or lost a rank (run
FAILED); 5 an A3C worker failed or died (run FAILED); 130/143 SIGINT/SIGTERM (checkpoint kept,
run KILLED).
`train(cfg)` and `resume(...)` are the library entry points; torch, Lightning and MLflow are
imported only once the config is valid, so a bad command line fails in a fraction of a second.
"""
from __future__ import annotations

import os
import signal
import sys
import warnings
from pathlib import Path

from omegaconf import DictConfig

from src.cli import ArgumentParser
from src.errors import ConfigError
from src.config import load_config

# Rank zero creates the MLflow run; the ranks that Lightning's DDP launcher starts inherit its id.
RUN_ID_ENV = "DVE_MLFLOW_RUN_ID"


def _set_status(logger, status: str, strict: bool = False, **tags) -> None:
    """Tags, then the run's status; on a failure path a tracking error must not hide the cause."""
    if not hasattr(logger, "experiment"):
        return  # a non-zero DDP rank (OtherRankRun): rank zero owns the run
    try:
        client = logger.experiment
        for key, value in tags.items():
            client.set_tag(logger.run_id, key, str(value)[:5000])
        if status == "RUNNING":
            client.update_run(logger.run_id, status="RUNNING")
        else:
            client.set_terminated(logger.run_id, status)
    except Exception as exc:
        if strict:
            raise
        print(f"warning: could not mark MLflow run {logger.run_id} {status}: {str(exc).splitlines()[0]}",
              file=sys.stderr)


def _fit(cfg, module, datamodule, logger, checkpoint_dir: Path, guard, callbacks=(), ckpt_path=None) -> dict:
    """trainer.fit with the NaN guard, under `guard` (a SignalGuard); maps failures to MLflow statuses.
    Rank zero's console lines go to stdout and <run folder>/train.log, uploaded to the run however
    fit ends; it ends with the line the CLI prints last (`finished_line`, or its stopped:/error:)."""
    from src.runtime.progress import RunConsole

    console = RunConsole(checkpoint_dir.parent / "train.log") if hasattr(logger, "experiment") else None
    try:
        result = _fit_run(cfg, module, datamodule, logger, checkpoint_dir, guard, callbacks, ckpt_path, console)
    except BaseException as exc:
        if console is not None:
            from src.runtime.faults import TrainingInterrupted

            what = "stopped" if isinstance(exc, (TrainingInterrupted, KeyboardInterrupt)) else "error"
            console.write(f"{what}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", echo=False)
            console.upload(logger)
        raise
    if console is not None:
        console.write(finished_line(result), echo=False)  # the CLI prints it (library callers stay quiet)
        console.upload(logger)
    return result


def finished_line(result: dict) -> str:
    return (f"run {result['run_id']} finished after {result['env_steps']} env steps; "
            f"checkpoints in {result['checkpoint_dir']}")


def _fit_run(cfg, module, datamodule, logger, checkpoint_dir: Path, guard, callbacks, ckpt_path, console) -> dict:
    from src.runtime.distributed import collective_failure, stop_launched_ranks
    from src.runtime.faults import FaultCallback

    from src.run.trainer import build_trainer

    faults = FaultCallback(guard, checkpoint_dir, resuming=ckpt_path is not None)
    trainer = None
    try:
        trainer = build_trainer(cfg, logger, checkpoint_dir, [faults, *callbacks], console)
        guard.trainer = trainer
        trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path)
    except BaseException as exc:
        failed = True
        failure = collective_failure(faults.exception or exc, trainer, cfg.trainer.collective_timeout_s)
        if failure is not None:
            _set_status(logger, "FAILED", failure=failure)
            if hasattr(logger, "experiment"):
                failure = type(failure)(f"{failure}; MLflow run {logger.run_id} marked FAILED")
            raise failure from None
        _raise_stop_or_failure(exc, logger, guard, faults)
    else:
        failed = False
    finally:
        if trainer is not None and trainer.is_global_zero:  # no rank outlives rank zero
            stop_launched_ranks(trainer, grace_s=0 if failed else 60)
    return {"run_id": logger.run_id, "experiment_id": logger.experiment_id,
            "checkpoint_dir": faults.checkpoint_dir,  # rank zero's folder (DDP broadcast)
            "env_steps": datamodule.env_steps,
            "metrics": {k: float(v) for k, v in trainer.callback_metrics.items()}}


def _raise_stop_or_failure(exc: BaseException, logger, guard, faults) -> None:
    """Mark the run for what ended trainer.fit, and raise it as this project's exception."""
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    from src.runtime.faults import NonFiniteError, TrainingInterrupted

    if isinstance(exc, NonFiniteError):
        _set_status(logger, "FAILED", failure=exc)
        raise exc
    if isinstance(exc, MisconfigurationException):
        _set_status(logger, "FAILED", failure=exc)
        raise ConfigError(f"Lightning rejects this config: {str(exc).splitlines()[0]}") from None
    # A stop is Lightning's SIGTERMException (a SystemExit), or the sys.exit(1) it makes of a
    # KeyboardInterrupt; any other exception is a failure even if a signal arrived meanwhile.
    signum = guard.requested if isinstance(exc, (SystemExit, KeyboardInterrupt)) else None
    if signum is None and isinstance(faults.exception or exc, KeyboardInterrupt):
        signum = signal.SIGINT  # a SIGINT that reached Lightning as KeyboardInterrupt
    if signum is None:
        _set_status(logger, "FAILED", failure=f"{type(exc).__name__}: {exc}")
        raise exc
    stop = TrainingInterrupted(signum, logger.run_id, faults.saved_env_steps, faults.last_checkpoint)
    _set_status(logger, "KILLED", interrupted=stop, resume_checkpoint=stop.checkpoint or "")
    raise stop from None


def train(cfg: DictConfig, callbacks=()) -> dict:
    """Train one run; returns its MLflow run id, checkpoint folder and last logged metrics."""
    from src.runtime.quiet import quiet_third_party

    quiet_third_party()
    from src.runtime.tracking import TrackingError, experiment_name, log_config, make_logger, tracking_uri

    from src.run.trainer import prepare_run

    uri = tracking_uri(cfg)
    module, datamodule, from_config = prepare_run(cfg, uri)  # checks first: a bad store fails in seconds

    from lightning.pytorch.utilities.rank_zero import rank_zero_only

    from src.runtime.distributed import OtherRankRun
    from src.runtime.faults import SignalGuard

    callbacks = [*from_config, *callbacks]
    zero = rank_zero_only.rank == 0  # set by Lightning from the launcher's RANK/LOCAL_RANK/SLURM_PROCID
    with SignalGuard() as guard:  # a signal from here on stops at the first safe point, run KILLED
        try:
            logger = make_logger(cfg) if zero else OtherRankRun(os.environ.get(RUN_ID_ENV))
            run_id = logger.run_id or f"rank{rank_zero_only.rank}"
        except Exception as exc:
            raise TrackingError(f"cannot create an MLflow run in {uri}: {str(exc).splitlines()[0]}") from None
        # Ranks started by torchrun/SLURM rather than by Lightning do not know rank zero's run id:
        # ModelCheckpoint and FaultCallback take rank zero's folder by broadcast.
        checkpoint_dir = (Path(cfg.output_dir) / experiment_name(cfg) / run_id / "checkpoints").resolve()
        if zero:
            try:
                log_config(logger, cfg)
                num_parameters = module.agent.num_parameters()
                logger.log_hyperparams({"model.num_parameters": num_parameters})
                logger.log_metrics({"model/num_parameters": num_parameters}, step=0)
                logger.experiment.set_tag(run_id, "checkpoint_dir", str(checkpoint_dir))
            except Exception as exc:
                _set_status(logger, "FAILED", failure=f"{type(exc).__name__}: {exc}")
                raise TrackingError(f"cannot log the config to MLflow run {run_id} in {uri} (run marked FAILED): "
                                    f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
            os.environ[RUN_ID_ENV] = run_id
        try:
            return _fit(cfg, module, datamodule, logger, checkpoint_dir, guard, callbacks)
        finally:
            if zero:
                os.environ.pop(RUN_ID_ENV, None)


def resume(target: str, config: str | None = None, overrides=(), callbacks=()) -> dict:
    """Continue the run of checkpoint `target` (or 'last': the newest of `config`'s runs) in the
    same MLflow run at the same env step; model, optimizer, reward normalizer and RNG restored."""
    from src.runtime.quiet import quiet_third_party
    from src.run.resume import plan_resume

    quiet_third_party()
    plan = plan_resume(target, config, overrides)  # every check; nothing created yet

    from lightning.pytorch.utilities.rank_zero import rank_zero_only

    from src.runtime.distributed import OtherRankRun
    from src.runtime.faults import SignalGuard
    from src.runtime.tracking import make_logger
    from src.run.trainer import prepare_run

    cfg = plan.cfg
    module, datamodule, from_config = prepare_run(cfg, plan.tracking_uri)  # as a fresh run's
    callbacks = [*from_config, *callbacks]
    with SignalGuard() as guard, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"Checkpoint directory .* exists and is not empty")
        logger = make_logger(cfg, run_id=plan.run_id, uri=plan.tracking_uri) if rank_zero_only.rank == 0 \
            else OtherRankRun(plan.run_id)
        _set_status(logger, "RUNNING", strict=True, resumed_from=plan.checkpoint, resumed_at_env_steps=plan.env_steps,
                    resumes=plan.resumes + 1, **{"resume.total_steps": cfg.trainer.total_steps})
        return _fit(cfg, module, datamodule, logger, plan.checkpoint.parent, guard, callbacks,
                    ckpt_path=str(plan.checkpoint))


def _epilog() -> str:
    """The config families in configs/ and where runs go, for --help."""
    from src.config.schema import CONFIG_DIR
    from src.runtime.tracking import DEFAULT_TRACKING_URI

    names = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml") if not p.stem.endswith("base"))
    games = sorted({n.rsplit("_", 1)[0] for n in names if n.endswith(("_baseline", "_dynamic", "_control"))}
                   - {"multiscene", "navigation"})
    nav = [n for n in names if n.startswith("navigation_")]
    return (f"configs (configs/): <game>_{{baseline,dynamic,control}} for the Procgen games {', '.join(games)}; "
            f"multiscene_{{baseline,dynamic,control}}; {', '.join(nav)}. Runs are tracked in the MLflow store "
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
    from src.runtime.distributed import wait_for_rank_zero

    wait_for_rank_zero()


def _main(argv=None, callbacks=()) -> int:
    args = parse_args(argv)
    try:
        if args.dry_run:
            from src.run.dry_run import report

            text, refused = report(load_config(args.config, args.overrides), verbose=args.verbose)
            print(text, end="")
            if refused:
                print(f"error: {refused}", file=sys.stderr)
                return 2
            return 0
        if args.resume is None:
            cfg = load_config(args.config, args.overrides)
            result = train(cfg, callbacks)
        else:
            result = resume(args.resume, args.config, args.overrides, callbacks)
    except ConfigError as exc:  # also CheckpointError and TrackingError
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        from src.rollout.workers import WorkerFailure
        from src.runtime.distributed import CollectiveFailure
        from src.runtime.faults import NonFiniteError, TrainingInterrupted

        if isinstance(exc, TrainingInterrupted):
            print(f"stopped: {exc}", file=sys.stderr)
            return exc.exit_code
        if isinstance(exc, NonFiniteError):
            print(f"error: {exc}", file=sys.stderr)
            return 3
        if isinstance(exc, (CollectiveFailure, WorkerFailure)):
            print(f"error: {exc}", file=sys.stderr)
            return exc.exit_code
        raise
    except KeyboardInterrupt:  # a second Ctrl+C outside trainer.fit
        print("stopped: interrupted by a second SIGINT", file=sys.stderr)
        return 130
    from lightning.pytorch.utilities.rank_zero import rank_zero_only

    if rank_zero_only.rank != 0:
        return 0  # rank zero reports for the run
    print(finished_line(result), flush=True)  # also the last line of the run's train.log
    return 0


if __name__ == "__main__":
    code = main()
    # Everything is logged and closed by now. The interpreter's final cyclic garbage collection
    # over the envs, models and MLflow/Lightning objects took 1-10 s here; a signalled run should
    # exit at once (SLURM kills after its grace period), so that last collection is skipped.
    import gc
    gc.freeze()
    sys.exit(code)
