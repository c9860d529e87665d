"""src/analysis/head_check.py: the recorded features are the critic's input, the positive control's
target, and the check separating clusters where the features allow it."""
import numpy as np
import pytest
import torch

from src.analysis import head_check
from src.config import load_config
from src.models.build import build_agent


def test_the_recorded_features_are_what_the_critic_reads():
    cfg = load_config("multiscene_dynamic.yaml")
    torch.manual_seed(0)
    agent = build_agent(cfg)
    data = head_check.record(agent, cfg, num_states=12, rollouts=2, chunk=8)
    assert data["h"].shape == (12, 64) and {k: v.shape for k, v in data.items() if k != "h"} == {
        "v": (12,), "v_hat": (12,), "cluster": (12,), "t": (12,)}
    with torch.no_grad():
        again = agent.critic(torch.as_tensor(data["h"]))["value"].numpy()
    assert np.allclose(again, data["v_hat"], atol=1e-5)  # the head on the recorded h gives the recorded V_hat
    assert set(data["cluster"]) <= {0, 1, 2} and ((0 <= data["t"]) & (data["t"] < 16)).all()


def test_the_positive_control_is_a_linear_map_per_cluster_at_the_asked_scale():
    rng = np.random.default_rng(0)
    h, cluster = rng.normal(size=(300, 8)), rng.integers(0, 3, 300)
    y = head_check.positive_target(h, cluster, 3, scale=2.0, seed=1)
    assert y.std() == pytest.approx(2.0)
    for k in range(3):  # within a cluster y is exactly linear in h
        X = np.c_[h[cluster == k], np.ones((cluster == k).sum())]
        resid = y[cluster == k] - X @ np.linalg.lstsq(X, y[cluster == k], rcond=None)[0]
        assert np.abs(resid).max() < 1e-8


def test_the_check_shows_a_head_separating_where_the_features_name_the_cluster():
    """Features that carry the cluster linearly: on the positive control the dynamic head with a
    wide alpha init fits far better than the linear head and its argmax alpha names the clusters;
    the oracle fits best."""
    rng = np.random.default_rng(0)
    n, cluster = 600, rng.integers(0, 3, 600)
    h = np.c_[4.0 * np.eye(3)[cluster], rng.normal(size=(n, 5))].astype(np.float32)
    data = {"h": h, "cluster": cluster, "t": np.full(n, 5), "v": rng.normal(size=n), "v_hat": np.zeros(n)}
    torch.set_num_threads(1)
    out = head_check.check(data, 3, 3, cue_from=0, restarts=1, steps=1500)
    pos = {k: v[0] for k, v in out["positive_control"]["heads"].items()}
    assert pos["dynamic_spread"]["pred_error"] < 0.3 * pos["linear"]["pred_error"]
    assert pos["dynamic_spread"]["accuracy"] > 0.9 and pos["dynamic_spread"]["own_basis"] == 3
    assert pos["oracle"]["pred_error"] < 0.05 * pos["linear"]["pred_error"] and "accuracy" not in pos["oracle"]
    assert out["trained_head_error"] == pytest.approx(np.mean(data["v"][300:] ** 2))
    assert out["probe_accuracy"] == 1.0  # the cluster is written into h
    noise = {**data, "h": rng.normal(size=(n, 8)).astype(np.float32)}
    assert head_check.probe_accuracy(noise["h"], cluster, np.arange(300), np.arange(300, n)) < 0.5


def test_the_oracle_knows_the_cluster_only_from_the_cue_and_errors_are_split_at_it():
    """The cue at t = 4: before it the oracle's alpha is uniform, so on the positive control its
    error before the cue is far above its error after; the MLP ceiling fits the control everywhere."""
    rng = np.random.default_rng(1)
    n, cluster = 800, rng.integers(0, 3, 800)
    h = np.c_[4.0 * np.eye(3)[cluster], rng.normal(size=(n, 5))].astype(np.float32)
    data = {"h": h, "cluster": cluster, "t": rng.integers(0, 16, n), "v": rng.normal(size=n), "v_hat": np.zeros(n)}
    torch.set_num_threads(1)
    out = head_check.check(data, 3, 3, cue_from=4, restarts=1, steps=1500, heads=("linear", "mlp", "oracle"))
    pos = {k: v[0] for k, v in out["positive_control"]["heads"].items()}
    assert pos["oracle"]["pred_error_after_cue"] < 0.05 * pos["oracle"]["pred_error_before_cue"]
    assert pos["mlp"]["pred_error"] < 0.2 * pos["linear"]["pred_error"]
    held = data["t"][n // 2:]
    weighted = (np.mean(held < 4) * pos["linear"]["pred_error_before_cue"]
                + np.mean(held >= 4) * pos["linear"]["pred_error_after_cue"])
    assert pos["linear"]["pred_error"] == pytest.approx(weighted, rel=1e-4)
    oracle = head_check.make_head("oracle", 8, 3, 1.0, cue_from=4)
    alpha = oracle(torch.as_tensor(h[:4]), (torch.as_tensor(cluster[:4]), torch.tensor([0, 3, 4, 9])))["alpha"]
    assert torch.allclose(alpha[:2], torch.full((2, 3), 1 / 3)) and alpha[2:].argmax(-1).tolist() == cluster[2:4].tolist()
