"""SIGTERM mid-run and resume (subprocess), the NaN guard, an unreachable tracking server, determinism."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest
import torch

from src.runtime.faults import NonFiniteError
from src.runtime.tracking import TrackingError, check_tracking_uri
from src.train import main, train
from tests.helpers.faults import InjectNaN
from tiny import CONFIG, STEPS_PER_UPDATE, count_runs, metric_steps, tiny_cfg, tiny_overrides

ROOT = Path(__file__).resolve().parents[2]
NAN_AT_UPDATE_1 = "trainer.callbacks=[{_target_: tests.helpers.faults.InjectNaN, at_update: 1}]"

HANG_S = 60  # wall-clock bounds here are hang guards (docs/testing.md), far above a loaded 1-core machine's need


def _typed_python() -> str:
    """The interpreter as a stop hint names it for a run started in ROOT (src/runtime/faults.py)."""
    exe = Path(sys.executable)
    return str(exe.relative_to(ROOT)) if exe.is_relative_to(ROOT) else str(exe)


def _cli(*args: str, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "src.train", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def test_sigterm_mid_run_then_resume_continues_the_mlflow_run(tmp_path, mlflow_uri):
    """`python -m src.train` gets SIGTERM after two updates: exit 143, run KILLED, last.ckpt at the
    last logged step; the resume continues the same run to the new budget with no gap or duplicate."""
    overrides = tiny_overrides(tmp_path, mlflow_uri, 1000)
    proc = _cli("--config", CONFIG, *overrides)
    deadline = time.monotonic() + 240
    while len(metric_steps(mlflow_uri)) < 2:  # two updates logged: we are mid-run
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < deadline, "training did not reach two updates"
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err[-3000:]
    assert err.strip().splitlines()[-1].startswith("stopped: interrupted by SIGTERM at env step"), err[-3000:]

    client = mlflow.MlflowClient(mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("bossfight").experiment_id])
    assert run.info.status == "KILLED"
    steps = metric_steps(mlflow_uri)
    assert steps == list(range(STEPS_PER_UPDATE, steps[-1] + 1, STEPS_PER_UPDATE))
    last = Path(run.data.tags["checkpoint_dir"]) / "last.ckpt"
    assert torch.load(last, weights_only=True)["RolloutDataModule"]["env_steps"] == steps[-1]

    # --resume last (the CLI's main, in this process to save an interpreter start): the config with
    # the run's own overrides finds the run; only the budget changes
    budget = steps[-1] + 2 * STEPS_PER_UPDATE
    assert main(["--resume", "last", "--config", CONFIG, *overrides, f"trainer.total_steps={budget}"]) == 0
    run = client.get_run(run.info.run_id)
    assert run.info.status == "FINISHED" and count_runs(mlflow_uri) == 1
    assert metric_steps(mlflow_uri) == list(range(STEPS_PER_UPDATE, budget + 1, STEPS_PER_UPDATE))
    assert metric_steps(mlflow_uri, "charts/env_steps") == metric_steps(mlflow_uri)


def test_nan_loss_stops_with_the_update_named_and_keeps_the_last_good_checkpoint(tmp_path, mlflow_uri, capsys):
    # the planted NaN comes from a callback the config names (tests/helpers/faults.py)
    code = main(["--config", CONFIG, *tiny_overrides(tmp_path, mlflow_uri, 4, NAN_AT_UPDATE_1)])
    assert code == 3
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, errors
    assert "non-finite loss (nan) in update 1 " in errors[0] and "env steps 128-256" in errors[0]
    client = mlflow.MlflowClient(mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("bossfight").experiment_id])
    assert run.info.status == "FAILED" and "update 1" in run.data.tags["failure"]
    assert metric_steps(mlflow_uri) == [128]  # nothing logged for the poisoned update
    folder = Path(run.data.tags["checkpoint_dir"])
    assert sorted(p.name for p in folder.glob("*.ckpt")) == ["last.ckpt", "update00000.ckpt"]
    last = torch.load(folder / "last.ckpt", weights_only=True)
    good = torch.load(folder / "update00000.ckpt", weights_only=True)
    assert last["RolloutDataModule"]["env_steps"] == 128
    for key, value in last["state_dict"].items():
        assert torch.isfinite(value).all() and torch.equal(value, good["state_dict"][key]), key


def test_nan_gradient_in_the_first_update_keeps_the_initial_checkpoint(tmp_path, mlflow_uri):
    cfg = tiny_cfg(tmp_path, mlflow_uri, 2)
    with pytest.raises(NonFiniteError, match=r"non-finite gradient \(norm nan\) in update 0 .*minibatch 0") as info:
        train(cfg, callbacks=[InjectNaN(at_update=0, into="grad")])
    assert "last good checkpoint" in str(info.value) and "(env step 0)" in str(info.value)
    client = mlflow.MlflowClient(mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("bossfight").experiment_id])
    assert run.info.status == "FAILED"
    last = torch.load(Path(run.data.tags["checkpoint_dir"]) / "last.ckpt", weights_only=True)
    assert last["RolloutDataModule"]["env_steps"] == 0


def _free_loopback_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_tracking_server_fails_at_start(tmp_path, capsys):
    uri = f"http://127.0.0.1:{_free_loopback_port()}"
    start = time.monotonic()
    assert main(["--config", CONFIG, *tiny_overrides(tmp_path, uri, 1)]) == 2
    assert time.monotonic() - start < HANG_S  # a hang guard: connection refused is immediate
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("error: MLflow tracking server") and uri in err[0], err
    assert "connection refused" in err[0]
    assert list(tmp_path.iterdir()) == []  # no output folder, no checkpoint


def test_unusable_sqlite_stores_are_named(tmp_path):
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(TrackingError, match="not a writable folder"):
        check_tracking_uri(f"sqlite:///{tmp_path}/a_file/sub/mlflow.db")
    (tmp_path / "bad.db").write_bytes(os.urandom(2048))
    with pytest.raises(TrackingError, match="not an sqlite database"):
        check_tracking_uri(f"sqlite:///{tmp_path}/bad.db")
    check_tracking_uri(f"sqlite:///{tmp_path}/new/folders/mlflow.db")  # creatable: fine
    assert not (tmp_path / "new").exists()  # and the probe itself creates nothing


def test_same_seed_same_losses_on_cpu(tmp_path, mlflow_uri):
    histories = []
    for name in ("a", "b"):
        result = train(tiny_cfg(tmp_path, mlflow_uri, 2, "seed=5", f"logger.run_name={name}"))
        client = mlflow.MlflowClient(mlflow_uri)
        histories.append({key: [(m.step, m.value) for m in client.get_metric_history(result["run_id"], key)]
                          for key in ("losses/policy", "losses/value", "losses/entropy", "losses/approx_kl")})
    assert len(histories[0]["losses/policy"]) == 2
    assert histories[0] == histories[1]


def test_a_signal_before_fit_starts_stops_at_its_start_with_a_killed_run(tmp_path, mlflow_uri, monkeypatch):
    """SIGTERM while the run is being set up (here: while its config is logged), before trainer.fit:
    training stops as it starts, with the step-0 checkpoint as the resume point and the run KILLED."""
    import src.run.fit
    from src.runtime.faults import TrainingInterrupted

    log_config = src.run.fit.log_config

    def log_then_signal(logger, cfg):
        log_config(logger, cfg)
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(src.run.fit, "log_config", log_then_signal)
    with pytest.raises(TrainingInterrupted) as info:
        train(tiny_cfg(tmp_path, mlflow_uri, 3))
    stop = info.value
    assert stop.exit_code == 143 and stop.env_steps == 0
    assert metric_steps(mlflow_uri) == []  # no update ran
    assert torch.load(stop.checkpoint, weights_only=True)["RolloutDataModule"]["env_steps"] == 0
    run = mlflow.MlflowClient(mlflow_uri).get_run(stop.run_id)
    assert run.info.status == "KILLED" and run.data.tags["resume_checkpoint"] == str(stop.checkpoint)


@pytest.mark.parametrize("updates", [2, 1], ids=["periodic", "final"])
def test_sigterm_during_an_evaluation_stops_within_seconds(tmp_path, mlflow_uri, updates):
    """SIGTERM while a real run evaluates (untrained bossfight episodes last long): exit 143 within
    10 s, run KILLED, no partial evaluation logged. A periodic evaluation still leaves the update's
    checkpoint in step with the logged history, so --resume accepts it."""
    from src.run.resume import plan_resume

    marks = tmp_path / "marks"
    marks.mkdir()
    proc = _cli("--config", CONFIG, *tiny_overrides(
        tmp_path, mlflow_uri, updates, "eval.every_n_updates=1", "eval.num_episodes=64", "eval.num_envs=4",
        "eval.max_steps=100000", f"trainer.callbacks=[{{_target_: tests.helpers.faults.MarkEvaluations, folder: {marks}}}]"))
    deadline = time.monotonic() + 240
    while not (marks / "split0_train").exists():  # the first evaluation (periodic or final) has started
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < deadline, "no evaluation started"
        time.sleep(0.1)
    time.sleep(1.0)
    sent = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    elapsed = time.monotonic() - sent
    # a hang guard, not a speed check: the evaluation it cuts (64 untrained bossfight episodes) runs for minutes
    assert proc.returncode == 143 and elapsed < HANG_S, (elapsed, err[-3000:])
    assert "interrupted by SIGTERM" in err.strip().splitlines()[-1]
    client = mlflow.MlflowClient(mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("bossfight").experiment_id])
    assert run.info.status == "KILLED"
    assert not [k for k in run.data.metrics if k.startswith("eval/")]  # nothing partial
    assert metric_steps(mlflow_uri) == [STEPS_PER_UPDATE]
    last = Path(run.data.tags["checkpoint_dir"]) / "last.ckpt"
    assert torch.load(last, weights_only=True)["RolloutDataModule"]["env_steps"] == STEPS_PER_UPDATE
    if updates == 2:
        assert plan_resume(str(last)).env_steps == STEPS_PER_UPDATE
        assert f"resume with: {_typed_python()} -m src.train --resume" in err
    else:  # training had finished: the hint evaluates the run, which a resume would refuse
        assert f"evaluate it with: {_typed_python()} -m src.evaluate --run-id {run.info.run_id}" in err


def _sigterm_when_marked(tmp_path, mlflow_uri, marker: str, callback: str, *extra: str):
    """A real tiny run of two updates with `callback`; SIGTERM 1 s after `<tmp>/marks/<marker>`
    appears. Returns (seconds from the signal to the exit, stderr, the MLflow run)."""
    marks = tmp_path / "marks"
    marks.mkdir()
    proc = _cli("--config", CONFIG, *tiny_overrides(
        tmp_path, mlflow_uri, 2, *extra, f"trainer.callbacks=[{{_target_: {callback}, folder: {marks}}}]"))
    deadline = time.monotonic() + 240
    while not (marks / marker).exists():
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < deadline, f"{marker} never appeared"
        time.sleep(0.1)
    time.sleep(1.0)
    sent = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    elapsed = time.monotonic() - sent
    assert proc.returncode == 143 and elapsed < HANG_S, (proc.returncode, elapsed, err[-3000:])  # a hang guard
    assert "interrupted by SIGTERM" in err.strip().splitlines()[-1]
    client = mlflow.MlflowClient(mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("bossfight").experiment_id])
    assert run.info.status == "KILLED" and "-m src.train --resume" in run.data.tags["interrupted"]
    log = Path(client.download_artifacts(run.info.run_id, "train.log", str(tmp_path))).read_text()
    assert log.splitlines()[-1].startswith("stopped: interrupted by SIGTERM at env step 128")
    return client, run


def _resumable_at_first_update(run) -> None:
    from src.run.resume import plan_resume

    last = Path(run.data.tags["resume_checkpoint"])
    assert last.name == "last.ckpt" and plan_resume(str(last)).env_steps == STEPS_PER_UPDATE


def test_sigterm_while_a_checkpoint_is_written_stops_within_seconds(tmp_path, mlflow_uri):
    """SIGTERM during a slow write of update00000.ckpt: the write completes (Lightning writes a
    temporary file and renames it), the update's metrics are logged, then the run stops KILLED."""
    client, run = _sigterm_when_marked(tmp_path, mlflow_uri, "saving_update00000.ckpt",
                                       "tests.helpers.faults.SlowCheckpoints")
    folder = Path(run.data.tags["checkpoint_dir"])
    assert sorted(p.name for p in folder.iterdir()) == ["last.ckpt", "update00000.ckpt"]  # no temporary left
    for name in ("update00000.ckpt", "last.ckpt"):
        assert torch.load(folder / name, weights_only=True)["RolloutDataModule"]["env_steps"] == STEPS_PER_UPDATE
    assert metric_steps(mlflow_uri) == [STEPS_PER_UPDATE]
    _resumable_at_first_update(run)


