"""The algorithms (ActorCriticModule subclasses), losses and returns; `build_module` maps
algo.name to its LightningModule (train, resume and tests use it)."""
from __future__ import annotations

from importlib import import_module

from omegaconf import DictConfig, OmegaConf

# algo.name -> "module:class"; imported only when built (the config checks import this file)
ALGORITHMS = {"ppo": "src.algos.ppo:PPOModule", "a2c": "src.algos.a2c:A2CModule",
              "a3c": "src.algos.a3c:A3CModule", "savn": "src.algos.savn:SAVNModule"}


def module_class(name: str):
    path, cls = ALGORITHMS[name].split(":")
    return getattr(import_module(path), cls)


def build_module(cfg: DictConfig):
    """The LightningModule of cfg.algo.name (PPO; A2C, the synchronous A3C), from a validated config."""
    return module_class(cfg.algo.name)(OmegaConf.to_container(cfg, resolve=True))
