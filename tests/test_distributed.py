"""Data-parallel training: a real 2-process CPU (gloo) run through `python -m src.train`.

The checks are on what the run left
behind: one MLflow run, identical parameters on both ranks after every update, episode counts
that add both ranks up (also when one rank finished no episode), and one set of checkpoints.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
UPDATES, ENVS, STEPS = 5, 4, 16


def _history(client, run_id: str, key: str) -> dict:
    return {m.step: m.value for m in client.get_metric_history(run_id, key)}


@pytest.mark.parametrize("launcher", ["lightning", "torchrun"])
def test_two_rank_cpu_run(tmp_path, mlflow_uri, launcher):
    # Lightning's launcher re-runs the command for rank 1; torchrun starts both ranks itself (as
    # SLURM does), so rank 1 does not know rank zero's run id and must not touch the store.
    start = [sys.executable, "-m", "src.train"] if launcher == "lightning" else \
        [str(Path(sys.executable).parent / "torchrun"), "--standalone", "--nproc-per-node", "2", "-m", "src.train"]
    cmd = [*start, "--config", "bossfight_dynamic.yaml", "trainer.devices=2",
           f"env.num_envs={ENVS}", f"algo.num_steps={STEPS}", "algo.num_minibatches=2", "algo.update_epochs=1",
           f"trainer.total_steps={UPDATES * ENVS * STEPS}", "eval.every_n_updates=0", "trainer.progress_bar=false",
           "trainer.checkpoint_every_n_updates=1", "trainer.torch_threads=1", "seed=2",
           f"logger.tracking_uri={mlflow_uri}", f"output_dir={tmp_path}/out"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("DVE_MLFLOW_RUN_ID", None)
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)  # a hang fails
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.count("finished after") == 1  # rank zero reports

    client = mlflow.MlflowClient(mlflow_uri)
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    assert len(runs) == 1, "rank 1 must not create an MLflow run"
    run = runs[0]
    assert run.info.status == "FINISHED" and run.data.params["trainer.devices"] == "2"
    run_id = run.info.run_id
    steps = [ENVS * STEPS * (u + 1) for u in range(UPDATES)]  # env steps per worker

    diff = _history(client, run_id, "ddp/param_max_abs_diff")
    assert sorted(diff) == steps and all(v == 0.0 for v in diff.values())
    assert _history(client, run_id, "charts/env_steps_all_workers") == {s: 2.0 * s for s in steps}

    total = _history(client, run_id, "charts/episodes")
    low = _history(client, run_id, "charts/episodes_rank_min")
    high = _history(client, run_id, "charts/episodes_rank_max")
    assert total and set(total) == set(low) == set(high)
    for step in total:  # two ranks: the total is the sum of both ranks' counts
        assert total[step] == low[step] + high[step]
    # this seed has an update where both ranks finished episodes (the total exceeds either rank)
    # and one where one rank finished none while the other did (the metric sync must not hang)
    assert any(low[s] >= 1 for s in total)
    assert any(low[s] == 0 < high[s] for s in total)
    assert "charts/episode_return" in run.data.metrics and "losses/policy" in run.data.metrics

    folder = Path(run.data.tags["checkpoint_dir"])
    assert sorted(p.name for p in folder.glob("*.ckpt")) == \
        ["last.ckpt"] + [f"update{u:05d}.ckpt" for u in range(UPDATES)]
    assert len(list(Path(tmp_path, "out").rglob("*.ckpt"))) == UPDATES + 1  # rank 1 wrote nothing elsewhere
    ckpt = torch.load(folder / "last.ckpt", weights_only=False)
    assert ckpt["mlflow"]["run_id"] == run_id
    assert ckpt["RolloutDataModule"]["env_steps"] == UPDATES * ENVS * STEPS
