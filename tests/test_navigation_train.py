"""End-to-end navigation: A2C on tiny generated scenes through the real Trainer, checked in MLflow."""
from __future__ import annotations

import csv

import mlflow
import pytest

from src.config import load_config
from src.envs.nav_generator import ensure_scenes
from src.evaluate import evaluate_checkpoint
from src.models.build import build_agent
from src.train import resume, train

# One kitchen scene per split (FloorPlan1 train, FloorPlan2 val, FloorPlan3 test), 8 feature channels.
SCENES = ["env.navigation.room_types=[kitchen]", "env.navigation.train_scenes=1", "env.navigation.val_scenes=1",
          "env.navigation.test_scenes=1", "env.navigation.feature_channels=8"]
TINY = ["algo.num_workers=4", "algo.num_steps=10", "trainer.total_steps=80", "model.num_basis=3",
        "model.hidden_size=32", "eval.every_n_updates=1", "eval.num_episodes=8", "eval.num_envs=4",
        "env.navigation.eval_episodes_per_room=12",
        "eval.max_steps=400", "diagnostics.figures_every_n_updates=1", "diagnostics.kl_envs=4",
        "trainer.checkpoint_every_n_updates=1", "trainer.progress_bar=false", "trainer.torch_threads=1"]
NAV_EVAL = {f"eval/{split}/{k}" for split in ("val", "test")
            for k in ("spl", "success", "total_reward", "episodes", "episodes_L5", "success_ci_low", "success_ci_high",
                      "spl_ci_low", "spl_ci_high", "total_reward_ci_low", "total_reward_ci_high")}
EXPECTED = {"losses/policy", "losses/value", "losses/entropy", "losses/explained_variance", "charts/SPS",
            "charts/env_steps", "charts/episode_return", "charts/episode_success", "model/num_parameters",
            "diagnostics/kl_old_new", "diagnostics/advantage_variance", "diagnostics/value_error",
            "diagnostics/alpha/0", "diagnostics/alpha/1", "diagnostics/alpha/2", "diagnostics/alpha_entropy",
            "diagnostics/confusion", "diagnostics/mu_std", "diagnostics/contribution/0"} | NAV_EVAL


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("nav") / "scenes"
    cfg = load_config("navigation_dynamic_a3c.yaml", SCENES + [f"env.navigation.data_dir={root}"])
    ensure_scenes(cfg.env.navigation, root)
    return root


def nav_cfg(config, scene_dir, tmp_path, uri, *extra):
    return load_config(config, SCENES + TINY + [f"env.navigation.data_dir={scene_dir}", "env.navigation.generate=false",
                                                f"logger.tracking_uri={uri}", f"output_dir={tmp_path}/out", *extra])


def _artifacts(client, run_id, path=None):
    out = []
    for a in client.list_artifacts(run_id, path):
        out.extend(_artifacts(client, run_id, a.path) if a.is_dir else [a.path])
    return out


