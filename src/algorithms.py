"""The one place that maps algo.name to its LightningModule (train, resume and tests use it)."""
from __future__ import annotations

from omegaconf import DictConfig, OmegaConf


def build_module(cfg: DictConfig):
    """PPOModule for algo.name=ppo, A2CModule (synchronous A3C) for a2c, from a validated config."""
    if cfg.algo.name == "a2c":
        from src.a2c import A2CModule as Module
    else:
        from src.ppo import PPOModule as Module
    return Module(OmegaConf.to_container(cfg, resolve=True))
