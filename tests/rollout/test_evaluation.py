"""src.rollout.evaluation: the same number of episodes from every eval env (no short-episode bias), and
test levels that lie outside the training range."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import src.rollout.evaluation
from src.config import load_config
from src.envs import make_env
from src.envs.base import EnvSpec, EpisodeTracker, StepResult, VecEnv
from src.rollout.evaluation import episode_summary, run_episodes, split_episodes
from src.models.agent import ActorCritic

FRAME = (8, 8, 3)


class ShortAndLongEpisodes(VecEnv):
    """Even envs: episodes of 1 step paying 1; odd envs: episodes of 10 steps paying 10 at the end."""

    spec = EnvSpec(num_actions=3, obs_shape=FRAME)

    def __init__(self, num_envs: int):
        self.num_envs = num_envs
        self.length = np.where(np.arange(num_envs) % 2 == 0, 1, 10)
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.tracker = EpisodeTracker(num_envs)

    def observe(self) -> StepResult:
        return StepResult(np.zeros((self.num_envs, *FRAME), np.uint8), np.zeros(self.num_envs, np.float32),
                          np.ones(self.num_envs, bool), np.arange(self.num_envs))

    def step(self, actions) -> StepResult:
        self.t += 1
        done = self.t >= self.length
        reward = np.where(done, self.length, 0).astype(np.float32)
        self.t[done] = 0
        episodes = self.tracker.update(reward, done, np.arange(self.num_envs))
        return StepResult(np.zeros((self.num_envs, *FRAME), np.uint8), reward, done.copy(),
                          np.arange(self.num_envs), episodes)


def _agent():
    torch.manual_seed(0)
    return ActorCritic(3, FRAME, critic="baseline", channels=(4, 4, 4), hidden_size=8)


def test_every_env_contributes_the_same_number_of_episodes():
    env = ShortAndLongEpisodes(4)
    episodes = run_episodes(_agent(), env, episodes_per_env=3, max_steps=1000)
    assert sorted(np.bincount([e["env"] for e in episodes]).tolist()) == [3, 3, 3, 3]
    summary = episode_summary(episodes)
    # balanced: half 1-step episodes, half 10-step ones; the first 12 to finish would be ~all short
    assert summary["episode_length"] == pytest.approx(5.5) and summary["episode_return"] == pytest.approx(5.5)
    assert summary["episodes"] == 12


def test_split_episodes_rounds_up_to_a_whole_number_per_env(monkeypatch):
    monkeypatch.setattr(src.rollout.evaluation, "make_env", lambda cfg, split, num_envs, seed_offset: ShortAndLongEpisodes(num_envs))
    cfg = load_config("coinrun_baseline.yaml")
    episodes = split_episodes(_agent(), cfg, "test", num_episodes=5, num_envs=2, max_steps=1000)
    assert np.bincount([e["env"] for e in episodes]).tolist() == [3, 3]  # ceil(5 / 2) from each env
    assert len(split_episodes(_agent(), cfg, "test", num_episodes=1, num_envs=4, max_steps=1000)) == 1


def _levels_seen(env, steps: int) -> set:
    rng = np.random.default_rng(0)
    seen = set(env.observe().level_seed.tolist())
    for _ in range(steps):
        res = env.step(rng.integers(0, 15, env.num_envs))
        seen |= set(res.level_seed.tolist()) | {e["level_seed"] for e in res.episodes}
    env.close()
    return seen


def test_procgen_test_levels_lie_outside_the_training_range():
    cfg = load_config("bossfight_baseline.yaml", ["env.num_levels=5", "env.start_level=20"])
    train = _levels_seen(make_env(cfg, "train", num_envs=8), 300)
    test = _levels_seen(make_env(cfg, "test", num_envs=8), 300)
    assert train <= set(range(20, 25)) and len(train) > 1
    assert len(test) > 4 and all(level >= 25 for level in test)  # [start + num_levels, ...)
    shifted = load_config("bossfight_baseline.yaml", ["env.num_levels=5", "env.test_start_level=1000",
                                                      "env.test_num_levels=3"])
    assert _levels_seen(make_env(shifted, "test", num_envs=4), 200) <= {1000, 1001, 1002}
