"""Asynchronous A3C workers (Mnih et al. 2016; SAVN's Hogwild setup) and the DataModule that owns them.

`WorkerDataModule` starts `algo.num_workers` processes (spawn, `algo.worker_threads` torch threads
each). Worker i steps its own single-env batch (env seed offset i) with a local copy of the agent
through the recurrent runner: it syncs the local weights from the shared agent, runs up to
`algo.num_steps` steps or to the episode's end, computes A3C's loss on that segment, clips its
gradient, copies it onto the shared parameters and steps the shared optimizer (SharedAdam),
without locks. It then reports the segment, its episodes and loss terms through a queue.

The main process (Lightning) consumes the reports: one Lightning epoch is `algo.update_steps`
(default `num_workers x num_steps`) reported env steps (summed over workers), after which the workers are paused (each
finishes its segment and says so), the queue is drained, and the epoch-end hooks (evaluation,
diagnostics, checkpoint) see frozen shared weights and an exact env-step count. A worker that
raises reports its error and the run fails naming it; a worker that dies is noticed within a
second; SIGINT/SIGTERM in the main process stop the workers through a flag. Workers ignore
SIGINT/SIGTERM themselves and exit when the main process is gone, so none is left behind. The
run/pause/stop flags are lock-free shared bytes that the workers poll: a worker killed while it
waits (e.g. by the OOM killer) can leave no lock held, where a multiprocessing Event's condition
would block every later set() for ever.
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
from torch.utils.data import DataLoader, IterableDataset

from src.config.schema import steps_per_update
from src.errors import ConfigError
from src.rollout.rollout import Rollout, Segment, WorkerError, WorkerIdle, WorkerReport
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

    def get(self, should_stop=lambda: False) -> WorkerReport:
        """The next data report; raises on a worker's error or death, and when `should_stop()`."""
        while True:
            if should_stop():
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
class _Reports(IterableDataset):
    """One Lightning epoch of reports: resume the workers, yield reports until the epoch's quota
    of env steps (summed over workers) is reached, pause them, yield what came meanwhile, and hand
    the epoch's segments to the learner as one Rollout."""

    def __init__(self, dm: "WorkerDataModule"):
        self.dm = dm

    def __iter__(self):
        dm = self.dm
        pool = dm.start()
        quota = steps_per_update(dm.cfg)
        start, done, segments, episodes, env_seconds = time.perf_counter(), 0, [], [], 0.0
        pool.resume()
        hooks = RunHooks.of(dm.trainer, "train")  # a wait for a report (asked every POLL_S) writes lines too

        def stop() -> bool:
            hooks.tick()
            return hooks.stopping()

        with dm.trainer.profiler.profile("rollout"):
            while done < quota:
                report = pool.get(stop)
                done += report.num_transitions
                dm.env_steps += report.num_transitions
                segments.append(Segment.from_report(report))
                episodes += report.episodes
                env_seconds += report.env_seconds
                yield report
            pending = pool.pause()
        for report in pending:
            dm.env_steps += report.num_transitions
            segments.append(Segment.from_report(report))
            episodes += report.episodes
            env_seconds += report.env_seconds
            yield report
        dm.learner.receive(Rollout(segments, episodes, time.perf_counter() - start, env_seconds, dm.env_steps))
        if dm.env_steps >= dm.cfg.trainer.total_steps:
            # The budget is reached: this update is the last (Lightning's max_epochs assumes exactly
            # algo.update_steps per update, but the workers' segments in flight at a pause add more).
            # Set before the epoch-end hooks, so the final evaluation is not preceded by a periodic one.
            dm.trainer.should_stop = True


class WorkerDataModule(L.LightningDataModule):
    """The asynchronous workers' DataModule: it owns the worker pool (and so the envs); the learner
    (A3CModule) owns the shared agent and the shared optimizer the workers update."""

    def __init__(self, cfg: DictConfig, learner, work):
        super().__init__()
        self.cfg, self.learner, self.work = cfg, learner, work
        self.pool = None
        self.env_steps = 0
        self.rollout = None

    def start(self) -> WorkerPool:
        if self.pool is None:
            self.pool = WorkerPool(self.cfg, self.work, self.learner.agent, self.learner.shared_optimizer)
        return self.pool

    def train_dataloader(self) -> DataLoader:
        return DataLoader(_Reports(self), batch_size=None, num_workers=0)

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
