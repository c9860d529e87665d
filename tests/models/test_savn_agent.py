"""SAVN's learned loss and inner steps (src/models/savn.py) on a tiny model: one inner step against
a hand-computed SGD step, the meta-gradient against finite differences, the loss's independence
of rewards, and evaluation that adapts without touching the shared weights."""
from __future__ import annotations

import inspect

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from nav_tiny import tiny_overrides, write_tiny_data_dir
from src.config import load_config
from src.models import savn
from src.models.savn import LEARNED, LearnedLoss, SAVNAgent
from src.rollout import evaluation

A, FEAT, TARGET, HIDDEN = 6, (3, 2, 2), 4, 5


def tiny_agent(k=2, limit=4, lr=0.1, dtype=torch.float32, seed=0) -> SAVNAgent:
    torch.manual_seed(seed)
    agent = SAVNAgent(A, FEAT, TARGET, critic="dynamic", num_basis=2, hidden_size=HIDDEN,
                      adapt_every=k, gradient_limit=limit, inner_lr=lr).to(dtype)
    for p in agent.parameters():  # larger weights than the init, so that every path carries signal
        p.data.add_(0.3 * torch.randn_like(p))
    return agent


def episode_inputs(T: int, dtype=torch.float32, seed=1) -> list:
    """T single-env steps of inputs (obs, prev_action, prev_reward, first), the first one starting an episode."""
    g = torch.Generator().manual_seed(seed)
    steps = []
    for t in range(T):
        obs = {"features": torch.rand((1, 1, *FEAT), generator=g, dtype=dtype),
               "target": torch.rand((1, 1, TARGET), generator=g, dtype=dtype)}
        steps.append((obs, torch.randint(0, A, (1, 1), generator=g), torch.randn((1, 1), generator=g, dtype=dtype),
                      torch.tensor([[t == 0]])))
    return steps


def run(policy, steps, dtype=torch.float32) -> list:
    """Feed the steps to `policy` one at a time, carrying its recurrent state; the outputs."""
    state = tuple(s.to(dtype) for s in policy.initial_state(1))
    outs = []
    for obs, prev_action, prev_reward, first in steps:
        out = policy(obs, prev_action, prev_reward, first, state)
        state = out["state"]
        outs.append(out)
    return outs


def hand_learned_loss(loss: LearnedLoss, rows: torch.Tensor) -> torch.Tensor:
    """SAVN's TCN written out: y1[c, f] = b1[c] + sum_i W1[c, i, 0] x[i, f - 1] + W1[c, i, 1] x[i, f]
    (causal, dilation 1), leaky ReLU; y2[f] = b2 + sum_c W2[0, c, 0] z[c, f - 2] + W2[0, c, 1] z[c, f]
    (dilation 2), leaky ReLU; the loss is ||y2||_2."""
    (w1, b1), (w2, b2) = [(c.weight, c.bias) for c in loss.convs]
    F_ = rows.shape[1]
    shift = lambda x, d: torch.cat([torch.zeros_like(x[:, :d]), x[:, :F_ - d]], 1)  # noqa: E731  x[:, f - d]
    z = F.leaky_relu(b1[:, None] + w1[:, :, 0] @ shift(rows, 1) + w1[:, :, 1] @ rows)
    y = F.leaky_relu(b2[:, None] + w2[:, :, 0] @ shift(z, 2) + w2[:, :, 1] @ z)
    return torch.sqrt((y ** 2).sum())


@pytest.mark.parametrize("grad_mode", [torch.enable_grad, torch.no_grad])  # evaluation runs under no_grad
def test_one_inner_step_is_the_hand_computed_sgd_step_and_leaves_the_learned_loss_alone(grad_mode):
    k, lr = 2, 0.1
    agent = tiny_agent(k=k, lr=lr)
    before = {n: p.detach().clone() for n, p in agent.named_parameters()}
    steps = episode_inputs(k + 1)
    policy = agent.episode_policy()
    with grad_mode():
        run(policy, steps)
    assert policy.inner_steps == 1 and len(policy.learned_losses) == 1  # taken before step k + 1
    adapted = policy.envs[0].params

    # by hand: the rows [h_t, pi_t] of the first k steps under the agent's own weights
    state, rows = agent.initial_state(1), []
    for obs, prev_action, prev_reward, first in steps[:k]:
        out = agent(obs, prev_action, prev_reward, first, state)
        state = out["state"]
        rows.append(torch.cat([state[0][0, 0], torch.softmax(out["logits"][0, 0], -1)]))
    loss = hand_learned_loss(agent.learned_loss, torch.stack(rows))
    assert policy.learned_losses[0] == pytest.approx(loss.item(), rel=1e-5)
    names = [n for n, _ in agent.named_parameters()]
    grads = dict(zip(names, torch.autograd.grad(loss, list(agent.parameters()), allow_unused=True)))
    for name, p in agent.named_parameters():
        if name.startswith(LEARNED):
            assert adapted[name] is p  # SAVN's SGD_step skips the learned loss's own parameters
        elif grads[name] is None:
            assert adapted[name] is p and name.startswith("critic.")  # the value heads are not on the loss's path
        else:
            torch.testing.assert_close(adapted[name], p - lr * grads[name], rtol=1e-5, atol=1e-7)
    assert not torch.equal(adapted["lstm.weight_ih"], agent.lstm.weight_ih)
    for name, p in agent.named_parameters():  # the agent's own weights did not move
        assert torch.equal(p, before[name]) and p.grad is None


