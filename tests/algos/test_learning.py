"""Learning, shown rather than assumed: PPO on the multi-scene benchmark and A3C on the navigation
sanity setting (slow: minutes each)."""
from __future__ import annotations

import lightning as L
import mlflow
import pytest

from src.config import load_config
from src.models.build import build_agent
from src.rollout.evaluation import evaluate_agent
from src.train import train

MARGIN = 2.0  # test-scene return: untrained agents score 0.2-0.4, trained ones 5-7 (docs/multiscene.md)


@pytest.mark.slow
def test_ppo_beats_the_untrained_agent_on_the_multiscene_benchmark(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    cfg = load_config("multiscene_baseline.yaml", ["seed=1", "diagnostics.true_values=false",
                                                   f"logger.tracking_uri={uri}", f"output_dir={tmp_path}/out"])
    L.seed_everything(cfg.seed, verbose=False)
    untrained = evaluate_agent(build_agent(cfg), cfg, "test", cfg.eval.num_episodes, cfg.eval.num_envs,
                               cfg.eval.max_steps)["episode_return"]
    result = train(cfg)  # the config's own budget: 40,960 env steps
    trained = mlflow.MlflowClient(uri).get_run(result["run_id"]).data.metrics["eval/test_levels/episode_return"]
    print(f"test-scene return: trained {trained:.2f}, untrained {untrained:.2f}")
    assert trained > untrained + MARGIN, (trained, untrained)


NAV_MARGIN = 0.15  # training success above the untrained agent's, measured in the test on the same settings


@pytest.mark.slow
def test_a3c_beats_the_untrained_agent_on_navigation_small(tmp_path):
    from src.envs.nav_metrics import navigation_metrics
    from src.rollout.evaluation import split_episodes

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    cfg = load_config("navigation_small.yaml", ["trainer.total_steps=40000", "eval.every_n_updates=0",
                                                f"logger.tracking_uri={uri}", f"output_dir={tmp_path}/out"])
    L.seed_everything(cfg.seed, verbose=False)
    episodes = split_episodes(build_agent(cfg), cfg, "train", 200, 10, cfg.env.navigation.train_max_steps, 10_000)
    untrained = navigation_metrics(episodes)["success"]
    result = train(cfg)  # 20 updates of 2000 env steps, 4 workers (~15 min here)
    history = mlflow.MlflowClient(uri).get_metric_history(result["run_id"], "charts/episode_success")
    assert len(history) == 20  # 20 updates of 2000 env steps
    trained = sum(m.value for m in history[-3:]) / 3  # the last 6000 env steps
    print(f"training success: trained {trained:.3f}, untrained {untrained:.3f}")
    assert trained > float(untrained) + NAV_MARGIN, (trained, untrained)
