"""End-to-end: tiny real-Procgen runs through the real Lightning Trainer, checked in MLflow."""
from __future__ import annotations

from pathlib import Path

import lightning as L
import mlflow
import pytest
import torch

from src.config import load_config
from src.train import train
from tiny import fresh_store

TINY = ["trainer.total_steps=256", "env.num_envs=4", "algo.num_steps=32", "algo.num_minibatches=2",
        "algo.update_epochs=2", "eval.every_n_updates=1", "eval.num_episodes=2", "eval.num_envs=2",
        "eval.max_steps=64", "trainer.checkpoint_every_n_updates=1", "trainer.progress_bar=false",
        "eval.video_episodes=0", "diagnostics.frame_figures=false"]  # media: tests/diagnostics/test_media.py

EXPECTED_METRICS = {"charts/SPS", "charts/env_steps", "losses/policy", "losses/value", "losses/entropy",
                    "losses/approx_kl", "losses/clipfrac", "losses/explained_variance",
                    "model/num_parameters", "eval/train_levels/episodes", "eval/test_levels/episodes"}


def tiny_cfg(tmp_path, config: str, *extra: str):
    return load_config(config, TINY + [f"logger.tracking_uri={fresh_store(tmp_path)}",
                                       f"output_dir={tmp_path}/out", *extra])


@pytest.mark.parametrize("variant", ["baseline", "dynamic", "control"])
def test_tiny_run_is_tracked_in_mlflow(tmp_path, variant):
    cfg = tiny_cfg(tmp_path, f"coinrun_{variant}.yaml", "seed=3")
    result = train(cfg)
    assert result["env_steps"] == 256  # 2 updates x 4 envs x 32 steps

    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    experiment = client.get_experiment_by_name("coinrun")
    runs = client.search_runs([experiment.experiment_id])
    assert len(runs) == 1
    run = runs[0]
    assert run.info.status == "FINISHED"
    assert run.info.run_id == result["run_id"]
    tags = run.data.tags
    assert (tags["variant"], tags["env"], tags["algo"], tags["seed"]) == (variant, "coinrun", "ppo", "3")
    params = run.data.params
    assert params["model.critic"] == variant
    assert params["env.num_levels"] == "500" and params["env.distribution_mode"] == "hard"
    assert params["algo.gamma"] == "0.999" and params["env.num_envs"] == "4"
    assert EXPECTED_METRICS <= set(run.data.metrics)
    # the x axis is env steps, one point per update
    steps = [m.step for m in client.get_metric_history(run.info.run_id, "losses/policy")]
    assert steps == [128, 256]
    assert client.get_metric_history(run.info.run_id, "charts/env_steps")[-1].value == 256
    assert 0.0 <= run.data.metrics["losses/clipfrac"] <= 1.0
    assert run.data.metrics["losses/entropy"] <= torch.log(torch.tensor(15.0)).item() + 1e-4
    n_params = int(run.data.metrics["model/num_parameters"])
    assert n_params == int(params["model.num_parameters"]) > 1_000_000

    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert "config.yaml" in artifacts
    ckpts = sorted(p.name for p in result["checkpoint_dir"].glob("*.ckpt"))
    assert ckpts == ["last.ckpt", "update00000.ckpt", "update00001.ckpt"]
    ckpt = torch.load(result["checkpoint_dir"] / "last.ckpt", weights_only=False)
    assert ckpt["mlflow"]["run_id"] == run.info.run_id
    assert ckpt["RolloutDataModule"]["env_steps"] == 256
    assert ckpt["hyper_parameters"]["cfg"]["model"]["critic"] == variant


def test_parameter_budgets_match_the_paper_design(tmp_path):
    counts = {}
    for variant in ("baseline", "dynamic", "control"):
        from src.models.build import build_agent
        counts[variant] = build_agent(load_config(f"coinrun_{variant}.yaml")).num_parameters()
    added = counts["dynamic"] - counts["baseline"]
    assert added == 2 * (256 * 6 + 6) - 257
    assert 0 < added / counts["baseline"] < 0.01
    assert abs(counts["control"] - counts["dynamic"]) < 0.01 * added + 16


def test_feedforward_variant_trains(tmp_path):
    cfg = tiny_cfg(tmp_path, "coinrun_baseline.yaml", "model.recurrent=false", "eval.every_n_updates=0")
    result = train(cfg)
    run = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db").get_run(result["run_id"])
    assert run.data.tags["memory"] == "feedforward"
    assert "losses/policy" in run.data.metrics
    assert not any(k.startswith("eval/") for k in run.data.metrics)


def test_default_settings_run_bar_periodic_checkpoints_and_tracking_uri_from_the_environment(
        tmp_path, monkeypatch, capsys):
    """The defaults no other test keeps: the progress bar on, periodic updateNNNNN.ckpt files, the
    tracking URI from $MLFLOW_TRACKING_URI; and Adam steps = updates x epochs x minibatches."""
    uri = f"sqlite:///{tmp_path}/from_env.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    cfg = load_config("bossfight_dynamic.yaml", [
        "trainer.total_steps=512", "env.num_envs=4", "algo.num_steps=32", "algo.num_minibatches=2",
        "algo.update_epochs=2", "eval.every_n_updates=0", "trainer.checkpoint_every_n_updates=2",
        f"output_dir={tmp_path}/out"])
    assert cfg.trainer.progress_bar and cfg.logger.tracking_uri is None

    class CountSteps(L.Callback):
        def on_train_end(self, trainer, pl_module):
            opt = trainer.optimizers[0]
            self.adam_steps = {int(opt.state[p]["step"]) for p in pl_module.agent.parameters()}
            self.global_step = trainer.global_step

    counter = CountSteps()
    result = train(cfg, callbacks=[counter])
    assert counter.adam_steps == {4 * 2 * 2} and counter.global_step == 16  # 4 updates x 2 epochs x 2 minibatches
    lines = capsys.readouterr().out.splitlines()  # not a terminal: the bar's plain lines, first and last
    assert lines[0].startswith("train 0s | step 0/512 (0.0%) | - SPS | ETA - | return - |"), lines
    assert lines[-1].startswith("done ") and " | step 512/512 (100.0%) | " in lines[-1] and " SPS | ETA 0s |" in lines[-1]
    run = mlflow.MlflowClient(uri).get_run(result["run_id"])  # the run is in the store the env named
    assert run.info.status == "FINISHED"
    assert sorted(p.name for p in result["checkpoint_dir"].glob("*.ckpt")) == \
        ["last.ckpt", "update00001.ckpt", "update00003.ckpt"]
    for name, steps in (("update00001.ckpt", 256), ("update00003.ckpt", 512), ("last.ckpt", 512)):
        ckpt = torch.load(result["checkpoint_dir"] / name, weights_only=True)
        assert ckpt["RolloutDataModule"]["env_steps"] == steps, name


def test_tracking_uri_precedence_config_then_environment_then_the_sqlite_default(monkeypatch):
    from src.runtime.tracking import DEFAULT_TRACKING_URI, artifact_location, tracking_uri

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    cfg = load_config("coinrun_dynamic.yaml")
    assert tracking_uri(cfg) == DEFAULT_TRACKING_URI == "sqlite:///mlruns/mlflow.db"
    assert artifact_location(cfg, DEFAULT_TRACKING_URI) == (Path.cwd() / "mlruns" / "artifacts").resolve().as_uri()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://tracking.example:5000")
    assert tracking_uri(cfg) == "http://tracking.example:5000"
    assert tracking_uri(load_config("coinrun_dynamic.yaml", ["logger.tracking_uri=sqlite:///x.db"])) == "sqlite:///x.db"

