"""Monte Carlo true values (src/diagnostics/true_values.py) against exact values, and Eq. 5."""
import csv

import mlflow
import numpy as np
import pytest
import torch
from torch import nn

from src.config import load_config
from src.diagnostics import make_diagnostics
from src.diagnostics.true_values import (TrueValueCallback, measure_true_values, minimal_mc_bias,
                                         monte_carlo_q, sample_on_policy, start_snapshot,
                                         variance_decomposition)
from src.envs import make_env
from src.envs.multiscene import CENTER, GRID, MOVES
from src.models.agent import ActorCritic

CFG = load_config("multiscene_dynamic.yaml")
GAMMA, H = CFG.algo.gamma, CFG.env.multiscene.horizon


def _agent(bias=None, seed=0):
    """A small real ActorCritic; with `bias`, its policy ignores the input: softmax(bias)."""
    torch.manual_seed(seed)
    agent = ActorCritic(4, (16, 16, 3), critic="baseline", channels=(4, 4, 4), hidden_size=16)
    if bias is not None:
        nn.init.zeros_(agent.actor.weight)
        with torch.no_grad():
            agent.actor.bias.copy_(torch.as_tensor(bias, dtype=torch.float32))
    return agent


class CountingAgent(nn.Module):
    """A recurrent test policy: its LSTM-like state counts the episode's steps, and the action is
    a deterministic function of that count, so a mis-cloned recurrent state changes the returns."""

    PLAN = np.array([0, 0, 3, 3, 1, 2, 2, 1, 0, 3, 1, 1, 2, 0, 3, 3])

    def __init__(self):
        super().__init__()
        self.dummy = nn.Parameter(torch.zeros(1))

    def initial_state(self, batch_size, device=None):
        return torch.zeros(1, batch_size, 1), torch.zeros(1, batch_size, 1)

    def forward(self, obs, prev_action, prev_reward, first, state):
        t = (state[0][0, :, 0] * (~first[0]).float()).long()
        logits = torch.full((1, len(t), 4), -40.0)
        logits[0, torch.arange(len(t)), torch.as_tensor(self.PLAN)[t % len(self.PLAN)]] = 40.0
        nxt = (t + 1).float().view(1, -1, 1)
        return {"logits": logits, "value": t.float().view(1, -1), "state": (nxt, nxt.clone())}


def _exact_q(env, scene, t, pos, probs=None):
    """Exact Q(s_t, a, M) of every action for a Markov policy, from backward induction."""
    V = np.concatenate([env.scene_values_exact(scene, GAMMA, probs), np.zeros((1, GRID, GRID))])
    nxt = np.clip(pos + MOVES, 0, GRID - 1)
    return env.reward(np.full(4, scene), nxt) + GAMMA * V[t + 1][nxt[:, 0], nxt[:, 1]]


def _estimate(agent, snap, K, seed=0):
    n = len(snap["env_state"]["t"])
    return monte_carlo_q(agent, snap, make_env(CFG, "train", num_envs=n * 4 * K, seed_offset=seed),
                         K, GAMMA, torch.Generator().manual_seed(seed))


def test_uniform_policy_matches_backward_induction():
    agent = _agent(bias=[0.0, 0.0, 0.0, 0.0])
    scenes = np.array([1, 5])  # clusters 1 and 2; rare goal hits make the returns skewed: K = 256
    env = make_env(CFG, "train", num_envs=len(scenes))
    est = _estimate(agent, start_snapshot(agent, env, scenes), K=256)
    assert torch.allclose(est["pi"], torch.full((2, 4), 0.25, dtype=torch.float64))
    exact_q = np.stack([_exact_q(env, s, 0, np.array([CENTER, CENTER])) for s in scenes])
    z = (est["q"].numpy() - exact_q) / est["q_se"].numpy()
    assert np.abs(z).max() < 4.5 and 0.2 < (z ** 2).mean() < 3.0
    exact_v = np.array([env.scene_values_exact(s, GAMMA)[0, CENTER, CENTER] for s in scenes])
    assert np.abs(est["v"].numpy() - exact_v).max() < 4.5 * est["v_se"].max().item()
    assert torch.allclose((est["pi"] * (est["q"] - est["v"][:, None])).sum(-1), torch.zeros(2, dtype=torch.float64))


