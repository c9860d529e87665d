"""The algorithms (ActorCriticModule subclasses), losses and returns; `build_module` maps algo.name
to its LightningModule through the table of algorithm facts (src/config/algorithms.py), which
train, resume and tests use."""
from __future__ import annotations

from importlib import import_module

from omegaconf import DictConfig

from src.config.algorithms import ALGORITHMS


def module_class(name: str):
    path, cls = ALGORITHMS[name].module.split(":")
    return getattr(import_module(path), cls)


def build_module(cfg: DictConfig):
    """The LightningModule of cfg.algo.name (PPO; A2C, the synchronous A3C), from a validated config."""
    return module_class(cfg.algo.name)(cfg)
