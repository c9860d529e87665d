"""Visual navigation metrics (paper §5.2) as torchmetrics Metrics: SPL, success rate, total reward.

Each Metric sums over the episodes it is updated with and computes the mean over them; with no
episodes its compute() is nan. `navigation_metrics` is nan-free: it reports the episode counts
and leaves out the other keys of a group with no episodes.
"""
from __future__ import annotations

import torch
from torchmetrics import Metric


class _EpisodeMean(Metric):
    full_state_update = False
    higher_is_better = True

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.add_state("total", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", default=torch.tensor(0, dtype=torch.int64), dist_reduce_fx="sum")

    def _add(self, values: torch.Tensor) -> None:
        values = torch.as_tensor(values, dtype=torch.float64, device=self.total.device).reshape(-1)
        self.total += values.sum()
        self.count += values.numel()

    def compute(self) -> torch.Tensor:
        if self.count == 0:
            return torch.tensor(float("nan"), dtype=torch.float64)
        return self.total / self.count


class SPL(_EpisodeMean):
    """Success weighted by Path Length (Anderson et al. 2018): mean over episodes of
    S_i * L_i / max(P_i, L_i).

    Counting convention (SAVN's code, which the paper's numbers come from): L_i is the shortest
    path in actions on the scene graph from the start state to any state from which an instance of
    the target class is visible, without the final Done; P_i is the number of actions the agent
    took, the final Done included. So an agent that walks a shortest path and then stops scores
    L / (L + 1), not 1 (e.g. 0.5 for L = 1, 0.8 for L = 4). max(P, L, 1) guards L = P = 0.
    """

    def update(self, success: torch.Tensor, shortest_path: torch.Tensor, path_length: torch.Tensor) -> None:
        s = torch.as_tensor(success, dtype=torch.float64)
        L = torch.as_tensor(shortest_path, dtype=torch.float64)
        P = torch.as_tensor(path_length, dtype=torch.float64)
        self._add(s * L / torch.maximum(torch.maximum(P, L), torch.ones_like(L)))


class SuccessRate(_EpisodeMean):
    """Mean of S_i in {0, 1}."""

    def update(self, success: torch.Tensor) -> None:
        self._add(torch.as_tensor(success, dtype=torch.float64))


class TotalReward(_EpisodeMean):
    """Mean undiscounted episode reward R_i."""

    def update(self, total_reward: torch.Tensor) -> None:
        self._add(torch.as_tensor(total_reward, dtype=torch.float64))


def navigation_metrics(episodes: list, min_length: int = 5) -> dict:
    """{"spl", "success", "total_reward", "episodes"} over all episodes and the same with suffix
    _L{min_length} ("spl_L5", ...) over those with shortest_path >= min_length (SAVN's L >= 5).
    Episode dicts need "success", "shortest_path", "length" (P) and "return". A group with no
    episodes reports "episodes"/"episodes_L5" = 0 and omits its other keys (never nan)."""
    out = {}
    groups = {"": episodes, f"_L{min_length}": [e for e in episodes if e["shortest_path"] >= min_length]}
    for suffix, group in groups.items():
        out[f"episodes{suffix}"] = len(group)
        if not group:
            continue
        success = torch.tensor([bool(e["success"]) for e in group])
        spl, rate, reward = SPL(), SuccessRate(), TotalReward()
        spl.update(success, torch.tensor([e["shortest_path"] for e in group]),
                   torch.tensor([e["length"] for e in group]))
        rate.update(success)
        reward.update(torch.tensor([float(e["return"]) for e in group]))
        out[f"spl{suffix}"] = float(spl.compute())
        out[f"success{suffix}"] = float(rate.compute())
        out[f"total_reward{suffix}"] = float(reward.compute())
    return out
