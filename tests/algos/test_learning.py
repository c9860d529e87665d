"""Learning, shown rather than assumed: PPO on the multi-scene benchmark (slow: a few minutes)."""
from __future__ import annotations

import lightning as L
import mlflow
import pytest

from src.config import load_config
from src.models.build import build_agent
from src.rollout.evaluation import evaluate_agent
from src.train import train

MARGIN = 2.0  # test-scene return: untrained agents score 0.2-0.4, trained ones 5-7 (README)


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