def test_deterministic_policy_is_exact_with_zero_stderr():
    agent = _agent(bias=[40.0, 0.0, 0.0, 0.0])  # always "up"
    env = make_env(CFG, "train", num_envs=3)
    scenes = np.array([3, 4, 8])
    est = _estimate(agent, start_snapshot(agent, env, scenes), K=2)
    up = np.zeros((H, GRID, GRID, 4))
    up[..., 0] = 1.0
    exact = np.stack([_exact_q(env, s, 0, np.array([CENTER, CENTER]), up) for s in scenes])
    assert np.allclose(est["q"].numpy(), exact, atol=1e-5)
    assert est["q_se"].abs().max() < 1e-6 and torch.allclose(est["v"], est["q"][:, 0])


def test_cloned_recurrent_state_drives_the_continuation():
    """Snapshots at varied t: positions, counts (the LSTM state) and Q all match the exact plan."""
    agent = CountingAgent()
    n = 16
    env = make_env(CFG, "train", num_envs=n, seed_offset=5)
    stop_at = np.random.default_rng(0).permutation(np.arange(n) % H)
    snap = sample_on_policy(agent, env, stop_at, torch.Generator().manual_seed(0))
    es = snap["env_state"]
    assert (es["t"] == stop_at).all() and (snap["state"][0][0, :, 0].numpy() == stop_at).all()
    probs = np.zeros((H, GRID, GRID, 4))
    probs[np.arange(H), :, :, CountingAgent.PLAN[:H]] = 1.0
    est = _estimate(agent, snap, K=2, seed=1)
    assert est["q_se"].abs().max() < 1e-6
    for i in range(n):
        pos = np.array([CENTER, CENTER])
        for t in range(stop_at[i]):
            pos = np.clip(pos + MOVES[CountingAgent.PLAN[t]], 0, GRID - 1)
        assert (es["pos"][i] == pos).all()
        exact = _exact_q(env, es["scene"][i], stop_at[i], pos, probs)
        assert np.allclose(est["q"][i].numpy(), exact, atol=1e-5), i


def test_stderr_shrinks_as_one_over_sqrt_k():
    agent = _agent(bias=[0.0, 0.0, 0.0, 0.0])
    scenes = np.array([0, 2])
    se = {}
    for K in (16, 256):
        env = make_env(CFG, "train", num_envs=len(scenes))
        se[K] = (_estimate(agent, start_snapshot(agent, env, scenes), K=K, seed=K)["q_se"] ** 2).mean().sqrt().item()
    assert 3.0 < se[16] / se[256] < 6.0  # sqrt(256 / 16) = 4; 1 if it did not shrink, 16 if ~1/K


def test_decomposition_identity_and_mc_bias():
    g = torch.Generator().manual_seed(0)
    q, v, v_hat = (torch.randn(1000, generator=g, dtype=torch.float64) for _ in range(3))
    terms = variance_decomposition(q, v, v_hat)
    cross = 2 * ((q - v) * (v - v_hat)).mean()
    expected = terms["minimal"] + terms["prediction_error"] + cross
    assert terms["total"].item() == pytest.approx(expected.item(), abs=1e-12)
    assert terms["residual"].item() == pytest.approx(cross.item(), abs=1e-12)
    pi = torch.softmax(torch.randn(5, 4, generator=g, dtype=torch.float64), -1)
    se, a = torch.rand(5, 4, generator=g, dtype=torch.float64), torch.tensor([0, 1, 2, 3, 0])
    w = -pi.clone()
    w[torch.arange(5), a] += 1.0  # Q_hat(a) - sum_b pi_b Q_hat(b) = sum_b w_b Q_hat(b)
    assert minimal_mc_bias(pi, se, a).item() == pytest.approx(((w * se) ** 2).sum(-1).mean().item())
    assert minimal_mc_bias(torch.eye(4, dtype=torch.float64), se[:4], torch.arange(4)).item() == 0.0


