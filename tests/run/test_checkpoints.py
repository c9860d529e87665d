"""Corrupt, truncated, foreign and mismatched checkpoints: one-line error, exit 2, nothing overwritten."""
from __future__ import annotations

import random
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from src import evaluate
from src.run.checkpoints import CheckpointError, load_checkpoint, read_checkpoint
from src.models.build import build_agent
from src.train import main, train
from tiny import count_runs, snapshot, tiny_cfg

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def run(tmp_path_factory, _mlflow_template):
    tmp = tmp_path_factory.mktemp("ckpt")
    shutil.copy(_mlflow_template, tmp / "mlflow.db")
    uri = f"sqlite:///{tmp}/mlflow.db"
    result = train(tiny_cfg(tmp, uri, 1))
    return tmp, uri, result["checkpoint_dir"] / "last.ckpt"


def _corrupt(good: Path, folder: Path, kind: str) -> Path:
    path = folder / f"{kind}.ckpt"
    data = good.read_bytes()
    if kind == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif kind == "garbage":
        path.write_bytes(bytes(random.Random(0).randrange(256) for _ in range(4096)))
    elif kind == "empty":
        path.write_bytes(b"")
    else:
        ckpt = torch.load(good, weights_only=True)
        if kind == "mismatched":  # another model config in hyper_parameters than the weights'
            ckpt["hyper_parameters"]["cfg"]["model"]["num_basis"] = 3
        elif kind == "foreign":
            ckpt = {"state_dict": ckpt["state_dict"]}
        elif kind == "no_optimizer":
            del ckpt["optimizer_states"]
        elif kind == "nan_weights":
            key = next(k for k in ckpt["state_dict"] if k.startswith("agent."))
            ckpt["state_dict"][key] = torch.full_like(ckpt["state_dict"][key], float("nan"))
        elif kind == "bad_config":
            ckpt["hyper_parameters"]["cfg"]["algo"]["gamma"] = 0.0
        elif kind == "unknown_run":
            ckpt["mlflow"]["run_id"] = "0" * 32
        elif kind == "unreachable_store":
            with socket.socket() as s:  # a free loopback port: nothing listens there
                s.bind(("127.0.0.1", 0))
                ckpt["mlflow"]["tracking_uri"] = f"http://127.0.0.1:{s.getsockname()[1]}"
        torch.save(ckpt, path)
    return path


CASES = [("truncated", "truncated or corrupt"), ("garbage", "truncated or corrupt"),
         ("empty", "truncated or corrupt"), ("mismatched", "do not fit its config's model"),
         ("foreign", "not written by src.train"), ("no_optimizer", "cannot be resumed"),
         ("nan_weights", "non-finite weights"), ("bad_config", "algo.gamma"),
         ("unknown_run", "does not have"), ("unreachable_store", "cannot be reached")]


@pytest.mark.parametrize("kind,fragment", CASES)
def test_bad_checkpoint_resume_exits_2_and_changes_nothing(run, tmp_path, capsys, kind, fragment):
    tmp, uri, good = run
    bad = _corrupt(good, tmp_path, kind)
    before, runs_before, out_before = snapshot(tmp_path), count_runs(uri), snapshot(tmp / "out")
    assert main(["--resume", str(bad), "trainer.total_steps=512"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("error:") and fragment in err[0], err
    assert str(bad) in err[0]
    assert snapshot(tmp_path) == before            # bytes and mtimes unchanged
    assert snapshot(tmp / "out") == out_before     # the run's own checkpoints untouched
    assert count_runs(uri) == runs_before          # no new MLflow run


@pytest.mark.parametrize("kind", ["truncated", "mismatched", "nan_weights"])
def test_evaluate_rejects_bad_checkpoints_with_one_line(run, tmp_path, capsys, kind):
    bad = _corrupt(run[2], tmp_path, kind)
    assert evaluate.main(["--checkpoint", str(bad), "--no-log"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:"), err


def test_cli_subprocess_truncated_checkpoint(run, tmp_path):
    bad = _corrupt(run[2], tmp_path, "truncated")
    proc = subprocess.run([sys.executable, "-m", "src.train", "--resume", str(bad)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "truncated or corrupt" in lines[0], proc.stderr[-2000:]


def test_good_checkpoint_loads_safely_with_rng_and_run(run):
    ckpt = read_checkpoint(run[2], for_resume=True)  # weights_only=True: no code runs from the file
    assert {"rng", "mlflow", "optimizer_states", "RolloutDataModule"} <= set(ckpt)
    assert set(ckpt["rng"]) >= {"torch", "numpy", "python"}
    cfg, agent, _ = load_checkpoint(run[2])
    assert cfg.model.num_basis == 6 and not agent.training
    saved = {k[len("agent."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("agent.")}
    loaded = agent.state_dict()
    assert set(loaded) == set(saved)
    for key, value in saved.items():  # the evaluated agent holds exactly the checkpoint's weights
        assert torch.equal(loaded[key], value), key
    fresh = build_agent(cfg).state_dict()  # and they are trained weights, not a new initialisation
    assert any(not torch.equal(fresh[k], saved[k]) for k in saved)
    with pytest.raises(CheckpointError, match="does not exist"):
        read_checkpoint(run[0] / "nope.ckpt")
