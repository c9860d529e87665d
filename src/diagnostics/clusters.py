"""Cluster probabilities of the dynamic critic (Eq. 8-9): alpha, confusion delta, contribution rho (§7.3).

delta(s_t, tau) = 1 / (N_b sum_i alpha_i^2), in [1/N_b, 1]: 1 for a uniform alpha (full
confusion), 1/N_b for a one-hot alpha. rho_i(tau) = (1/T) sum_t delta_t alpha_{i,t} over an episode.
"""
from __future__ import annotations

from collections import deque

import numpy as np
import torch

import src.diagnostics.figures as figures
from src.config.schema import rollout_envs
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
    """Accumulates sum_t delta_t alpha_t per lane (env, or A3C worker) across rollouts; emits rho
    when an episode ends.

    At the start of training every lane starts a fresh episode; after a resume, a lane's first
    episode counts from the first tracked step. The first `keep_envs` lanes also keep their alpha
    history, for the per-episode figures.
    """

    def __init__(self, num_envs: int, num_basis: int, keep_envs: int, keep_episodes: int):
        self.sum = torch.zeros(num_envs, num_basis, dtype=torch.float64)
        self.steps = torch.zeros(num_envs, dtype=torch.long)
        self.level = torch.zeros(num_envs, dtype=torch.long)  # the scene each lane was last seen in
        self.keep_envs = keep_envs
        self.history = [[] for _ in range(keep_envs)]
        self.recent = deque(maxlen=keep_episodes)

    def update(self, alpha: torch.Tensor, first: torch.Tensor, next_first: torch.Tensor,
               level_seed: torch.Tensor, lanes: torch.Tensor | None = None) -> list:
        """alpha [T, B, N_b], first [T, B], next_first [B], level_seed [T, B] of a segment whose
        column j continues lane lanes[j] (default: lane j) -> [(level, rho)] of the ended episodes."""
        T, B = first.shape
        lanes = torch.arange(B) if lanes is None else lanes
        ends = torch.cat([first[1:], next_first.unsqueeze(0)], 0)  # step t is the last of its episode
        weighted = (confusion(alpha).unsqueeze(-1) * alpha).double()
        kept = [(j, int(lane)) for j, lane in enumerate(lanes.tolist()) if lane < self.keep_envs]
        done = []
        for t in range(T):
            self.sum[lanes] += weighted[t]
            self.steps[lanes] += 1
            for j, lane in kept:
                self.history[lane].append(alpha[t, j])
            for j in torch.nonzero(ends[t]).flatten().tolist():
                lane, level = int(lanes[j]), int(level_seed[t, j])
                done.append((level, (self.sum[lane] / self.steps[lane]).float()))
                if lane < self.keep_envs:
                    self.recent.append({"alpha": torch.stack(self.history[lane]).numpy(), "level_seed": level})
                    self.history[lane] = []
                self.sum[lane] = 0.0
                self.steps[lane] = 0
        self.level[lanes] = level_seed[-1].long()
        return done

    def samples(self) -> list:
        """Recent complete episodes, topped up with the kept lanes' episodes still in progress."""
        episodes = list(self.recent)
        for b in range(self.keep_envs):
            if len(episodes) >= self.recent.maxlen:
                break
            if self.history[b]:
                episodes.append({"alpha": torch.stack(self.history[b]).numpy(),
                                 "level_seed": int(self.level[b]), "in_progress": True})
        return episodes


class ClusterCallback(DiagnosticCallback):
    """alpha, confusion and contribution metrics every update; the per-level contribution table and
    the figures every `every_n_updates` updates and at the end. The table and the confusion
    histogram cover the last `window` updates (0: every update since the last table), so a final
    table describes the trained alpha, not the run's average."""

    def __init__(self, num_basis: int, every_n_updates: int = 50, sample_episodes: int = 4, window: int = 10):
        super().__init__(every_n_updates)
        self.num_basis = num_basis
        self.sample_episodes = sample_episodes
        self.tracker = None
        self.window = window
        self.updates = deque(maxlen=window or None)  # per update: ((levels, rho) or None, deltas)
        self.fresh = False  # updates measured since the last table

    def measure(self, trainer, pl_module) -> None:
        segments = pl_module.rollout.segments
        if len(segments) == 1:
            alpha, mu = segments[0].storage.extras["alpha"], segments[0].storage.extras["mu"]
        else:  # A3C: the workers' rollouts, as one list of steps
            alpha, mu = (torch.cat([seg.storage.extras[k].reshape(-1, self.num_basis) for seg in segments])
                         for k in ("alpha", "mu"))
        delta = confusion(alpha)
        metrics = {f"diagnostics/alpha/{i}": alpha[..., i].mean() for i in range(self.num_basis)}
        metrics.update({"diagnostics/alpha_entropy": alpha_entropy(alpha).mean(),
                        "diagnostics/confusion": delta.mean(),
                        "diagnostics/mu_std": mu.std(-1).mean(),
                        "diagnostics/mu_range": (mu.max(-1).values - mu.min(-1).values).mean()})
        if self.tracker is None:
            lanes = rollout_envs(pl_module.cfg)  # envs, or A3C's workers
            self.tracker = EpisodeContributions(lanes, self.num_basis, min(self.sample_episodes, lanes),
                                                self.sample_episodes)
        finished = []
        for seg in segments:
            s = seg.storage
            finished += self.tracker.update(s.extras["alpha"], s.first, s.next_first, s.level_seed, seg.lanes)
        ended = None
        if finished:
            rho = torch.stack([r for _, r in finished])
            metrics.update({f"diagnostics/contribution/{i}": rho[:, i].mean() for i in range(self.num_basis)})
            ended = (torch.tensor([lvl for lvl, _ in finished]), rho)
        self.log_metrics(pl_module, metrics)
        self.updates.append((ended, delta.flatten().numpy()))
        self.fresh = True
        if self.due(trainer):
            self.dump(trainer, pl_module)

    def dump(self, trainer, pl_module) -> None:
        tag = self.tag(trainer)
        levels = LevelAccumulator(tuple(f"rho_{i}" for i in range(self.num_basis)))
        for ended, _ in self.updates:
            if ended is not None:
                levels.add(ended[0], **{f"rho_{i}": ended[1][:, i] for i in range(self.num_basis)})
        rows = levels.rows()
        self.log_csv(trainer, rows, ["level_seed", "episodes"] + [f"rho_{i}" for i in range(self.num_basis)],
                     f"diagnostics/per_level/contribution_{tag}.csv")
        episodes = self.tracker.samples() if self.tracker else []
        made = []  # (path, make): made one at a time, so that a signal skips the rest
        if episodes:
            made += [(f"figures/alpha_over_time_{tag}.png", lambda: figures.alpha_over_time(episodes)),
                     (f"figures/confusion_over_time_{tag}.png",
                      lambda: figures.confusion_over_time(episodes, confusion))]
        if rows:
            made.append((f"figures/contribution_per_level_{tag}.png", lambda: figures.contribution_bars(rows)))
        if self.updates:
            deltas = np.concatenate([d for _, d in self.updates])
            made.append((f"figures/confusion_histogram_{tag}.png",
                         lambda: figures.confusion_histogram(deltas, self.num_basis)))
        self.log_figures(trainer, made)
        self.fresh = False
        if not self.window:
            self.updates.clear()

    def finish(self, trainer, pl_module) -> None:
        if self.fresh:
            self.dump(trainer, pl_module)
