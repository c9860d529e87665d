"""NavigationAgent (SAVN's non-adaptive A3C model): shapes, resets at `first`, the carried previous
action distribution, and the three critics."""
import pytest
import torch

from src.models.nav_agent import NavigationAgent

A, C, H, W, D, HID = 6, 8, 3, 3, 5, 16


def make_agent(critic="baseline", num_basis=3, seed=0):
    torch.manual_seed(seed)
    return NavigationAgent(A, (C, H, W), D, critic=critic, num_basis=num_basis, hidden_size=HID)


def random_obs(T, B, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"features": torch.rand(T, B, C, H, W, generator=g).half(), "target": torch.randn(T, B, D, generator=g)}


def run(agent, obs, first, state):
    T, B = first.shape
    return agent(obs, torch.zeros(T, B, dtype=torch.long), torch.zeros(T, B), first, state)


def random_state(B, seed=1):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(1, B, HID, generator=g), torch.randn(1, B, HID, generator=g),
            torch.softmax(torch.randn(1, B, A, generator=g), -1))


@pytest.mark.parametrize("critic", ["baseline", "dynamic", "control"])
def test_forward_shapes_and_state(critic):
    T, B = 4, 3
    agent = make_agent(critic)
    out = run(agent, random_obs(T, B), torch.zeros(T, B, dtype=torch.bool), agent.initial_state(B))
    assert out["logits"].shape == (T, B, A) and out["value"].shape == (T, B)
    h, c, p = out["state"]
    assert h.shape == c.shape == (1, B, HID) and p.shape == (1, B, A)
    # the carried distribution is the softmax of the last step's logits
    torch.testing.assert_close(p[0], torch.softmax(out["logits"][-1], -1))
    if critic == "dynamic":
        assert out["alpha"].shape == out["mu"].shape == (T, B, 3)
        torch.testing.assert_close(out["value"], (out["alpha"] * out["mu"]).sum(-1))
    else:
        assert "alpha" not in out


def test_initial_state_is_zero_with_prev_probs():
    h, c, p = make_agent().initial_state(5)
    assert h.shape == (1, 5, HID) and p.shape == (1, 5, A)
    assert not h.any() and not c.any() and not p.any()


def test_first_resets_lstm_state_and_prev_action_distribution():
    T, B = 5, 2
    agent = make_agent()
    obs = random_obs(T, B)
    first = torch.zeros(T, B, dtype=torch.bool)
    first[2, 1] = True  # env 1 starts a new episode at t=2
    out = run(agent, obs, first, random_state(B))
    # env 1 from t=2 must equal a fresh start (zero h, c and prev probs) on the suffix
    suffix = {k: v[2:, 1:2] for k, v in obs.items()}
    suffix_first = torch.zeros(T - 2, 1, dtype=torch.bool)
    suffix_first[0] = True
    fresh = run(agent, suffix, suffix_first, random_state(1, seed=7))  # any state: reset at t=0
    torch.testing.assert_close(out["logits"][2:, 1], fresh["logits"][:, 0])
    torch.testing.assert_close(out["value"][2:, 1], fresh["value"][:, 0])
    # env 0 kept its (random) state: it differs from a fresh start at t=2
    assert not torch.allclose(out["logits"][:2, 0], run(agent, {k: v[:2, :1] for k, v in obs.items()},
                                                        torch.zeros(2, 1, dtype=torch.bool),
                                                        agent.initial_state(1))["logits"][:, 0])


def test_sequence_equals_step_by_step_with_carried_state():
    """One call over T steps = T calls of one step each, passing the returned (h, c, p) on."""
    T, B = 6, 3
    agent = make_agent("dynamic")
    obs = random_obs(T, B)
    first = torch.zeros(T, B, dtype=torch.bool)
    first[0] = True
    first[3, 0] = True
    whole = run(agent, obs, first, agent.initial_state(B))
    state = agent.initial_state(B)
    for t in range(T):
        step = run(agent, {k: v[t:t + 1] for k, v in obs.items()}, first[t:t + 1], state)
        state = step["state"]
        torch.testing.assert_close(step["logits"][0], whole["logits"][t])
        torch.testing.assert_close(step["alpha"][0], whole["alpha"][t])
    for a, b in zip(state, whole["state"]):
        torch.testing.assert_close(a, b)


def test_prev_action_distribution_is_an_input():
    """With first=False the carried distribution changes the output; with first=True it is ignored."""
    B = 2
    agent = make_agent()
    obs = random_obs(1, B)
    h, c, _ = random_state(B)
    p1 = torch.zeros(1, B, A)
    p1[..., 0] = 1.0
    p2 = torch.zeros(1, B, A)
    p2[..., 4] = 1.0
    keep = torch.zeros(1, B, dtype=torch.bool)
    a, b = run(agent, obs, keep, (h, c, p1)), run(agent, obs, keep, (h, c, p2))
    assert not torch.allclose(a["logits"], b["logits"])
    reset = torch.ones(1, B, dtype=torch.bool)
    torch.testing.assert_close(run(agent, obs, reset, (h, c, p1))["logits"],
                               run(agent, obs, reset, agent.initial_state(B))["logits"])


