"""Failure handling during training: SIGINT/SIGTERM, the NaN guard and the resume point.

* `SignalGuard` turns the first SIGINT or SIGTERM into Lightning's "stop" flag
  (`trainer.received_sigterm`): the rollout stops at the next env step, an update at the next
  minibatch, and training never stops half-way through the end-of-update hooks, so the last
  checkpoint and the MLflow history always agree. A second SIGINT interrupts at once.
* `FaultCallback` writes `last.ckpt` before the first update (later ModelCheckpoint rewrites it
  after every update), so an interrupted or failed run always has a resume point, and stops
  training with `NonFiniteError` on a non-finite loss or gradient. It records each minibatch's
  finiteness on the device (no host-device sync per minibatch) and decides once per update,
  after its last minibatch, before any end-of-update hook (diagnostics, logging, the update's
  checkpoint), and before any checkpoint is written: a poisoned update is never logged or saved,
  and the message names the first non-finite minibatch.
"""
from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

import lightning as L
from lightning.pytorch.utilities.exceptions import SIGTERMException
import torch


def this_python() -> str:
    """The interpreter running this, as a command to type: relative to the working folder where it
    lies under it (.venv/bin/python), else its full path."""
    exe = Path(sys.executable)
    try:
        return str(exe.relative_to(Path.cwd()))
    except ValueError:
        return str(exe)


class NonFiniteError(RuntimeError):
    """A non-finite loss or gradient; the message names the update."""


class TrainingInterrupted(Exception):
    """Training stopped on SIGINT/SIGTERM; the run is KILLED and `checkpoint` resumes it."""

    def __init__(self, signum: int, run_id: str, env_steps: int, checkpoint: Path | None,
                 total_steps: int | None = None):
        self.signum, self.run_id, self.env_steps, self.checkpoint = signum, run_id, env_steps, checkpoint
        name = signal.Signals(signum).name
        python = this_python()
        if total_steps is not None and env_steps >= total_steps:  # stopped in the final evaluation
            where = f"training had finished; evaluate it with: {python} -m src.evaluate --run-id {run_id}"
        elif checkpoint:
            where = f"resume with: {python} -m src.train --resume {checkpoint}"
        else:
            where = "no checkpoint was written"
        super().__init__(f"interrupted by {name} at env step {env_steps}; MLflow run {run_id} marked KILLED; {where}")

    @property
    def exit_code(self) -> int:
        return 128 + self.signum  # the shell convention: 130 for SIGINT, 143 for SIGTERM


class SignalGuard:
    """Context manager: SIGINT and SIGTERM request a graceful stop instead of killing the process."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.requested: int | None = None
        self.trainer = None
        self._saved = {}

    def __enter__(self) -> "SignalGuard":
        if threading.current_thread() is threading.main_thread():
            self._saved = {s: signal.getsignal(s) for s in self.SIGNALS}
            for s in self.SIGNALS:
                signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._saved.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        self._saved = {}

    def _handle(self, signum, frame) -> None:
        if self.requested is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl+C: stop now
        if self.requested is None:
            self.requested = signum
        self.request_stop()

    def request_stop(self) -> None:
        # Lightning resets this flag when fit starts (FaultCallback sets it again at train start).
        if self.requested is not None and self.trainer is not None:
            self.trainer._signal_connector.received_sigterm = True


class FaultCallback(L.Callback):
    """The pre-training resume point, the NaN guard, and signals that arrive before fit."""

    def __init__(self, guard: SignalGuard, checkpoint_dir: Path, resuming: bool):
        self.guard, self.checkpoint_dir, self.resuming = guard, Path(checkpoint_dir), resuming
        self.update = 0
        self.steps_at_update_start = 0
        self.saved_env_steps = 0   # env steps in the newest checkpoint written (the resume point)
        self.exception: BaseException | None = None
        self._batch_idx: int | None = None
        self._events: list = []  # this update's (kind, minibatch, value on the device), checked at its end

    @property
    def last_checkpoint(self) -> Path | None:
        path = self.checkpoint_dir / "last.ckpt"
        return path if path.is_file() else None

    def on_train_start(self, trainer, pl_module) -> None:
        self.checkpoint_dir = Path(trainer.strategy.broadcast(str(self.checkpoint_dir)))  # rank zero's (DDP)
        self.saved_env_steps = trainer.datamodule.env_steps  # 0, or the resumed checkpoint's
        if not self.resuming:
            trainer.save_checkpoint(self.checkpoint_dir / "last.ckpt")  # env step 0
        self.guard.trainer = trainer
        self.guard.request_stop()
        if trainer.received_sigterm:
            raise SIGTERMException

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        self.update = trainer.current_epoch
        self.steps_at_update_start = trainer.datamodule.env_steps
        self._events = []

    def on_save_checkpoint(self, trainer, pl_module, checkpoint: dict) -> None:
        self._check(trainer, collective=False)  # never save weights after a non-finite step
        self.saved_env_steps = trainer.datamodule.env_steps

    def _fail(self, trainer, what: str, batch_idx: int | None = None) -> None:
        ckpt = self.last_checkpoint
        good = f"last good checkpoint: {ckpt} (env step {self.saved_env_steps})" if ckpt \
            else "no checkpoint was written"
        where = f", minibatch {batch_idx}" if batch_idx is not None else ""
        raise NonFiniteError(f"non-finite {what} in update {self.update} (0-based; env steps "
                             f"{self.steps_at_update_start}-{trainer.datamodule.env_steps}{where}); "
                             f"training stopped; {good}")

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self._batch_idx = batch_idx

    def on_before_backward(self, trainer, pl_module, loss: torch.Tensor) -> None:
        self._events.append(("loss", self._batch_idx, loss.detach().float().reshape(-1)[:1]))

    def on_before_optimizer_step(self, trainer, pl_module, optimizer) -> None:
        scaler = getattr(trainer.precision_plugin, "scaler", None)
        if scaler is not None:
            return  # fp16 AMP: GradScaler skips steps with inf/nan gradients by design
        grads = [p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        if grads:
            norms = torch.stack([torch.linalg.vector_norm(g.detach().float()) for g in grads])
            self._events.append(("gradient", self._batch_idx, torch.linalg.vector_norm(norms).reshape(1)))

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if batch_idx + 1 == trainer.num_training_batches:  # the update's last minibatch
            self._check(trainer)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self._check(trainer)  # an update cut short (a signal) has not been checked yet

    def _check(self, trainer, collective: bool = True) -> None:
        """One host-device sync for the update's recorded losses and gradient norms; under DDP
        (`collective`) every rank decides together, or the others would wait in the next
        all-reduce. Raises NonFiniteError naming the first non-finite one."""
        events, self._events = self._events, []
        if not events:  # every rank runs the same minibatches: none has anything to decide
            return
        finite = bool(torch.isfinite(torch.cat([v for _, _, v in events])).all())
        agreed = trainer.strategy.reduce_boolean_decision(finite, all=True) if collective else finite
        if agreed:
            return
        for kind, batch_idx, value in events:
            if not torch.isfinite(value).all():
                what = f"loss ({value.item()})" if kind == "loss" else f"gradient (norm {value.item()})"
                self._fail(trainer, what, batch_idx)
        self._fail(trainer, "loss or gradient on another DDP rank", None)

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        self.exception = exception
