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
