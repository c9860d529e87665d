"""The diagnostics callbacks in tiny real runs, and the compare tool on runs trained here."""
import csv

import mlflow
import pytest

from src.config import load_config
from src.train import train
from tiny import fresh_store
from tools import compare_runs

TINY = ["trainer.total_steps=512", "env.num_envs=4", "algo.num_steps=64", "algo.num_minibatches=2",
        "algo.update_epochs=1", "eval.every_n_updates=2", "eval.num_episodes=2", "eval.num_envs=2",
        "eval.max_steps=64", "trainer.progress_bar=false", "diagnostics.figures_every_n_updates=1",
        "diagnostics.kl_envs=2", "model.num_basis=3",
        "eval.video_episodes=0", "diagnostics.frame_figures=false"]  # media: test_media.py
COMMON = {"diagnostics/kl_old_new", "diagnostics/advantage_variance", "diagnostics/value_error",
          "diagnostics/overhead_fraction", "losses/approx_kl"}
DYNAMIC = {"diagnostics/alpha/0", "diagnostics/alpha/1", "diagnostics/alpha/2", "diagnostics/alpha_entropy",
           "diagnostics/confusion", "diagnostics/mu_std", "diagnostics/mu_range"}
FIGURES = {"alpha_over_time", "confusion_over_time", "contribution_per_level", "confusion_histogram"}


def _run(tmp_path, variant, seed=0, extra=(), game="coinrun"):
    uri = f"sqlite:///{tmp_path}/mlflow.db" if (tmp_path / "mlflow.db").exists() else fresh_store(tmp_path)
    cfg = load_config(f"{game}_{variant}.yaml", TINY + [f"logger.tracking_uri={uri}",
                                                         f"output_dir={tmp_path}/out", f"seed={seed}", *extra])
    return train(cfg)["run_id"]


def _artifacts(client, run_id, path=None):
    out = []
    for a in client.list_artifacts(run_id, path):
        out.extend(_artifacts(client, run_id, a.path) if a.is_dir else [a.path])
    return out


def test_dynamic_run_records_every_diagnostic_and_figure(tmp_path):
    run_id = _run(tmp_path, "dynamic")
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    metrics = client.get_run(run_id).data.metrics
    assert COMMON | DYNAMIC <= set(metrics)
    assert 1 / 3 - 1e-6 <= metrics["diagnostics/confusion"] <= 1 + 1e-6
    assert sum(metrics[f"diagnostics/alpha/{i}"] for i in range(3)) == pytest.approx(1.0, abs=1e-4)
    assert metrics["diagnostics/kl_old_new"] > 0  # measured after the update: the policy moved
    assert metrics["diagnostics/advantage_variance"] != metrics["diagnostics/value_error"]
    assert 0 < metrics["diagnostics/overhead_fraction"] < 1
    assert 0 < metrics["diagnostics/overhead_fraction_run"] < 1
    steps = [m.step for m in client.get_metric_history(run_id, "diagnostics/kl_old_new")]
    assert steps == [256, 512]
    artifacts = _artifacts(client, run_id)
    for name in FIGURES - {"contribution_per_level"}:
        assert f"figures/{name}_update00000.png" in artifacts, name
        assert f"figures/{name}_final.png" in artifacts, name
    # rho needs a finished episode: none ends in update 0 of this seeded run, some in update 1.
    assert "figures/contribution_per_level_final.png" in artifacts
    rho = client.download_artifacts(run_id, "diagnostics/per_level/contribution_final.csv", str(tmp_path))
    rho_rows = list(csv.DictReader(open(rho)))
    assert rho_rows
    for r in rho_rows:  # each episode's rho sums to mean_t(delta), within [1/N_b, 1]
        assert 1 / 3 - 1e-4 <= sum(float(r[f"rho_{i}"]) for i in range(3)) <= 1 + 1e-4
    assert "diagnostics/per_level/variance_final.csv" in artifacts
    table = client.download_artifacts(run_id, "diagnostics/per_level/variance_final.csv", str(tmp_path))
    rows = list(csv.DictReader(open(table)))
    assert rows and all(0 <= int(r["level_seed"]) < 500 for r in rows)
    assert sum(int(r["steps"]) for r in rows) == 256  # the second update's 4 envs x 64 steps


def test_baseline_run_has_no_alpha_metrics(tmp_path):
    run_id = _run(tmp_path, "baseline")
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    metrics = set(client.get_run(run_id).data.metrics)
    assert COMMON <= metrics
    assert not {m for m in metrics if m.startswith(("diagnostics/alpha", "diagnostics/confusion",
                                                    "diagnostics/contribution", "diagnostics/mu"))}
    assert not [a for a in _artifacts(client, run_id) if a.startswith("figures/")]


def test_diagnostics_can_be_switched_off(tmp_path):
    run_id = _run(tmp_path, "dynamic", extra=["diagnostics.kl=false", "diagnostics.clusters=false",
                                              "diagnostics.advantage_variance=false"])
    metrics = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db").get_run(run_id).data.metrics
    assert not [m for m in metrics if m.startswith("diagnostics/")]


@pytest.mark.slow  # ~60 s of training; tests/tools/test_compare_runs.py covers the tool on seeded stores
def test_compare_tool_on_runs_trained_here(tmp_path, capsys):
    for seed in range(3):
        for variant in ("baseline", "dynamic"):
            # BossFight: a random policy's episodes last ~40 steps, so every eval finishes episodes.
            _run(tmp_path, variant, seed, game="bossfight",
                 extra=["diagnostics.figures_every_n_updates=0", "trainer.total_steps=256", "eval.max_steps=200"])
    out = tmp_path / "compare"
    assert compare_runs.main(["--experiment", "bossfight", "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db",
                              "--out", str(out), "--reps", "200"]) == 0
    rows = {r["variant"]: r for r in csv.DictReader(open(out / "final_returns.csv"))}
    assert int(rows["baseline"]["train_n_seeds"]) == 3 and int(rows["dynamic"]["test_n_seeds"]) == 3
    assert "P(dynamic > baseline)" in rows
    assert (out / "learning_curves.png").stat().st_size > 1000
    assert "P(dynamic > baseline)" in capsys.readouterr().out


@pytest.mark.parametrize("window,episodes", [(1, (64, 64)), (0, (128, 128))])
def test_the_contribution_table_covers_its_window_of_updates(tmp_path, window, episodes):
    """Multi-scene: 32 envs x 32 steps and 16-step episodes end 64 episodes an update. Over 4 updates
    with a table every 2: a window of 1 update counts 64 episodes in each table, no window (0) the
    128 of the 2 updates since the last table."""
    uri = fresh_store(tmp_path)
    cfg = load_config("multiscene_dynamic.yaml", [
        "trainer.total_steps=4096", "eval.every_n_updates=0", "diagnostics.true_values=false",
        "diagnostics.kl=false", "diagnostics.figures_every_n_updates=2", f"diagnostics.contribution_window_updates={window}",
        "logger.system_metrics_every_s=0", "eval.video_episodes=0", "diagnostics.frame_figures=false",
        f"logger.tracking_uri={uri}", f"output_dir={tmp_path}/out"])
    run_id = train(cfg)["run_id"]
    client = mlflow.MlflowClient(uri)
    counts = []
    for tag in ("update00001", "final"):
        path = client.download_artifacts(run_id, f"diagnostics/per_level/contribution_{tag}.csv", str(tmp_path / tag))
        with open(path) as f:
            counts.append(sum(int(r["episodes"]) for r in csv.DictReader(f)))
    assert tuple(counts) == episodes
