"""What one rollout collection produced: the typed record callbacks read, as `pl_module.rollout`."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from src.rollout.storage import RolloutStorage


@dataclass
class Rollout:
    """The latest rollout of one rank. `storage` holds the T x B transitions with their GAE
    advantages and returns and the critic's extras (logits, alpha, mu); `episodes` the episodes
    that finished during it (dicts: return, length, level_seed, env, and what the env family adds,
    e.g. navigation's success); `next_value` is V_hat(o_T), the bootstrap; `env_steps` counts this
    worker's env steps once the rollout is done. Valid until the next rollout overwrites storage."""
    storage: RolloutStorage
    episodes: list
    next_value: torch.Tensor
    seconds: float          # wall time of the collection (env stepping included)
    env_seconds: float      # of which inside env.step
    env_steps: int

    @property
    def num_steps(self) -> int:
        """Env steps in this rollout (T x B)."""
        return self.storage.num_steps * self.storage.num_envs
