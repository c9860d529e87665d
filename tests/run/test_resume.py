"""Resume: same MLflow run, same env step, restored state, no gap or duplicate step; refused overrides."""
from __future__ import annotations

import os
import random
import signal

import lightning as L
import mlflow
import numpy as np
import pytest
import torch

from src.run.checkpoints import CheckpointError
from src.errors import ConfigError
from src.runtime.faults import SignalGuard, TrainingInterrupted
from src.run.resume import find_last_checkpoint
from src.train import main, resume, train
from tiny import CONFIG, STEPS_PER_UPDATE, count_runs, metric_steps, tiny_cfg, tiny_overrides

# The handlers this process started with (SIGINT is SIG_IGN under a non-interactive `cmd &`),
# which SignalGuard must restore.
SIGINT_AT_START = signal.getsignal(signal.SIGINT)
SIGTERM_AT_START = signal.getsignal(signal.SIGTERM)


class SendSignal(L.Callback):
    """Deliver `signum` to this process when update `at` starts (during its rollout)."""

    def __init__(self, at: int, signum: int):
        self.at, self.signum = at, signum

    def on_train_epoch_start(self, trainer, pl_module):
        if trainer.current_epoch == self.at:
            os.kill(os.getpid(), self.signum)


class SignalAtPhase(L.Callback):
    """SIGTERM during update 1's minibatches ("update") or in its end-of-update hooks ("epoch_end")."""

    def __init__(self, phase: str):
        self.phase = phase

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if self.phase == "update" and trainer.current_epoch == 1 and batch_idx == 0:
            os.kill(os.getpid(), signal.SIGTERM)

    def on_train_epoch_end(self, trainer, pl_module):
        if self.phase == "epoch_end" and trainer.current_epoch == 1:
            os.kill(os.getpid(), signal.SIGTERM)


class Probe(L.Callback):
    """What the resumed run looks like when training starts again."""

    def on_load_checkpoint(self, trainer, pl_module, checkpoint):
        # right after the module restored the RNGs (creating the dataloader's iterator draws one seed)
        self.rng = (torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate())

    def on_train_start(self, trainer, pl_module):
        client = trainer.logger.experiment
        self.status = client.get_run(trainer.logger.run_id).info.status
        self.env_steps = trainer.datamodule.env_steps
        self.epoch = trainer.current_epoch
        self.adam_steps = [int(s["step"]) for s in trainer.optimizers[0].state_dict()["state"].values()]
        self.normalizer = trainer.datamodule.normalizer.state_dict()
        self.weights = {k: v.detach().clone() for k, v in pl_module.agent.state_dict().items()}
        self.adam_state = [{k: v.clone() for k, v in s.items()} for s in trainer.optimizers[0].state.values()]
        self.precision = (pl_module.cfg.trainer.precision, type(trainer.precision_plugin).__name__)


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory, _mlflow_template):
    """Two updates done, then SIGINT during the third update's rollout."""
    import shutil

    tmp = tmp_path_factory.mktemp("resume")
    shutil.copy(_mlflow_template, tmp / "mlflow.db")
    uri = f"sqlite:///{tmp}/mlflow.db"
    with pytest.raises(TrainingInterrupted) as info:
        train(tiny_cfg(tmp, uri, 6), callbacks=[SendSignal(2, signal.SIGINT)])
    return tmp, uri, info.value


def test_sigint_saves_checkpoint_and_marks_run_killed(interrupted):
    tmp, uri, stop = interrupted
    assert stop.exit_code == 130 and stop.env_steps == 2 * STEPS_PER_UPDATE
    assert signal.getsignal(signal.SIGINT) is SIGINT_AT_START  # our handlers are gone again
    client = mlflow.MlflowClient(uri)
    run = client.get_run(stop.run_id)
    assert run.info.status == "KILLED"
    assert run.data.tags["resume_checkpoint"] == str(stop.checkpoint)
    ckpt = torch.load(stop.checkpoint, weights_only=True)
    assert ckpt["RolloutDataModule"]["env_steps"] == 2 * STEPS_PER_UPDATE
    assert [m.step for m in client.get_metric_history(stop.run_id, "losses/policy")] == [128, 256]


