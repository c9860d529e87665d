"""Cluster probabilities of the dynamic critic (Eq. 8-9): alpha, confusion delta, contribution rho (§7.3).

delta(s_t, tau) = 1 / (N_b sum_i alpha_i^2), in [1/N_b, 1]: 1 for a uniform alpha (full
confusion), 1/N_b for a one-hot alpha. rho_i(tau) = (1/T) sum_t delta_t alpha_{i,t} over an episode.
"""
from __future__ import annotations

from collections import deque

import numpy as np
import torch

import src.diagnostics.figures as figures
from src.diagnostics.base import DiagnosticCallback
from src.diagnostics.variance import LevelAccumulator


def confusion(alpha: torch.Tensor) -> torch.Tensor:
    """delta over the last dim of alpha."""
    return 1.0 / (alpha.shape[-1] * (alpha ** 2).sum(-1))


def alpha_entropy(alpha: torch.Tensor) -> torch.Tensor:
    return -(alpha * torch.log(alpha.clamp_min(1e-12))).sum(-1)


def contribution(alpha_episode: torch.Tensor) -> torch.Tensor:
    """rho [N_b] of one episode, from its alpha [T, N_b]."""
    return (confusion(alpha_episode).unsqueeze(-1) * alpha_episode).mean(0)


class EpisodeContributions:
    """Accumulates sum_t delta_t alpha_t per env across rollouts; emits rho when an episode ends.

    At the start of training every env starts a fresh episode; after a resume, an env's first
    episode counts from the first tracked step. The first `keep_envs` envs also keep their alpha
    history, for the per-episode figures.
    """

    def __init__(self, num_envs: int, num_basis: int, keep_envs: int, keep_episodes: int):
        self.sum = torch.zeros(num_envs, num_basis, dtype=torch.float64)
        self.steps = torch.zeros(num_envs, dtype=torch.long)
        self.keep_envs = keep_envs
        self.history = [[] for _ in range(keep_envs)]
        self.recent = deque(maxlen=keep_episodes)

    def update(self, alpha: torch.Tensor, first: torch.Tensor, next_first: torch.Tensor,
               level_seed: torch.Tensor) -> list:
        """alpha [T, B, N_b], first [T, B], next_first [B], level_seed [T, B] -> [(level, rho)]."""
        T = alpha.shape[0]
        ends = torch.cat([first[1:], next_first.unsqueeze(0)], 0)  # step t is the last of its episode
        weighted = (confusion(alpha).unsqueeze(-1) * alpha).double()
        done = []
        for t in range(T):
            self.sum += weighted[t]
            self.steps += 1
            for b in range(self.keep_envs):
                self.history[b].append(alpha[t, b])
            for b in torch.nonzero(ends[t]).flatten().tolist():
                level = int(level_seed[t, b])
                done.append((level, (self.sum[b] / self.steps[b]).float()))
                if b < self.keep_envs:
                    self.recent.append({"alpha": torch.stack(self.history[b]).numpy(), "level_seed": level})
                    self.history[b] = []
                self.sum[b] = 0.0
                self.steps[b] = 0
        return done

    def samples(self, current_level: torch.Tensor) -> list:
        """Recent complete episodes, topped up with the kept envs' episodes still in progress."""
        episodes = list(self.recent)
        for b in range(self.keep_envs):
            if len(episodes) >= self.recent.maxlen:
                break
            if self.history[b]:
                episodes.append({"alpha": torch.stack(self.history[b]).numpy(),
                                 "level_seed": int(current_level[b]), "in_progress": True})
        return episodes


class ClusterCallback(DiagnosticCallback):
    def __init__(self, num_basis: int, every_n_updates: int = 50, sample_episodes: int = 4):
        super().__init__(every_n_updates)
        self.num_basis = num_basis
        self.sample_episodes = sample_episodes
        self.tracker = None
        self.rho_levels = LevelAccumulator(tuple(f"rho_{i}" for i in range(num_basis)))
        self.deltas = []

    def measure(self, trainer, pl_module) -> None:
        s = pl_module.rollout.storage
        alpha, mu = s.extras["alpha"], s.extras["mu"]
        delta = confusion(alpha)
        metrics = {f"diagnostics/alpha/{i}": alpha[..., i].mean() for i in range(self.num_basis)}
        metrics.update({"diagnostics/alpha_entropy": alpha_entropy(alpha).mean(),
                        "diagnostics/confusion": delta.mean(),
                        "diagnostics/mu_std": mu.std(-1).mean(),
                        "diagnostics/mu_range": (mu.max(-1).values - mu.min(-1).values).mean()})
        if self.tracker is None:
            self.tracker = EpisodeContributions(s.num_envs, self.num_basis,
                                                min(self.sample_episodes, s.num_envs), self.sample_episodes)
        finished = self.tracker.update(alpha, s.first, s.next_first, s.level_seed)
        if finished:
            rho = torch.stack([r for _, r in finished])
            metrics.update({f"diagnostics/contribution/{i}": rho[:, i].mean() for i in range(self.num_basis)})
            self.rho_levels.add(torch.tensor([lvl for lvl, _ in finished]),
                                **{f"rho_{i}": rho[:, i] for i in range(self.num_basis)})
        self.log_metrics(pl_module, metrics)
        self.deltas.append(delta.flatten().numpy())
        if self.due(trainer):
            self.dump(trainer, pl_module)

    def dump(self, trainer, pl_module) -> None:
        tag = self.tag(trainer)
        rows = self.rho_levels.rows()
        self.log_csv(trainer, rows, ["level_seed", "episodes"] + [f"rho_{i}" for i in range(self.num_basis)],
                     f"diagnostics/per_level/contribution_{tag}.csv")
        episodes = self.tracker.samples(pl_module.rollout.storage.level_seed[-1]) if self.tracker else []
        if episodes:
            self.log_figure(trainer, figures.alpha_over_time(episodes), f"figures/alpha_over_time_{tag}.png")
            self.log_figure(trainer, figures.confusion_over_time(episodes, confusion),
                            f"figures/confusion_over_time_{tag}.png")
        if rows:
            self.log_figure(trainer, figures.contribution_bars(rows), f"figures/contribution_per_level_{tag}.png")
        if self.deltas:
            self.log_figure(trainer, figures.confusion_histogram(np.concatenate(self.deltas), self.num_basis),
                            f"figures/confusion_histogram_{tag}.png")
        self.rho_levels.reset()
        self.deltas = []

    def finish(self, trainer, pl_module) -> None:
        if self.deltas or self.rho_levels.sums:
            self.dump(trainer, pl_module)
