"""src.evaluate: a checkpoint's train/test-level returns land in its own MLflow run; bad input exits 2."""
import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
import torch

from src.config import load_config
from src.evaluate import evaluate_checkpoint, main
from src.train import train

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    cfg = load_config("bossfight_dynamic.yaml", [
        "trainer.total_steps=128", "env.num_envs=4", "algo.num_steps=32", "algo.num_minibatches=2",
        "algo.update_epochs=1", "eval.every_n_updates=0", "trainer.progress_bar=false",
        f"logger.tracking_uri=sqlite:///{tmp}/mlflow.db", f"output_dir={tmp}/out"])
    result = train(cfg)
    return tmp, result


def test_evaluation_is_logged_to_the_checkpoints_run(trained):
    tmp, result = trained
    out = evaluate_checkpoint(result["checkpoint_dir"] / "last.ckpt", episodes=4, num_envs=2, max_steps=2000)
    assert out["run_id"] == result["run_id"] and out["env_steps"] == 128
    m = out["metrics"]
    assert m["eval/train_levels/episodes"] == 4 and m["eval/test_levels/episodes"] == 4
    client = mlflow.MlflowClient(f"sqlite:///{tmp}/mlflow.db")
    run = client.get_run(result["run_id"])
    for split in ("train", "test"):
        history = client.get_metric_history(result["run_id"], f"eval/{split}_levels/episode_return")
        assert [h.step for h in history] == [128]
        assert history[0].value == pytest.approx(m[f"eval/{split}_levels/episode_return"])
    assert run.data.tags["evaluated_checkpoint"].endswith("last.ckpt")


def test_no_log_leaves_the_run_untouched(trained):
    tmp, result = trained
    client = mlflow.MlflowClient(f"sqlite:///{tmp}/mlflow.db")
    before = len(client.get_metric_history(result["run_id"], "eval/test_levels/episode_return"))
    evaluate_checkpoint(result["checkpoint_dir"] / "last.ckpt", 2, 2, 2000, log=False)
    assert len(client.get_metric_history(result["run_id"], "eval/test_levels/episode_return")) == before


def _bad(tmp_path, kind):
    path = tmp_path / "bad.ckpt"
    if kind == "garbage":
        path.write_text("not a checkpoint")
    elif kind == "foreign":
        torch.save({"state_dict": {}}, path)
    elif kind == "missing":
        return tmp_path / "nope.ckpt"
    return path


@pytest.mark.parametrize("kind,fragment", [("missing", "does not exist"), ("garbage", "cannot be read"),
                                           ("foreign", "not written by src.train")])
