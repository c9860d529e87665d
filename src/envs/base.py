"""The vectorized-environment interface the rollout DataModule drives.

Every env family (Procgen here; other multi-scene families plug in the same way) returns, per
step, the next observation (uint8 NHWC), the reward, `first` (the observation starts a new
episode), the `level_seed` of the scene each observation belongs to (the MDP identity M), and
the episodes that just finished, with their undiscounted return, length and level.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np
from omegaconf import DictConfig


@dataclass(frozen=True)
class EnvSpec:
    num_actions: int
    obs_shape: tuple                # or a dict name -> shape, for dict observations
    supports_cloning: bool = False  # get_state/set_state, for Monte Carlo true values
    obs_dtype: object = "uint8"     # numpy dtype string, or a dict name -> dtype string


@dataclass
class StepResult:
    obs: np.ndarray            # [B, H, W, C] uint8
    reward: np.ndarray         # [B] float32, the reward of the action just taken
    first: np.ndarray          # [B] bool, obs is the first of a new episode
    level_seed: np.ndarray     # [B] int64, scene of obs
    episodes: list = field(default_factory=list)  # dicts: return, length, level_seed, env


class VecEnv(ABC):
    num_envs: int
    spec: EnvSpec

    @abstractmethod
    def observe(self) -> StepResult:
        """The current observation batch, without stepping."""

    @abstractmethod
    def step(self, actions: np.ndarray) -> StepResult:
        """Apply one action per env; auto-resets finished episodes."""

    def close(self) -> None:
        pass


class EpisodeTracker:
    """Undiscounted per-env return and length, reported when an episode ends."""

    def __init__(self, num_envs: int):
        self.returns = np.zeros(num_envs, dtype=np.float64)
        self.lengths = np.zeros(num_envs, dtype=np.int64)

    def update(self, reward: np.ndarray, first_next: np.ndarray, level_of_step: np.ndarray) -> list:
        self.returns += reward
        self.lengths += 1
        done = np.flatnonzero(first_next)
        episodes = [{"return": float(self.returns[i]), "length": int(self.lengths[i]),
                     "level_seed": int(level_of_step[i]), "env": int(i)} for i in done]
        self.returns[done] = 0.0
        self.lengths[done] = 0
        return episodes


def env_spec(cfg: DictConfig) -> EnvSpec:
    if cfg.env.name == "procgen":
        from src.envs.procgen import PROCGEN_SPEC
        return PROCGEN_SPEC
    if cfg.env.name == "multiscene":
        from src.envs.multiscene import MULTISCENE_SPEC
        return MULTISCENE_SPEC
    if cfg.env.name == "navigation":
        from src.envs.navigation import navigation_spec
        return navigation_spec(cfg.env.navigation)
    raise ValueError(f"env.name={cfg.env.name!r} is not a known environment family")


def make_env(cfg: DictConfig, split: str = "train", num_envs: int | None = None,
             seed_offset: int = 0) -> VecEnv:
    """split: 'train' (the training levels) or 'test' (unseen levels outside that range);
    navigation also has 'val' (its scenes are split train / val / test by room type)."""
    if cfg.env.name == "navigation":
        from src.envs.navigation import NavigationVecEnv
        if split not in ("train", "val", "test"):
            raise ValueError(f"split={split!r}: choose train, val or test")
        return NavigationVecEnv.from_config(cfg, split, num_envs, seed_offset)
    if split not in ("train", "test"):
        raise ValueError(f"split={split!r}: choose train or test")
    if cfg.env.name == "procgen":
        from src.envs.procgen import ProcgenVecEnv
        return ProcgenVecEnv.from_config(cfg, split, num_envs, seed_offset)
    if cfg.env.name == "multiscene":
        from src.envs.multiscene import MultiSceneVecEnv
        return MultiSceneVecEnv.from_config(cfg, split, num_envs, seed_offset)
    raise ValueError(f"env.name={cfg.env.name!r} is not a known environment family")
