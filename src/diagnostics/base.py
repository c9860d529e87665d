"""Shared plumbing for the diagnostic callbacks: timing, metric logging, MLflow artifacts."""
from __future__ import annotations

import io
import time

import lightning as L
from lightning.pytorch.utilities.exceptions import SIGTERMException
import torch

from src.runtime.progress import received_signal


class DiagnosticCallback(L.Callback):
    """Subclasses implement `measure(trainer, pl_module)`; its wall time is metered."""

    def __init__(self, every_n_updates: int = 0):
        self.every_n_updates = every_n_updates
        self.seconds = 0.0

    def measure(self, trainer, pl_module) -> None:  # pragma: no cover - interface
        """Read the finished rollout (pl_module.rollout, src/rollout/rollout.py) and update, and log."""

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        start = time.perf_counter()
        self.measure(trainer, pl_module)
        self.seconds += time.perf_counter() - start

    def on_train_end(self, trainer, pl_module) -> None:
        """The final figures and tables; a signal during them (they are skipped) ends the run KILLED."""
        start = time.perf_counter()
        self.finish(trainer, pl_module)
        self.seconds += time.perf_counter() - start
        if received_signal(trainer):
            raise SIGTERMException

    def finish(self, trainer, pl_module) -> None:
        """Final figures and tables at the end of the run."""

    # ---- helpers ---------------------------------------------------------------------------
    def due(self, trainer) -> bool:
        """Figures and tables every K updates (the last update is covered by finish())."""
        k = self.every_n_updates
        return bool(k) and (trainer.current_epoch + 1) % k == 0 and trainer.current_epoch + 1 < trainer.max_epochs

    @staticmethod
    def log_metrics(pl_module, metrics: dict) -> None:
        for name, value in metrics.items():
            pl_module.log(name, torch.as_tensor(float(value)), on_step=False, on_epoch=True)

    @staticmethod
    def _mlflow(trainer):
        logger = trainer.logger
        if logger is None or not trainer.is_global_zero or not hasattr(logger, "run_id"):
            return None, None
        return logger.experiment, logger.run_id

    def log_figure(self, trainer, fig, path: str) -> None:
        client, run_id = self._mlflow(trainer)
        if client is not None:
            client.log_figure(run_id, fig, path)

    def log_figures(self, trainer, figures: list) -> None:
        """(path, make) pairs: each figure made and logged in turn. After SIGINT/SIGTERM the rest
        are skipped, so a signal waits for one figure at most, and every logged one is whole."""
        for path, make in figures:
            if received_signal(trainer):
                return
            self.log_figure(trainer, make(), path)

    def log_csv(self, trainer, rows: list, header: list, path: str) -> None:
        client, run_id = self._mlflow(trainer)
        if client is None or received_signal(trainer):  # a stopping run skips its tables too
            return
        buf = io.StringIO()
        buf.write(",".join(header) + "\n")
        for row in rows:
            buf.write(",".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in row) + "\n")
        client.log_text(run_id, buf.getvalue(), path)

    @staticmethod
    def tag(trainer) -> str:
        """'updateNNNNN' with the 0-based update index, as in the checkpoint names; 'final' at the end."""
        return "final" if trainer.current_epoch + 1 >= trainer.max_epochs else f"update{trainer.current_epoch:05d}"


class DiagnosticsOverhead(L.Callback):
    """diagnostics/overhead_fraction: the callbacks' share of each update's wall time, and
    diagnostics/overhead_fraction_run: their share of the whole run, figures and tables included."""

    def __init__(self, callbacks: list):
        self.callbacks = callbacks
        self._start = None
        self._spent_at_start = 0.0
        self._run_start = None

    def on_train_start(self, trainer, pl_module) -> None:
        self._run_start = time.perf_counter()

    def on_train_end(self, trainer, pl_module) -> None:
        # Runs after the diagnostics' own on_train_end (this callback is registered last).
        if trainer.logger is not None and self._run_start is not None:
            total = time.perf_counter() - self._run_start
            trainer.logger.log_metrics({"diagnostics/overhead_fraction_run": self._spent() / max(total, 1e-9)},
                                       step=pl_module.rollout.env_steps)

    def _spent(self) -> float:
        return sum(c.seconds for c in self.callbacks)

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        self._start = time.perf_counter()
        self._spent_at_start = self._spent()

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        total = time.perf_counter() - self._start
        spent = self._spent() - self._spent_at_start
        pl_module.log("diagnostics/overhead_fraction", torch.as_tensor(spent / max(total, 1e-9)),
                      on_step=False, on_epoch=True)
        pl_module.log("diagnostics/seconds", torch.as_tensor(spent), on_step=False, on_epoch=True)
