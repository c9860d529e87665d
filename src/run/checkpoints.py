"""Reading and checking the checkpoints `src.train` writes, for evaluation and for resuming.

Every problem (missing, truncated or corrupt file, a foreign checkpoint, weights that do not fit
the checkpoint's own model config, non-finite weights) is a `CheckpointError` with a one-line
message, raised before anything is created or overwritten. The RNG helpers store and restore the
torch, numpy and python generators inside Lightning checkpoints.
"""
from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from src.errors import ConfigError
from src.config.schema import RunConfig
from src.config.validation import validate

# What a resume needs beyond the weights: Lightning's optimizer and loop states, the DataModule's
# env-step count and reward normalizer, the MLflow run to reopen and the RNG states.
RESUME_KEYS = ("optimizer_states", "loops", "mlflow", "rng")
# Lightning keeps a DataModule's state under its class name: the rollout's, or A3C's workers'.
DATAMODULE_KEYS = ("RolloutDataModule", "WorkerDataModule")
# The sections that define a run; a resume with --config must agree with the checkpoint on them.
IDENTITY_SECTIONS = ("seed", "env", "model", "algo")


class CheckpointError(ConfigError):
    """A checkpoint that cannot be used; the message is one line naming the file."""


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:300] if text else type(exc).__name__


def _load_error(exc: BaseException) -> str:
    """torch.load's reason in a few words (its messages run to paragraphs)."""
    text = " ".join(str(exc).split())
    if "WeightsUnpickler error:" in text:  # weights_only refused something: the reason follows the marker
        reason = text.split("WeightsUnpickler error:", 1)[1].split(" Check the documentation")[0].strip()
        return f"{type(exc).__name__}: {reason[:200] or 'unsupported content'}"
    return f"{type(exc).__name__}: {text.split('. ')[0][:200]}" if text else type(exc).__name__


def read_checkpoint(path: Path, for_resume: bool = False) -> dict:
    """The checkpoint dict, after checking it is a complete checkpoint written by src.train."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint '{path}' does not exist")
    try:
        # weights_only: what Lightning's own resume uses, and no code runs from the file
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, garbage bytes, an empty file, a foreign pickle
        raise CheckpointError(f"checkpoint '{path}' cannot be read as a PyTorch checkpoint "
                              f"(truncated or corrupt?): {_load_error(exc)}") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("hyper_parameters"), dict) \
            or "cfg" not in ckpt["hyper_parameters"] or not isinstance(ckpt.get("state_dict"), dict):
        raise CheckpointError(f"checkpoint '{path}' was not written by src.train "
                              "(it lacks hyper_parameters.cfg or state_dict)")
    if for_resume:
        missing = [k for k in RESUME_KEYS if k not in ckpt]
        if not any(k in ckpt for k in DATAMODULE_KEYS):
            missing.append("RolloutDataModule")
        if missing:
            raise CheckpointError(f"checkpoint '{path}' cannot be resumed: it lacks {', '.join(missing)} "
                                  "(written by an older version, or weights only)")
        dm, run = datamodule_state(ckpt), ckpt["mlflow"]
        if not isinstance(dm, dict) or not isinstance(dm.get("env_steps"), int) or dm["env_steps"] < 0:
            raise CheckpointError(f"checkpoint '{path}' has no valid RolloutDataModule.env_steps")
        if not isinstance(run, dict) or not run.get("run_id") or not run.get("tracking_uri"):
            raise CheckpointError(f"checkpoint '{path}' does not name its MLflow run (mlflow.run_id, tracking_uri)")
    return ckpt


def datamodule_state(ckpt: dict) -> dict:
    """The DataModule's saved state (env_steps, the reward normalizer), {} if there is none."""
    return next((ckpt[k] for k in DATAMODULE_KEYS if k in ckpt), {})


def checkpoint_config(ckpt: dict, path: Path) -> DictConfig:
    """The checkpoint's run config, merged into today's schema and validated."""
    saved = dict(ckpt["hyper_parameters"]["cfg"])
    debug = saved.pop("debug", None)  # the test hooks of older versions, now trainer.callbacks
    if isinstance(debug, dict) and debug.get("inject_nan_at_update") is not None:
        raise CheckpointError(f"checkpoint '{path}' was written with a planted NaN (debug.inject_nan_at_update); "
                              "it is a test artifact, not a run to continue")
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(RunConfig), saved)
        validate(cfg)
    except ConfigError as exc:
        raise CheckpointError(f"checkpoint '{path}' holds a config this version rejects: {exc}") from None
    except Exception as exc:
        raise CheckpointError(f"checkpoint '{path}' holds a config this version rejects: {_first_line(exc)}") from None
    return cfg


def check_weights(ckpt: dict, cfg: DictConfig, path: Path):
    """An agent built from `cfg` with the checkpoint's weights (strict); the weights must be finite."""
    from src.models.build import build_agent  # here: models import the env registry, which is heavy

    prefix = "agent."
    weights = {k[len(prefix):]: v for k, v in ckpt["state_dict"].items() if k.startswith(prefix)}
    bad = [k for k, v in weights.items()
           if torch.is_tensor(v) and v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"checkpoint '{path}' has non-finite weights ({bad[0]}, {len(bad)} tensors)")
    agent = build_agent(cfg)
    try:
        agent.load_state_dict(weights)
    except RuntimeError as exc:
        detail = " ".join(str(exc).split())
        detail = detail.split(":", 1)[1].strip() if ":" in detail else detail
        detail = detail.split(". ")[0].replace("copying a param with shape ", "checkpoint ") \
            .replace(" from checkpoint, the shape in current model is ", " vs config's ")
        raise CheckpointError(f"checkpoint '{path}' weights do not fit its config's model "
                              f"(model.critic={cfg.model.critic}, model.num_basis={cfg.model.num_basis}, "
                              f"model.hidden_size={cfg.model.hidden_size}): {detail[:240]}") from None
    return agent


def load_checkpoint(path: Path):
    """(cfg, agent in eval mode, checkpoint dict) from a checkpoint written by `src.train`."""
    ckpt = read_checkpoint(path)
    cfg = checkpoint_config(ckpt, path)
    agent = check_weights(ckpt, cfg, path)
    agent.eval()
    return cfg, agent, ckpt


def config_differences(expected: DictConfig, actual: DictConfig, sections=IDENTITY_SECTIONS) -> list:
    """'key: a != b' for the dotted keys under `sections` where the two configs disagree."""
    def flat(cfg):
        out, data = {}, OmegaConf.to_container(cfg, resolve=True)

        def walk(node, prefix):
            for key, value in node.items():
                if isinstance(value, dict):
                    walk(value, f"{prefix}{key}.")
                else:
                    out[f"{prefix}{key}"] = value
        walk({k: data[k] for k in sections if k in data}, "")
        return out

    a, b = flat(expected), flat(actual)
    return [f"{k}: {a.get(k)!r} != {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
