"""Policy evaluation on training levels and on unseen test levels (navigation: val and test scenes).

Every eval env runs the same number of episodes (ceil(N / num_envs)); taking the first N
episodes to finish instead would over-sample short episodes and bias the mean.
Procgen and multiscene log eval/{train,test}_levels/{episode_return,...}; navigation logs
eval/{val,test}/{spl,success,total_reward} and their _L5 variants (src.metrics.navigation_metrics),
each episode capped at env.navigation.eval_max_steps by the env itself.
"""
from __future__ import annotations

import math

import lightning as L
import numpy as np
import torch
from omegaconf import DictConfig
from torch.distributions import Categorical

from src.envs import make_env
from src.obs import map_obs, obs_from_numpy


@torch.no_grad()
def run_episodes(agent, env, episodes_per_env: int, max_steps: int) -> list:
    device = next(agent.parameters()).device
    B = env.num_envs
    obs = env.observe()
    o, first = obs_from_numpy(obs.obs), torch.from_numpy(obs.first)
    prev_a, prev_r = torch.zeros(B, dtype=torch.long), torch.zeros(B)
    state = agent.initial_state(B, device)
    done_count = np.zeros(B, dtype=np.int64)
    episodes = []
    for _ in range(max_steps):
        out = agent(map_obs(lambda x: x.unsqueeze(0).to(device), o), prev_a.unsqueeze(0).to(device),
                    prev_r.unsqueeze(0).to(device), first.unsqueeze(0).to(device), state)
        state = out["state"]
        action = Categorical(logits=out["logits"][0].float()).sample().cpu()
        res = env.step(action.numpy())
        for ep in res.episodes:
            if done_count[ep["env"]] < episodes_per_env:
                episodes.append(ep)
            done_count[ep["env"]] += 1
        if (done_count >= episodes_per_env).all():
            break
        o, first = obs_from_numpy(res.obs), torch.from_numpy(res.first)
        prev_a, prev_r = action, torch.from_numpy(res.reward)
    return episodes


def split_episodes(agent, cfg: DictConfig, split: str, num_episodes: int, num_envs: int,
                   max_steps: int, seed_offset: int = 10_000) -> list:
    """The finished episodes of `num_episodes` (rounded up to a multiple of the env count) on a split."""
    num_envs = min(num_envs, num_episodes)
    env = make_env(cfg, split, num_envs=num_envs, seed_offset=seed_offset)
    try:
        return run_episodes(agent, env, math.ceil(num_episodes / num_envs), max_steps)
    finally:
        env.close()


def evaluate_agent(agent, cfg: DictConfig, split: str, num_episodes: int, num_envs: int,
                   max_steps: int, seed_offset: int = 10_000) -> dict:
    """Mean undiscounted return and length of `num_episodes` episodes on the split's levels."""
    episodes = split_episodes(agent, cfg, split, num_episodes, num_envs, max_steps, seed_offset)
    if not episodes:
        return {"episodes": 0}
    returns = np.array([e["return"] for e in episodes])
    return {"episode_return": float(returns.mean()),
            "episode_return_std": float(returns.std()),
            "episode_length": float(np.mean([e["length"] for e in episodes])),
            "episodes": len(episodes)}


def evaluate_splits(agent, cfg: DictConfig, num_episodes: int, num_envs: int, max_steps: int,
                    seed_offset: int) -> dict:
    """eval/{train,test}_levels/* metrics: training levels, then unseen test levels;
    navigation: eval/{val,test}/* from the val and test scenes."""
    metrics = {}
    if cfg.env.name == "navigation":
        from src.metrics import navigation_metrics

        for split in ("val", "test"):
            episodes = split_episodes(agent, cfg, split, num_episodes, num_envs, max_steps, seed_offset)
            metrics.update({f"eval/{split}/{k}": float(v) for k, v in navigation_metrics(episodes).items()})
        return metrics
    for split in ("train", "test"):
        res = evaluate_agent(agent, cfg, split, num_episodes, num_envs, max_steps, seed_offset=seed_offset)
        metrics.update({f"eval/{split}_levels/{k}": v for k, v in res.items()})
    return metrics


class EvaluationCallback(L.Callback):
    """Every `eval.every_n_updates` updates and at the end: eval/{train,test}_levels/* metrics."""

    def __init__(self, cfg: DictConfig):
        self.cfg = cfg

    def _evaluate(self, trainer, pl_module) -> None:
        if not trainer.is_global_zero:
            return  # under DDP rank zero evaluates; the others wait at the next gradient all-reduce
        e = self.cfg.eval
        metrics = evaluate_splits(pl_module.agent, self.cfg, e.num_episodes, e.num_envs, e.max_steps,
                                  seed_offset=10_000 + trainer.current_epoch)
        if trainer.logger is not None:
            trainer.logger.log_metrics(metrics, step=trainer.datamodule.env_steps)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        every = self.cfg.eval.every_n_updates
        if every and (trainer.current_epoch + 1) % every == 0 and \
                trainer.current_epoch + 1 < trainer.max_epochs:
            self._evaluate(trainer, pl_module)

    def on_train_end(self, trainer, pl_module) -> None:
        if self.cfg.eval.every_n_updates:
            self._evaluate(trainer, pl_module)