@pytest.mark.parametrize("phase,done", [("update", 1), ("epoch_end", 2)])
def test_sigterm_in_any_phase_leaves_checkpoint_and_history_in_step(tmp_path, mlflow_uri, phase, done):
    """Mid-update the update is abandoned; in the end-of-update hooks it completes (checkpoint and
    metrics both written) before training stops. Either way last.ckpt is at the last logged step."""
    with pytest.raises(TrainingInterrupted) as info:
        train(tiny_cfg(tmp_path, mlflow_uri, 4), callbacks=[SignalAtPhase(phase)])
    stop = info.value
    assert stop.exit_code == 143 and stop.env_steps == done * STEPS_PER_UPDATE
    assert metric_steps(mlflow_uri) == [STEPS_PER_UPDATE * (i + 1) for i in range(done)]
    assert torch.load(stop.checkpoint, weights_only=True)["RolloutDataModule"]["env_steps"] == stop.env_steps
    assert mlflow.MlflowClient(mlflow_uri).get_run(stop.run_id).info.status == "KILLED"
    assert signal.getsignal(signal.SIGTERM) is SIGTERM_AT_START


def test_resume_continues_the_same_run_without_gap_or_duplicate(interrupted, tmp_path, monkeypatch):
    tmp, uri, stop = interrupted
    ckpt = torch.load(stop.checkpoint, weights_only=True)
    # a machine that would resolve trainer.precision=auto the other way: the resume keeps the run's
    saved_precision = ckpt["hyper_parameters"]["cfg"]["trainer"]["precision"]
    import src.precision as precision
    (tmp_path / "cpuinfo").write_text("flags\t\t: fpu avx512f" + (" amx_bf16" if saved_precision == "32-true" else "") + "\n")
    monkeypatch.setattr(precision, "CPUINFO", tmp_path / "cpuinfo")
    assert precision.resolve_precision("auto", "cpu") != saved_precision
    probe = Probe()
    result = resume(str(stop.checkpoint), overrides=[f"trainer.total_steps={4 * STEPS_PER_UPDATE}"],
                    callbacks=[probe])
    assert result["run_id"] == stop.run_id and result["env_steps"] == 4 * STEPS_PER_UPDATE
    assert count_runs(uri) == 1
    # reopened as RUNNING, at the checkpoint's env step, with its optimizer, normalizer and RNG
    assert probe.status == "RUNNING" and probe.env_steps == 256 and probe.epoch == 2
    assert probe.adam_steps == [int(s["step"]) for s in ckpt["optimizer_states"][0]["state"].values()]
    saved = {k[len("agent."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("agent.")}
    assert set(probe.weights) == set(saved)
    for key, value in saved.items():  # the weights training resumes from are the checkpoint's
        assert torch.equal(probe.weights[key], value), key
    for got, want in zip(probe.adam_state, ckpt["optimizer_states"][0]["state"].values()):
        assert torch.equal(got["exp_avg"], want["exp_avg"]) and torch.equal(got["exp_avg_sq"], want["exp_avg_sq"])
    assert probe.normalizer["rms"] == ckpt["RolloutDataModule"]["normalizer"]["rms"]
    assert not probe.normalizer["ret"].any()  # the envs restart from fresh episodes
    assert torch.equal(probe.rng[0], ckpt["rng"]["torch"])
    assert (probe.rng[1] == ckpt["rng"]["numpy"]["keys"].numpy()).all() and probe.rng[2] == ckpt["rng"]["python"]
    client = mlflow.MlflowClient(uri)
    run = client.get_run(stop.run_id)
    assert run.info.status == "FINISHED" and run.data.tags["resumes"] == "1"
    # the last attempt's stop tags went with the resume: a finished run carries no stale interruption
    assert not {"interrupted", "resume_checkpoint", "failure"} & set(run.data.tags), run.data.tags
    assert run.data.tags["resumed_from"] == str(stop.checkpoint)
    assert probe.precision[0] == saved_precision == run.data.params["trainer.precision"]
    assert probe.precision[1] == ("MixedPrecision" if saved_precision == "bf16-mixed" else "Precision")
    for key in ("losses/policy", "losses/value", "charts/env_steps", "charts/SPS"):
        assert [m.step for m in client.get_metric_history(stop.run_id, key)] == [128, 256, 384, 512], key
    assert sorted(p.name for p in stop.checkpoint.parent.glob("*.ckpt")) == \
        ["last.ckpt"] + [f"update{i:05d}.ckpt" for i in range(4)]


def test_resume_refusals_are_one_line(interrupted, capsys):
    tmp, uri, stop = interrupted
    path = str(stop.checkpoint.parent / "update00000.ckpt")
    cases = [([str(stop.checkpoint), "algo.lr=0.1"], "only trainer.total_steps"),
             ([str(stop.checkpoint), "bogus=1"], "bogus"),
             ([str(stop.checkpoint), "trainer.total_steps=128"], "pass a larger trainer.total_steps"),
             ([path, "trainer.total_steps=9999"], "already logged up to step"),  # older than the history
             (["last"], "--resume last needs --config")]
    runs = count_runs(uri)
    for (target, *overrides), fragment in cases:
        assert main(["--resume", target, *overrides]) == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and fragment in err[0], (target, overrides, err)
    assert count_runs(uri) == runs


def test_resume_last_finds_the_newest_run_with_a_checkpoint(interrupted):
    """Runs after the test above (4 updates done): `--resume last` adds a fifth."""
    tmp, uri, stop = interrupted
    assert find_last_checkpoint(tiny_cfg(tmp, uri, 5)) == stop.checkpoint
    with pytest.raises(ConfigError, match="no run of experiment"):
        find_last_checkpoint(tiny_cfg(tmp, uri, 5, "seed=7"))
    with pytest.raises(CheckpointError, match="different model config"):  # --config's model != the checkpoint's
        resume("last", CONFIG, tiny_overrides(tmp, uri, 5, "model.num_basis=3"))
    assert main(["--resume", "last", "--config", CONFIG, *tiny_overrides(tmp, uri, 5)]) == 0
    client = mlflow.MlflowClient(uri)
    assert client.get_run(stop.run_id).info.status == "FINISHED" and count_runs(uri) == 1
    assert [m.step for m in client.get_metric_history(stop.run_id, "losses/policy")] == [128, 256, 384, 512, 640]


def test_second_sigint_interrupts_at_once():
    with SignalGuard() as guard:
        os.kill(os.getpid(), signal.SIGINT)
        assert guard.requested == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is SIGINT_AT_START


def test_a_checkpoint_whose_store_is_gone_is_refused_and_no_store_is_created(interrupted, tmp_path, capsys):
    import torch

    _, _, stop = interrupted
    ckpt = torch.load(stop.checkpoint, map_location="cpu", weights_only=False)
    gone = tmp_path / "moved" / "mlflow.db"
    ckpt["mlflow"]["tracking_uri"] = f"sqlite:///{gone}"
    moved = tmp_path / "last.ckpt"
    torch.save(ckpt, moved)
    assert main(["--resume", str(moved), "trainer.total_steps=99999"]) == 2  # a budget left, whatever ran before
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "a store that does not exist" in err[0], err
    assert not gone.exists() and not gone.parent.exists()  # a client would have created an empty store


def test_a_file_store_is_refused_before_anything_is_created(tmp_path, monkeypatch):
    from src.runtime.tracking import TrackingError, check_tracking_uri

    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    for uri in (str(tmp_path / "mlruns"), f"file://{tmp_path}/mlruns", "./mlruns"):
        with pytest.raises(TrackingError, match="MLflow 3 refuses file stores .* use sqlite:///"):
            check_tracking_uri(uri)
    assert not (tmp_path / "mlruns").exists()
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")  # MLflow's own opt-out
    check_tracking_uri(f"file://{tmp_path}/mlruns")


def test_resume_last_against_a_missing_store_creates_nothing(tmp_path, capsys):
    gone = tmp_path / "nowhere" / "mlflow.db"
    assert main(["--resume", "last", "--config", CONFIG, f"logger.tracking_uri=sqlite:///{gone}"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "the store does not exist" in err[0], err
    assert not gone.exists() and not gone.parent.exists()
