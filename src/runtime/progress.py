"""What a run tells its console, and keeps as its MLflow artifact `train.log`.

* `RunProgressBar`: one bar over the whole run's `trainer.total_steps` env steps (a resumed run
  starts at its resumed step) with SPS, ETA, the mean episode return and the last evaluation's
  test numbers (navigation: success and SPL too). Off a terminal (SLURM, nohup, `> run.log`) it
  draws nothing: it prints one plain line every `trainer.log_every_s` seconds and one at each
  evaluation. Lines are written from the training hooks (every minibatch, A3C report and
  update), so a phase with no hook (a PPO rollout, an evaluation) delays a line until it ends.
* `RunConsole`: those plain lines, echoed to stdout and appended to `<run folder>/train.log`,
  which `src.train` uploads at the end of fit, on a signal and on a failure.
* `RunLogger`: Lightning's MLFlowLogger that also hands what it logs to listeners (the bar reads
  each update's metrics and each evaluation's from there).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from lightning.pytorch.callbacks import TQDMProgressBar
from lightning.pytorch.callbacks.progress.tqdm_progress import Tqdm
from lightning.pytorch.loggers import MLFlowLogger

LOSSES = ("policy", "value", "entropy")  # losses/<term>: PPO, A2C and A3C all log these
# (label, metric) per env family: the training episodes' means, then the last evaluation's
TRAIN_FIELDS = {"navigation": (("return", "charts/episode_return"), ("success", "charts/episode_success")),
                "other": (("return", "charts/episode_return"),)}
EVAL_FIELDS = {"navigation": (("test success", "eval/test/success"), ("test SPL", "eval/test/spl")),
               "other": (("test return", "eval/test_levels/episode_return"),)}


def duration(seconds: float | None) -> str:
    """'42s', '7m01s', '3h05m', '2d04h'; '-' when unknown."""
    if seconds is None:
        return "-"
    s = int(round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    if s < 86400:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    return f"{s // 86400}d{s % 86400 // 3600:02d}h"


def _number(value, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


class RunConsole:
    """A run's plain lines: printed to `stream` (stdout by default) and appended to `path`."""

    def __init__(self, path: Path | None = None, stream=None):
        self.path = Path(path) if path is not None else None
        self._stream = stream

    @property
    def stream(self):
        return self._stream if self._stream is not None else sys.stdout  # looked up late (pytest swaps it)

    def is_terminal(self) -> bool:
        isatty = getattr(self.stream, "isatty", None)
        return bool(isatty and isatty())

    def write(self, text: str, echo: bool = True) -> None:
        """One line; `echo=False`: to the file only (a terminal shows the bar instead)."""
        if echo:
            print(text, file=self.stream, flush=True)
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a") as f:
                f.write(text + "\n")

    def upload(self, logger) -> None:
        """The file as the MLflow run's artifact `train.log` (a resume's replaces it: same file, appended)."""
        if self.path is None or not self.path.is_file() or not hasattr(logger, "experiment"):
            return
        try:
            logger.experiment.log_artifact(logger.run_id, str(self.path))
        except Exception as exc:  # the run's outcome is already decided; say so, do not hide it
            print(f"warning: could not upload {self.path} to MLflow run {logger.run_id}: "
                  f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)


