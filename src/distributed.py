"""Data-parallel training (Lightning DDP): per-rank sampling seeds, cross-rank episode metrics,
and a check that every rank holds the same parameters.

`trainer.devices=N` starts N ranks (gloo on CPU, nccl on GPU). Each rank steps its own envs
(seeded by rank, see RolloutDataModule.setup) and collects its own rollout; DDP all-reduces the
gradients of every minibatch, so the N ranks take identical Adam steps on an N-times larger batch,
as the paper's 4 parallel workers do. `trainer.total_steps` counts env steps per worker.
Rank zero alone logs to MLflow and writes checkpoints; the diagnostics callbacks measure rank
zero's rollout (an unbiased sample of the same quantities).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from lightning.pytorch import Callback
from torch import nn
from torchmetrics import MaxMetric, MeanMetric, MinMetric, SumMetric


def world_size(trainer) -> int:
    return 1 if trainer is None else int(trainer.world_size)


def reseed_per_rank(trainer) -> None:
    """Distinct action-sampling RNG streams per rank, derived from the (restored) shared state.

    Every rank starts from the same seed (and, on resume, from rank zero's saved RNG), so the
    ranks draw one common number and offset it by their rank: deterministic, resume-safe, and
    the model initialisation (broadcast from rank zero by DDP anyway) is untouched.
    """
    if world_size(trainer) <= 1:
        return
    base = int(torch.randint(0, 2**62, (1,)).item())
    rank = int(trainer.global_rank)
    torch.manual_seed(base + rank)
    np.random.seed((base + rank) % 2**32)


@dataclass(frozen=True)
class OtherRankRun:
    """What a non-zero DDP rank holds in place of an MLflow logger: rank zero's run id where the
    launcher passed it down (Lightning's own launcher does; torchrun and SLURM do not), and no
    connection to the tracking store, which rank zero alone opens (a fresh sqlite store would race)."""
    run_id: Optional[str]
    experiment_id: Optional[str] = None


class EpisodeMetrics(nn.Module):
    """Episode return, length and count of one update, aggregated over all ranks (torchmetrics sync).

    compute() is a collective: every rank calls it every update, also a rank that saw no episode
    (its metric states are zeros, so it adds nothing to the means). Returns {} when no rank
    finished an episode.
    """

    def __init__(self):
        super().__init__()
        self.episode_return = MeanMetric()
        self.episode_length = MeanMetric()
        self.episodes = SumMetric()
        self.rank_min = MinMetric()
        self.rank_max = MaxMetric()

    def forward(self, episodes: list, device) -> dict:
        count = torch.tensor(float(len(episodes)), device=device)
        if episodes:
            self.episode_return.update(torch.tensor([e["return"] for e in episodes], device=device))
            self.episode_length.update(torch.tensor([float(e["length"]) for e in episodes], device=device))
        else:  # a zero-weight update keeps the metric states defined (and torchmetrics quiet)
            self.episode_return.update(torch.zeros(1, device=device), weight=0.0)
            self.episode_length.update(torch.zeros(1, device=device), weight=0.0)
        self.episodes.update(count)
        self.rank_min.update(count)
        self.rank_max.update(count)
        total = float(self.episodes.compute())
        metrics = {"charts/episodes": total}
        if total > 0:
            metrics["charts/episode_return"] = float(self.episode_return.compute())
            metrics["charts/episode_length"] = float(self.episode_length.compute())
        if torch.distributed.is_available() and torch.distributed.is_initialized() \
                and torch.distributed.get_world_size() > 1:
            metrics["charts/episodes_rank_min"] = float(self.rank_min.compute())
            metrics["charts/episodes_rank_max"] = float(self.rank_max.compute())
        for metric in (self.episode_return, self.episode_length, self.episodes, self.rank_min, self.rank_max):
            metric.reset()
        return metrics if total > 0 else {}


class ParameterSyncCheck(Callback):
    """ddp/param_max_abs_diff after every update: the largest difference between any rank's
    parameters and rank zero's (0.0 when DDP keeps the replicas identical, as it must)."""

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        if world_size(trainer) <= 1:
            return
        flat = torch.cat([p.detach().float().flatten() for p in pl_module.parameters()])
        gathered = pl_module.all_gather(flat)  # [world, P]
        diff = (gathered - gathered[0:1]).abs().max()
        pl_module.log("ddp/param_max_abs_diff", diff, on_step=False, on_epoch=True)
