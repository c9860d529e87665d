"""Data-parallel training: real 2-process CPU (gloo) runs through `python -m src.train`, with the
default settings (progress bar on, periodic evaluation and every diagnostic on).

The checks are on what the runs left behind: one MLflow run, identical parameters on both ranks
after every update, episode counts that add both ranks up (also when one rank finished no
episode), pooled evaluations, one set of checkpoints; and, for a deliberate collective mismatch,
a fast one-line failure, a FAILED run and no process left.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
UPDATES, ENVS, STEPS = 5, 4, 16


def _history(client, run_id: str, key: str) -> dict:
    return {m.step: m.value for m in client.get_metric_history(run_id, key)}


def _env() -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("DVE_MLFLOW_RUN_ID", None)
    return env


def _only_run(uri: str):
    client = mlflow.MlflowClient(uri)
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    assert len(runs) == 1, "rank 1 must not create an MLflow run"
    return client, runs[0]


def _processes_mentioning(marker: str) -> list:
    """PIDs of live processes whose command line contains `marker` (a test's tmp path)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if marker in cmdline:
                found.append(int(entry.name))
    return found


# torchrun: the same run through torchrun (slow: ~50 s; Lightning's launcher stays in the default suite)
@pytest.mark.parametrize("launcher", ["lightning", pytest.param("torchrun", marks=pytest.mark.slow)])
def test_two_rank_cpu_run_with_default_settings(tmp_path, mlflow_uri, launcher):
    # Lightning's launcher re-runs the command for rank 1; torchrun starts both ranks itself (as
    # SLURM does), so rank 1 does not know rank zero's run id and must not touch the store.
    start = [sys.executable, "-m", "src.train"] if launcher == "lightning" else \
        [str(Path(sys.executable).parent / "torchrun"), "--standalone", "--nproc-per-node", "2", "-m", "src.train"]
    cmd = [*start, "--config", "bossfight_dynamic.yaml", "trainer.devices=2",
           f"env.num_envs={ENVS}", f"algo.num_steps={STEPS}", "algo.num_minibatches=2", "algo.update_epochs=1",
           f"trainer.total_steps={UPDATES * ENVS * STEPS}", "eval.every_n_updates=2", "eval.num_episodes=4",
           "eval.num_envs=2", "trainer.checkpoint_every_n_updates=1", "seed=0",
           f"logger.tracking_uri={mlflow_uri}", f"output_dir={tmp_path}/out"]
    proc = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)  # a hang fails
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.count("finished after") == 1  # rank zero reports
    # the progress lines (stdout is not a terminal): rank zero's alone, one at each evaluation
    lines = proc.stdout.splitlines()
    assert sum(line.startswith("train 0s | step 0/320 (0.0%)") for line in lines) == 1, lines
    assert [line.split(" | ")[1] for line in lines if line.startswith("eval ")] == \
        ["step 128/320 (40.0%)", "step 256/320 (80.0%)", "step 320/320 (100.0%)"], lines

    client, run = _only_run(mlflow_uri)
    assert run.info.status == "FINISHED" and run.data.params["trainer.devices"] == "2"
    run_id = run.info.run_id
    steps = [ENVS * STEPS * (u + 1) for u in range(UPDATES)]  # env steps per worker

    diff = _history(client, run_id, "ddp/param_max_abs_diff")
    assert sorted(diff) == steps and all(v == 0.0 for v in diff.values())
    assert _history(client, run_id, "charts/env_steps_all_workers") == {s: 2.0 * s for s in steps}
    assert sorted(_history(client, run_id, "losses/policy")) == steps
    assert sorted(_history(client, run_id, "diagnostics/kl_old_new")) == steps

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
    assert "charts/episode_return" in run.data.metrics

    # evaluation after updates 2 and 4 (every 2) and at the end: each rank ran 2 of the 4 episodes
    # per split on its own envs, and rank zero logged all 4
    for split in ("train_levels", "test_levels"):
        assert _history(client, run_id, f"eval/{split}/episodes") == {steps[1]: 4.0, steps[3]: 4.0, steps[4]: 4.0}

    folder = Path(run.data.tags["checkpoint_dir"])
    assert sorted(p.name for p in folder.glob("*.ckpt")) == \
        ["last.ckpt"] + [f"update{u:05d}.ckpt" for u in range(UPDATES)]
    assert len(list(Path(tmp_path, "out").rglob("*.ckpt"))) == UPDATES + 1  # rank 1 wrote nothing elsewhere
    ckpt = torch.load(folder / "last.ckpt", weights_only=False)
    assert ckpt["mlflow"]["run_id"] == run_id
    assert ckpt["RolloutDataModule"]["env_steps"] == UPDATES * ENVS * STEPS
    assert not _processes_mentioning(str(tmp_path))


