"""RolloutDataModule.collect with dict observations and a 3-tensor recurrent state (h, c, prev_probs).

A tiny dict-observation VecEnv stands in for an env family here: each observation encodes its
(env, step), so the storage can be checked entry by entry; the agent is the real NavigationAgent.
"""
from types import SimpleNamespace

import numpy as np
import torch
from lightning.pytorch.plugins.precision import Precision
from torch.distributions import Categorical

import src.data
from src.config import load_config
from src.data import RolloutDataModule
from src.envs.base import EnvSpec, EpisodeTracker, StepResult, VecEnv
from src.models.nav_agent import NavigationAgent

C, H, W, D, A = 2, 2, 2, 3, 6
SPEC = EnvSpec(num_actions=A, obs_shape={"features": (C, H, W), "target": (D,)},
               obs_dtype={"features": "float16", "target": "float32"})


class CodedDictEnv(VecEnv):
    """Env b runs episodes of 2 + b steps; features are filled with 100 b + (global step)."""

    spec = SPEC

    def __init__(self, num_envs: int):
        self.num_envs = num_envs
        self.t_global, self.t = 0, np.zeros(num_envs, dtype=np.int64)
        self.first = np.ones(num_envs, dtype=bool)
        self.tracker = EpisodeTracker(num_envs)

    def _obs(self) -> dict:
        code = 100 * np.arange(self.num_envs) + self.t_global
        return {"features": np.broadcast_to(code[:, None, None, None], (self.num_envs, C, H, W)).astype(np.float16),
                "target": np.eye(D, dtype=np.float32)[np.arange(self.num_envs) % D]}

    def observe(self) -> StepResult:
        return StepResult(self._obs(), np.zeros(self.num_envs, np.float32), self.first.copy(),
                          10 + np.arange(self.num_envs))

    def step(self, actions) -> StepResult:
        self.t += 1
        self.t_global += 1
        done = self.t >= 2 + np.arange(self.num_envs)
        reward = np.where(done, 5.0, -0.01).astype(np.float32)
        self.t[done] = 0
        self.first = done
        episodes = self.tracker.update(reward, done, 10 + np.arange(self.num_envs))
        return StepResult(self._obs(), reward, done.copy(), 10 + np.arange(self.num_envs), episodes)


def make_datamodule(monkeypatch, B=3, T=5):
    monkeypatch.setattr(src.data, "env_spec", lambda cfg: SPEC)
    monkeypatch.setattr(src.data, "make_env", lambda cfg, split, num_envs=None, seed_offset=0: CodedDictEnv(num_envs))
    cfg = load_config("coinrun_baseline.yaml", ["algo.name=a2c", "algo.update_epochs=1", "algo.num_minibatches=1",
                                                f"algo.num_workers={B}", f"algo.num_steps={T}", "algo.norm_reward=false"])
    torch.manual_seed(0)
    agent = NavigationAgent(A, (C, H, W), D, critic="dynamic", num_basis=3, hidden_size=8)
    dm = RolloutDataModule(cfg)
    dm.trainer = SimpleNamespace(global_rank=0, lightning_module=SimpleNamespace(agent=agent),
                                 precision_plugin=Precision(), received_sigterm=False)
    dm.setup("fit")
    return dm, agent


def test_collect_stores_dict_observations_entry_by_entry(monkeypatch):
    dm, agent = make_datamodule(monkeypatch)
    s = dm.storage
    assert set(s.obs) == {"features", "target"}
    assert s.obs["features"].dtype == torch.float16 and s.obs["features"].shape == (5, 3, C, H, W)
    assert s.obs["target"].dtype == torch.float32 and s.obs["target"].shape == (5, 3, D)
    assert len(s.init_state) == 3 and s.init_state[2].shape == (1, 3, A)
    dm.collect(agent)
    expected = 100 * torch.arange(3).view(1, 3) + torch.arange(5).view(5, 1)
    assert torch.equal(s.obs["features"][:, :, 0, 1, 1].float(), expected.float())
    assert torch.equal(s.obs["target"][0].argmax(-1), torch.arange(3) % D)
    # env b's episodes last 2 + b steps: first at t = 0, 2, 4 (env 0), 0, 3 (env 1), 0, 4 (env 2)
    assert s.first[:, 0].tolist() == [True, False, True, False, True]
    assert s.first[:, 1].tolist() == [True, False, False, True, False]
    assert torch.equal(s.level_seed, (10 + torch.arange(3)).expand(5, 3))
    assert dm.env_steps == 15 and len(dm.last_rollout["episodes"]) == 2 + 1 + 1


def test_replaying_the_stored_rollout_reproduces_the_behaviour_policy(monkeypatch):
    """The update's forward pass (stored initial state + stored sequence) gives exactly the
    log-probabilities and values the rollout was collected with, across two rollouts: the carry
    of (h, c, prev_probs) and the resets at `first` agree between collection and training."""
    dm, agent = make_datamodule(monkeypatch)
    for rollout in range(2):
        carried = tuple(x.clone() for x in dm.carry["state"])
        dm.collect(agent)
        s = dm.storage
        for a, b in zip(s.init_state, carried):
            torch.testing.assert_close(a, b)
        if rollout == 1:
            assert s.init_state[2].abs().sum() > 0  # a non-trivial prev-action distribution was carried
        batch = s.minibatch(torch.arange(3))
        with torch.no_grad():
            out = agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"], batch["state"])
        torch.testing.assert_close(Categorical(logits=out["logits"]).log_prob(batch["action"]), s.logprob)
        torch.testing.assert_close(out["value"], s.value)
        torch.testing.assert_close(out["logits"], s.extras["logits"])
        for a, b in zip(out["state"], dm.carry["state"]):
            torch.testing.assert_close(a, b)


def test_minibatch_slices_every_observation_key(monkeypatch):
    dm, agent = make_datamodule(monkeypatch)
    dm.collect(agent)
    mb = dm.storage.minibatch(torch.tensor([2, 0]))
    assert set(mb["obs"]) == {"features", "target"}
    assert torch.equal(mb["obs"]["features"], dm.storage.obs["features"][:, [2, 0]])
    assert [x.shape[1] for x in mb["state"]] == [2, 2, 2]
    torch.testing.assert_close(mb["state"][2], dm.storage.init_state[2][:, [2, 0]])
