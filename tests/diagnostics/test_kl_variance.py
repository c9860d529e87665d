"""KL(pi_old || pi_new) and the per-level accumulator."""
import pytest
import torch
from torch.distributions import Categorical, kl_divergence

from src.diagnostics.kl import kl_old_new
from src.diagnostics.variance import LevelAccumulator


def test_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    old, new = torch.randn(32, 8, 15, generator=g), torch.randn(32, 8, 15, generator=g)
    expected = kl_divergence(Categorical(logits=old), Categorical(logits=new)).mean()
    assert kl_old_new(old, new).item() == pytest.approx(expected.item(), rel=1e-5)
    assert kl_old_new(old, old).item() == pytest.approx(0.0, abs=1e-7)


def test_level_accumulator_groups_by_level_seed():
    acc = LevelAccumulator(("x", "y"))
    acc.add(torch.tensor([[3, 5], [3, 3]]), x=torch.tensor([[1.0, 10.0], [2.0, 3.0]]),
            y=torch.tensor([[0.0, 1.0], [0.0, 3.0]]))
    acc.add(torch.tensor([5]), x=torch.tensor([20.0]), y=torch.tensor([3.0]))
    assert acc.rows() == [[3, 3, pytest.approx(2.0), pytest.approx(1.0)],
                          [5, 2, pytest.approx(15.0), pytest.approx(2.0)]]
    acc.reset()
    assert acc.rows() == []


def _stubs(dm, agent, rollout):
    """The trainer and module attributes the callbacks read, and the metrics they log."""
    from types import SimpleNamespace

    logged = {}
    pl_module = SimpleNamespace(agent=agent, device=torch.device("cpu"), cfg=dm.cfg, rollout=rollout,
                                log=lambda name, value, **kw: logged.__setitem__(name, float(value)))
    trainer = SimpleNamespace(datamodule=dm, precision_plugin=dm.trainer.precision_plugin, current_epoch=0,
                              max_epochs=10, logger=None, is_global_zero=True)
    return trainer, pl_module, logged


def test_kl_is_zero_before_any_update_and_exact_after_a_known_policy_change(monkeypatch):
    from coded_envs import make_rl2_datamodule
    from src.diagnostics.kl import KLCallback

    dm, agent, env, cfg = make_rl2_datamodule(monkeypatch, B=6, T=5)
    rollout = dm.collect()
    trainer, pl_module, logged = _stubs(dm, agent, rollout)
    callback = KLCallback(num_envs=4)
    callback.measure(trainer, pl_module)  # the policy that collected the rollout: no change yet
    assert logged["diagnostics/kl_old_new"] == pytest.approx(0.0, abs=1e-6)
    delta = torch.tensor([0.5, -1.0, 0.0, 2.0, 0.25])
    with torch.no_grad():
        agent.actor.bias += delta  # shifts every logit of every state by delta, exactly
    torch.manual_seed(7)
    callback.measure(trainer, pl_module)
    torch.manual_seed(7)
    idx = torch.randperm(6)[:4]
    old = torch.log_softmax(dm.storage.extras["logits"][:, idx], -1)
    new = torch.log_softmax(dm.storage.extras["logits"][:, idx] + delta, -1)
    expected = (old.exp() * (old - new)).sum(-1).mean().item()
    assert expected > 0.05
    assert logged["diagnostics/kl_old_new"] == pytest.approx(expected, rel=1e-4)


def test_advantage_variance_and_value_error_recomputed_from_the_storage(monkeypatch):
    from coded_envs import make_rl2_datamodule
    from src.diagnostics.variance import AdvantageVarianceCallback

    dm, agent, env, cfg = make_rl2_datamodule(monkeypatch, B=4, T=9)
    dm.collect()
    rollout = dm.collect()
    s = dm.storage
    trainer, pl_module, logged = _stubs(dm, agent, rollout)
    AdvantageVarianceCallback(every_n_updates=0).measure(trainer, pl_module)
    assert logged["diagnostics/advantage_variance"] == pytest.approx((s.advantages.double() ** 2).mean().item(),
                                                                      rel=1e-6)
    # the empirical discounted return (lambda = 1), cut at episode starts, bootstrapped at the end
    gamma, T = cfg.algo.gamma, s.num_steps
    returns = torch.zeros(T, s.num_envs, dtype=torch.float64)
    following = rollout.next_value.double()
    for t in reversed(range(T)):
        cut = s.next_first if t == T - 1 else s.first[t + 1]
        following = s.reward[t].double() + gamma * (~cut).double() * following
        returns[t] = following
    expected = ((returns - s.value.double()) ** 2).mean().item()
    assert logged["diagnostics/value_error"] == pytest.approx(expected, rel=1e-5)
    assert logged["diagnostics/value_error"] != pytest.approx(logged["diagnostics/advantage_variance"], rel=1e-3)
