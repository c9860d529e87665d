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