def test_bad_checkpoints_exit_2_with_one_line(tmp_path, capsys, kind, fragment):
    assert main(["--checkpoint", str(_bad(tmp_path, kind)), "--no-log"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and fragment in err[0]


def test_bad_episode_count_exits_2(tmp_path, capsys):
    assert main(["--checkpoint", str(tmp_path / "x.ckpt"), "--episodes", "0"]) == 2
    assert "--episodes must be > 0" in capsys.readouterr().err


@pytest.mark.slow  # ~20-35 s of subprocess start-up; main() itself is tested in-process above
def test_cli_runs_as_a_module(trained):
    tmp, result = trained
    proc = subprocess.run([sys.executable, "-m", "src.evaluate", "--checkpoint",
                           str(result["checkpoint_dir"] / "last.ckpt"), "--episodes", "2", "--num-envs", "2",
                           "--no-log"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert '"eval/test_levels/episode_return"' in proc.stdout


def test_best_of_refuses_a_family_without_a_val_split(trained, capsys):
    tmp, result = trained
    assert main(["--best-of", str(result["checkpoint_dir"]), "--no-log"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no val split to select on" in err[0]
    assert main(["--best-of", str(tmp / "nowhere"), "--no-log"]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_best_of_picks_the_best_val_checkpoint_and_reports_it_on_test(tmp_path, mlflow_uri, monkeypatch, capsys):
    """A 3-update navigation run with a checkpoint per update: each is evaluated on the same fixed
    val episodes, the one with the best val success on test (SAVN's strict >: the earliest of
    ties, none when all are 0); the run gets select/val/* per checkpoint and best/* at the chosen
    one's step. The val successes are planted (update 1's best, update 0's and 2's tied below it
    on success, 2 ahead on SPL), the test numbers are the real ones of the chosen checkpoint."""
    import src.evaluate as evaluate
    from nav_tiny import tiny_overrides, write_tiny_data_dir

    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_a2c.yaml", [*tiny_overrides(tmp_path / "scenes"), "algo.num_workers=2",
                                              "algo.num_steps=8", "trainer.total_steps=48", "model.hidden_size=16",
                                              "eval.every_n_updates=0", "trainer.checkpoint_every_n_updates=1",
                                              "trainer.progress_bar=false", "env.navigation.eval_episodes_per_room=10",
                                              f"logger.tracking_uri={mlflow_uri}", f"output_dir={tmp_path}/out"])
    result = train(cfg)
    planted = {16: (0.2, 0.1), 32: (0.5, 0.0), 48: (0.2, 0.3)}  # env steps -> (val success, val SPL)
    loaded, real_load, real_eval = [], evaluate.load_checkpoint, evaluate.evaluate_splits

    def load(path):
        out = real_load(path)
        loaded.append(int(evaluate.datamodule_state(out[2])["env_steps"]))
        return out

    def splits(agent, cfg, *args, splits=None):
        metrics = real_eval(agent, cfg, *args, splits=splits)
        if splits == ("val",):
            metrics["eval/val/success"], metrics["eval/val/spl"] = planted[loaded[-1]]
        return metrics

    monkeypatch.setattr(evaluate, "load_checkpoint", load)
    monkeypatch.setattr(evaluate, "evaluate_splits", splits)
    out = evaluate.select_best(result["checkpoint_dir"], None, 4, 1000, uri=mlflow_uri)
    assert [c["env_steps"] for c in out["candidates"]] == [16, 32, 48] and out["episodes"] == 10  # last.ckpt once
    assert out["env_steps"] == 32 and out["best_checkpoint"].endswith("update00001.ckpt")
    assert out["metrics"]["best/val/success"] == 0.5 and out["metrics"]["best/val/episodes"] == 10
    monkeypatch.undo()
    again = evaluate_checkpoint(out["best_checkpoint"], 10, 4, 1000, log=False)["metrics"]  # the same episodes and seeds
    assert out["metrics"]["best/test/episodes"] == 10
    assert again["eval/test/spl"] == out["metrics"]["best/test/spl"]
    assert again["eval/test/total_reward"] == out["metrics"]["best/test/total_reward"]
    client = mlflow.MlflowClient(mlflow_uri)
    run = client.get_run(result["run_id"])
    assert run.data.tags["best_env_steps"] == "32" and run.data.tags["best_checkpoint"].endswith("update00001.ckpt")
    assert [(m.step, m.value) for m in client.get_metric_history(result["run_id"], "select/val/success")] == \
        [(16, 0.2), (32, 0.5), (48, 0.2)]
    assert [m.step for m in client.get_metric_history(result["run_id"], "best/test/success")] == [32]
    assert run.data.tags["best_selected"] == "true" and out["selected"]
    monkeypatch.setattr(evaluate, "load_checkpoint", load)
    monkeypatch.setattr(evaluate, "evaluate_splits", splits)
    planted[48] = (0.5, 0.9)  # tied on success, ahead on SPL, later: SAVN keeps the earliest
    assert evaluate.select_best(result["checkpoint_dir"], None, 4, 1000, log=False)["env_steps"] == 32
    planted.update({16: (0.0, 0.0), 32: (0.0, 0.0), 48: (0.0, 0.4)})  # no val success: SAVN selects none
    capsys.readouterr()
    none = evaluate.select_best(result["checkpoint_dir"], None, 4, 1000, uri=mlflow_uri)
    assert (none["env_steps"], none["selected"]) == (48, False) and none["best_checkpoint"].endswith("update00002.ckpt")
    assert "every checkpoint's val success is 0, so SAVN's selection picks none" in capsys.readouterr().err
    assert client.get_run(result["run_id"]).data.tags["best_selected"] == "false"


def test_run_id_finds_the_runs_last_checkpoint_through_mlflow(trained, capsys):
    tmp, result = trained
    uri = f"sqlite:///{tmp}/mlflow.db"
    assert main(["--run-id", result["run_id"], "--tracking-uri", uri, "--episodes", "2", "--num-envs", "2"]) == 0
    client = mlflow.MlflowClient(uri)
    assert [h.step for h in client.get_metric_history(result["run_id"], "eval/test_levels/episodes")][-1] == 128
    assert client.get_run(result["run_id"]).data.tags["evaluated_checkpoint"] == \
        str((result["checkpoint_dir"] / "last.ckpt").resolve())
    capsys.readouterr()
    assert main(["--run-id", "0" * 32, "--tracking-uri", uri]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == f"error: --run-id {'0' * 32}: no such run in the MLflow store {uri} (--tracking-uri picks another)"
    other = client.create_run(client.get_run(result["run_id"]).info.experiment_id, run_name="not_a_training_run")
    assert main(["--run-id", other.info.run_id, "--tracking-uri", uri]) == 2
    assert "the run has no checkpoint_dir tag" in capsys.readouterr().err


@pytest.fixture(scope="module")
def multiscene_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval_video")
    cfg = load_config("multiscene_dynamic.yaml", [
        "trainer.total_steps=512", "env.num_envs=8", "algo.num_steps=64", "eval.every_n_updates=0",
        "diagnostics.true_values=false", "logger.system_metrics_every_s=0",
        f"logger.tracking_uri=sqlite:///{tmp}/mlflow.db", f"output_dir={tmp}/out"])
    return f"sqlite:///{tmp}/mlflow.db", train(cfg)


def test_run_id_with_video_records_gifs_into_the_run(multiscene_run, capsys):
    uri, result = multiscene_run
    assert main(["--run-id", result["run_id"], "--tracking-uri", uri, "--episodes", "4", "--video", "1"]) == 0
    client = mlflow.MlflowClient(uri)
    files = [a.path.rsplit("/", 1)[1] for a in client.list_artifacts(result["run_id"], "videos/evaluate_step512")]
    assert sorted((f.split("_level")[0], f.rsplit(".", 1)[1]) for f in files) == \
        [("test_episode0", "gif"), ("test_episode0", "json"), ("train_episode0", "gif"), ("train_episode0", "json")]
    assert '"episodes": 2' in capsys.readouterr().out


def test_run_id_best_takes_the_checkpoint_best_of_chose(multiscene_run, capsys):
    uri, result = multiscene_run
    client = mlflow.MlflowClient(uri)
    assert main(["--run-id", result["run_id"], "--tracking-uri", uri, "--checkpoint", "best"]) == 2
    assert "the run has no best checkpoint" in capsys.readouterr().err
    chosen = result["checkpoint_dir"] / "last.ckpt"
    client.set_tag(result["run_id"], "best_checkpoint", str(chosen))
    assert main(["--run-id", result["run_id"], "--tracking-uri", uri, "--checkpoint", "best", "--episodes", "2"]) == 0
    assert client.get_run(result["run_id"]).data.tags["evaluated_checkpoint"] == str(chosen.resolve())


@pytest.mark.parametrize("argv, fragment", [
    (["--run-id", "x", "--checkpoint", "first"], "--checkpoint first with --run-id: choose last or best"),
    (["--checkpoint", "a.ckpt", "--video", "-1"], "--video must be >= 0, got -1"),
    (["--untrained", "multiscene_dynamic.yaml", "--video", "2"], "--video records into a run"),
    (["--checkpoint", "a.ckpt", "--untrained", "multiscene_dynamic.yaml"], "are exclusive: give one"),
    ([], "give one of --checkpoint PATH, --run-id ID"),
])
def test_bad_argument_combinations_exit_2_with_one_line(argv, fragment, capsys):
    assert main(argv) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert fragment in line


def test_video_with_no_log_is_refused_before_anything_runs(multiscene_run, capsys):
    uri, result = multiscene_run
    assert main(["--checkpoint", str(result["checkpoint_dir"] / "last.ckpt"), "--no-log", "--video", "1"]) == 2
    assert capsys.readouterr().err.strip() == "error: --video 1 logs GIFs to the run; drop --no-log"
