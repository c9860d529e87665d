"""Advantage variance E[psi^2] and value error E[(R - V_hat)^2] over the rollout (Eq. 3-5), per level.

psi is the raw GAE advantage (before PPO's per-minibatch normalization). R is the empirical
discounted return (GAE with lambda = 1, bootstrapped only where the rollout is cut): with the
lambda-return instead, R - V_hat would equal psi and the two numbers would coincide. Both are in
the units of the normalized rewards the critic is trained on.
"""
from __future__ import annotations

import torch

from src.diagnostics.base import DiagnosticCallback
from src.rollout.returns import gae


class LevelAccumulator:
    """Running per-level sums keyed by level_seed (the scene identity M)."""

    def __init__(self, names: tuple):
        self.names = names
        self.sums: dict = {}

    def add(self, level_seed: torch.Tensor, **values: torch.Tensor) -> None:
        levels, inverse = torch.unique(level_seed.flatten(), return_inverse=True)
        counts = torch.bincount(inverse, minlength=len(levels)).double()
        per = {n: torch.zeros(len(levels), dtype=torch.float64).index_add_(0, inverse, values[n].flatten().double())
               for n in self.names}
        for j, level in enumerate(levels.tolist()):
            row = self.sums.setdefault(level, [0.0] * (1 + len(self.names)))
            row[0] += counts[j].item()
            for k, n in enumerate(self.names):
                row[k + 1] += per[n][j].item()

    def rows(self) -> list:
        """[level_seed, count, mean of each name], sorted by level."""
        return [[level, int(row[0]), *[v / row[0] for v in row[1:]]] for level, row in sorted(self.sums.items())]

    def reset(self) -> None:
        self.sums = {}


class AdvantageVarianceCallback(DiagnosticCallback):
    def __init__(self, every_n_updates: int = 50):
        super().__init__(every_n_updates)
        self.levels = LevelAccumulator(("advantage_variance", "value_error"))

    def measure(self, trainer, pl_module) -> None:
        psi2, verr, adv = [], [], []
        for seg in pl_module.rollout.segments:
            s = seg.storage
            _, mc_returns = gae(s.reward, s.value, s.first, seg.next_value, s.next_first, pl_module.cfg.algo.gamma, 1.0)
            psi2.append((s.advantages ** 2).flatten())
            verr.append(((mc_returns - s.value) ** 2).flatten())
            adv.append(s.advantages.flatten())
            self.levels.add(s.level_seed, advantage_variance=psi2[-1], value_error=verr[-1])
        self.log_metrics(pl_module, {"diagnostics/advantage_variance": torch.cat(psi2).mean(),
                                     "diagnostics/value_error": torch.cat(verr).mean(),
                                     "diagnostics/advantage_mean": torch.cat(adv).mean()})
        if self.due(trainer):
            self.dump(trainer)

    def dump(self, trainer) -> None:
        """Per-level table over the updates since the last dump."""
        self.log_csv(trainer, self.levels.rows(), ["level_seed", "steps", "advantage_variance", "value_error"],
                     f"diagnostics/per_level/variance_{self.tag(trainer)}.csv")
        self.levels.reset()

    def finish(self, trainer, pl_module) -> None:
        if self.levels.sums:
            self.dump(trainer)