def _meta_objective(agent, steps, actions) -> torch.Tensor:
    """An episode's loss on outputs produced under theta_0, then (after the inner step) theta_1."""
    outs = run(agent.episode_policy(meta=True), steps, torch.float64)
    logp = torch.stack([torch.log_softmax(o["logits"][0, 0], -1)[a] for o, a in zip(outs, actions)])
    values = torch.stack([o["value"][0, 0] for o in outs])
    return logp.sum() + (values ** 2).sum()


def test_the_meta_gradient_matches_finite_differences_through_one_inner_step():
    """Tolerance: central differences in float64 with eps 1e-5 (at 1e-6 float64 roundoff alone
    reaches 1e-5 of the smallest checked gradient; at 1e-5 all agree to 2e-7), relative error below 1e-5."""
    agent = tiny_agent(k=2, limit=1, lr=0.5, dtype=torch.float64)
    steps, actions = episode_inputs(4, torch.float64), [1, 4, 2, 5]
    agent.zero_grad()
    _meta_objective(agent, steps, actions).backward()
    params = dict(agent.named_parameters())
    checked = [("learned_loss.convs.0.weight", (3, 1, 0)), ("learned_loss.convs.1.bias", (0,)),
               ("lstm.weight_ih", (2, 5)), ("actor.weight", (1, 3)), ("image.bias", (4,)), ("critic.mu.weight", (1, 2))]
    eps = 1e-5
    for name, index in checked:
        p = params[name]
        saved, values = p[index].item(), []
        for value in (saved + eps, saved - eps):
            with torch.no_grad():
                p[index] = value
            values.append(_meta_objective(agent, steps, actions).item())
        with torch.no_grad():
            p[index] = saved
        numeric = (values[0] - values[1]) / (2 * eps)
        assert p.grad[index].item() == pytest.approx(numeric, rel=1e-5, abs=1e-9), name
    # The learned loss's parameters are reached only through the inner step's gradient: a
    # first-order step (no create_graph) would give them no gradient at all.
    assert params["learned_loss.convs.0.weight"].grad.abs().sum() > 0


def test_the_learned_loss_takes_no_reward_input():
    assert list(inspect.signature(LearnedLoss.forward).parameters) == ["self", "rows"]
    agent = tiny_agent(k=2, limit=3)
    steps = episode_inputs(7)
    other = [(obs, a, torch.randn_like(r) * 100, first) for obs, a, r, first in steps]  # other rewards
    results = []
    for inputs in (steps, other):
        policy = agent.episode_policy()
        run(policy, inputs)
        results.append(policy)
    a, b = results
    assert a.inner_steps == b.inner_steps == 3
    assert a.learned_losses == b.learned_losses
    assert all(torch.equal(a.envs[0].params[n], b.envs[0].params[n]) for n in a.envs[0].params)


