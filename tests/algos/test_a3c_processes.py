"""Asynchronous A3C with real spawned workers: one shared parameter set and one shared optimizer
state, a Lightning run stopped by SIGTERM and resumed, a failing worker, a worker killed while
paused, the budget's last update, and no process left behind."""
from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest
import torch
from lightning.pytorch.profilers import PassThroughProfiler
from lightning.pytorch.utilities.exceptions import SIGTERMException

from a3c_tiny import STEPS, WORKERS, a3c_overrides, alive, children
from nav_tiny import write_tiny_data_dir
from src.algos import build_module
from src.algos.a3c import WorkerRollouts
from src.config import load_config
from src.algos.worker_pool import WorkerPool
from src.runtime.progress import RunHooks
from src.train import main, resume, train
from tiny import count_runs, metric_steps


ROOT = Path(__file__).resolve().parents[2]


def test_two_workers_update_one_shared_parameter_set_and_optimizer(tmp_path):
    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_a3c.yaml", a3c_overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400, 2))
    module = build_module(cfg)
    optimizer = module.configure_optimizers()
    assert all(p.is_shared() for p in module.agent.parameters())
    assert all(v.is_shared() for s in optimizer.state.values() for v in s.values())
    before = [p.detach().clone() for p in module.agent.parameters()]
    pool = WorkerPool(cfg, WorkerRollouts, module.agent, optimizer)
    try:
        pool.resume()
        reports, deadline = [], time.monotonic() + 120
        while min(sum(r.worker == w for r in reports) for w in (0, 1)) < 4:  # spawn start-up differs
            assert time.monotonic() < deadline, "both workers did not report four updates"
            reports.append(pool.get())
        ticks = []  # the run's one stop hook, asked (with a tick) before a report is taken
        with pytest.raises(SIGTERMException):
            pool.get(RunHooks(tick=lambda detail=None: ticks.append(detail), stopping=lambda: True))
        assert ticks == [None]
        reports += pool.pause()
        # paused: every worker has acknowledged (nothing more comes), the shared weights hold
        # still, and they moved away from the initial ones
        frozen = [p.detach().clone() for p in module.agent.parameters()]
        with pytest.raises(queue.Empty):
            pool.reports.get(timeout=1.0)
        assert all(torch.equal(a, b) for a, b in zip(frozen, module.agent.parameters()))
        assert any(not torch.equal(a, b) for a, b in zip(before, frozen))
        by_worker = {w: [r.optimizer_steps for r in reports if r.worker == w] for w in (0, 1)}
        assert by_worker[0] and by_worker[1]  # both workers stepped
        # one step counter for both: this process sees every step either worker took, and each
        # worker's count jumps over the other's steps (with separate states each would count 1, 2, ...)
        assert optimizer.steps == max(r.optimizer_steps for r in reports) >= len(reports) - 1
        for w in (0, 1):
            assert by_worker[w][-1] > len(by_worker[w])
        assert all(r.num_transitions <= STEPS for r in reports) and {r.worker for r in reports} == {0, 1}
    finally:
        pool.close()
    assert not any(p.is_alive() for p in pool.procs)


class _Trainer:
    """What A3CModule.update_batches reads of its trainer."""

    def __init__(self, dm, optimizer):
        self.datamodule, self.optimizers, self.profiler = dm, [optimizer], PassThroughProfiler()
        self.should_stop, self.received_sigterm, self.progress_bar_callback = False, False, None


