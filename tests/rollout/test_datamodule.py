"""RolloutDataModule.collect with dict observations and a 3-tensor recurrent state (h, c, prev_probs).

A tiny dict-observation VecEnv stands in for an env family here: each observation encodes its
(env, step), so the storage can be checked entry by entry; the agent is the real NavigationAgent.
"""
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from lightning.pytorch.plugins.precision import Precision
from lightning.pytorch.profilers import PassThroughProfiler
from torch.distributions import Categorical

import src.rollout.datamodule
from src.config import load_config
from src.rollout.datamodule import RolloutDataModule
from src.envs.base import EnvSpec, EpisodeTracker, StepResult, VecEnv
from src.models.nav_agent import NavigationAgent
from coded_envs import make_rl2_datamodule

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
    monkeypatch.setattr(src.rollout.datamodule, "env_spec", lambda cfg: SPEC)
    monkeypatch.setattr(src.rollout.datamodule, "make_env", lambda cfg, split, num_envs=None, seed_offset=0: CodedDictEnv(num_envs))
    cfg = load_config("coinrun_baseline.yaml", ["algo.name=a2c", "algo.update_epochs=1", "algo.num_minibatches=1",
                                                f"algo.num_workers={B}", f"algo.num_steps={T}", "algo.norm_reward=false"])
    torch.manual_seed(0)
    agent = NavigationAgent(A, (C, H, W), D, critic="dynamic", num_basis=3, hidden_size=8)
    dm = RolloutDataModule(cfg, agent, batches_per_update=1)
    dm.trainer = SimpleNamespace(global_rank=0, profiler=PassThroughProfiler(),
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
    rollout = dm.collect()
    expected = 100 * torch.arange(3).view(1, 3) + torch.arange(5).view(5, 1)
    assert torch.equal(s.obs["features"][:, :, 0, 1, 1].float(), expected.float())
    assert torch.equal(s.obs["target"][0].argmax(-1), torch.arange(3) % D)
    # env b's episodes last 2 + b steps: first at t = 0, 2, 4 (env 0), 0, 3 (env 1), 0, 4 (env 2)
    assert s.first[:, 0].tolist() == [True, False, True, False, True]
    assert s.first[:, 1].tolist() == [True, False, False, True, False]
    assert torch.equal(s.level_seed, (10 + torch.arange(3)).expand(5, 3))
    assert dm.env_steps == rollout.env_steps == 15 and len(rollout.episodes) == 2 + 1 + 1


def test_replaying_the_stored_rollout_reproduces_the_behaviour_policy(monkeypatch):
    """The update's forward pass (stored initial state + stored sequence) gives exactly the
    log-probabilities and values the rollout was collected with, across two rollouts: the carry
    of (h, c, prev_probs) and the resets at `first` agree between collection and training."""
    dm, agent = make_datamodule(monkeypatch)
    for rollout in range(2):
        carried = tuple(x.clone() for x in dm.runner.carry.state)
        dm.collect()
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
        for a, b in zip(out["state"], dm.runner.carry.state):
            torch.testing.assert_close(a, b)


def test_minibatch_slices_every_observation_key(monkeypatch):
    dm, agent = make_datamodule(monkeypatch)
    dm.collect()
    mb = dm.storage.minibatch(torch.tensor([2, 0]))
    assert set(mb["obs"]) == {"features", "target"}
    assert torch.equal(mb["obs"]["features"], dm.storage.obs["features"][:, [2, 0]])
    assert [x.shape[1] for x in mb["state"]] == [2, 2, 2]
    torch.testing.assert_close(mb["state"][2], dm.storage.init_state[2][:, [2, 0]])


# ---- the RL^2 rollout on the default path: ActorCritic, reward normalization, bf16 ------------
def test_rl2_rollout_carries_previous_action_and_raw_reward_and_normalizes_the_reward(monkeypatch):
    dm, agent, env, cfg = make_rl2_datamodule(monkeypatch)
    s, T, B = dm.storage, dm.storage.num_steps, dm.storage.num_envs
    # the normalizer's discount is VecNormalize's 0.99 (Cobbe et al.), not PPO's gamma of 0.999
    assert dm.normalizer.gamma == cfg.algo.reward_norm_gamma == 0.99 and cfg.algo.gamma == 0.999
    ret, history = np.zeros(B), []  # an independent running discounted return, reset after an episode
    last_action = None
    for rollout in range(2):
        collected = dm.collect()
        paid = np.stack(env.paid[rollout * T:(rollout + 1) * T])          # [T, B] raw rewards
        assert torch.equal(s.raw_reward, torch.from_numpy(paid))
        # RL^2 inputs: (a_{t-1}, r_{t-1}) with the RAW reward, carried across the rollout boundary
        assert torch.equal(s.prev_action[1:], s.action[:-1])
        assert torch.equal(s.prev_reward[1:], s.raw_reward[:-1])
        if last_action is None:
            assert (s.prev_action[0] == 0).all() and (s.prev_reward[0] == 0).all()
        else:
            assert torch.equal(s.prev_action[0], last_action[0]) and torch.equal(s.prev_reward[0], last_action[1])
        last_action = (s.action[-1].clone(), s.raw_reward[-1].clone())
        # the critic's reward is the raw one over the running std of the discounted return
        for t in range(T):
            ret = ret * cfg.algo.reward_norm_gamma + paid[t]
            history.append(ret.copy())
            std = np.sqrt(np.concatenate(history).var() + 1e-8)
            np.testing.assert_allclose(s.reward[t].numpy(), np.clip(paid[t] / std, -10, 10), rtol=2e-3)
            ret[s.first[t + 1].numpy() if t + 1 < T else s.next_first.numpy()] = 0.0
    assert not torch.allclose(s.reward, s.raw_reward)
    # episode returns stay raw: env b's episode of 3 + b steps pays (b + 1)(1 + ... + (3 + b)) / 4
    episodes = collected.episodes
    assert episodes
    for e in episodes:
        b = e["env"]
        assert e["length"] == 3 + b
        assert e["return"] == pytest.approx((b + 1) * (3 + b) * (4 + b) / 8)


def test_rl2_rollout_replays_exactly_under_bf16(monkeypatch):
    """The update's forward (stored initial LSTM state + stored RL^2 inputs, in the trainer's bf16
    context) reproduces the rollout's log-probabilities, values and alpha."""
    dm, agent, env, cfg = make_rl2_datamodule(monkeypatch)
    for _ in range(2):
        dm.collect()
    s = dm.storage
    batch = s.minibatch(torch.arange(s.num_envs))
    with torch.no_grad(), dm.trainer.precision_plugin.forward_context():
        out = agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"], batch["state"])
    torch.testing.assert_close(Categorical(logits=out["logits"].float()).log_prob(batch["action"]), s.logprob)
    torch.testing.assert_close(out["value"].float(), s.value)
    torch.testing.assert_close(out["alpha"].float(), s.extras["alpha"])
    assert s.first.any() and s.first[1:].any()  # resets inside the rollout were replayed


# ---- collect, then learn: the module drives, the DataModule hands over ----------------------
class _Trainer:
    """What the module's update hook reads of its trainer."""

    def __init__(self, dm):
        self.datamodule, self.profiler = dm, PassThroughProfiler()


def test_the_module_collects_once_per_update_and_the_dataloader_yields_every_env_once_per_epoch(monkeypatch):
    from src.algos.ppo import PPOModule

    dm, agent, env, _ = make_rl2_datamodule(monkeypatch, B=6, T=4)
    cfg = load_config("coinrun_dynamic.yaml", ["env.num_envs=6", "algo.num_steps=4", "algo.num_minibatches=3",
                                               "algo.update_epochs=4", "model.hidden_size=16"])
    module = PPOModule(cfg)
    module.agent = agent
    dm = RolloutDataModule(cfg, agent, module.minibatches_per_update())
    dm.trainer = SimpleNamespace(global_rank=0, precision_plugin=Precision(), received_sigterm=False,
                                 profiler=PassThroughProfiler())
    dm.setup("fit")
    module.trainer = _Trainer(dm)
    collects = []
    original = dm.collect
    monkeypatch.setattr(dm, "collect", lambda: collects.append(1) or original())
    torch.manual_seed(3)
    orders = []
    for update in range(2):
        dm.hand_over(module.update_batches())  # as the module's fit-start and epoch-end hooks do
        assert len(collects) == update  # nothing runs before the update's first batch is asked for
        batches = list(dm.train_dataloader())
        assert len(collects) == update + 1  # the rollout is collected once, at the start of the update
        assert module.rollout.env_steps == 24 * (update + 1) and not hasattr(dm, "rollout")  # kept by the module only
        assert len(batches) == len(dm.train_dataloader()) == 4 * 3
        envs = [(mb["value"][0] == dm.storage.value[0].unsqueeze(1)).float().argmax(0).tolist() for mb in batches]
        for epoch in range(4):
            chunk = envs[epoch * 3:(epoch + 1) * 3]
            assert all(len(c) == 2 for c in chunk)
            assert sorted(e for c in chunk for e in c) == list(range(6))  # every env once per epoch
            orders.append([e for c in chunk for e in c])
        for mb, idx in zip(batches, envs):  # whole sequences, with their own initial state
            assert torch.equal(mb["action"], dm.storage.action[:, idx])
            assert torch.equal(mb["state"][0], dm.storage.init_state[0][:, idx])
        with pytest.raises(RuntimeError, match="no batches were handed over to RolloutDataModule"):
            list(dm.train_dataloader())  # a pass without a new hand-over: nothing stale is replayed
    assert len({tuple(o) for o in orders}) > 1  # reshuffled between epochs


def test_a_steps_outputs_reach_the_host_in_one_copy(monkeypatch):
    """From a device, a policy step's outputs (action, log-prob, value, logits, the critic's
    extras, dropout masks) go to the host in one copy and come back exact; on the CPU nothing is
    copied at all (the same tensors)."""
    from src.rollout.runner import to_host

    g = torch.Generator().manual_seed(0)
    B = 5
    parts = {"action": torch.randint(0, 15, (B,), generator=g), "logprob": torch.randn(B, generator=g),
             "value": torch.randn(B, generator=g), "logits": torch.randn(B, 15, generator=g),
             "alpha": torch.softmax(torch.randn(B, 6, generator=g), -1),
             "dropout_masks": torch.rand(B, 2, 64, 2, 2, generator=g) > 0.25}
    assert all(to_host(parts)[k] is v for k, v in parts.items())  # the CPU: no copy
    copies = []
    cpu = torch.Tensor.cpu
    monkeypatch.setattr(torch.Tensor, "cpu", lambda self, *a, **k: (copies.append(self.shape), cpu(self, *a, **k))[1])
    host = to_host(parts, pack=True)
    assert len(copies) == 1 and copies[0] == (B, 1 + 1 + 1 + 15 + 6 + 512)
    for k, v in parts.items():
        assert host[k].dtype == v.dtype and host[k].shape == v.shape and torch.equal(host[k], v), k