def test_evaluation_takes_inner_steps_and_leaves_the_shared_weights_unchanged(tmp_path, monkeypatch):
    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_savn.yaml", [
        *tiny_overrides(tmp_path / "scenes"), "model.hidden_size=16", "env.navigation.eval_max_steps=20",
        "algo.savn.adapt_every=3", "algo.savn.inner_lr=0.01"])
    from src.models.build import build_agent

    torch.manual_seed(0)
    agent = build_agent(cfg)
    before = {n: p.detach().clone() for n, p in agent.named_parameters()}
    policies, original = [], SAVNAgent.episode_policy

    def spy(self, meta=False):
        policies.append(original(self, meta))
        return policies[-1]

    monkeypatch.setattr(SAVNAgent, "episode_policy", spy)
    moved, sgd_step = [], savn.sgd_step

    def recorded_step(params, names, *args, **kwargs):
        new = sgd_step(params, names, *args, **kwargs)
        moved.append(not torch.equal(new["lstm.weight_ih"], params["lstm.weight_ih"]))
        return new

    monkeypatch.setattr(savn, "sgd_step", recorded_step)
    episodes = evaluation.split_episodes(agent, cfg, "val", num_episodes=6, num_envs=1, max_steps=500)
    (policy,) = policies
    assert len(episodes) == 6
    # one inner step before steps 4, 7, 10 and 13 of an episode that gets there (limit 4)
    expected = sum(min(4, (e["length"] - 1) // 3) for e in episodes)
    assert policy.inner_steps == expected > 0
    assert len(policy.learned_losses) == expected and np.isfinite(policy.learned_losses).all()
    assert len(moved) == expected and all(moved)  # each inner step changed the acting weights
    for name, p in agent.named_parameters():
        assert torch.equal(p, before[name]) and p.grad is None


def test_a_batch_of_envs_adapts_each_env_as_if_it_ran_alone():
    """Envs of one batch adapt at different steps (their episodes start at different times): each
    env's outputs equal those of a policy that steps that env alone, under no_grad as in evaluation."""
    agent = tiny_agent(k=2, limit=3)
    T, restart = 9, 3
    alone = [episode_inputs(T, seed=1), episode_inputs(T, seed=2)]
    alone[1] = [(o, a, r, torch.tensor([[t in (0, restart)]])) for t, (o, a, r, _) in enumerate(alone[1])]
    batched = []
    for (o0, a0, r0, f0), (o1, a1, r1, f1) in zip(*alone):
        batched.append(({k: torch.cat([o0[k], o1[k]], 1) for k in o0}, torch.cat([a0, a1], 1), torch.cat([r0, r1], 1),
                        torch.cat([f0, f1], 1)))
    with torch.no_grad():
        policy = agent.episode_policy()
        state, outs = tuple(s for s in agent.initial_state(2)), []
        for inputs in batched:
            outs.append(policy(*inputs, state))
            state = outs[-1]["state"]
        singles = [agent.episode_policy() for _ in alone]
        single_outs = [run(p, steps) for p, steps in zip(singles, alone)]
    for b in range(2):
        for t in range(T):
            torch.testing.assert_close(outs[t]["logits"][:, b], single_outs[b][t]["logits"][:, 0], rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(outs[t]["value"][:, b], single_outs[b][t]["value"][:, 0], rtol=1e-5, atol=1e-6)
    # env 0: inner steps before steps 3, 5 and 7 (limit 3); env 1 restarts at step 3, then before 5 and 7 once more
    assert policy.inner_steps == sum(p.inner_steps for p in singles) == 3 + 1 + 2


def _plain_steps(agent, params, steps, state):
    """`agent` under `params` (functional_call), one step at a time from `state`: outputs, state."""
    from torch.func import functional_call

    outs = []
    for obs, prev_action, prev_reward, first in steps:
        out = functional_call(agent, params, (obs, prev_action, prev_reward, first, state))
        state = out["state"]
        outs.append(out)
    return outs, state


def test_two_episodes_adapt_once_each_and_the_second_starts_from_theta0():
    """k = 2, a limit of 1, two episodes in one env (4 steps, then 3): the evaluation policy's
    outputs equal a hand computation: steps 0-1 under theta_0, one SGD step on the learned loss of
    their rows [h, pi], steps 2-3 under theta_1 = theta_0 - lr grad (no second step: the limit);
    episode 2 starts again from theta_0 and the zero state, and adapts after its own first 2 steps."""
    agent = tiny_agent(k=2, limit=1, lr=0.5, dtype=torch.float64)
    steps = episode_inputs(7, torch.float64, seed=5)
    obs, prev_action, prev_reward, _ = steps[4]
    steps[4] = (obs, prev_action, prev_reward, torch.tensor([[True]]))  # episode 2 starts at step 4
    with torch.no_grad():
        outs = run(agent.episode_policy(meta=False), steps, torch.float64)

    theta0 = dict(agent.named_parameters())
    names = [n for n in theta0 if not n.startswith(LEARNED)]
    expected = []
    for episode in (steps[:4], steps[4:]):
        state = tuple(s.to(torch.float64) for s in agent.initial_state(1))
        first, state_after = _plain_steps(agent, theta0, episode[:2], state)
        rows = torch.stack([torch.cat([o["state"][0][0, 0], o["state"][2][0, 0]]) for o in first])
        loss = agent.learned_loss(rows)
        grads = torch.autograd.grad(loss, [theta0[n] for n in names], allow_unused=True)
        theta1 = {**theta0, **{n: theta0[n] - 0.5 * g for n, g in zip(names, grads) if g is not None}}
        later, _ = _plain_steps(agent, theta1, episode[2:], state_after)
        expected += first + later
    for t, (got, want) in enumerate(zip(outs, expected)):
        for key in ("logits", "value"):
            torch.testing.assert_close(got[key], want[key].detach(), rtol=1e-9, atol=1e-12, msg=f"step {t} {key}")
    plain = agent(*steps[4][:3], steps[4][3], tuple(s.to(torch.float64) for s in agent.initial_state(1)))
    torch.testing.assert_close(outs[4]["logits"], plain["logits"].detach(), rtol=0, atol=0)  # theta_0 again
    assert not torch.allclose(outs[2]["logits"], _plain_steps(agent, theta0, steps[:3], tuple(
        s.to(torch.float64) for s in agent.initial_state(1)))[0][2]["logits"])  # theta_1 differs from theta_0