def test_gradients_reach_every_parameter():
    agent = make_agent("dynamic")
    out = run(agent, random_obs(3, 2), torch.zeros(3, 2, dtype=torch.bool), random_state(2))
    (out["logits"].square().sum() + out["value"].sum()).backward()
    missing = [n for n, p in agent.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing


def test_parameter_counts_of_the_three_critics():
    counts = {k: make_agent(k, num_basis=6).num_parameters() for k in ("baseline", "dynamic", "control")}
    trunk = (C * 64 + 64) + (D * 64 + 64) + (A * 10 + 10) + (138 * 64 + 64) \
        + 4 * HID * (64 * H * W + HID) + 8 * HID + (HID * A + A)
    assert counts["baseline"] == trunk + HID + 1
    assert counts["dynamic"] == trunk + 2 * (HID * 6 + 6)
    assert counts["control"] == trunk + (HID * 12 + 12) + 13
    # SAVN's size: 512 x 7 x 7 ResNet features, 300-d GloVe targets, LSTM 512
    full = NavigationAgent(6, (512, 7, 7), 300, critic="baseline", hidden_size=512).num_parameters()
    assert full == 32_832 + 19_264 + 70 + 8_896 + 4 * 512 * (3136 + 512) + 8 * 512 + 3_078 + 513


def _glorot_bound(w: torch.Tensor) -> float:
    receptive = w[0, 0].numel()
    return (6.0 / (w.shape[1] * receptive + w.shape[0] * receptive)) ** 0.5


@pytest.mark.parametrize("critic", ["baseline", "dynamic", "control"])
@torch.no_grad()
def test_initialisation_is_savns(critic):
    """SAVN's BaseModel: Glorot-uniform Linear/Conv weights with zero biases (weights_init), conv1
    times the ReLU gain, norm_col_init rows of norm 0.01 (actor) and 1.0 (every critic layer), the
    LSTM cell's PyTorch default weights with zero biases."""
    torch.manual_seed(0)
    agent = NavigationAgent(A, (64, 7, 7), 300, critic=critic, num_basis=6, hidden_size=512)
    gain = 2 ** 0.5
    for name in ("target", "action", "pointwise", "image"):
        layer = getattr(agent, name)
        bound = _glorot_bound(layer.weight) * (gain if name == "image" else 1.0)
        w = layer.weight.detach().abs()
        assert w.max() <= bound and w.max() > 0.9 * bound, name  # uniform up to the bound:
        assert w.mean().item() == pytest.approx(bound / 2, abs=5 * bound / (12 * w.numel()) ** 0.5), name  # mean b/2
        assert torch.count_nonzero(layer.bias) == 0, name
    torch.testing.assert_close(agent.actor.weight.norm(dim=1), torch.full((A,), 0.01))
    critic_layers = [m for m in agent.critic.modules() if isinstance(m, torch.nn.Linear)]
    assert len(critic_layers) == {"baseline": 1, "dynamic": 2, "control": 2}[critic]
    for layer in critic_layers:
        torch.testing.assert_close(layer.weight.norm(dim=1), torch.ones(layer.out_features))
        assert torch.count_nonzero(layer.bias) == 0
    assert torch.count_nonzero(agent.actor.bias) == 0
    assert torch.count_nonzero(agent.lstm.bias_ih) == 0 and torch.count_nonzero(agent.lstm.bias_hh) == 0
    lstm_bound = 512 ** -0.5  # nn.LSTMCell's own U(+-1/sqrt(hidden))
    assert agent.lstm.weight_ih.abs().max() <= lstm_bound and agent.lstm.weight_ih.abs().max() > 0.99 * lstm_bound


def test_the_learned_loss_keeps_pytorchs_default_initialisation():
    """SAVN builds its TCN after apply(weights_init): Conv1d's defaults, U(+-1/sqrt(fan_in)) for
    weights and biases alike (so the biases are not zero)."""
    from src.models.savn import SAVNAgent

    torch.manual_seed(0)
    agent = SAVNAgent(A, (C, H, W), D, hidden_size=HID, adapt_every=6)
    for conv in agent.learned_loss.convs:
        bound = (conv.in_channels * conv.kernel_size[0]) ** -0.5
        assert conv.weight.abs().max() <= bound and conv.bias.abs().max() <= bound
        assert torch.count_nonzero(conv.bias) == conv.bias.numel()


def test_dropout_draws_masks_in_training_and_replays_them():
    """Training mode: a pass draws keep masks (about 1 - p kept) and returns them; a pass given
    them reproduces its outputs exactly, one without them does not; eval mode uses none."""
    torch.manual_seed(0)
    agent = NavigationAgent(A, (C, H, W), D, critic="dynamic", num_basis=3, hidden_size=HID, dropout=0.25)
    T, B = 6, 4
    obs, first = random_obs(T, B), torch.zeros(T, B, dtype=torch.bool)
    first[0] = True
    acting = run(agent, obs, first, agent.initial_state(B))
    masks = acting["dropout_masks"]
    assert masks.shape == (T, B, 2, 64, H, W) and masks.dtype == torch.bool
    assert abs(masks.float().mean().item() - 0.75) < 0.02
    replay = agent(obs, torch.zeros(T, B, dtype=torch.long), torch.zeros(T, B), first, agent.initial_state(B),
                   dropout_masks=masks)
    for key in ("logits", "value", "alpha"):
        torch.testing.assert_close(replay[key], acting[key], rtol=0, atol=0)
    fresh = run(agent, obs, first, agent.initial_state(B))
    assert not torch.allclose(fresh["logits"], acting["logits"], atol=1e-4)
    agent.eval()
    out = run(agent, obs, first, agent.initial_state(B))
    assert "dropout_masks" not in out
    torch.testing.assert_close(out["logits"], run(agent, obs, first, agent.initial_state(B))["logits"])
