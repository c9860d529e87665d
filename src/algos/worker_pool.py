"""The asynchronous workers of A3C and SAVN (Mnih et al. 2016; SAVN's Hogwild setup): their
process loop, their pool, and the DataModule that owns the pool.

`WorkerPool` starts `algo.num_workers` processes (spawn, `algo.worker_threads` torch threads each).
Worker i (`worker_main`) builds its side of the algorithm (`work`: A3C's `WorkerRollouts`,
src/algos/a3c.py, or SAVN's) on its own single-env batch (env seed offset i) and calls its
`rollout_and_update()` over and over: sync the local weights from the shared agent, one rollout,
its loss, its gradient onto the shared parameters, a step of the shared optimizer, without
locks. Each returns a WorkerReport, which goes to the main process through a queue.

The main process: `A3CModule` (src/algos/a3c.py) drives each update through the
`WorkerDataModule`: it resumes the workers, takes reports (`next_report`) up to the update's quota
of env steps, pauses them (each finishes its segment and says so) and takes what came
meanwhile, so that the epoch-end hooks (evaluation, diagnostics, checkpoint) see frozen shared
weights and an exact env-step count. A worker that raises reports its error and the run fails
naming it; a worker that dies is noticed within a second; a SIGINT/SIGTERM in the main process
stops the wait for a report (the run's `RunHooks`) and the pool stops the workers through a flag.
Workers ignore SIGINT/SIGTERM themselves and exit when the main process is gone, so none is left
behind. The run/pause/stop flags are lock-free shared bytes that the workers poll: a worker
killed while it waits (e.g. by the OOM killer) can leave no lock held, where a
multiprocessing Event's condition would block every later set() for ever.
"""
from __future__ import annotations

import os
import queue
import signal
import time

import lightning as L
import torch
import torch.multiprocessing as mp
from omegaconf import DictConfig
from lightning.pytorch.utilities.exceptions import SIGTERMException
from torch.utils.data import DataLoader

from src.errors import ConfigError
from src.rollout.datamodule import HandedOver
from src.rollout.rollout import WorkerError, WorkerIdle, WorkerReport
from src.runtime.faults import NonFiniteError
from src.runtime.progress import RunHooks

POLL_S = 0.5
FLAG_POLL_S = 0.02  # how often an idle worker looks at the run/stop flags


class WorkerFailure(RuntimeError):
    """An asynchronous worker raised or died; one line naming it (the run is marked FAILED)."""

    exit_code = 5


