"""Data-parallel training (Lightning DDP): per-rank sampling seeds, cross-rank episode metrics,
and a check that every rank holds the same parameters.

`trainer.devices=N` starts N ranks (gloo on CPU, nccl on GPU). Each rank steps its own envs
(seeded by rank, see RolloutDataModule.setup) and collects its own rollout; DDP all-reduces the
gradients of every minibatch, so the N ranks take identical Adam steps on an N-times larger batch,
as the paper's 4 parallel workers do. `trainer.total_steps` counts env steps per worker.
Rank zero alone logs to MLflow and writes checkpoints; the diagnostics callbacks measure rank
zero's rollout (an unbiased sample of the same quantities).

Every collective runs on every rank in the same order. Nothing that only rank zero runs (the
progress bar, logging, figures) may start one: the module computes and syncs its epoch metrics
in its own hook (all ranks) and logs plain, already-reduced numbers, never `sync_dist=True`
values that a rank-zero-only reader (the bar) would reduce alone. Evaluation runs on every rank,
each on its share of the episodes. A mismatch still cannot hang for gloo's 30 minutes: the process
group has `trainer.collective_timeout_s`, and a timed-out collective ends the run with one line
naming the rank and the phase (`PhaseProfiler`), the run FAILED and no rank left running.
"""
from __future__ import annotations

import os
import signal
import subprocess
import time
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from typing import Optional

import numpy as np
import torch
from lightning.pytorch import Callback
from lightning.pytorch.profilers import Profiler
from lightning.pytorch.strategies import DDPStrategy
from lightning.pytorch.utilities.rank_zero import rank_zero_only
from torch import nn
from torchmetrics import MaxMetric, MeanMetric, MinMetric, SumMetric

from src.machine import on_cuda


def world_size(trainer) -> int:
    return 1 if trainer is None else int(trainer.world_size)


def reseed_per_rank(trainer) -> None:
    """Distinct action-sampling RNG streams per rank, derived from the (restored) shared state.

    Every rank starts from the same seed (and, on resume, from rank zero's saved RNG), so the
    ranks draw one common number and offset it by their rank: deterministic, resume-safe, and
    the model initialisation (broadcast from rank zero by DDP anyway) is untouched.
    """
    if world_size(trainer) <= 1:
        return
    base = int(torch.randint(0, 2**62, (1,)).item())
    rank = int(trainer.global_rank)
    torch.manual_seed(base + rank)
    np.random.seed((base + rank) % 2**32)


@dataclass(frozen=True)
class OtherRankRun:
    """What a non-zero DDP rank holds in place of an MLflow logger: rank zero's run id where the
    launcher passed it down (Lightning's own launcher does; torchrun and SLURM do not), and no
    connection to the tracking store, which rank zero alone opens (a fresh sqlite store would race)."""
    run_id: Optional[str]
    experiment_id: Optional[str] = None


class EpisodeMetrics(nn.Module):
    """Episode return, length and count of one update, aggregated over all ranks (torchmetrics sync),
    and the mean of each of `fields`: per-episode numbers an env family adds to its episode records
    (navigation: success), logged as charts/episode_<field>.

    compute() is a collective: every rank calls it every update, also a rank that saw no episode
    (its metric states are zeros, so it adds nothing to the means). Returns {} when no rank
    finished an episode.
    """

    def __init__(self, fields: tuple = ()):
        super().__init__()
        self.keys = {"return": "return", "length": "length", **{f: f for f in fields}}
        self.means = nn.ModuleDict({name: MeanMetric() for name in self.keys})
        self.episodes = SumMetric()
        self.rank_min = MinMetric()
        self.rank_max = MaxMetric()

    def forward(self, episodes: list, device) -> dict:
        count = torch.tensor(float(len(episodes)), device=device)
        for name, metric in self.means.items():
            if episodes:
                metric.update(torch.tensor([float(e[self.keys[name]]) for e in episodes], device=device))
            else:  # a zero-weight update keeps the metric states defined (and torchmetrics quiet)
                metric.update(torch.zeros(1, device=device), weight=0.0)
        self.episodes.update(count)
        self.rank_min.update(count)
        self.rank_max.update(count)
        total = float(self.episodes.compute())
        metrics = {"charts/episodes": total}
        means = {f"charts/episode_{name}": float(metric.compute()) for name, metric in self.means.items()}
        if total > 0:
            metrics.update(means)
        if torch.distributed.is_available() and torch.distributed.is_initialized() \
                and torch.distributed.get_world_size() > 1:
            metrics["charts/episodes_rank_min"] = float(self.rank_min.compute())
            metrics["charts/episodes_rank_max"] = float(self.rank_max.compute())
        for metric in (*self.means.values(), self.episodes, self.rank_min, self.rank_max):
            metric.reset()
        return metrics if total > 0 else {}


def param_max_abs_diff(parameters) -> torch.Tensor:
    """A collective: the largest |difference| between any rank's parameters and rank zero's."""
    flat = torch.cat([p.detach().float().flatten() for p in parameters])
    gathered = [torch.empty_like(flat) for _ in range(torch.distributed.get_world_size())]
    torch.distributed.all_gather(gathered, flat)
    return torch.stack([(g - gathered[0]).abs().max() for g in gathered]).max()


class ParameterSyncCheck(Callback):
    """ddp/param_max_abs_diff after every update: the largest difference between any rank's
    parameters and rank zero's (0.0 when DDP keeps the replicas identical, as it must)."""

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        if world_size(trainer) <= 1:
            return
        pl_module.log("ddp/param_max_abs_diff", param_max_abs_diff(pl_module.parameters()),
                      on_step=False, on_epoch=True)