def test_an_update_is_the_reports_up_to_its_quota_and_those_of_the_pause_and_they_are_its_rollout(tmp_path):
    """A3CModule.update_batches with real workers: the reports it yields are the update's rollout,
    segment for segment and episode for episode (those that came during the pause included), the
    DataModule counts the same env steps, the next update goes on from there, and the update that
    reaches the budget stops the run."""
    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_a3c.yaml", a3c_overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 30, 2))
    module = build_module(cfg)
    dm = module.make_datamodule()
    module.trainer = trainer = _Trainer(dm, module.configure_optimizers())
    try:
        for update in range(2):
            reports = list(module.update_batches())
            r = module.rollout
            assert sum(x.num_transitions for x in reports) >= 2 * STEPS  # the quota: workers x num_steps
            assert r.num_transitions == sum(x.num_transitions for x in reports) and len(r.segments) == len(reports)
            assert [int(seg.lanes[0]) for seg in r.segments] == [x.worker for x in reports]
            assert r.episodes == [e for x in reports for e in x.episodes]
            assert r.env_steps == dm.env_steps and not hasattr(dm, "rollout")
            assert trainer.should_stop == (dm.env_steps >= 30)
            if update == 0:
                first = dm.env_steps
        assert dm.env_steps == first + r.num_transitions and trainer.should_stop  # 2 updates of >= 20 steps
    finally:
        pool = dm.pool
        dm.teardown()
    assert not any(p.is_alive() for p in pool.procs)


@pytest.mark.slow  # ~80 s each: two runs of 4 spawned workers; the failing-worker test checks the teardown in the default suite
@pytest.mark.parametrize("algo", ["a3c", "savn"])
def test_sigterm_leaves_a_checkpoint_a_killed_run_and_no_worker_and_resume_continues(tmp_path, mlflow_uri, algo):
    write_tiny_data_dir(tmp_path / "scenes")
    overrides = a3c_overrides(tmp_path / "scenes", tmp_path, mlflow_uri, 400_000, algo=algo)
    proc = subprocess.Popen([sys.executable, "-m", "src.train", "--config", f"navigation_dynamic_{algo}.yaml", *overrides],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline, workers = time.monotonic() + 240, set()
    while len(metric_steps(mlflow_uri)) < 3:  # three updates logged: mid-run
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < deadline, "the A3C run did not reach three updates"
        workers |= children(proc.pid)
        time.sleep(0.2)
    workers |= children(proc.pid)
    assert len(workers) >= WORKERS  # the spawned workers (and multiprocessing's resource tracker)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err[-3000:]
    assert err.strip().splitlines()[-1].startswith("stopped: interrupted by SIGTERM"), err[-2000:]
    time.sleep(0.5)
    assert not alive(workers), "a worker outlived the run"
    client = mlflow.MlflowClient(mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("navigation").experiment_id])
    assert run.info.status == "KILLED"
    last = Path(run.data.tags["checkpoint_dir"]) / "last.ckpt"
    ckpt = torch.load(last, weights_only=True)
    steps = metric_steps(mlflow_uri)
    assert ckpt["epoch"] == len(steps) - 1 and ckpt["global_step"] >= len(steps) * WORKERS
    assert ckpt["WorkerDataModule"]["env_steps"] == steps[-1] >= 3 * WORKERS * STEPS
    assert int(ckpt["optimizer_states"][0]["state"][0]["step"]) > 0  # the shared optimizer's state

    budget = steps[-1] + 3 * WORKERS * STEPS
    result = resume(str(last), overrides=[f"trainer.total_steps={budget}"])
    assert result["run_id"] == run.info.run_id and result["env_steps"] >= budget and count_runs(mlflow_uri) == 1
    run = client.get_run(run.info.run_id)
    assert run.info.status == "FINISHED"
    resumed = metric_steps(mlflow_uri)
    assert resumed[:len(steps)] == steps and resumed[-1] == result["env_steps"] and len(resumed) > len(steps)
    m = run.data.metrics
    assert {"eval/val/success", "eval/test/spl", "charts/episode_success", "charts/optimizer_steps",
            "diagnostics/alpha/0", "diagnostics/confusion", "diagnostics/advantage_variance",
            "diagnostics/kl_old_new"} <= set(m)
    assert m["charts/optimizer_steps"] > int(ckpt["optimizer_states"][0]["state"][0]["step"])
    assert sum(m[f"diagnostics/alpha/{i}"] for i in range(3)) == pytest.approx(1.0, abs=1e-4)
    assert run.data.tags["algo"] == algo
    if algo == "savn":
        assert m["savn/inner_steps"] > 0 and m["savn/learned_loss"] > 0