# ---- the worker process ----------------------------------------------------------------------
def worker_main(rank: int, cfg: DictConfig, work, shared_agent, optimizer, reports, running, stop, parent: int) -> None:
    """One worker: `work(cfg, rank, shared_agent, optimizer).rollout_and_update()` (e.g. A3C's
    WorkerRollouts) over and over while `running.value`, until `stop.value` (or until the main
    process is gone)."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)  # the main process decides; it stops us through `stop`
    reports.cancel_join_thread()  # never block this process's exit on unread reports
    try:
        torch.set_num_threads(cfg.algo.worker_threads)
        work = work(cfg, rank, shared_agent, optimizer)
        while not stop.value and os.getppid() == parent:
            if not running.value:
                reports.put(WorkerIdle(rank))
                while not running.value:
                    if stop.value or os.getppid() != parent:
                        return
                    time.sleep(FLAG_POLL_S)
                continue
            reports.put(work.rollout_and_update())
    except BaseException as exc:  # noqa: BLE001 - reported, then this worker ends
        text = " ".join(str(exc).split()) or type(exc).__name__
        reports.put(WorkerError(rank, type(exc).__name__, text))


class WorkerPool:
    """The worker processes, their report queue and the run/pause/stop flags."""

    def __init__(self, cfg: DictConfig, work, shared_agent, optimizer):
        ctx = mp.get_context("spawn")
        self.reports = ctx.Queue()
        self.running, self.stop_flag = ctx.RawValue("b", 0), ctx.RawValue("b", 0)
        # the run's DictConfig itself (it pickles, schema and read-only flag included)
        self.procs = [ctx.Process(target=worker_main, name=f"a3c-worker-{i}", daemon=True,
                                  args=(i, cfg, work, shared_agent, optimizer, self.reports, self.running,
                                        self.stop_flag, os.getpid()))
                      for i in range(cfg.algo.num_workers)]
        for p in self.procs:
            p.start()
        self._checked = time.monotonic()

    def resume(self) -> None:
        self.running.value = 1

    def get(self, hooks: RunHooks = RunHooks()) -> WorkerReport:
        """The next data report; raises on a worker's error or death, and (Lightning's
        SIGTERMException) when `hooks.stopping()`, asked, with a `hooks.tick()`, every POLL_S."""
        while True:
            hooks.tick()
            if hooks.stopping():
                raise SIGTERMException
            report = self._receive()
            if isinstance(report, WorkerReport):
                return report

    def pause(self) -> list:
        """Stop the workers after their current segment; returns the reports that came meanwhile."""
        self.running.value = 0
        idle, pending = set(), []
        while len(idle) < len(self.procs):
            report = self._receive()
            if report is None:
                continue
            if isinstance(report, WorkerIdle):
                idle.add(report.worker)
            else:
                pending.append(report)
        return pending

    def _receive(self):
        """A report, or None after POLL_S without one; raises on a worker's error or death (also
        checked every POLL_S while the other workers keep reporting)."""
        now = time.monotonic()
        if now - self._checked > POLL_S:
            self._checked = now
            self._check_alive()
        try:
            report = self.reports.get(timeout=POLL_S)
        except queue.Empty:
            self._check_alive()
            return None
        if isinstance(report, WorkerError):
            raise failure(report)
        return report

    def _check_alive(self) -> None:
        for i, p in enumerate(self.procs):
            if not p.is_alive():
                try:  # a report of its error may still be in flight
                    report = self.reports.get(timeout=POLL_S)
                    if isinstance(report, WorkerError):
                        raise failure(report)
                except queue.Empty:
                    pass
                raise WorkerFailure(f"A3C worker {i} died (exit code {p.exitcode}) without reporting an error")

    def close(self, grace_s: float = 10.0) -> None:
        """Stop every worker: the flag first, then SIGTERM, then SIGKILL; none is left running."""
        self.stop_flag.value = 1
        self.running.value = 1
        deadline = time.monotonic() + grace_s
        while any(p.is_alive() for p in self.procs) and time.monotonic() < deadline:
            try:
                self.reports.get(timeout=0.1)  # drain, so that no worker waits on a full pipe
            except queue.Empty:
                pass
        for p in self.procs:
            if p.is_alive():
                p.kill()
            p.join(timeout=5)
        self.reports.cancel_join_thread()
        self.reports.close()


def failure(report: WorkerError) -> Exception:
    """The exception a worker's error report stands for."""
    if report.kind == "NonFiniteError":
        return NonFiniteError(f"A3C worker {report.worker}: {report.error}")
    return WorkerFailure(f"A3C worker {report.worker} failed: {report.kind}: {report.error}")


# ---- the DataModule --------------------------------------------------------------------------
class WorkerDataModule(L.LightningDataModule):
    """The asynchronous workers' DataModule: it owns the worker pool (and so the envs) and counts
    the env steps of the reports it passes on (summed over workers: `env_steps`, checkpointed).
    The learner (A3CModule) owns the shared agent and optimizer the workers update, drives each
    update, and hands over the reports its `training_step` is to see (`hand_over`)."""

    def __init__(self, cfg: DictConfig, work):
        super().__init__()
        self.cfg, self.work = cfg, work
        self.pool = None
        self.env_steps = 0
        self.batches = None

    def start(self, shared_agent, optimizer) -> None:
        """Start the worker processes, once per fit."""
        if self.pool is None:
            self.pool = WorkerPool(self.cfg, self.work, shared_agent, optimizer)

    def resume(self) -> None:
        self.pool.resume()

    def next_report(self, hooks: RunHooks) -> WorkerReport:
        """The next report of any worker (WorkerPool.get), counted."""
        report = self.pool.get(hooks)
        self.env_steps += report.num_transitions
        return report

    def pause(self) -> list:
        """Pause every worker after its current segment; the reports that came meanwhile, counted."""
        pending = self.pool.pause()
        self.env_steps += sum(report.num_transitions for report in pending)
        return pending

    def hand_over(self, batches) -> None:
        """What the next pass over the train dataloader yields: one update's reports."""
        self.batches = batches

    def train_dataloader(self) -> DataLoader:
        return DataLoader(HandedOver(self), batch_size=None, num_workers=0)

    def teardown(self, stage: str = "fit") -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None

    def on_exception(self, exception: BaseException) -> None:
        """A failure or a stop ends the workers too (Lightning's teardown hook runs only on success)."""
        self.teardown()

    def state_dict(self) -> dict:
        return {"env_steps": self.env_steps}

    def load_state_dict(self, state: dict) -> None:
        if "env_steps" not in state:
            raise ConfigError("checkpoint's datamodule state lacks 'env_steps'; it was not written by this project")
        self.env_steps = int(state["env_steps"])