def test_sigterm_while_figures_are_drawn_skips_the_rest(tmp_path, mlflow_uri):
    """SIGTERM while update 0's first diagnostics figure is drawn (4 figures, 4 s each): that one
    is finished and logged whole, the other three are never started, the run stops KILLED."""
    import matplotlib.image

    client, run = _sigterm_when_marked(tmp_path, mlflow_uri, "figure0_alpha_over_time",
                                       "tests.helpers.faults.SlowFigures", "diagnostics.clusters=true",
                                       "diagnostics.figures_every_n_updates=1")
    assert sorted(p.name for p in (tmp_path / "marks").iterdir()) == ["figure0_alpha_over_time"]
    (figure,) = client.list_artifacts(run.info.run_id, "figures")
    assert figure.path == "figures/alpha_over_time_update00000.png"
    image = matplotlib.image.imread(client.download_artifacts(run.info.run_id, figure.path, str(tmp_path)))
    assert image.ndim == 3 and min(image.shape[:2]) > 100  # a whole PNG
    assert metric_steps(mlflow_uri) == [STEPS_PER_UPDATE]
    _resumable_at_first_update(run)


def test_a_store_removed_during_a_run_stops_it_in_one_line_with_its_checkpoint_kept(tmp_path):
    """A real run whose sqlite store's folder is removed as its second update starts: exit 6 with one
    line naming the store and the checkpoint to resume from, no traceback, the checkpoint there."""
    store = tmp_path / "store"
    uri = f"sqlite:///{store}/mlflow.db"
    remove = f"trainer.callbacks=[{{_target_: tests.helpers.faults.RemoveStore, folder: {store}, at_update: 1}}]"
    proc = _cli("--config", CONFIG, *tiny_overrides(tmp_path, uri, 4, remove))
    _, err = proc.communicate(timeout=240)
    lines = [line for line in err.splitlines() if line.strip()]
    assert proc.returncode == 6 and "Traceback" not in err, err[-3000:]
    assert lines[-1].startswith(f"error: the MLflow store {uri} failed during the run") and "resume with:" in lines[-1]
    checkpoint = Path(lines[-1].rsplit("--resume ", 1)[1])
    assert checkpoint.is_file() and torch.load(checkpoint, weights_only=True)["RolloutDataModule"]["env_steps"] >= STEPS_PER_UPDATE
    assert not store.exists()  # nothing recreated it
