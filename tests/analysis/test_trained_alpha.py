"""src/analysis/trained_alpha.py: the measures on hand-made alpha, the steps played from the cue on,
and a real checkpoint's measure."""
import numpy as np
import pytest
import torch

from src.analysis import trained_alpha
from src.config import load_config
from src.errors import ConfigError
from src.models.build import build_agent


def test_measures_by_hand():
    # 3 clusters, 3 bases: cluster 0 -> basis 1, clusters 1 and 2 share basis 2, basis 0 unused
    alpha = np.array([[0.1, 0.8, 0.1]] * 4 + [[0.1, 0.2, 0.7]] * 3 + [[0.2, 0.2, 0.6]] * 3)
    cluster = np.array([0] * 4 + [1] * 3 + [2] * 3)
    m = trained_alpha.measures(alpha, cluster, 3)
    assert m["steps"] == 10 and m["top_basis"] == [1, 2, 2] and m["own_basis"] == 1
    assert m["accuracy"] == pytest.approx(0.7)  # basis 1 -> cluster 0 (4 steps), basis 2 -> cluster 1 or 2 (3 of 6)
    assert m["largest_share"] == pytest.approx(0.4)
    assert np.allclose(m["mean_alpha"][0], [0.1, 0.8, 0.1]) and m["top_alpha"][1] == pytest.approx(0.7)
    assert 0 < m["nmi"] < 1
    one_to_one = trained_alpha.measures(np.eye(3)[cluster[[0, 4, 7]]], cluster[[0, 4, 7]], 3)
    assert one_to_one["accuracy"] == 1.0 and one_to_one["nmi"] == pytest.approx(1.0) and one_to_one["own_basis"] == 3
    uniform = trained_alpha.measures(np.full((10, 3), 1 / 3), cluster, 3)
    assert uniform["accuracy"] == pytest.approx(0.4) and uniform["nmi"] == pytest.approx(0.0)


def test_the_steps_played_are_those_from_the_cue_on_with_the_scenes_clusters():
    cfg = load_config("multiscene_dynamic.yaml", ["env.multiscene.cue=delayed", "env.multiscene.cue_delay=4"])
    torch.manual_seed(0)
    agent = build_agent(cfg)
    played = trained_alpha.play(agent, cfg, "test", episodes=40, num_envs=8)
    assert played["alpha"].shape == (5 * 8 * (16 - 4), 3)  # 40 episodes in 5 batches of 8, t = 4..15
    assert np.allclose(played["alpha"].sum(1), 1.0, atol=1e-5) and set(played["cluster"]) <= {0, 1, 2}
    again = trained_alpha.play(agent, cfg, "test", episodes=40, num_envs=8)
    assert np.array_equal(again["alpha"], played["alpha"])  # its own seeds: the same episodes
    m = trained_alpha.measure_agent(agent, cfg, episodes=32, num_envs=16)
    assert set(m) == {"train", "test"} and m["train"]["steps"] == 2 * 16 * 12
    with pytest.raises(ConfigError, match="only the dynamic critic"):
        trained_alpha.play(build_agent(load_config("multiscene_baseline.yaml")), load_config("multiscene_baseline.yaml"),
                           "train", 8, 8)