def test_measurement_matches_an_independent_recomputation():
    """variance/* against the same states and rollouts worked through by hand from the raw Monte
    Carlo returns: Q of the sampled action, V = sum_a pi Q, and the three squared errors."""
    agent, n, K, seed = _agent(seed=1), 32, 4, 3
    m = measure_true_values(agent, CFG, num_states=n, num_rollouts=K, seed=seed)
    generator = torch.Generator().manual_seed(seed)
    env = make_env(CFG, "train", num_envs=n, seed_offset=seed)
    snap = sample_on_policy(agent, env, env.rng.permutation(np.arange(n) % H), generator)
    mc_env = make_env(CFG, "train", num_envs=n * 4 * K, seed_offset=seed + 1)
    est = monte_carlo_q(agent, snap, mc_env, K, GAMMA, generator)
    a_t = torch.multinomial(est["pi"].float(), 1, generator=generator).squeeze(-1)
    q_all = est["returns"].mean(-1)                       # [n, A] from the raw returns
    q_t = q_all[torch.arange(n), a_t]
    v = (est["pi"] * q_all).sum(-1)
    v_hat = est["v_hat"]
    assert m["variance/minimal"] == pytest.approx(((q_t - v) ** 2).mean().item(), rel=1e-9)
    assert m["variance/prediction_error"] == pytest.approx(((v - v_hat) ** 2).mean().item(), rel=1e-9)
    assert m["variance/total"] == pytest.approx(((q_t - v_hat) ** 2).mean().item(), rel=1e-9)
    assert m["variance/mc_stderr"] == pytest.approx(
        (est["returns"].std(-1, unbiased=True)[torch.arange(n), a_t] ** 2 / K).mean().sqrt().item(), rel=1e-9)
    assert m["variance/true_value_mean"] == pytest.approx(v.mean().item(), rel=1e-9)
    assert m["variance/value_pred_mean"] == pytest.approx(v_hat.mean().item(), rel=1e-6)
    assert m["variance/mc_stderr"] > 0 and m["variance/minimal"] > 0


def test_callback_only_on_cloning_envs():
    assert any(isinstance(c, TrueValueCallback) for c in make_diagnostics(CFG))
    assert not any(isinstance(c, TrueValueCallback) for c in make_diagnostics(load_config("coinrun_dynamic.yaml")))
    off = load_config("multiscene_dynamic.yaml", ["diagnostics.true_values=false"])
    assert not any(isinstance(c, TrueValueCallback) for c in make_diagnostics(off))


def test_tiny_multiscene_run_logs_the_decomposition(tmp_path):
    from src.train import train

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    cfg = load_config("multiscene_dynamic.yaml", [
        "trainer.total_steps=384", "env.num_envs=8", "algo.num_steps=16", "algo.num_minibatches=2",
        "algo.update_epochs=1", "eval.every_n_updates=3", "eval.num_episodes=8", "eval.num_envs=8",
        "diagnostics.true_values_every_n_updates=2", "diagnostics.true_values_states=16",
        "diagnostics.true_values_final_states=32", "diagnostics.true_values_rollouts=2",
        f"logger.tracking_uri={uri}", f"output_dir={tmp_path}/out"])
    result = train(cfg)
    client = mlflow.MlflowClient(uri)
    run = client.get_run(result["run_id"])
    assert run.info.status == "FINISHED"
    assert client.get_experiment(run.info.experiment_id).name == "multiscene"
    assert run.data.params["env.name"] == "multiscene" and run.data.params["algo.norm_reward"] == "False"
    names = ("minimal", "prediction_error", "total", "residual", "mc_stderr")
    assert {f"variance/{k}" for k in names} <= set(run.data.metrics)
    steps = [m.step for m in client.get_metric_history(run.info.run_id, "variance/prediction_error")]
    assert steps == [256, 384]  # every 2 updates of 128 steps, and the last
    met = run.data.metrics
    assert all(np.isfinite(met[f"variance/{k}"]) for k in names) and met["variance/mc_stderr"] > 0
    assert "eval/test_levels/episode_return" in met
    path = client.download_artifacts(run.info.run_id, "true_values/scene_values.csv", str(tmp_path))
    rows = list(csv.DictReader(open(path)))
    assert [int(r["scene"]) for r in rows] == list(range(CFG.env.multiscene.num_scenes))
    assert {int(r["cluster"]) for r in rows} == {0, 1, 2}
    assert "figures/true_values_final.png" in {a.path for a in client.list_artifacts(run.info.run_id, "figures")}


