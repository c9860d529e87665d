"""Vectorized multi-scene environments behind one interface (`VecEnv` in base.py), and their registry.

Each env family is an entry of the family table (src/config/families.py) and a module with
`spec(env) -> EnvSpec` and a VecEnv class with `from_config(env, split, num_envs, seed, render,
local_ranks)` and `view(i)` (what a picture of env i's state is drawn from:
src/diagnostics/pictures.py). `make_env` is the one place that picks the family,
checks the split, fills the default env count and derives the seed (`env_seed`); a family sees
only the run's `env` section.
"""
from __future__ import annotations

from importlib import import_module

from omegaconf import OmegaConf

from src.config.families import family_spec
from src.envs.base import EnvSpec, VecEnv

SPLIT_SEEDS = {"train": 0, "val": 300, "test": 500}


def family_class(env) -> type:
    """The VecEnv class of the env family of `env` (a run's `env` section), imported here."""
    module, cls = family_spec(env).vec_env.split(":")
    return getattr(import_module(module), cls)


def env_seed(cfg, split: str, seed_offset: int = 0) -> int:
    """The one seed formula: run seed x 1000, plus the caller's offset (the DDP rank for training
    envs, the evaluation round, a diagnostic's own stream), plus the split's (train 0, val 300,
    test 500), so that no two env batches of a run share a stream by accident."""
    return cfg.seed * 1000 + seed_offset + SPLIT_SEEDS[split]


def env_spec(env) -> EnvSpec:
    """The spec (actions, observations, episode fields, cloning) of the env family of `env` (a run's
    `env` section), for its settings."""
    return import_module(family_spec(env).vec_env.split(":")[0]).spec(env)


def eval_splits(cfg) -> tuple:
    """The splits evaluation reports: val and test where the family has a val split, else train and test."""
    splits = family_spec(cfg).splits
    return ("val", "test") if "val" in splits else ("train", "test")


def make_env(cfg, split: str = "train", num_envs: int | None = None, seed_offset: int = 0,
             render: bool = False) -> VecEnv:
    """split: 'train' (the training levels/scenes), 'test' (unseen ones outside that range), and
    'val' where the family has one (navigation). num_envs defaults to env.num_envs for training
    and eval.num_envs otherwise. `render`: the env's `view` shows its large picture (Procgen's
    512x512 render; the other families draw theirs from the state, so it changes nothing there)."""
    splits = family_spec(cfg).splits
    if split not in splits:
        raise ValueError(f"split={split!r}: choose {', '.join(splits[:-1])} or {splits[-1]}")
    if num_envs is None:
        num_envs = cfg.env.num_envs if split == "train" else cfg.eval.num_envs
    return family_class(cfg.env).from_config(cfg.env, split, num_envs, env_seed(cfg, split, seed_offset), render=render,
                              local_ranks=OmegaConf.select(cfg, "trainer.devices", default=1))