@pytest.mark.slow  # ~70 s; the default-settings run above covers the same launcher and settings
def test_the_readme_ddp_command_finishes(tmp_path, mlflow_uri):
    """docs/speed.md's multi-worker command on a CPU (accelerator cpu, 2 ranks), shortened by overrides."""
    cmd = [sys.executable, "-m", "src.train", "--config", "coinrun_dynamic.yaml",
           "trainer.accelerator=cpu", "trainer.devices=2",
           "trainer.total_steps=512", "env.num_envs=8", "algo.num_steps=32", "eval.num_episodes=4", "eval.num_envs=2",
           f"logger.tracking_uri={mlflow_uri}", f"output_dir={tmp_path}/out"]
    proc = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-2000:]
    client, run = _only_run(mlflow_uri)
    assert run.info.status == "FINISHED"
    assert _history(client, run.info.run_id, "ddp/param_max_abs_diff") == {256: 0.0, 512: 0.0}
    assert _history(client, run.info.run_id, "eval/test_levels/episodes") == {512: 4.0}
    assert not _processes_mentioning(str(tmp_path))


@pytest.mark.slow  # ~40-65 s: it waits out a 40 s collective timeout on two real ranks
def test_a_collective_mismatch_fails_within_the_timeout(tmp_path, mlflow_uri):
    """Rank zero alone enters an extra collective after update 1 (tests/helpers/ddp_mismatch.py):
    the run ends within trainer.collective_timeout_s with a one-line error naming the rank and the
    phase, exit 4, the MLflow run FAILED, and no rank process left running."""
    # the collective timeout must cover the ranks' legitimate skew on a loaded machine too (rank 1
    # starts seconds after rank zero; a 15 s timeout fired before the planted mismatch with 14
    # processes on 2 cores), so it is no shorter than this
    timeout_s, marker = 40, tmp_path / "mismatch_at"
    cmd = [sys.executable, str(ROOT / "tests" / "helpers" / "ddp_mismatch.py"), str(marker),
           "--config", "bossfight_dynamic.yaml", "trainer.devices=2", f"trainer.collective_timeout_s={timeout_s}",
           f"env.num_envs={ENVS}", f"algo.num_steps={STEPS}", "algo.num_minibatches=2", "algo.update_epochs=1",
           f"trainer.total_steps={UPDATES * ENVS * STEPS}", "eval.every_n_updates=0", "seed=2",
           f"logger.tracking_uri={mlflow_uri}", f"output_dir={tmp_path}/out"]
    proc = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
    ended = time.time()
    assert proc.returncode == 4, proc.stderr[-3000:]
    assert marker.exists(), "the mismatch was never reached"
    assert ended - float(marker.read_text()) < timeout_s + 120  # a hang guard: not gloo's 30-minute default

    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    (zero,) = [line for line in errors if "DDP rank 0 of 2" in line]
    # rank zero's own collective timed out, or gloo closed the pair when rank 1's timed out first
    assert f"timed out after {timeout_s} s" in zero or "lost its connection to another rank" in zero, zero
    assert "in [Callback]RankZeroOnlyCollective.on_train_epoch_end" in zero
    assert "(update 1)" in zero and "marked FAILED" in zero
    assert all(line.count("DDP rank ") == 1 for line in errors)  # each rank: one line naming itself

    client, run = _only_run(mlflow_uri)
    assert run.info.status == "FAILED" and "timed out" in run.data.tags["failure"]
    assert not _processes_mentioning(str(tmp_path))