class RunLogger(MLFlowLogger):
    """MLFlowLogger that passes every batch of logged metrics (and its step) to `listeners`."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.listeners: list = []

    def log_metrics(self, metrics, step=None) -> None:
        super().log_metrics(metrics, step)
        for listener in list(self.listeners):
            listener(metrics, step)


class RunProgressBar(TQDMProgressBar):
    """The whole run's progress over env steps: a tqdm bar on a terminal, plain lines off one.

    `clock` (seconds, monotonic) and `console` are injectable; under DDP Lightning's ProgressBar
    disables it on every rank but zero (`setup`)."""

    def __init__(self, total_steps: int, log_every_s: float, family: str = "other", console: RunConsole | None = None,
                 clock=time.monotonic):
        super().__init__()
        self.total, self.every = int(total_steps), float(log_every_s)
        self.family = "navigation" if family == "navigation" else "other"
        self.console = console or RunConsole()
        self.clock = clock
        self.metrics: dict = {}
        self.terminal = False
        self._start_time = self._start_steps = self._last_line = None
        self._eval_pending = False
        self._listeners = None

    @classmethod
    def for_config(cls, cfg, console: RunConsole | None = None) -> "RunProgressBar":
        t = cfg.trainer
        return cls(t.total_steps, t.log_every_s, cfg.env.name, console)

    # ---- what a line shows -----------------------------------------------------------------
    def _metric(self, key: str):
        value = self.metrics.get(key)
        if value is None and self._listeners is None and self._trainer is not None:
            value = self._trainer.callback_metrics.get(key)  # no RunLogger (e.g. no MLflow): Lightning's
        return None if value is None else float(value)

    def rates(self, steps: int, now: float) -> tuple:
        """(SPS, ETA in seconds) over this session, or (None, None) before any progress."""
        elapsed, done = now - self._start_time, steps - self._start_steps
        if elapsed <= 0 or done <= 0:
            return None, None
        sps = done / elapsed
        return sps, max(0, self.total - steps) / sps

    def line(self, kind: str, steps: int, now: float) -> str:
        """e.g. 'train 7m02s | step 16384/32768 (50.0%) | 38.8 SPS | ETA 7m02s | return 5.20 | ...'."""
        sps, eta = self.rates(steps, now)
        parts = [f"{kind} {duration(now - self._start_time)}", f"step {steps}/{self.total} ({100 * steps / self.total:.1f}%)",
                 f"{_number(sps, '.1f')} SPS", f"ETA {duration(eta)}"]
        for label, key in (*TRAIN_FIELDS[self.family], *EVAL_FIELDS[self.family]):
            parts.append(f"{label} {_number(self._metric(key))}")
        losses = [(name, self._metric(f"losses/{name}")) for name in LOSSES]
        parts.append("loss " + " ".join(f"{name} {_number(v, '.4g')}" for name, v in losses))
        return " | ".join(parts)

    def postfix(self, steps: int, now: float) -> dict:
        sps, eta = self.rates(steps, now)
        shown = {"SPS": _number(sps, ".1f"), "ETA": duration(eta)}
        for label, key in (*TRAIN_FIELDS[self.family], *EVAL_FIELDS[self.family]):
            shown[label] = _number(self._metric(key))
        return shown

    # ---- output ----------------------------------------------------------------------------
    def _steps(self) -> int:
        return int(self.trainer.datamodule.env_steps)

    def _write(self, kind: str, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        text = self.line(kind, self._steps(), now)
        self._last_line = now
        if self.terminal and kind == "train":
            self.console.write(text, echo=False)  # the bar shows it
        elif self.terminal and self._train_progress_bar is not None:
            self.train_progress_bar.write(text, file=self.console.stream)  # above the bar
            self.console.write(text, echo=False)
        else:
            self.console.write(text)

    def _tick(self, line: str | None = None) -> None:
        """Move the bar; then the line `line` ("eval"), or a periodic one when `log_every_s` has
        passed since the last line."""
        now = self.clock()
        if self.terminal and self._train_progress_bar is not None:
            bar = self.train_progress_bar
            bar.n = self._steps()
            bar.set_postfix(self.postfix(bar.n, now), refresh=True)
        if line is not None or now - self._last_line >= self.every:
            self._write(line or "train", now)

    def _logged(self, metrics, step) -> None:
        """RunLogger's listener: an evaluation's metrics wait for the update's own (logged after
        the checkpoint), so that its line shows that update's return and losses."""
        self.metrics.update({k: float(v) for k, v in metrics.items() if not isinstance(v, str)})
        if any(k.startswith("eval/") for k in metrics):
            self._eval_pending = True
        elif "charts/env_steps" in metrics and self._start_time is not None:
            line, self._eval_pending = ("eval" if self._eval_pending else None), False
            self._tick(line)

    # ---- Lightning hooks -------------------------------------------------------------------
    def setup(self, trainer, pl_module, stage: str) -> None:
        super().setup(trainer, pl_module, stage)  # disables the bar on DDP ranks other than zero
        listeners = getattr(trainer.logger, "listeners", None)
        if self.is_enabled and listeners is not None and self._logged not in listeners:
            listeners.append(self._logged)
            self._listeners = listeners

    def teardown(self, trainer, pl_module, stage: str) -> None:
        if self._listeners is not None and self._logged in self._listeners:
            self._listeners.remove(self._logged)

    def init_train_tqdm(self) -> Tqdm:
        return Tqdm(desc="env steps", total=self.total, initial=self._start_steps, disable=self.is_disabled,
                    leave=True, dynamic_ncols=True, file=self.console.stream, smoothing=0,
                    bar_format="{desc} {n}/{total} {percentage:3.0f}%|{bar}| {elapsed}{postfix}")

    def on_train_start(self, trainer, pl_module) -> None:
        if self.is_disabled:
            return
        self.terminal = self.console.is_terminal()
        self._start_time, self._start_steps = self.clock(), self._steps()
        if self.terminal:
            self.train_progress_bar = self.init_train_tqdm()
        self._write("train", self._start_time)

    def on_train_epoch_start(self, trainer, *_) -> None:
        pass  # one bar for the whole run: nothing restarts per update

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self.is_enabled and self._start_time is not None:
            self._tick()

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        pass  # the update's metrics reach `_logged` after its checkpoint

    def on_train_end(self, trainer, pl_module) -> None:
        """The final evaluation's line (it ran in the hook before this one), else a last line."""
        if self.is_disabled or self._start_time is None:
            return
        line, self._eval_pending = ("eval" if self._eval_pending else "done"), False
        self._tick(line)
        self._close()

    def on_exception(self, trainer, pl_module, exception) -> None:
        self._close()

    def _close(self) -> None:
        if self._train_progress_bar is not None:
            self._train_progress_bar.close()
            self._train_progress_bar = None
