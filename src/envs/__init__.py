"""Vectorized multi-scene environments behind one interface (`VecEnv` in base.py), and their registry.

Each env family is a module with `spec(cfg) -> EnvSpec` and a VecEnv class with
`from_config(cfg, split, num_envs, seed[, render])` and `view(i)` (what a picture of env i's
state is drawn from: src/diagnostics/pictures.py). `make_env` is the one place that picks the family,
checks the split, fills the default env count and derives the seed (`env_seed`).
"""
from __future__ import annotations

from importlib import import_module

from src.envs.base import EnvSpec, VecEnv

# env.name -> (module, VecEnv class, its splits)
FAMILIES = {
    "procgen": ("src.envs.procgen", "ProcgenVecEnv", ("train", "test")),
    "multiscene": ("src.envs.multiscene", "MultiSceneVecEnv", ("train", "test")),
    "navigation": ("src.envs.navigation", "NavigationVecEnv", ("train", "val", "test")),
}
SPLIT_SEEDS = {"train": 0, "val": 300, "test": 500}


def _family(cfg):
    if cfg.env.name not in FAMILIES:
        raise ValueError(f"env.name={cfg.env.name!r} is not a known environment family; "
                         f"choose one of: {', '.join(FAMILIES)}")
    return FAMILIES[cfg.env.name]


def env_seed(cfg, split: str, seed_offset: int = 0) -> int:
    """The one seed formula: run seed x 1000, plus the caller's offset (the DDP rank for training
    envs, the evaluation round, a diagnostic's own stream), plus the split's (train 0, val 300,
    test 500), so that no two env batches of a run share a stream by accident."""
    return cfg.seed * 1000 + seed_offset + SPLIT_SEEDS[split]


def env_spec(cfg) -> EnvSpec:
    return import_module(_family(cfg)[0]).spec(cfg)


def eval_splits(cfg) -> tuple:
    """The splits evaluation reports: val and test where the family has a val split, else train and test."""
    splits = _family(cfg)[2]
    return ("val", "test") if "val" in splits else ("train", "test")


def make_env(cfg, split: str = "train", num_envs: int | None = None, seed_offset: int = 0,
             render: bool = False) -> VecEnv:
    """split: 'train' (the training levels/scenes), 'test' (unseen ones outside that range), and
    'val' where the family has one (navigation). num_envs defaults to env.num_envs for training
    and eval.num_envs otherwise. `render`: the env's `view` shows its large picture (Procgen's
    512x512 render; the other families draw theirs from the state, so it changes nothing there)."""
    module, cls, splits = _family(cfg)
    if split not in splits:
        raise ValueError(f"split={split!r}: choose {', '.join(splits[:-1])} or {splits[-1]}")
    if num_envs is None:
        num_envs = cfg.env.num_envs if split == "train" else cfg.eval.num_envs
    return getattr(import_module(module), cls).from_config(cfg, split, num_envs, env_seed(cfg, split, seed_offset),
                                                           render=render)
