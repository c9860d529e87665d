"""Planning a resume: find and check the checkpoint and its MLflow run before anything is touched.

The checkpoint's own config is the run's config. Overrides may change only the budget
(`trainer.total_steps`); any other override must agree with the checkpoint (with `--resume last`
they select the run: `seed=3`, `logger.tracking_uri=...`). `plan_resume` raises a one-line
`ConfigError` (or `CheckpointError` / `TrackingError`) for anything that would make the resumed
run inconsistent: a corrupt or foreign checkpoint, a changed key, a model config that differs
from `--config`'s, a missing run, or a checkpoint older than the run's logged history (resuming
it would log duplicate steps).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mlflow.tracking import MlflowClient
from omegaconf import DictConfig, OmegaConf

from src.config import load_config, merge_overrides
from src.config.validation import validate
from src.errors import ConfigError
from src.run.checkpoints import (
    CheckpointError,
    check_weights,
    checkpoint_config,
    config_differences,
    datamodule_state,
    read_checkpoint,
)
from src.runtime.tracking import TrackingError, check_tracking_uri, experiment_name, store_exists, tracking_uri

RESUME_OVERRIDES = ("trainer.total_steps",)  # the budget; anything else would change the run
HISTORY_METRIC = "losses/policy"             # logged once per update at the env-step count


@dataclass
class ResumePlan:
    cfg: DictConfig
    checkpoint: Path
    run_id: str
    tracking_uri: str
    env_steps: int
    resumes: int


def apply_overrides(cfg: DictConfig, overrides) -> DictConfig:
    """The checkpoint's config with the budget override applied; other overrides must be no-ops."""
    merged = merge_overrides(cfg.copy(), overrides)
    for item in overrides or []:
        key = item.split("=", 1)[0].strip()
        if key not in RESUME_OVERRIDES and OmegaConf.select(merged, key) != OmegaConf.select(cfg, key):
            raise ConfigError(f"with --resume only {', '.join(k + '=N' for k in RESUME_OVERRIDES)} may change "
                              f"(the run's config comes from its checkpoint); '{item}' differs from the "
                              f"checkpoint's {key}={OmegaConf.select(cfg, key)!r}")
    validate(merged)
    return merged


def find_last_checkpoint(cfg: DictConfig) -> Path:
    """last.ckpt of the newest run of cfg's experiment, variant and seed that has one."""
    uri, name = tracking_uri(cfg), experiment_name(cfg)
    what = f"experiment '{name}' (variant {cfg.model.critic}, seed {cfg.seed}) in {uri}"
    if not store_exists(uri):  # opening it would create an empty store: a refused resume leaves nothing
        raise ConfigError(f"--resume last: no {what}: the store does not exist (logger.tracking_uri picks another)")
    check_tracking_uri(uri)
    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name(name)
    if experiment is None:
        raise ConfigError(f"--resume last: no {what}")
    runs = client.search_runs([experiment.experiment_id], max_results=200, order_by=["attributes.start_time DESC"],
                              filter_string=f"tags.variant = '{cfg.model.critic}' and tags.seed = '{cfg.seed}'")
    for run in runs:
        folder = run.data.tags.get("checkpoint_dir")
        if folder and (Path(folder) / "last.ckpt").is_file():
            return Path(folder) / "last.ckpt"
    raise ConfigError(f"--resume last: no run of {what} has a checkpoint ({len(runs)} runs searched)")


def plan_resume(target: str, config: str | None = None, overrides=()) -> ResumePlan:
    located = load_config(config, overrides) if config else None
    if target == "last":
        if located is None:
            raise ConfigError("--resume last needs --config NAME (to find that config's newest run)")
        path = find_last_checkpoint(located)
    else:
        path = Path(target)
    path = path.resolve() if path.exists() else path
    ckpt = read_checkpoint(path, for_resume=True)
    cfg = checkpoint_config(ckpt, path)
    check_weights(ckpt, cfg, path)
    if located is not None:
        diffs = config_differences(located, cfg, sections=("model",))
        if diffs:
            raise CheckpointError(f"checkpoint '{path}' has a different model config than '{config}' "
                                  f"({'; '.join(diffs[:3])}); pass the run's overrides or --resume PATH alone")
    cfg = apply_overrides(cfg, overrides)
    OmegaConf.set_readonly(cfg, True)
    env_steps = datamodule_state(ckpt)["env_steps"]
    if env_steps >= cfg.trainer.total_steps:
        raise ConfigError(f"checkpoint '{path}' is at env step {env_steps}, which already reaches "
                          f"trainer.total_steps={cfg.trainer.total_steps}; pass a larger trainer.total_steps=N")
    uri, run_id = ckpt["mlflow"]["tracking_uri"], ckpt["mlflow"]["run_id"]
    try:
        check_tracking_uri(uri)
    except TrackingError as exc:
        raise TrackingError(f"checkpoint '{path}' logs to run {run_id}, but: {exc}") from None
    if not store_exists(uri):
        # a client would create an empty store there: a refused resume must leave nothing behind
        raise CheckpointError(f"checkpoint '{path}' belongs to MLflow run {run_id} in {uri}, a store that does not "
                              "exist (moved? put the store, or a link to it, back at that path)")
    client = MlflowClient(uri)
    try:
        run = client.get_run(run_id)
    except Exception:
        run = None
    if run is None or run.info.lifecycle_stage != "active":
        raise CheckpointError(f"checkpoint '{path}' belongs to MLflow run {run_id}, which {uri} does not have "
                              "(or it was deleted)")
    logged = [m.step for m in client.get_metric_history(run_id, HISTORY_METRIC)]
    if logged and max(logged) > env_steps:
        raise CheckpointError(f"checkpoint '{path}' is at env step {env_steps} but run {run_id} already logged "
                              f"up to step {max(logged)}; resume from its newest checkpoint (last.ckpt)")
    resumes = run.data.tags.get("resumes", "0")
    return ResumePlan(cfg, path, run_id, uri, env_steps, int(resumes) if resumes.isdigit() else 0)
