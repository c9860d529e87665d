"""Critic heads of Fig. 3: outcomes checked against values computed by hand from the weights."""
import math

import pytest
import torch
from torch import nn

from src.config import load_config
from src.models.agent import ActorCritic
from src.models.build import build_agent
from src.models.critics import BaselineCritic, ControlCritic, DynamicCritic, make_critic


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# ---- dynamic critic: V_hat = sum_i alpha_i mu_i (Eq. 8-9) -------------------------------------

def test_dynamic_value_on_hand_set_weights():
    # in_features=2, N_b=2. alpha logits = [0, ln 3] for every h -> alpha = [1/4, 3/4];
    # mu = identity(h) -> for h = [2, 4]: mu = [2, 4];  V = 1/4*2 + 3/4*4 = 0.5 + 3 = 3.5.
    critic = DynamicCritic(in_features=2, num_basis=2)
    with torch.no_grad():
        critic.alpha_logits.weight.zero_()
        critic.alpha_logits.bias.copy_(torch.tensor([0.0, math.log(3.0)]))
        critic.mu.weight.copy_(torch.eye(2))
        critic.mu.bias.zero_()
    out = critic(torch.tensor([[2.0, 4.0]]))
    assert torch.allclose(out["alpha"], torch.tensor([[0.25, 0.75]]), atol=1e-6)
    assert torch.allclose(out["mu"], torch.tensor([[2.0, 4.0]]), atol=1e-6)
    assert torch.allclose(out["value"], torch.tensor([3.5]), atol=1e-6)


def test_dynamic_value_equals_sum_alpha_mu_from_layer_weights():
    torch.manual_seed(0)
    critic = DynamicCritic(in_features=16, num_basis=5)
    with torch.no_grad():  # make alpha far from uniform so the weighting matters
        critic.alpha_logits.weight.normal_(0, 1.0)
        critic.alpha_logits.bias.normal_(0, 1.0)
    h = torch.randn(3, 4, 16)
    out = critic(h)

    Wa, ba = critic.alpha_logits.weight.detach().double(), critic.alpha_logits.bias.detach().double()
    Wm, bm = critic.mu.weight.detach().double(), critic.mu.bias.detach().double()
    hd = h.double()
    for t in range(3):
        for b in range(4):
            x = hd[t, b]
            logits = [float(Wa[i] @ x + ba[i]) for i in range(5)]
            z = sum(math.exp(l) for l in logits)
            alpha = [math.exp(l) / z for l in logits]
            mu = [float(Wm[i] @ x + bm[i]) for i in range(5)]
            value = sum(a * m for a, m in zip(alpha, mu))
            assert out["value"][t, b].item() == pytest.approx(value, abs=1e-5)
            assert out["alpha"][t, b].tolist() == pytest.approx(alpha, abs=1e-6)
            assert out["mu"][t, b].tolist() == pytest.approx(mu, abs=1e-5)
    assert out["value"].shape == (3, 4)
    assert out["alpha"].shape == out["mu"].shape == (3, 4, 5)


def test_dynamic_alpha_is_a_distribution():
    torch.manual_seed(1)
    critic = DynamicCritic(in_features=8, num_basis=7)
    with torch.no_grad():
        critic.alpha_logits.weight.normal_(0, 5.0)  # extreme logits
    alpha = critic(torch.randn(50, 8) * 10)["alpha"]
    assert (alpha >= 0).all()
    assert torch.allclose(alpha.sum(-1), torch.ones(50), atol=1e-6)


def test_dynamic_value_gradients_reach_alpha_and_mu_layers():
    torch.manual_seed(2)
    critic = DynamicCritic(in_features=8, num_basis=4)
    critic(torch.randn(10, 8))["value"].sum().backward()
    for layer in (critic.alpha_logits, critic.mu):
        assert layer.weight.grad is not None and layer.bias.grad is not None
        assert layer.weight.grad.abs().sum() > 0
        assert layer.bias.grad.abs().sum() > 0


# ---- baseline and control ---------------------------------------------------------------------

def test_baseline_output_shape_and_value():
    critic = BaselineCritic(in_features=8)
    h = torch.randn(5, 3, 8)
    v = critic(h)["value"]
    assert v.shape == (5, 3)
    expected = h @ critic.fc.weight.detach()[0] + critic.fc.bias.detach()[0]
    assert torch.allclose(v, expected, atol=1e-6)
    assert critic(torch.randn(7, 8))["value"].shape == (7,)


def test_control_structure_hidden_2nb_relu():
    nb = 3
    critic = ControlCritic(in_features=4, num_basis=nb)
    assert (critic.hidden.in_features, critic.hidden.out_features) == (4, 2 * nb)
    assert (critic.out.in_features, critic.out.out_features) == (2 * nb, 1)
    # Hidden pre-activations for h=[1,0,0,0] are the first weight column + bias: set them to
    # [1, -2, 3, -4, 5, -6]; ReLU keeps [1, 0, 3, 0, 5, 0]; out weights all 1, bias 0.5 -> 9.5.
    with torch.no_grad():
        critic.hidden.weight.zero_()
        critic.hidden.weight[:, 0] = torch.tensor([1.0, -2.0, 3.0, -4.0, 5.0, -6.0])
        critic.hidden.bias.zero_()
        critic.out.weight.fill_(1.0)
        critic.out.bias.fill_(0.5)
    v = critic(torch.tensor([[1.0, 0.0, 0.0, 0.0]]))["value"]
    assert v.shape == (1,)
    assert v.item() == pytest.approx(9.5)