@pytest.mark.slow  # ~20-35 s; the pool's failure path also: test_a_worker_killed_while_paused_...
def test_a_failing_worker_stops_the_run_with_one_line_and_a_failed_run(tmp_path, mlflow_uri, capsys):
    write_tiny_data_dir(tmp_path / "scenes")
    (tmp_path / "scenes" / "FloorPlan1" / "features.hdf5").write_bytes(b"not an hdf5 file")  # the train scene
    start = time.monotonic()
    code = main(["--config", "navigation_dynamic_a3c.yaml", *a3c_overrides(tmp_path / "scenes", tmp_path, mlflow_uri, 4000)])
    assert code == 5 and time.monotonic() - start < 120
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "A3C worker" in errors[0] and "features.hdf5: not a readable HDF5 file" in errors[0]
    client = mlflow.MlflowClient(mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("navigation").experiment_id])
    assert run.info.status == "FAILED" and "features.hdf5" in run.data.tags["failure"]
    time.sleep(0.5)
    assert not children(os.getpid()), "a worker outlived the run"


def test_the_run_ends_at_the_first_update_that_reaches_the_budget(tmp_path, mlflow_uri):
    """Each update is at least algo.update_steps env steps (segments in flight at the pause add
    more), so a fixed number of epochs would overshoot trainer.total_steps: the run stops at the
    first update that reaches it, and the final evaluation is the only one at that step."""
    write_tiny_data_dir(tmp_path / "scenes")
    total = 100
    result = train(load_config("navigation_dynamic_a3c.yaml", a3c_overrides(
        tmp_path / "scenes", tmp_path, mlflow_uri, total, workers=2) + ["eval.every_n_updates=1"]))
    steps = metric_steps(mlflow_uri)
    assert steps[-1] == result["env_steps"] >= total and all(s < total for s in steps[:-1])
    assert len(steps) < -(-total // (2 * STEPS))  # fewer updates than max_epochs
    evals = metric_steps(mlflow_uri, "eval/val/success")
    assert evals == steps  # one evaluation per update, none twice at the last step
    assert count_runs(mlflow_uri) == 1


@pytest.mark.timeout(120)  # a hang guard: a death left unnoticed loops on the live worker's reports
def test_a_worker_killed_while_paused_neither_hangs_the_pool_nor_leaves_a_process(tmp_path):
    """A worker SIGKILLed while it idles (as the OOM killer did to a SAVN worker) is reported, and
    closing the pool returns at once. With multiprocessing Events it did not: the dead waiter
    never acknowledged the wake-up, so the next Event.set() blocked for ever."""
    import threading

    from src.algos.worker_pool import WorkerFailure

    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_a3c.yaml", a3c_overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400, 2))
    module = build_module(cfg)
    pool = WorkerPool(cfg, WorkerRollouts, module.agent, module.configure_optimizers())
    try:
        pool.resume()
        pool.get()  # both running
        pool.pause()
        time.sleep(0.5)  # idle, polling their flags
        os.kill(pool.procs[0].pid, signal.SIGKILL)
        pool.procs[0].join(timeout=10)
        pool.resume()  # must not block
        with pytest.raises(WorkerFailure, match="worker 0 died"):
            while True:
                pool.get()
    finally:
        closer = threading.Thread(target=pool.close, daemon=True)
        closer.start()
        closer.join(timeout=30)
        assert not closer.is_alive(), "closing the pool hung"
    assert not any(p.is_alive() for p in pool.procs)


def test_count_optimizer_step_moves_global_step(tmp_path):
    """The one place that touches Lightning's internals (src/algos/a3c.py): if Lightning renames or
    stops reading the manual-optimization step progress, global_step no longer follows it here."""
    import lightning as L

    from src.algos.a3c import count_optimizer_step

    class Module(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.automatic_optimization = False
            self.layer = torch.nn.Linear(1, 1)

        def training_step(self, batch, batch_idx):
            for _ in range(2):
                count_optimizer_step(self.trainer)

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.0)

        def train_dataloader(self):
            return torch.utils.data.DataLoader(torch.zeros(3, 1), batch_size=1)

    trainer = L.Trainer(max_epochs=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path)
    trainer.fit(Module())
    assert trainer.global_step == 3 * 2
