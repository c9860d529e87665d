"""Visual navigation metrics (paper §5.2) as torchmetrics Metrics: SPL, success rate, total reward.

Each Metric sums over the episodes it is updated with and computes the mean over them; with no
episodes its compute() is nan. `navigation_metrics` is nan-free: it reports the episode counts
and leaves out the other keys of a group with no episodes; beside each mean it gives a 95%
interval over the episodes (success: Wilson's binomial interval; SPL and reward: a percentile
bootstrap of the mean, src.stats.bootstrap_mean_ci, seeded).

Counting follows allenai/savn, whose numbers the paper's Table 2 sits beside: its `compute_spl`
(runners/train_util.py) returns best / eps_len, where `best` is `len(nx.shortest_path(...))` in
its offline controller, the number of *states* on a shortest path to a view of the target
(actions + 1), and `eps_len` the agent's actions, the final Done included. Our episodes report
L = the shortest path in actions (`shortest_path`) and P = the actions taken, Done included
(`length`), so SPL = S * (L + 1) / P, and an agent that walks a shortest path and says Done scores
exactly 1 (Anderson et al.'s definition). SAVN's `GreaterThan/5` bucket holds the episodes with
best >= 5, i.e. L >= 4 actions: our `_L5` keys.
"""
from __future__ import annotations

import torch
from torchmetrics import Metric

from src.stats import bootstrap_mean_ci, wilson_interval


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
    """Success weighted by Path Length (Anderson et al. 2018), counted as SAVN's `compute_spl`:
    mean over episodes of S_i * B_i / max(P_i, B_i), with B_i = L_i + 1 the states on a shortest
    path (L_i its actions, from the start to any state that sees an instance of the target class)
    and P_i the agent's actions, the final Done included. A success takes at least L_i moves and
    the Done, so P_i >= B_i and the max (a guard only) never binds: walking a shortest path and
    saying Done scores 1; two extra moves score (L + 1) / (L + 3).
    """

    def update(self, success: torch.Tensor, shortest_path: torch.Tensor, path_length: torch.Tensor) -> None:
        self._add(spl_terms(success, shortest_path, path_length))


def spl_terms(success, shortest_path, path_length) -> torch.Tensor:
    """Each episode's S * B / max(P, B), B = L + 1 (see SPL), as float64."""
    s = torch.as_tensor(success, dtype=torch.float64)
    best = torch.as_tensor(shortest_path, dtype=torch.float64) + 1  # states on the path
    P = torch.as_tensor(path_length, dtype=torch.float64)
    return s * best / torch.maximum(P, best)


class SuccessRate(_EpisodeMean):
    """Mean of S_i in {0, 1}."""

    def update(self, success: torch.Tensor) -> None:
        self._add(torch.as_tensor(success, dtype=torch.float64))


class TotalReward(_EpisodeMean):
    """Mean undiscounted episode reward R_i."""

    def update(self, total_reward: torch.Tensor) -> None:
        self._add(torch.as_tensor(total_reward, dtype=torch.float64))


MIN_PATH_STATES = 5  # SAVN's GreaterThan/5 bucket: shortest paths of >= 5 states, i.e. L >= 4 actions


def in_long_bucket(shortest_path: int, min_states: int = MIN_PATH_STATES) -> bool:
    """Whether an episode of shortest path L (actions) falls in SAVN's GreaterThan/<min_states>."""
    return shortest_path + 1 >= min_states


def interval(name: str, values) -> tuple[float, float]:
    """The 95% interval of the mean of per-episode `values`: Wilson's for success, else a
    percentile bootstrap (2,000 resamples, seed 0)."""
    values = [float(v) for v in values]
    if name == "success":
        return wilson_interval(int(sum(values)), len(values))
    return bootstrap_mean_ci(values)[1:]


def navigation_metrics(episodes: list, min_states: int = MIN_PATH_STATES) -> dict:
    """{"spl", "success", "total_reward", "episodes"} over all episodes, each mean with its 95%
    interval (`<key>_ci_low`, `<key>_ci_high`), and the same with suffix _L{min_states} ("spl_L5",
    ...) over SAVN's GreaterThan/{min_states} bucket: the episodes whose shortest path has at
    least `min_states` states (L >= min_states - 1 actions). Episode dicts need "success",
    "shortest_path" (L, actions), "length" (P, the Done included) and "return". A group with no
    episodes reports "episodes"/"episodes_L5" = 0 and omits its other keys (never nan)."""
    out = {}
    groups = {"": episodes, f"_L{min_states}": [e for e in episodes if in_long_bucket(e["shortest_path"], min_states)]}
    for suffix, group in groups.items():
        out[f"episodes{suffix}"] = len(group)
        if not group:
            continue
        success = torch.tensor([bool(e["success"]) for e in group])
        L, P = torch.tensor([e["shortest_path"] for e in group]), torch.tensor([e["length"] for e in group])
        rewards = torch.tensor([float(e["return"]) for e in group], dtype=torch.float64)
        spl, rate, reward = SPL(), SuccessRate(), TotalReward()
        spl.update(success, L, P)
        rate.update(success)
        reward.update(rewards)
        per_episode = {"spl": (spl, spl_terms(success, L, P)), "success": (rate, success), "total_reward": (reward, rewards)}
        for name, (metric, values) in per_episode.items():
            out[f"{name}{suffix}"] = float(metric.compute())
            out[f"{name}{suffix}_ci_low"], out[f"{name}{suffix}_ci_high"] = interval(name, values.tolist())
    return out
