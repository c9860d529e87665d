"""A2C: a2c_loss against a hand computation, and one update moving a real agent the right way."""
import pytest
import torch
from torch.distributions import Categorical

from src.errors import ConfigError
from src.config import load_config
from src.algos.losses import a2c_loss
from src.models.nav_agent import NavigationAgent


def test_a2c_loss_matches_hand_computation():
    logprob = torch.tensor([[-1.0, -0.5], [-2.0, -0.25]])
    entropy = torch.tensor([[1.5, 1.0], [0.5, 1.0]])
    value = torch.tensor([[0.5, -1.0], [2.0, 0.0]])
    advantages = torch.tensor([[1.0, -2.0], [0.5, 4.0]])
    returns = torch.tensor([[1.5, 0.0], [1.0, 2.0]])
    terms = a2c_loss(logprob, entropy, value, advantages, returns, ent_coef=0.01, vf_coef=0.5)
    # per worker (column), summed over t, then the mean of the 2 workers:
    # policy: -[(1*-1 + 0.5*-2), (-2*-0.5 + 4*-0.25)] = -[-2, 0] -> mean 1.0
    assert terms["policy"].item() == pytest.approx(1.0)
    # value: 0.5 [(1 + 1), (1 + 4)] = [1, 2.5] -> mean 1.75
    assert terms["value"].item() == pytest.approx(1.75)
    assert terms["entropy"].item() == pytest.approx(2.0)  # [2, 2]
    assert terms["loss"].item() == pytest.approx(1.0 + 0.5 * 1.75 - 0.01 * 2.0)


def test_a2c_loss_holds_advantages_and_returns_fixed():
    """One worker (B = 1) of T = 2 steps: d/dV 0.5 sum_t (V - R)^2 = V - R, d/dlog pi = -psi."""
    value = torch.tensor([[1.0], [2.0]], requires_grad=True)
    logprob = torch.tensor([[-1.0], [-1.0]], requires_grad=True)
    adv = torch.tensor([[1.0], [-1.0]], requires_grad=True)
    returns = torch.zeros(2, 1, requires_grad=True)
    a2c_loss(logprob, torch.zeros(2, 1), value, adv, returns, 0.0, 1.0)["loss"].backward()
    assert adv.grad is None and returns.grad is None
    torch.testing.assert_close(value.grad, torch.tensor([[1.0], [2.0]]))
    torch.testing.assert_close(logprob.grad, torch.tensor([[-1.0], [1.0]]))


def _fixed_batch(T=4, B=3):
    torch.manual_seed(0)
    agent = NavigationAgent(6, (4, 2, 2), 3, critic="dynamic", num_basis=3, hidden_size=16)
    g = torch.Generator().manual_seed(0)
    obs = {"features": torch.rand(T, B, 4, 2, 2, generator=g).half(), "target": torch.randn(T, B, 3, generator=g)}
    first = torch.zeros(T, B, dtype=torch.bool)
    first[0] = True
    action = torch.randint(0, 6, (T, B), generator=g)

    def forward():
        out = agent(obs, action, torch.zeros(T, B), first, agent.initial_state(B))
        dist = Categorical(logits=out["logits"])
        return dist.log_prob(action), dist.entropy(), out["value"]

    return agent, forward


def _one_step(agent, forward, advantages, returns, ent_coef, vf_coef):
    """One AMSGrad Adam step (SAVN's optimizer) on a2c_loss; returns the terms before and after."""
    opt = torch.optim.Adam(agent.parameters(), lr=1e-4, amsgrad=True)
    before = a2c_loss(*forward(), advantages, returns, ent_coef, vf_coef)
    params = [p.detach().clone() for p in agent.parameters()]
    before["loss"].backward()
    opt.step()
    assert any(not torch.equal(a, b) for a, b in zip(params, agent.parameters()))
    with torch.no_grad():
        after = a2c_loss(*forward(), advantages, returns, ent_coef, vf_coef)
    return before, after


@pytest.mark.parametrize("env", [0, 2])
def test_policy_step_makes_advantaged_actions_likelier(env):
    """Advantage +1 on one env's actions, 0 elsewhere: their mean log-probability rises."""
    agent, forward = _fixed_batch()
    adv = torch.zeros(4, 3)
    adv[:, env] = 1.0
    lp_before = forward()[0][:, env].mean().item()
    _one_step(agent, forward, adv, torch.zeros(4, 3), ent_coef=0.0, vf_coef=0.0)
    with torch.no_grad():
        assert forward()[0][:, env].mean().item() > lp_before
    adv[:, env] = -1.0  # and a negative advantage makes them less likely
    agent, forward = _fixed_batch()
    _one_step(agent, forward, adv, torch.zeros(4, 3), ent_coef=0.0, vf_coef=0.0)
    with torch.no_grad():
        assert forward()[0][:, env].mean().item() < lp_before


def test_value_step_moves_v_hat_towards_returns_and_total_loss_falls():
    agent, forward = _fixed_batch()
    before, after = _one_step(agent, forward, torch.zeros(4, 3), torch.full((4, 3), 2.0), 0.0, 0.5)
    assert after["value"] < before["value"]
    agent, forward = _fixed_batch()
    adv = torch.randn(4, 3, generator=torch.Generator().manual_seed(1))
    before, after = _one_step(agent, forward, adv, torch.full((4, 3), 2.0), 0.01, 0.5)
    assert after["loss"] < before["loss"]


def test_a2c_config_checks():
    cfg = load_config("coinrun_baseline.yaml", ["algo.name=a2c", "algo.update_epochs=1", "algo.num_minibatches=1",
                                                "algo.num_workers=4", "algo.num_steps=50"])
    from src.config.schema import rollout_envs, updates_for
    assert rollout_envs(cfg) == 4 and updates_for(cfg) == -(-cfg.trainer.total_steps // 200)
    with pytest.raises(ConfigError, match="algo.name=a2c uses each rollout once"):
        load_config("coinrun_baseline.yaml", ["algo.name=a2c"])  # update_epochs=3
    per_worker = load_config("coinrun_baseline.yaml", ["algo.name=a2c", "algo.update_epochs=1",
                                                       "algo.num_workers=12", "algo.num_minibatches=12"])
    assert per_worker.algo.num_minibatches == 12  # one Adam step per worker sequence, as A3C's count
    with pytest.raises(ConfigError, match="algo.num_workers=12 must be divisible by algo.num_minibatches=5"):
        load_config("coinrun_baseline.yaml", ["algo.name=a2c", "algo.update_epochs=1", "algo.num_workers=12",
                                              "algo.num_minibatches=5"])
    with pytest.raises(ConfigError, match="algo.num_workers=0"):
        load_config("coinrun_baseline.yaml", ["algo.name=a2c", "algo.update_epochs=1", "algo.num_minibatches=1",
                                              "algo.num_workers=0"])
