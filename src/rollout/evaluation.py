"""Policy evaluation on training levels and on unseen test levels (navigation: val and test scenes).

Every eval env runs the same number of episodes (ceil(N / num_envs)); taking the first N
episodes to finish instead would over-sample short episodes and bias the mean. Navigation's val
and test splits play fixed episode lists instead (src/envs/nav_episodes.py, SAVN's protocol):
the first N of the list, each env its own share, every one to its end, so two checkpoints or
two systems are measured on the same episodes. The agent acts in eval mode (no dropout).
Procgen and multiscene log eval/{train,test}_levels/{episode_return,...}; navigation logs
eval/{val,test}/{spl,success,total_reward} with 95% intervals and their _L5 variants
(src.envs.nav_metrics.navigation_metrics), each episode capped by the env itself
(env.navigation.eval_max_steps, eval_max_steps_by_room). The callback that runs them during
training is src/diagnostics/evaluation.py's.
"""
from __future__ import annotations

import math
from contextlib import contextmanager

import numpy as np
import torch
from omegaconf import DictConfig

from src.config.families import family_spec
from src.envs import env_seed, eval_splits, make_env
from src.envs.nav_metrics import navigation_metrics
from src.rollout.runner import RecurrentRunner
from src.runtime.progress import RunHooks


class EvaluationStopped(Exception):
    """A signal arrived during an evaluation: its episodes are dropped, nothing is logged."""


@torch.no_grad()
def run_episodes(agent, env, episodes_per_env, max_steps: int, hooks: RunHooks = RunHooks(), generator=None) -> list:
    """The first `episodes_per_env` episodes each env of `env` finishes (the others are dropped);
    `episodes_per_env` is one count for every env or an array with each env's own (a fixed list's
    quotas). Before every step `hooks` tick (`37/64 episodes`) and are asked whether to stop: when a
    signal asks it (during a training run's evaluation), EvaluationStopped is raised and nothing
    partial is returned. The agent acts in
    eval mode (dropout off, as SAVN's `model.eval()` at validation) and is put back in its mode
    afterwards. A self-adaptive agent (SAVN) acts through its episode policy: it takes its inner
    steps on val/test scenes too, as SAVN's savn_val.py does (with autograd switched on where it
    adapts), and leaves `agent` as it was. `generator`: the actions' own random stream (else torch's
    global one)."""
    quota = np.broadcast_to(np.asarray(episodes_per_env, dtype=np.int64), (env.num_envs,))
    with acting(agent) as policy:
        runner = RecurrentRunner(env, policy, generator=generator)
        done_count = np.zeros(env.num_envs, dtype=np.int64)
        episodes, total = [], int(quota.sum())
        for _ in range(max_steps):
            if (done_count >= quota).all():
                break
            hooks.tick(f"{len(episodes)}/{total} episodes")
            if hooks.stopping():
                raise EvaluationStopped
            res = runner.step(runner.act())
            for ep in res.episodes:
                if done_count[ep["env"]] < quota[ep["env"]]:
                    episodes.append(ep)
                done_count[ep["env"]] += 1
        return episodes


@contextmanager
def acting(agent):
    """The policy an evaluation acts with: `agent` in eval mode (dropout off), through its episode
    policy where it has one (SAVN's inner steps); `agent` is put back in its mode afterwards."""
    training = agent.training
    agent.eval()
    try:
        yield agent.episode_policy() if hasattr(agent, "episode_policy") else agent
    finally:
        agent.train(training)


def split_episodes(agent, cfg: DictConfig, split: str, num_episodes: int, num_envs: int,
                   max_steps: int, seed_offset: int = 10_000, hooks: RunHooks = RunHooks(), part: int = 0,
                   parts: int = 1) -> list:
    """The finished episodes of a split. On a family with fixed evaluation episodes (navigation's
    val and test lists, src/envs/nav_episodes.py): the first `num_episodes` of the list, this
    rank's `part` of `parts` (DDP) of them, every one of them played to its end (`max_steps` is
    raised to what the longest share needs under the episode caps). Otherwise `num_episodes` per
    part, rounded up to a whole number per env. The actions are sampled from a generator seeded
    like the envs (env_seed), so a checkpoint evaluated twice with the same seeds plays the same
    episodes the same way, and evaluation draws nothing from the training's random stream."""
    if parts > 1 and not _fixed(cfg, split):
        num_episodes = math.ceil(num_episodes / parts)
    num_envs = min(num_envs, num_episodes)
    env = make_env(cfg, split, num_envs=num_envs, seed_offset=seed_offset)
    try:
        if getattr(env, "fixed", None) is not None:
            quota = env.assign(num_episodes, part, parts)
            max_steps = max(max_steps, int(quota.max()) * env.max_steps)
        else:
            quota = math.ceil(num_episodes / num_envs)
        generator = torch.Generator().manual_seed(env_seed(cfg, split, seed_offset))
        return run_episodes(agent, env, quota, max_steps, hooks, generator)
    finally:
        env.close()


def _fixed(cfg: DictConfig, split: str) -> bool:
    """Whether the split is played from a fixed episode list (navigation's val and test)."""
    return family_spec(cfg).fixed_eval_episodes is not None and split != "train"


def episode_summary(episodes: list) -> dict:
    """Mean undiscounted return and length of finished episodes (and their count)."""
    if not episodes:
        return {"episodes": 0}
    returns = np.array([e["return"] for e in episodes])
    return {"episode_return": float(returns.mean()),
            "episode_return_std": float(returns.std()),
            "episode_length": float(np.mean([e["length"] for e in episodes])),
            "episodes": len(episodes)}


def evaluate_agent(agent, cfg: DictConfig, split: str, num_episodes: int, num_envs: int,
                   max_steps: int, seed_offset: int = 10_000) -> dict:
    """Mean undiscounted return and length of `num_episodes` episodes on the split's levels."""
    return episode_summary(split_episodes(agent, cfg, split, num_episodes, num_envs, max_steps, seed_offset))


def split_metrics(cfg: DictConfig, split: str, episodes: list) -> dict:
    """eval/{train,test}_levels/* (navigation: eval/{val,test}/*) from a split's finished episodes."""
    if family_spec(cfg).success_metrics:
        return {f"eval/{split}/{k}": float(v) for k, v in navigation_metrics(episodes).items()}
    return {f"eval/{split}_levels/{k}": v for k, v in episode_summary(episodes).items()}


def evaluate_splits(agent, cfg: DictConfig, num_episodes: int, num_envs: int, max_steps: int,
                    seed_offset: int, splits=None) -> dict:
    """eval/{train,test}_levels/* metrics: training levels, then unseen test levels;
    navigation: eval/{val,test}/* from the val and test scenes' fixed episodes. `splits`: only these."""
    metrics = {}
    for split in splits or eval_splits(cfg):
        episodes = split_episodes(agent, cfg, split, num_episodes, num_envs, max_steps, seed_offset)
        metrics.update(split_metrics(cfg, split, episodes))
    return metrics
