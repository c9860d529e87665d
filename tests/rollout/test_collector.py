"""The one collector (src/rollout/collector.py), against hand computations on coded envs, and the
four algorithms collecting through it."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from lightning.pytorch.utilities.exceptions import SIGTERMException

import src.algos.a3c
import src.rollout.datamodule
from src.algos import build_module
from src.algos.a3c import WorkerRollouts
from src.algos.savn import SAVNRollouts
from src.config import load_config
from src.models.agent import ActorCritic
from src.rollout.collector import collect_segment
from src.rollout.returns import RewardNormalizer
from src.rollout.runner import RecurrentRunner
from src.rollout.storage import RolloutStorage
from src.runtime.progress import RunHooks
from coded_envs import FRAME, FRAME_SPEC, NA, CodedFrameEnv
from nav_tiny import tiny_overrides, write_tiny_data_dir

GAMMA, LAM = 0.9, 0.8


def _setup(B: int, T: int, seed: int = 0):
    torch.manual_seed(seed)
    agent = ActorCritic(NA, FRAME, critic="dynamic", num_basis=3, channels=(4, 8, 8), hidden_size=16)
    env = CodedFrameEnv(B)
    runner = RecurrentRunner(env, agent)
    storage = RolloutStorage(T, B, FRAME_SPEC.obs_shape, obs_dtype=FRAME_SPEC.obs_dtype,
                             initial_state=agent.initial_state(B))
    return agent, env, runner, storage


def _hand_gae(reward, value, first, next_value, next_first, gamma, lam):
    T, B = reward.shape
    adv = np.zeros((T, B))
    last = np.zeros(B)
    for t in reversed(range(T)):
        nonterminal = 1.0 - (next_first if t == T - 1 else first[t + 1]).astype(float)
        v_next = next_value if t == T - 1 else value[t + 1]
        delta = reward[t] + gamma * v_next * nonterminal - value[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
    return adv


def test_a_full_segment_records_every_step_bootstraps_and_computes_gae_as_by_hand():
    """B=3 envs (episodes of 3, 4, 5 steps), T=7: the raw rewards are the env's, the rewards its
    normalised ones (an independent normaliser fed the same stream), the values and o_T's
    bootstrap are the agent's on the recorded inputs, and the advantages are GAE's by hand."""
    B, T = 3, 7
    agent, env, runner, storage = _setup(B, T)
    start_state = tuple(x.clone() for x in runner.carry.state)
    seg = collect_segment(runner, storage, GAMMA, LAM, normalizer=RewardNormalizer(B, 0.99))
    s = seg.storage
    assert s is storage and seg.num_transitions == B * T and seg.outputs == []
    np.testing.assert_array_equal(s.raw_reward.numpy(), np.stack(env.paid))
    twin, first = RewardNormalizer(B, 0.99), s.first.clone()
    dones = torch.cat([first[1:], s.next_first[None]])  # step t's done is o_{t+1}'s first flag
    want = torch.stack([twin(torch.from_numpy(env.paid[t]), dones[t]) for t in range(T)])
    torch.testing.assert_close(s.reward, want, rtol=0, atol=0)
    assert [int(x) for x in s.first[:, 2]] == [1, 0, 0, 0, 0, 1, 0]  # env 2's episode is 5 steps long
    assert sorted((e["env"], e["length"]) for e in seg.episodes) == [(0, 3), (0, 3), (1, 4), (2, 5)]
    for a, b in zip(s.init_state, start_state):
        torch.testing.assert_close(a, b)
    with torch.no_grad():  # the stored inputs replayed in one pass give the stored values
        batch = s.minibatch(torch.arange(B))
        out = agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"], batch["state"])
        torch.testing.assert_close(out["value"].float(), s.value, rtol=1e-5, atol=1e-5)
        boot = runner.bootstrap().value
    torch.testing.assert_close(seg.next_value, boot)
    adv = _hand_gae(s.reward.numpy(), s.value.numpy(), s.first.numpy(), seg.next_value.numpy(),
                    s.next_first.numpy(), GAMMA, LAM)
    np.testing.assert_allclose(s.advantages.numpy(), adv, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s.returns.numpy(), adv + s.value.numpy(), rtol=1e-5, atol=1e-6)


def test_a_segment_cut_at_the_episode_end_has_no_bootstrap_and_its_lane():
    """A3C's and SAVN's cut: one env (episodes of 3 steps), room for 10: the segment ends after 3
    steps with V(o_T) = 0, returns the discounted rewards (lambda = 1), and the episode names the lane."""
    agent, env, runner, storage = _setup(1, 10)
    seg = collect_segment(runner, storage, GAMMA, 1.0, cut_at_episode_end=True, lanes=torch.tensor([5]))
    s = seg.storage
    assert s.num_steps == 3 and seg.num_transitions == 3 and bool(s.next_first.all())
    assert float(seg.next_value) == 0.0 and [e["env"] for e in seg.episodes] == [5]
    r = np.stack(env.paid)[:, 0]
    np.testing.assert_allclose(s.returns[:, 0].numpy(), [r[0] + GAMMA * r[1] + GAMMA ** 2 * r[2],
                                                         r[1] + GAMMA * r[2], r[2]], rtol=1e-6)
    assert s.extras["logits"].shape[0] == 3 and s.to_arrays()["fields"]["reward"].shape == (3, 1)
    # the next segment continues the same carry: a new episode, cut again after 3 steps
    nxt = collect_segment(runner, RolloutStorage(10, 1, FRAME, initial_state=runner.carry.state), GAMMA, 1.0,
                          cut_at_episode_end=True)
    assert nxt.storage.num_steps == 3 and bool(nxt.storage.first[0, 0])
    # a segment that fills its room before the episode ends is bootstrapped from V_hat(o_T)
    short = collect_segment(runner, RolloutStorage(2, 1, FRAME, initial_state=runner.carry.state), GAMMA, 1.0,
                            cut_at_episode_end=True)
    with torch.no_grad():
        boot = runner.bootstrap().value
    assert short.storage.num_steps == 2 and not bool(short.storage.next_first.all())
    assert float(short.next_value) != 0.0 and torch.equal(short.next_value, boot)


def test_keep_graph_hands_back_outputs_with_their_graph_and_stores_detached_values():
    agent, env, runner, storage = _setup(1, 10)
    seg = collect_segment(runner, storage, GAMMA, 1.0, cut_at_episode_end=True, keep_graph=True)
    assert len(seg.outputs) == 3 and all(o.value.grad_fn is not None for o in seg.outputs)
    assert not seg.storage.value.requires_grad and not seg.storage.advantages.requires_grad
    torch.stack([o.value for o in seg.outputs]).sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.parameters())


def test_without_keep_graph_the_agent_acts_with_autograd_off(monkeypatch):
    """PPO's, A2C's and A3C's segments build no graph (SAVN's keep_graph is the one exception):
    every act of the agent runs under no_grad, so a long rollout holds no activations."""
    agent, env, runner, storage = _setup(2, 6)
    act, grad_enabled = runner.act, []

    def spy(*args, **kwargs):
        grad_enabled.append(torch.is_grad_enabled())
        return act(*args, **kwargs)

    monkeypatch.setattr(runner, "act", spy)
    collect_segment(runner, storage, GAMMA, LAM)
    assert len(grad_enabled) == 6 and not any(grad_enabled)
    collect_segment(runner, storage, GAMMA, LAM, keep_graph=True)
    assert grad_enabled[6:] == [True] * 6


def test_the_injected_hooks_tick_each_step_and_a_stop_abandons_the_segment():
    agent, env, runner, storage = _setup(2, 6)
    ticks = []
    hooks = RunHooks(tick=lambda detail=None: ticks.append(detail), stopping=lambda: len(ticks) >= 2)
    with pytest.raises(SIGTERMException):
        collect_segment(runner, storage, GAMMA, LAM, hooks=hooks)
    assert len(ticks) == 2 and len(env.paid) == 2  # stopped before the third env step


@pytest.fixture
def spied(monkeypatch):
    """Every collect_segment call of the rollout DataModule and of the asynchronous workers."""
    calls = []

    def spy(runner, storage, gamma, gae_lambda, **kw):
        seg = collect_segment(runner, storage, gamma, gae_lambda, **kw)
        calls.append({"steps": seg.num_transitions, **{k: kw.get(k, False) for k in ("cut_at_episode_end", "keep_graph")},
                      "normalizer": kw.get("normalizer") is not None})
        return seg

    monkeypatch.setattr(src.rollout.datamodule, "collect_segment", spy)
    monkeypatch.setattr(src.algos.a3c, "collect_segment", spy)
    return calls


@pytest.mark.parametrize("algo", ["ppo", "a2c"])
def test_ppo_and_a2c_collect_through_it(spied, algo):
    extra = ["algo.num_workers=4", "algo.update_epochs=1"] if algo == "a2c" else ["env.num_envs=4"]
    cfg = load_config("multiscene_dynamic.yaml", [f"algo.name={algo}", "algo.num_steps=8", "algo.num_minibatches=1",
                                                  "trainer.torch_threads=1", *extra])
    module = build_module(cfg)
    dm = module.make_datamodule()
    dm.setup("fit")
    rollout = dm.collect(hooks=RunHooks())
    assert spied == [{"steps": 32, "cut_at_episode_end": False, "keep_graph": False, "normalizer": cfg.algo.norm_reward}]
    assert rollout.env_steps == 32 and rollout.storage.advantages.abs().sum() > 0


@pytest.mark.parametrize("algo", ["a3c", "savn"])
def test_a3c_and_savn_workers_collect_through_it(spied, tmp_path, algo):
    write_tiny_data_dir(tmp_path / "scenes")
    config = "navigation_dynamic_savn.yaml" if algo == "savn" else "navigation_dynamic_a3c.yaml"
    cfg = load_config(config, [*tiny_overrides(tmp_path / "scenes"), "env.navigation.train_max_steps=8",
                               "algo.num_steps=8", "algo.num_workers=1", "model.hidden_size=32",
                               "trainer.torch_threads=1"])
    module = build_module(cfg)
    work = (SAVNRollouts if algo == "savn" else WorkerRollouts)(cfg, 0, module.agent, module.configure_optimizers())
    report = work.rollout_and_update()
    assert spied == [{"steps": report.num_transitions, "cut_at_episode_end": True, "keep_graph": algo == "savn",
                      "normalizer": False}]
    assert report.storage["fields"]["returns"].shape == (report.num_transitions, 1) and report.optimizer_steps == 1