def test_dynamic_a2c_navigation_run_is_tracked(scene_dir, tmp_path, mlflow_uri):
    result = train(nav_cfg("navigation_a2c.yaml", scene_dir, tmp_path, mlflow_uri, "seed=1"))
    assert result["env_steps"] == 80  # 2 updates x 4 workers x 10 steps
    client = mlflow.MlflowClient(mlflow_uri)
    run = client.get_run(result["run_id"])
    assert run.info.status == "FINISHED"
    assert (run.data.tags["algo"], run.data.tags["env"], run.data.tags["variant"]) == ("a2c", "navigation", "dynamic")
    assert run.data.params["algo.amsgrad"] == "True" and run.data.params["algo.gae_lambda"] == "1.0"
    metrics = run.data.metrics
    assert EXPECTED <= set(metrics), sorted(EXPECTED - set(metrics))
    assert not {m for m in metrics if m.startswith(("losses/approx_kl", "losses/clipfrac"))}  # PPO-only terms
    assert [m.step for m in client.get_metric_history(run.info.run_id, "losses/policy")] == [40, 80]
    for split in ("val", "test"):
        for key in ("spl", "success"):
            assert 0.0 <= metrics[f"eval/{split}/{key}"] <= 1.0
        assert metrics[f"eval/{split}/spl"] <= metrics[f"eval/{split}/success"]
        # the first 8 of the fixed list after update 0 (eval.num_episodes), the whole list of 12 at the end
        assert [m.value for m in client.get_metric_history(run.info.run_id, f"eval/{split}/episodes")] == [8, 12]
        assert metrics[f"eval/{split}/success_ci_low"] <= metrics[f"eval/{split}/success"] \
            <= metrics[f"eval/{split}/success_ci_high"]
    # the _L5 keys: logged exactly at the evaluations that had episodes with shortest path >= 5
    with_l5 = 0
    for split in ("val", "test"):
        counts = {m.step: m.value for m in client.get_metric_history(run.info.run_id, f"eval/{split}/episodes_L5")}
        for key in ("spl_L5", "success_L5", "total_reward_L5"):
            steps = {m.step for m in client.get_metric_history(run.info.run_id, f"eval/{split}/{key}")}
            assert steps == {s for s, n in counts.items() if n > 0}, (split, key)
        with_l5 += sum(n > 0 for n in counts.values())
    assert with_l5 > 0
    # the dynamic critic's diagnostics, per scene: level_seed is the FloorPlan number of the train scene
    assert sum(metrics[f"diagnostics/alpha/{i}"] for i in range(3)) == pytest.approx(1.0, abs=1e-4)
    assert 1 / 3 - 1e-6 <= metrics["diagnostics/confusion"] <= 1 + 1e-6
    artifacts = _artifacts(client, run.info.run_id)
    assert {"figures/alpha_over_time_final.png", "figures/confusion_histogram_final.png"} <= set(artifacts)
    table = client.download_artifacts(run.info.run_id, "diagnostics/per_level/variance_final.csv", str(tmp_path))
    rows = list(csv.DictReader(open(table)))
    assert [int(r["level_seed"]) for r in rows] == [1] and int(rows[0]["steps"]) == 40

    # src.evaluate on the navigation checkpoint: the same eval/{val,test}/* keys, without logging
    out = evaluate_checkpoint(result["checkpoint_dir"] / "last.ckpt", episodes=4, num_envs=2, max_steps=400, log=False)
    assert out["env_steps"] == 80 and out["metrics"]["eval/val/episodes"] == 4
    assert {"eval/test/spl", "eval/test/success", "eval/test/total_reward"} <= set(out["metrics"])

    # --resume builds the A2C module again (algo.name from the checkpoint) and goes on in the same run
    resumed = resume(str(result["checkpoint_dir"] / "last.ckpt"), overrides=["trainer.total_steps=120"])
    assert resumed["run_id"] == result["run_id"] and resumed["env_steps"] == 120
    assert [m.step for m in client.get_metric_history(run.info.run_id, "losses/policy")] == [40, 80, 120]


def test_three_navigation_configs_build_the_three_critics(scene_dir):
    counts = {}
    for name, critic in (("navigation_a3c", "baseline"), ("navigation_dynamic_a3c", "dynamic"),
                         ("navigation_control_a3c", "control")):
        cfg = load_config(name, SCENES + [f"env.navigation.data_dir={scene_dir}", "env.navigation.generate=false"])
        assert (cfg.algo.name, cfg.model.critic, cfg.algo.num_workers, cfg.algo.num_steps) == ("a3c", critic, 12, 50)
        assert cfg.algo.lr == pytest.approx(1e-4) and cfg.algo.max_grad_norm == 100 and cfg.algo.amsgrad
        counts[critic] = build_agent(cfg).num_parameters()
    assert counts["dynamic"] - counts["baseline"] == 2 * (512 * 6 + 6) - 513
    assert counts["control"] - counts["baseline"] == (512 * 12 + 12) + 13 - 513
