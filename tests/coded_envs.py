"""Fake envs whose every observation or reward names its env and step, and a RolloutDataModule
wired to one of them with the real ActorCritic (RL^2 inputs, reward normalization, bf16), for
checking the rollout entry by entry."""
from types import SimpleNamespace

import numpy as np
import torch
from lightning.pytorch.profilers import PassThroughProfiler

import src.rollout.datamodule
from src.config import load_config
from src.rollout.datamodule import RolloutDataModule
from src.envs.base import EnvSpec, EpisodeTracker, StepResult, VecEnv



FRAME, NA = (8, 8, 3), 5
FRAME_SPEC = EnvSpec(num_actions=NA, obs_shape=FRAME)


class CodedFrameEnv(VecEnv):
    """uint8 frames; env b runs episodes of 3 + b steps and pays raw reward (b + 1) * (t + 1) / 4 at
    episode step t (t = 0, 1, ...), so every raw reward names its env and step."""

    spec = FRAME_SPEC

    def __init__(self, num_envs: int):
        self.num_envs = num_envs
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.first = np.ones(num_envs, dtype=bool)
        self.tracker = EpisodeTracker(num_envs)
        self.rng = np.random.default_rng(0)
        self.paid = []  # the raw reward of every step, as the env paid it

    def _obs(self):
        return self.rng.integers(0, 256, (self.num_envs, *FRAME), dtype=np.uint8)

    def observe(self) -> StepResult:
        return StepResult(self._obs(), np.zeros(self.num_envs, np.float32), self.first.copy(),
                          np.arange(self.num_envs))

    def step(self, actions) -> StepResult:
        b = np.arange(self.num_envs)
        reward = ((b + 1) * (self.t + 1) / 4).astype(np.float32)
        self.t += 1
        done = self.t >= 3 + b
        self.t[done] = 0
        self.first = done
        self.paid.append(reward.copy())
        episodes = self.tracker.update(reward, done, b)
        return StepResult(self._obs(), reward, done.copy(), b, episodes)


def make_rl2_datamodule(monkeypatch, B=3, T=7, precision=None):
    from lightning.pytorch.plugins.precision import MixedPrecision

    from src.models.agent import ActorCritic

    env = CodedFrameEnv(B)
    monkeypatch.setattr(src.rollout.datamodule, "env_spec", lambda cfg: FRAME_SPEC)
    monkeypatch.setattr(src.rollout.datamodule, "make_env", lambda cfg, split, num_envs=None, seed_offset=0: env)
    cfg = load_config("coinrun_dynamic.yaml", [f"env.num_envs={B}", f"algo.num_steps={T}", "algo.num_minibatches=1",
                                               "model.hidden_size=16", "model.num_basis=3"])
    assert cfg.algo.norm_reward and cfg.model.rl2_inputs and cfg.trainer.precision == "32-true"  # defaults
    torch.manual_seed(0)
    agent = ActorCritic(NA, FRAME, critic="dynamic", num_basis=3, channels=(4, 8, 8), hidden_size=16)
    plugin = precision or MixedPrecision("bf16-mixed", "cpu")
    dm = RolloutDataModule(cfg, agent, batches_per_update=cfg.algo.update_epochs * cfg.algo.num_minibatches)
    dm.trainer = SimpleNamespace(global_rank=0,
                                 precision_plugin=plugin, received_sigterm=False, profiler=PassThroughProfiler())
    dm.setup("fit")
    return dm, agent, env, cfg


