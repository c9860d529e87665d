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


@dataclass(frozen=True)
class EnvSpec:
    num_actions: int
    obs_shape: tuple                # or a dict name -> shape, for dict observations
    supports_cloning: bool = False  # get_state / set_state / set_state_tiled (Monte Carlo true values)
    obs_dtype: object = "uint8"     # numpy dtype string, or a dict name -> dtype string
    episode_fields: tuple = ()      # numeric keys the family adds to its episode records (logged as means)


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

    @classmethod
    def missing_data(cls, env) -> str | None:
        """The config key of a data folder the family reads and `env` lacks (the first run makes
        it), else None: nothing to read."""
        return None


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


# ---- env-state snapshots (get_state / set_state), whose values are arrays or dicts of arrays ---
def state_rows(state: dict, idx) -> dict:
    """The snapshot of envs `idx` (copies); `rng` (a generator state, not per env) is dropped."""
    take = lambda v: {k: x[idx].copy() for k, x in v.items()} if isinstance(v, dict) else v[idx].copy()  # noqa: E731
    return {k: take(v) for k, v in state.items() if k != "rng"}


def state_repeat(state: dict, repeats: int) -> dict:
    """Each env's snapshot repeated `repeats` times (env-major), without the RNG."""
    rep = lambda v: np.repeat(v, repeats, axis=0)  # noqa: E731
    return {k: ({n: rep(x) for n, x in v.items()} if isinstance(v, dict) else rep(v))
            for k, v in state.items() if k != "rng"}


def state_assign(dst: dict, idx, src: dict) -> None:
    """dst[k][idx] = src[k][idx] for every key (dict values key by key), in place."""
    for k, v in dst.items():
        if isinstance(v, dict):
            for n in v:
                v[n][idx] = src[k][n][idx]
        else:
            v[idx] = src[k][idx]