def test_navigation_clones_give_exact_q_for_the_done_action(tmp_path):
    """On navigation snapshots, Done ends the episode at once: Q(s, Done) is the success reward
    where the target is visible and the step penalty elsewhere, exactly, whatever the policy."""
    from nav_tiny import tiny_overrides, write_tiny_data_dir
    from src.envs import nav_moves as nm
    from src.models.build import build_agent

    write_tiny_data_dir(tmp_path)
    cfg = load_config("navigation_dynamic_a3c.yaml", [*tiny_overrides(tmp_path), "model.hidden_size=16"])
    torch.manual_seed(0)
    agent = build_agent(cfg)
    n, K = 12, 2
    env = make_env(cfg, "train", num_envs=n, seed_offset=5)
    snap = sample_on_policy(agent, env, np.arange(n) % 4, torch.Generator().manual_seed(0))
    es = snap["env_state"]
    for i in range(0, n, 2):  # half the snapshots moved to a state that sees their target
        es["state"][i] = np.flatnonzero(env.set.visible[:, es["target"][i]])[0]
        es["obs"]["features"][i] = env.set.features[es["state"][i]]
    mc_env = make_env(cfg, "train", num_envs=n * 6 * K, seed_offset=6)
    est = monte_carlo_q(agent, snap, mc_env, K, cfg.algo.gamma, torch.Generator().manual_seed(1))
    visible = env.set.visible[es["state"], es["target"]]
    expected = np.where(visible, cfg.env.navigation.success_reward, cfg.env.navigation.step_reward)
    np.testing.assert_allclose(est["q"][:, nm.DONE].numpy(), expected, rtol=1e-6)
    assert est["q_se"][:, nm.DONE].abs().max() == 0
    assert visible.any() and not visible.all()  # both kinds of state were sampled
    assert torch.isfinite(est["v"]).all() and (est["pi"].sum(-1) - 1).abs().max() < 1e-6


def test_seeded_sampling_draws_on_the_generators_device(monkeypatch):
    """The true values sample from CPU generators; on CUDA the logits are on the GPU, and
    torch.multinomial refuses a generator of another device. The probabilities are moved to the
    generator's device first (watched here through the multinomial call), the action comes back
    to the logits' device, and the stream is the CPU's."""
    from src.rollout.runner import sample_actions

    seen = []
    multinomial = torch.multinomial

    def watched(probs, n, generator=None):
        seen.append((probs.device, generator.device))
        return multinomial(probs, n, generator=generator)

    monkeypatch.setattr(torch, "multinomial", watched)
    logits = torch.randn(64, 15, generator=torch.Generator().manual_seed(3))
    a = sample_actions(logits, torch.Generator().manual_seed(0))
    b = multinomial(torch.softmax(logits, -1), 1, generator=torch.Generator().manual_seed(0)).squeeze(-1)
    assert seen == [(torch.device("cpu"), torch.device("cpu"))] and torch.equal(a, b) and a.device == logits.device
    moved = []
    to = torch.Tensor.to
    monkeypatch.setattr(torch.Tensor, "to", lambda self, *args, **kw: (moved.append(args[:1]), to(self, *args, **kw))[1])
    sample_actions(logits, torch.Generator().manual_seed(0))
    assert moved[0] == (torch.device("cpu"),)  # to the generator's device, before multinomial