# ---- failing loudly instead of hanging -------------------------------------------------------
class PhaseProfiler(Profiler):
    """Lightning's profiler hook used as a phase tracker: `current` is the innermost action the
    Trainer (or our code, through `trainer.profiler.profile(...)`) is in, e.g.
    "[Callback]TQDMProgressBar.on_train_epoch_end" or "rollout". It times nothing and prints no
    report; a failed collective names it."""

    def __init__(self):
        super().__init__()
        self.stack: list = []
        self.failed_in: Optional[str] = None  # the innermost action an exception left

    @contextmanager
    def profile(self, action_name: str):
        self.start(action_name)
        try:
            yield action_name
        except BaseException:
            if self.failed_in is None:
                self.failed_in = self.current
            raise
        finally:
            self.stop(action_name)

    def start(self, action_name: str) -> None:
        self.stack.append(action_name)

    def stop(self, action_name: str) -> None:
        for i in range(len(self.stack) - 1, -1, -1):
            if self.stack[i] == action_name:
                del self.stack[i]
                return

    @property
    def current(self) -> str:
        return self.stack[-1] if self.stack else "setup or teardown"

    def summary(self) -> str:
        return ""


class CollectiveFailure(RuntimeError):
    """A DDP collective timed out or lost a rank; one line naming the rank and the phase."""

    exit_code = 4


_LOST = "lost its connection to another rank (whose collective timed out first, or which died)"
# gloo says "timed out"; NCCL's blocking wait "... ran for N milliseconds before timing out" or
# "Watchdog caught collective operation timeout"
_FAILURE_MARKS = {"timed out": "timed out", "timing out": "timed out", "operation timeout": "timed out",
                  "connection closed by peer": _LOST, "connection reset by peer": _LOST, "broken pipe": _LOST}


def collective_failure(exc: BaseException, trainer, timeout_s: float) -> Optional[CollectiveFailure]:
    """A CollectiveFailure describing `exc` if it is a failed collective of a multi-rank run, else None."""
    if trainer is None or world_size(trainer) <= 1 or not isinstance(exc, RuntimeError):
        return None
    text = " ".join(str(exc).split()).lower()
    dist_error = getattr(torch.distributed, "DistError", ())
    what = next((v for k, v in _FAILURE_MARKS.items() if k in text), None)
    if what is None and not (dist_error and isinstance(exc, dist_error)):
        return None
    if what == "timed out":
        what = f"timed out after {timeout_s:g} s (trainer.collective_timeout_s)"
    profiler = trainer.profiler
    phase = (profiler.failed_in or profiler.current) if isinstance(profiler, PhaseProfiler) else "an unknown phase"
    return CollectiveFailure(f"DDP rank {trainer.global_rank} of {world_size(trainer)}: a collective {what or 'failed'} "
                             f"in {phase} (update {trainer.current_epoch}); the ranks did not run the same "
                             "collectives in the same order, or a rank died")


NCCL_ENV = {"TORCH_NCCL_BLOCKING_WAIT": "1"}


def ddp_strategy(timeout_s: float, accelerator: str = "cpu"):
    """Lightning's DDP strategy with a collective timeout (gloo and nccl; the default is 30 minutes).

    On CUDA (nccl) a collective is asynchronous: a timed-out one is found by NCCL's watchdog thread,
    which tears the process down (no exception, no FAILED run, no rank stopped), and a hang may only
    surface at a later sync, in another phase. NCCL's blocking wait (TORCH_NCCL_BLOCKING_WAIT=1,
    which takes precedence over its async error handling) makes every collective's wait block and
    raise in the thread that called it, in its own phase, so the one-line CollectiveFailure path
    (exit 4) holds on GPUs as on gloo. Set here, before the launcher starts the other ranks (they
    inherit the environment) and before any process group exists; a value the user set is kept."""
    if on_cuda(accelerator):
        for key, value in NCCL_ENV.items():
            os.environ.setdefault(key, value)
    return DDPStrategy(timeout=timedelta(seconds=timeout_s))


def stop_launched_ranks(trainer, grace_s: float = 0.0) -> None:
    """Rank zero under Lightning's own launcher: end the rank processes it started, after `grace_s`
    seconds to finish on their own (0 after a failure or a stop), so none is left behind."""
    procs = getattr(getattr(getattr(trainer, "strategy", None), "launcher", None), "procs", None) or []
    deadline = time.monotonic() + grace_s
    for proc in procs:
        try:
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            proc.wait()


_waited = False


def wait_for_rank_zero(limit_s: float = 60.0, stop=lambda: False) -> None:
    """On a non-zero DDP rank about to exit with an error: wait (up to `limit_s`, once per process)
    for rank zero to end, since Lightning's launcher SIGKILLs rank zero as soon as a child exits
    non-zero, and rank zero must first mark the MLflow run. Rank zero (or torchrun) ends this
    process meanwhile; on rank zero, or in a single process, this returns at once."""
    global _waited
    if rank_zero_only.rank == 0 or _waited:
        return
    _waited = True
    parent = os.getppid()
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline and os.getppid() == parent and not stop():
        time.sleep(0.2)


class RankZeroReportsFailures(Callback):
    """On a non-zero rank whose collective failed: wait for rank zero before Lightning tears the
    process group down. Tearing it down would end rank zero's own wait with a lost connection
    instead of its timeout, in a phase it cannot name; waiting lets rank zero time out in its own
    phase, mark the run FAILED and end this rank."""

    def __init__(self, timeout_s: float):
        self.timeout_s = timeout_s

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        if not trainer.is_global_zero and collective_failure(exception, trainer, self.timeout_s) is not None:
            wait_for_rank_zero(self.timeout_s + 30, stop=lambda: received_signal(trainer))