def _helpers_on_one_rank(rank: int, port: int, out: str) -> None:
    """One rank of a real 2-process gloo group running the helpers of src/runtime/distributed.py."""
    from types import SimpleNamespace

    import torch.distributed as dist

    from src.runtime.distributed import EpisodeMetrics, param_max_abs_diff, reseed_per_rank

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=2)
    results = {}
    # rank 0 finished two episodes, rank 1 none: rank 1 adds zero weight, not a zero return
    episodes = [{"return": 1.0, "length": 2, "success": True}, {"return": 3.0, "length": 4, "success": False}]
    results["episodes"] = EpisodeMetrics(fields=("success",))(episodes if rank == 0 else [], torch.device("cpu"))
    results["nobody"] = EpisodeMetrics()([], torch.device("cpu"))
    # a planted difference in one parameter of rank 1 is reported, on both ranks
    params = [torch.arange(6.0).view(2, 3), torch.ones(4)]
    results["same"] = param_max_abs_diff(params).item()
    if rank == 1:
        params[1][2] += 0.25
    results["planted"] = param_max_abs_diff(params).item()
    # per-rank sampling streams: distinct across ranks, reproducible from the shared state
    trainer = SimpleNamespace(world_size=2, global_rank=rank)
    draws = []
    for _ in range(2):
        torch.manual_seed(5)
        reseed_per_rank(trainer)
        draws.append(torch.rand(3))
    results["draws"] = draws
    torch.manual_seed(5)
    before = torch.get_rng_state()
    reseed_per_rank(SimpleNamespace(world_size=1, global_rank=0))
    results["single_unchanged"] = torch.equal(before, torch.get_rng_state())
    torch.save(results, f"{out}/rank{rank}.pt")
    dist.destroy_process_group()


def test_distributed_helpers_on_two_real_ranks(tmp_path):
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_helpers_on_one_rank, args=(port, str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in (0, 1))
    for r in (r0, r1):  # the same pooled numbers on both ranks
        assert r["episodes"] == {"charts/episodes": 2.0, "charts/episode_return": 2.0, "charts/episode_length": 3.0,
                                 "charts/episode_success": 0.5, "charts/episodes_rank_min": 0.0,
                                 "charts/episodes_rank_max": 2.0}
        assert r["nobody"] == {}
        assert r["same"] == 0.0 and r["planted"] == 0.25
        assert r["single_unchanged"]
        assert torch.equal(r["draws"][0], r["draws"][1])  # reproducible
    assert not torch.equal(r0["draws"][0], r1["draws"][0])  # distinct per rank


def test_nccl_runs_wait_blocking_so_a_timed_out_collective_raises(monkeypatch):
    """On CUDA the strategy turns on NCCL's blocking wait (a timed-out collective then raises in its
    own phase instead of NCCL's watchdog tearing the process down), keeps a value the user set,
    and leaves CPU runs alone; NCCL's timeout texts are read as timeouts."""
    from types import SimpleNamespace

    from src.runtime.distributed import PhaseProfiler, collective_failure, ddp_strategy

    monkeypatch.delenv("TORCH_NCCL_BLOCKING_WAIT", raising=False)
    ddp_strategy(15, "cpu")
    assert "TORCH_NCCL_BLOCKING_WAIT" not in os.environ
    ddp_strategy(15, "gpu")
    assert os.environ["TORCH_NCCL_BLOCKING_WAIT"] == "1"
    monkeypatch.setenv("TORCH_NCCL_BLOCKING_WAIT", "0")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    ddp_strategy(15, "auto")
    assert os.environ["TORCH_NCCL_BLOCKING_WAIT"] == "0"  # the user's choice stands

    profiler = PhaseProfiler()
    profiler.start("rollout")
    trainer = SimpleNamespace(world_size=2, global_rank=1, current_epoch=3, profiler=profiler)
    for text in ("[Rank 1] Watchdog caught collective operation timeout: WorkNCCL(SeqNum=9, OpType=ALLREDUCE) "
                 "ran for 15000 milliseconds before timing out.",
                 "NCCL communicator was aborted on rank 1. Original reason for failure was: Watchdog caught "
                 "collective operation timeout"):
        failure = collective_failure(torch.distributed.DistBackendError(text), trainer, 15)
        assert failure is not None and str(failure).startswith("DDP rank 1 of 2: a collective timed out after 15 s "
                                                               "(trainer.collective_timeout_s) in rollout (update 3)")
