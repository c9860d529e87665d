"""What a run tells its console, and keeps as its MLflow artifact `train.log`.

* `RunProgressBar`: one bar over the whole run's `trainer.total_steps` env steps (a resumed run
  starts at its resumed step) with SPS, ETA, the mean episode return and the last evaluation's
  test numbers (navigation: success and SPL too). Off a terminal (SLURM, nohup, `> run.log`) it
  draws nothing: it prints one plain line every `trainer.log_every_s` seconds and one at each
  evaluation. The training hooks (every minibatch, A3C report and update) and `tick()` write
  them; `tick()` is called at every env step of the phases without a hook: the PPO/A2C rollout
  (src/rollout/datamodule.py), an evaluation (src/rollout/evaluation.py) and an A3C wait for a
  report, so no phase goes a `log_every_s` without a line. A line's first word is its kind:
  `train` (periodic, from the training hooks: an update's minibatches, A3C), `rollout` (periodic,
  while a PPO/A2C rollout steps its envs), `evaluating` (periodic, while an evaluation runs),
  `eval` (after an evaluation, with its numbers), `done` (the end of a run without a final one).
* Progress, the line's percentage and the ETA: PPO and A2C count updates, not env steps, since an
  update's env steps are all counted when its rollout ends, before its optimisation (often the
  longer part) has begun: progress = (updates completed + minibatches done in the current update
  / minibatches per update) / updates, i.e. `(epoch + (batch_idx + 1) / trainer.num_training_batches)
  / trainer.max_epochs`; its rollout counts as no progress. A3C (no fixed number of reports per
  update) counts env steps: steps / `trainer.total_steps`. At update boundaries both read the same
  (when `trainer.total_steps` is a whole number of updates). On a terminal the bar is drawn over
  this same progress, with the env steps beside it; its ETA is this one.
  ETA = elapsed * (1 - progress) / (progress - progress at this session's start), over wall time
  (rollouts, evaluation and diagnostics included); `-` before any progress, and once training is
  done but the run is not (the final evaluation's `evaluating` lines), `0s` on the run's last line
  only: while work is left, a remaining time that rounds to 0 s reads `<1s` (`eta_text`). While
  the progress stands still (a rollout, an evaluation) the ETA counts down from its value at the
  last move, so it never rises while nothing moves. An evaluation's lines and the bar also say how
  many of the split's episodes are done (`evaluating 1m00s | test 37/64 episodes | ...`).
  SPS counts env steps. So the last update of a two-update run reads `step 32768/32768 (75.0%)`
  halfway through its optimisation, never 100% and `ETA 0s` before it ends.
* `RunConsole`: those plain lines, echoed to stdout and appended to `<run folder>/train.log`,
  which `src.train` uploads at the end of fit, on a signal and on a failure.
* `RunLogger`: Lightning's MLFlowLogger that also hands what it logs to listeners (the bar reads
  each update's metrics and each evaluation's from there).
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from lightning.pytorch.callbacks import TQDMProgressBar
from lightning.pytorch.callbacks.progress.tqdm_progress import Tqdm
from lightning.pytorch.loggers import MLFlowLogger

from src.config.families import reports_success
from src.errors import StoreLost

LOSSES = ("policy", "value", "entropy")  # losses/<term>: PPO, A2C and A3C all log these
# (label, metric) per env family: the training episodes' means, then the last evaluation's
TRAIN_FIELDS = {"success": (("return", "charts/episode_return"), ("success", "charts/episode_success")),
                "return": (("return", "charts/episode_return"),)}
EVAL_FIELDS = {"success": (("test success", "eval/test/success"), ("test SPL", "eval/test/spl")),
               "return": (("test return", "eval/test_levels/episode_return"),)}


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


def eta_text(seconds: float | None, last: bool) -> str:
    """The ETA as a line shows it: `0s` only on the run's last line (`last`); while work is left,
    a time that rounds to 0 s reads `<1s`, never `0s`; '-' when unknown."""
    if seconds is None or last:
        return "-" if seconds is None else "0s"
    return "<1s" if round(seconds) < 1 else duration(seconds)


def _number(value, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


PERIODIC = ("train", "rollout", "evaluating")  # kinds of the periodic lines (on a terminal: train.log only)
DRAW_EVERY_S = 0.5  # on a terminal, `tick()` redraws the bar at most this often


def _nothing(detail=None) -> None:
    pass


def received_signal(trainer) -> bool:
    """SIGINT/SIGTERM arrived (src/runtime/faults.py sets Lightning's stop flag); False without a trainer."""
    return bool(getattr(trainer, "received_sigterm", False))


@dataclass(frozen=True)
class RunHooks:
    """The one way a phase that plays envs learns of the run around it, injected by its caller:
    the PPO/A2C rollout, the A3C/SAVN wait for a worker's report, an evaluation, a recording (videos,
    frame figures). `tick(detail=None)` at each env step (the progress lines, `detail` saying what
    the phase has done); `stopping()`, asked as often: whether a signal asks the run to stop (the
    phase then raises and leaves nothing half-done). The default: no run around it."""
    tick: Callable = _nothing
    stopping: Callable[[], bool] = lambda: False

    @classmethod
    def of(cls, trainer, kind: str) -> "RunHooks":
        """The hooks of a phase of `kind` (PERIODIC) under `trainer` (None: no run)."""
        return cls(ticker(trainer, kind), lambda: received_signal(trainer))

    def labelled(self, label: str) -> "RunHooks":
        """These hooks, each tick's detail prefixed by `label` (e.g. `test 37/64 episodes`)."""
        tick = self.tick
        return RunHooks(lambda detail=None: tick(label if detail is None else f"{label} {detail}"), self.stopping)


def ticker(trainer, kind: str):
    """The callable a phase without training hooks calls at each of its env steps: the trainer's
    RunProgressBar's `tick(kind)`, or a no-op when there is none (`trainer.progress_bar=false`,
    no trainer, a DDP rank other than zero)."""
    bar = getattr(trainer, "progress_bar_callback", None) if trainer is not None else None
    if isinstance(bar, RunProgressBar) and bar.is_enabled:
        return lambda detail=None: bar.tick(kind, detail)
    return _nothing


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
        if self.path is None or not self.path.is_file() or not hasattr(logger, "experiment") or getattr(logger, "lost", False):
            return  # (a lost store: the log stays beside the checkpoints, nothing is written where the store was)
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

    lost = False  # the store failed while the run logged to it (StoreLost)

    def log_metrics(self, metrics, step=None) -> None:
        try:
            super().log_metrics(metrics, step)
        except Exception as exc:  # the store failed (removed, full, unreachable): stop the run, in one line
            self.lost = True
            raise StoreLost(self._tracking_uri, exc) from None
        for listener in list(self.listeners):
            listener(metrics, step)

    def finalize(self, status: str = "success") -> None:
        if not self.lost:  # a lost store cannot be marked; the run's end is the StoreLost line
            super().finalize(status)


class RunProgressBar(TQDMProgressBar):
    """The whole run's progress over env steps: a tqdm bar on a terminal, plain lines off one.

    `clock` (seconds, monotonic) and `console` are injectable; under DDP Lightning's ProgressBar
    disables it on every rank but zero (`setup`)."""

    def __init__(self, total_steps: int, log_every_s: float, family: str = "other", console: RunConsole | None = None,
                 clock=time.monotonic):
        super().__init__()
        self.total, self.every = int(total_steps), float(log_every_s)
        self.family = "success" if reports_success(family) else "return"  # what the family reports
        self.console = console or RunConsole()
        self.clock = clock
        self.metrics: dict = {}
        self.terminal = False
        self._start_time = self._start_steps = self._last_line = None
        self._start_progress, self._last_draw = 0.0, float("-inf")
        self._eta_at = None  # (progress, clock) when the progress last moved
        self._detail = None  # what the current phase has done, e.g. "test 37/64 episodes"
        self._update = None  # the current update (Lightning epoch) and its minibatches done
        self._batches = 0
        self._finished = False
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

    def progress(self, steps: int) -> float:
        """The run's progress in [0, 1] (see the module docstring): updates and minibatches where an
        update has a fixed number of them (PPO, A2C), env steps otherwise (A3C, no trainer)."""
        t = self._trainer
        updates, per_update = getattr(t, "max_epochs", None), getattr(t, "num_training_batches", None)
        if self._update is not None and updates and updates > 0 and isinstance(per_update, (int, float)) \
                and math.isfinite(per_update) and per_update > 0:
            return min(1.0, (self._update + min(self._batches, per_update) / per_update) / updates)
        return min(1.0, steps / self.total)

    def rates(self, steps: int, now: float) -> tuple:
        """(SPS, ETA in seconds) over this session; None where unknown (before any progress, and the
        ETA once training is done but the run is not: its final evaluation)."""
        elapsed, done = now - self._start_time, steps - self._start_steps
        sps = done / elapsed if elapsed > 0 and done > 0 else None
        fraction = self.progress(steps)
        gained = fraction - self._start_progress
        moved = self._note_progress(fraction, now) - self._start_time  # when the progress reached `fraction`
        # the ETA at that moment, counted down since: it never rises while the progress stands still
        eta = max(0.0, moved * (1 - fraction) / gained - (elapsed - moved)) if moved > 0 and gained > 0 else None
        if self._finished:
            eta = 0.0
        elif fraction >= 1:
            eta = None
        return sps, eta

    def _note_progress(self, fraction: float, now: float) -> float:
        """The clock when the progress reached `fraction` (now, the first time it is seen)."""
        if self._eta_at is None or self._eta_at[0] != fraction:
            self._eta_at = (fraction, now)
        return self._eta_at[1]

    def line(self, kind: str, steps: int, now: float) -> str:
        """e.g. 'train 7m02s | step 16384/32768 (50.0%) | 38.8 SPS | ETA 7m02s | return 5.20 | ...'."""
        sps, eta = self.rates(steps, now)
        parts = [f"{kind} {duration(now - self._start_time)}", *([self._detail] if self._detail else []),
                 f"step {steps}/{self.total} ({100 * self.progress(steps):.1f}%)",
                 f"{_number(sps, '.1f')} SPS", f"ETA {eta_text(eta, self._finished)}"]
        for label, key in (*TRAIN_FIELDS[self.family], *EVAL_FIELDS[self.family]):
            parts.append(f"{label} {_number(self._metric(key))}")
        losses = [(name, self._metric(f"losses/{name}")) for name in LOSSES]
        parts.append("loss " + " ".join(f"{name} {_number(v, '.4g')}" for name, v in losses))
        return " | ".join(parts)

    def postfix(self, steps: int, now: float) -> dict:
        sps, eta = self.rates(steps, now)
        shown = {"step": f"{steps}/{self.total}", "SPS": _number(sps, ".1f"), "ETA": eta_text(eta, self._finished)}
        if self._detail:
            shown["now"] = self._detail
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
        if self.terminal and kind in PERIODIC:
            self.console.write(text, echo=False)  # the bar shows it
        elif self.terminal and self._train_progress_bar is not None:
            self.train_progress_bar.write(text, file=self.console.stream)  # above the bar
            self.console.write(text, echo=False)
        else:
            self.console.write(text)

    def _draw(self, now: float) -> None:
        if self.terminal and self._train_progress_bar is not None:
            self._last_draw = now
            bar, steps = self.train_progress_bar, self._steps()
            bar.n = round(self.progress(steps) * self.total)  # the lines' progress figure, not the env steps
            bar.set_postfix(self.postfix(steps, now), refresh=True)

    def _tick(self, line: str | None = None) -> None:
        """From a training hook: move the bar; then the line `line` ("eval", "done"), or a periodic
        `train` one when `log_every_s` has passed since the last line."""
        now = self.clock()
        self._detail = None  # a training hook: the phase with a detail (an evaluation) is over
        if self._trainer is not None:
            self._note_progress(self.progress(self._steps()), now)
        self._draw(now)
        if line is not None or now - self._last_line >= self.every:
            self._write(line or "train", now)

    def tick(self, kind: str = "train", detail: str | None = None) -> None:
        """From a phase without training hooks, at each env step (see `ticker`): a periodic line of
        kind `kind` when `log_every_s` has passed since the last line; on a terminal, the bar redrawn
        at most every DRAW_EVERY_S. Otherwise a clock read and two comparisons. Before the run
        starts, after it ends and when the bar is disabled: nothing."""
        if self._start_time is None or self._finished:
            return
        self._detail = detail
        now = self.clock()
        if now - self._last_line >= self.every:
            self._draw(now)
            self._write(kind, now)
        elif self.terminal and now - self._last_draw >= DRAW_EVERY_S:
            self._draw(now)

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
        return Tqdm(desc="progress", total=self.total, initial=round(self._start_progress * self.total),
                    disable=self.is_disabled, leave=True, dynamic_ncols=True, file=self.console.stream, smoothing=0,
                    bar_format="{desc} {percentage:3.0f}%|{bar}| {elapsed}{postfix}")

    def on_train_start(self, trainer, pl_module) -> None:
        if self.is_disabled:
            return
        self.terminal = self.console.is_terminal()
        self._update, self._batches, self._finished = getattr(trainer, "current_epoch", 0), 0, False
        self._start_time, self._start_steps = self.clock(), self._steps()
        self._start_progress = self.progress(self._start_steps)
        if self.terminal:
            self.train_progress_bar = self.init_train_tqdm()
        self._write("train", self._start_time)

    def on_train_epoch_start(self, trainer, *_) -> None:
        self._update, self._batches = getattr(trainer, "current_epoch", 0), 0  # one bar for the whole run: it goes on

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self.is_enabled and self._start_time is not None:
            self._batches = batch_idx + 1
            self._tick()

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        pass  # the update's metrics reach `_logged` after its checkpoint

    def on_train_end(self, trainer, pl_module) -> None:
        """The final evaluation's line (it ran in the hook before this one), else a last line."""
        if self.is_disabled or self._start_time is None:
            return
        line, self._eval_pending = ("eval" if self._eval_pending else "done"), False
        self._finished = True
        self._tick(line)
        self._close()

    def on_exception(self, trainer, pl_module, exception) -> None:
        self._close()

    def _close(self) -> None:
        if self._train_progress_bar is not None:
            self._train_progress_bar.close()
            self._train_progress_bar = None