# ---- parameter counts ---------------------------------------------------------------------------

@pytest.mark.parametrize("nb", [1, 2, 6, 10])
def test_parameter_counts(nb):
    assert n_params(BaselineCritic(256)) == 257
    dynamic, control = n_params(DynamicCritic(256, nb)), n_params(ControlCritic(256, nb))
    assert dynamic == 2 * (256 * nb + nb)
    assert control == 256 * 2 * nb + 2 * nb + 2 * nb + 1
    assert abs(control - dynamic) < 0.01 * dynamic


def test_full_agent_dynamic_increase_is_small():
    # Counts do not depend on values: build on the meta device to skip the (slow) orthogonal init.
    with torch.device("meta"):
        baseline = ActorCritic(num_actions=15, obs_shape=(64, 64, 3), critic="baseline")
    total = baseline.num_parameters()
    assert total == n_params(baseline)
    for nb in range(1, 11):
        with torch.device("meta"):
            dynamic = ActorCritic(num_actions=15, obs_shape=(64, 64, 3), critic="dynamic",
                                  num_basis=nb)
        increase = dynamic.num_parameters() - total
        assert increase == 2 * (256 * nb + nb) - 257  # only the critic head differs
        assert 0 < increase < 0.01 * total


def test_make_critic_kinds():
    assert isinstance(make_critic("baseline", 8, 3), BaselineCritic)
    assert isinstance(make_critic("dynamic", 8, 3), DynamicCritic)
    assert isinstance(make_critic("control", 8, 3), ControlCritic)
    with pytest.raises(ValueError, match="bogus"):
        make_critic("bogus", 8, 3)


def test_make_critic_passes_sizes_through():
    for kind, count in (("baseline", 8 + 1), ("dynamic", 2 * (8 * 3 + 3)), ("control", 8 * 6 + 6 + 6 + 1)):
        assert n_params(make_critic(kind, 8, 3)) == count, kind


def test_default_sizes_are_the_papers():
    assert BaselineCritic().fc.in_features == 256
    for cls in (DynamicCritic, ControlCritic):
        critic = cls()
        first = critic.alpha_logits if cls is DynamicCritic else critic.hidden
        assert first.in_features == 256 and first.out_features == (6 if cls is DynamicCritic else 12)


@pytest.mark.parametrize("make, layers", [
    (lambda: BaselineCritic(64), {"fc": 1.0}),
    (lambda: DynamicCritic(64, 4), {"alpha_logits": 0.01, "mu": 1.0}),  # near-uniform alpha at the start
    (lambda: ControlCritic(64, 4), {"hidden": 2 ** 0.5, "out": 1.0}),
])
def test_heads_start_orthogonal_with_their_gains_and_zero_bias(make, layers):
    """Orthogonal init with gain g: the weight's singular values all equal g (cleanrl's heads)."""
    torch.manual_seed(0)
    critic = make()
    for name, gain in layers.items():
        layer = getattr(critic, name)
        singular = torch.linalg.svdvals(layer.weight.detach())
        torch.testing.assert_close(singular, torch.full_like(singular, gain), rtol=1e-4, atol=1e-6, msg=name)
        assert torch.equal(layer.bias, torch.zeros_like(layer.bias)), name


# ---- the dynamic critic's open choices (model.alpha_init_gain, mu_bias_spread, alpha_temperature) ----

def test_the_open_choices_default_to_the_heads_of_before_and_each_does_what_it_says():
    torch.manual_seed(3)
    default = DynamicCritic(16, 4)
    torch.manual_seed(3)
    alpha = nn.Linear(16, 4)
    nn.init.orthogonal_(alpha.weight, 0.01)
    mu = nn.Linear(16, 4)
    nn.init.orthogonal_(mu.weight, 1.0)
    assert torch.equal(default.alpha_logits.weight, alpha.weight) and torch.equal(default.mu.weight, mu.weight)
    assert not default.alpha_logits.bias.any() and not default.mu.bias.any()
    # orthogonal rows of norm = gain (4 rows of 16)
    wide = DynamicCritic(16, 4, alpha_init_gain=1.0)
    assert torch.allclose(wide.alpha_logits.weight.norm(dim=1), torch.ones(4), atol=1e-5)
    spread = DynamicCritic(16, 4, mu_bias_spread=1.5)
    assert torch.allclose(spread.mu.bias, torch.tensor([-1.5, -0.5, 0.5, 1.5]))
    h = torch.randn(5, 16)
    hot = DynamicCritic(16, 4, alpha_init_gain=1.0, alpha_temperature=0.25)
    logits = hot.alpha_logits(h)
    out = hot(h)
    assert torch.allclose(out["alpha"], torch.softmax(logits / 0.25, -1))
    assert torch.allclose(out["value"], (out["alpha"] * out["mu"]).sum(-1))


def test_the_agent_builder_passes_the_open_choices_to_the_dynamic_critic_only():
    cfg = load_config("multiscene_dynamic.yaml", ["model.mu_bias_spread=2.0", "model.alpha_temperature=0.5"])
    critic = build_agent(cfg).critic
    assert torch.allclose(critic.mu.bias, torch.tensor([-2.0, 0.0, 2.0])) and critic.temperature == 0.5
    assert isinstance(build_agent(load_config("multiscene_baseline.yaml")).critic, BaselineCritic)