def test_the_curve_averages_the_runs_per_env_step_count():
    def rec(steps, acc, nmi, own):
        m = {"accuracy": acc, "largest_share": 0.4, "nmi": nmi, "own_basis": own}
        return {"env_steps": steps, "test": m, "train": {**m, "accuracy": acc / 2}}
    records = [rec(200, 0.6, 0.3, 2), rec(100, 0.4, 0.1, 1), rec(100, 0.5, 0.2, 1), rec(200, 0.8, 0.5, 3)]
    rows = trained_alpha.curve(records)
    assert [(r["env_steps"], r["n"]) for r in rows] == [(100, 2), (200, 2)]
    mean, low, high = rows[1]["accuracy"]
    assert mean == pytest.approx(0.7) and (low, high) == (0.0, 1.0)  # 0.7 -+ 1.27, inside the accuracy's bounds
    assert rows[0]["own_basis"] == (1.0, 1.0, 1.0) and rows[0]["largest_share"][0] == pytest.approx(0.4)
    assert trained_alpha.curve(records, "train")[1]["accuracy"][0] == pytest.approx(0.35)
    assert rows[0]["return"] is None  # no run logged anything
    records[1]["logged"], records[2]["logged"] = {"return": 3.0, "pred_error": 0.2}, {"return": 5.0, "pred_error": 0.2}
    rows = trained_alpha.curve(records)
    assert rows[0]["return"][0] == 4.0 and rows[0]["pred_error"] == (0.2, 0.2, 0.2) and rows[1]["return"] is None
    table = trained_alpha.curve_markdown(rows).splitlines()
    assert len(table) == 4 and table[2].startswith("| 100 | 2 | 0.45 [") and table[2].endswith("| 0.200 [0.200, 0.200] |")
    assert table[3].endswith("| – | – |")


def test_the_null_is_random_layers_of_the_trained_norm_on_the_same_features():
    rng = np.random.default_rng(0)
    cluster = np.repeat(np.arange(3), 200)
    h = rng.standard_normal((600, 8))
    trained = {"accuracy": 0.5, "nmi": 0.2, "own_basis": 1}
    one = trained_alpha.null(h, cluster, trained, weight_norm=2.0, num_basis=3, num_clusters=3, layers=1, seed=5)
    w = np.random.default_rng(5).standard_normal((3, 8))
    logits = h @ (2.0 * w / np.linalg.norm(w)).T  # by hand: the layer scaled to norm 2, bias 0
    by_hand = trained_alpha.measures(np.exp(logits) / np.exp(logits).sum(1, keepdims=True), cluster, 3)
    assert one["accuracy"]["mean"] == pytest.approx(by_hand["accuracy"]) and one["nmi"]["mean"] == pytest.approx(by_hand["nmi"])
    assert one["accuracy"]["beaten"] == (1.0 if 0.5 > by_hand["accuracy"] else 0.0)
    # features that carry no cluster: random readouts name nothing; features that encode it: they do
    blind = trained_alpha.null(h, cluster, trained, 5.0, 3, 3, seed=1)
    coded = trained_alpha.null(np.eye(3)[cluster] * 3 + 0.1 * h[:, :3], cluster, trained, 5.0, 3, 3, seed=1)
    assert blind["layers"] == trained_alpha.NULL_LAYERS and blind["nmi"]["mean"] < 0.02
    assert coded["nmi"]["mean"] > 0.3 and coded["accuracy"]["high"] > 0.9
    for k in trained_alpha.NULL_MEASURES:
        assert coded[k]["low"] <= coded[k]["mean"] <= coded[k]["high"]


def test_the_probe_is_held_out_by_episode_and_reads_what_h_encodes():
    rng = np.random.default_rng(1)
    cluster, episode = np.repeat(np.arange(3), 100), np.arange(300) // 10
    coded = trained_alpha.probe(np.eye(3)[cluster] + 0.3 * rng.standard_normal((300, 3)), cluster, episode)
    blind = trained_alpha.probe(rng.standard_normal((300, 3)), cluster, episode)
    assert coded["accuracy"] > 0.95 and coded["folds"] == 5 and blind["accuracy"] < 0.5
    assert blind["largest_share"] == pytest.approx(1 / 3)


def test_a_critic_without_a_learned_alpha_gets_the_probe_alone():
    cfg = load_config("multiscene_baseline.yaml")
    torch.manual_seed(0)
    m = trained_alpha.measure_agent(build_agent(cfg), cfg, episodes=32, num_envs=16, probe_only=True)
    assert set(m["test"]) == {"steps", "probe"} and 0 <= m["test"]["probe"]["accuracy"] <= 1
    dyn = load_config("multiscene_dynamic.yaml")
    full = trained_alpha.measure_agent(build_agent(dyn), dyn, episodes=32, num_envs=16)
    assert {"accuracy", "null", "probe"} <= set(full["train"]) and full["train"]["null"]["layers"] == 16
