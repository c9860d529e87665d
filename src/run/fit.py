"""One training run through Lightning, fresh (`train`) or resumed (`resume`), and how it ends:
the MLflow run's status and tags, the console log, the exception the CLI maps to an exit code
(`exit_code`). src/train.py is the command line and the library entry point; it imports this
module only once the config is valid, so a bad command line fails before torch loads."""
from __future__ import annotations

import os
import signal
import sys
import warnings
from pathlib import Path

from lightning.fabric.utilities.exceptions import MisconfigurationException
from lightning.pytorch.utilities.rank_zero import rank_zero_only
from omegaconf import DictConfig

from src.algos.worker_pool import WorkerFailure
from src.errors import ConfigError, StoreLost
from src.run.resume import plan_resume
from src.run.trainer import build_trainer, prepare_run
from src.runtime.distributed import CollectiveFailure, OtherRankRun, collective_failure, stop_launched_ranks
from src.runtime.faults import FaultCallback, NonFiniteError, SignalGuard, TrainingInterrupted, this_python
from src.runtime.progress import RunConsole
from src.runtime.quiet import quiet_third_party
from src.runtime.tracking import TrackingError, experiment_name, log_config, make_logger, tracking_uri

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
    console = RunConsole(checkpoint_dir.parent / "train.log") if hasattr(logger, "experiment") else None
    try:
        result = _fit_run(cfg, module, datamodule, logger, checkpoint_dir, guard, callbacks, ckpt_path, console)
    except BaseException as exc:
        if console is not None:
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
        _raise_stop_or_failure(exc, logger, guard, faults, cfg.trainer.total_steps)
    else:
        failed = False
    finally:
        if trainer is not None and trainer.is_global_zero:  # no rank outlives rank zero
            stop_launched_ranks(trainer, grace_s=0 if failed else 60)
    return {"run_id": logger.run_id, "experiment_id": logger.experiment_id,
            "checkpoint_dir": faults.checkpoint_dir,  # rank zero's folder (DDP broadcast)
            "env_steps": datamodule.env_steps,
            "metrics": {k: float(v) for k, v in trainer.callback_metrics.items()}}


def _raise_stop_or_failure(exc: BaseException, logger, guard, faults, total_steps: int | None = None) -> None:
    """Mark the run for what ended trainer.fit, and raise it as this project's exception."""
    if isinstance(exc, NonFiniteError):
        _set_status(logger, "FAILED", failure=exc)
        raise exc
    if isinstance(exc, StoreLost):  # nothing can be marked in a store that failed
        raise StoreLost(exc.uri, exc.cause, faults.last_checkpoint, this_python()) from None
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
    stop = TrainingInterrupted(signum, logger.run_id, faults.saved_env_steps, faults.last_checkpoint, total_steps)
    _set_status(logger, "KILLED", interrupted=stop, resume_checkpoint=stop.checkpoint or "")
    raise stop from None


def train(cfg: DictConfig, callbacks=()) -> dict:
    """Train one run; returns its MLflow run id, checkpoint folder and last logged metrics."""
    quiet_third_party()
    uri = tracking_uri(cfg)
    cfg, module, datamodule, from_config, extra_params = prepare_run(cfg, uri)  # checks first: a bad store fails in seconds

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
                logger.log_hyperparams({"model.num_parameters": num_parameters, **extra_params})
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
    quiet_third_party()
    plan = plan_resume(target, config, overrides)  # every check; nothing created yet

    cfg = plan.cfg
    cfg, module, datamodule, from_config, _ = prepare_run(cfg, plan.tracking_uri)  # as a fresh run's (params are a fresh run's)
    callbacks = [*from_config, *callbacks]
    with SignalGuard() as guard, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"Checkpoint directory .* exists and is not empty")
        logger = make_logger(cfg, run_id=plan.run_id, uri=plan.tracking_uri) if rank_zero_only.rank == 0 \
            else OtherRankRun(plan.run_id)
        _set_status(logger, "RUNNING", strict=True, resumed_from=plan.checkpoint, resumed_at_env_steps=plan.env_steps,
                    resumes=plan.resumes + 1, **{"resume.total_steps": cfg.trainer.total_steps})
        _clear_stop_tags(logger)
        return _fit(cfg, module, datamodule, logger, plan.checkpoint.parent, guard, callbacks,
                    ckpt_path=str(plan.checkpoint))


STOP_TAGS = ("failure", "interrupted", "resume_checkpoint", "sweep_failure")  # why the last attempt stopped


def _clear_stop_tags(logger) -> None:
    """A resumed run drops the tags of its last attempt's stop (`resumes` and `resumed_from` keep the count),
    so that a run that then finishes carries no stale failure."""
    if not hasattr(logger, "experiment"):
        return  # a non-zero DDP rank: rank zero owns the run
    client = logger.experiment
    for key in set(STOP_TAGS) & set(client.get_run(logger.run_id).data.tags):
        client.delete_tag(logger.run_id, key)


def exit_code(exc: BaseException) -> tuple[int, str] | None:
    """(exit code, the CLI's last line) for a run's known ends, None for an unexpected exception:
    stopped by a signal (130/143), non-finite (3), a lost DDP rank (4), a failed A3C worker (5)."""
    if isinstance(exc, TrainingInterrupted):
        return exc.exit_code, f"stopped: {exc}"
    if isinstance(exc, NonFiniteError):
        return 3, f"error: {exc}"
    if isinstance(exc, StoreLost):
        return exc.exit_code, f"error: {exc}"
    if isinstance(exc, (CollectiveFailure, WorkerFailure)):
        return exc.exit_code, f"error: {exc}"
    return None


def is_rank_zero() -> bool:
    """Whether this process is rank zero (which reports for the run)."""
    return rank_zero_only.rank == 0
