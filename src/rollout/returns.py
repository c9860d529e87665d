"""Advantage estimation (GAE, Schulman et al. 2016) and PPO's running reward normalization."""
from __future__ import annotations

import torch


@torch.no_grad()
def gae(rewards: torch.Tensor, values: torch.Tensor, firsts: torch.Tensor,
        next_value: torch.Tensor, next_first: torch.Tensor, gamma: float, lam: float):
    """Generalized advantage estimation over a [T, B] rollout.

    firsts[t] marks that step t starts an episode, so the bootstrap from t to t+1 is cut where
    firsts[t+1] (or next_first after the last step) is set. Returns (advantages, returns).
    """
    T = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(T)):
        if t == T - 1:
            nonterminal, next_v = 1.0 - next_first.float(), next_value
        else:
            nonterminal, next_v = 1.0 - firsts[t + 1].float(), values[t + 1]
        delta = rewards[t] + gamma * next_v * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        advantages[t] = last
    return advantages, advantages + values


class RunningMeanStd:
    """Streaming mean and variance (parallel-variance update of Chan et al.)."""

    def __init__(self, epsilon: float = 1e-4):
        self.mean, self.var, self.count = 0.0, 1.0, epsilon

    def update(self, x: torch.Tensor) -> None:
        x = x.double()
        b_mean, b_var, b_count = x.mean().item(), x.var(unbiased=False).item(), x.numel()
        delta, total = b_mean - self.mean, self.count + b_count
        m2 = self.var * self.count + b_var * b_count + delta ** 2 * self.count * b_count / total
        self.mean, self.var, self.count = self.mean + delta * b_count / total, m2 / total, total

    def state_dict(self) -> dict:
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.mean, self.var, self.count = state["mean"], state["var"], state["count"]


class RewardNormalizer:
    """Divide rewards by the running std of the discounted return (baselines' VecNormalize, ob=False).

    This is the reward normalization of Cobbe et al. 2019; the reported episode returns stay raw.
    """

    def __init__(self, num_envs: int, gamma: float, clip: float = 10.0, epsilon: float = 1e-8):
        self.gamma, self.clip, self.epsilon = gamma, clip, epsilon
        self.ret = torch.zeros(num_envs, dtype=torch.float64)
        self.rms = RunningMeanStd()

    def __call__(self, reward: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
        self.ret = self.ret * self.gamma + reward.double()
        self.rms.update(self.ret)
        self.ret[done] = 0.0
        scaled = reward / (self.rms.var + self.epsilon) ** 0.5
        return scaled.clamp(-self.clip, self.clip).float()

    def state_dict(self) -> dict:
        return {"ret": self.ret.clone(), "rms": self.rms.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.ret = state["ret"].clone()
        self.rms.load_state_dict(state["rms"])
