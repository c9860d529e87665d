"""Test callbacks that plant faults in a real run, passed in-process (`train(cfg, callbacks=[...])`)
or from the command line through the `trainer.callbacks` config key, e.g.

    python -m src.train --config X 'trainer.callbacks=[{_target_: tests.helpers.faults.InjectNaN, at_update: 1}]'
"""
from __future__ import annotations

import lightning as L
from omegaconf import OmegaConf


class InjectNaN(L.Callback):
    """Make update `at_update` (0-based) produce a NaN loss (`into="loss"`: the training step's loss
    times NaN) or a NaN gradient (`into="grad"`: one parameter's gradient after backward). With
    `when="dotted.key=value"`, only in runs whose config has that value (e.g. one sweep cell)."""

    def __init__(self, at_update: int, into: str = "loss", when: str | None = None):
        if into not in ("loss", "grad"):
            raise ValueError(f"into={into!r}: choose loss or grad")
        self.at_update, self.into, self.when = at_update, into, when
        self._step = None

    def _armed(self, trainer, pl_module) -> bool:
        if trainer.current_epoch != self.at_update:
            return False
        if self.when is None:
            return True
        key, value = self.when.split("=", 1)
        return str(OmegaConf.select(pl_module.cfg, key)) == value

    def on_train_epoch_start(self, trainer, pl_module):
        if self._step is not None:  # the update after the planted one runs normally
            pl_module.training_step = self._step
            self._step = None
        if self.into == "loss" and self._armed(trainer, pl_module):
            step = self._step = pl_module.training_step
            pl_module.training_step = lambda *args, **kwargs: step(*args, **kwargs) * float("nan")

    def on_after_backward(self, trainer, pl_module):
        if self.into == "grad" and self._armed(trainer, pl_module):
            next(p for p in pl_module.parameters() if p.grad is not None).grad.fill_(float("nan"))


class MarkEvaluations(L.Callback):
    """Touch `<folder>/split<k>_<name>` as each evaluation split starts (k counts splits over the
    run), so that a test can signal a real run while it evaluates."""

    def __init__(self, folder: str):
        self.folder = folder

    def setup(self, trainer, pl_module, stage):
        import itertools
        from pathlib import Path

        import src.diagnostics.evaluation as evaluation  # the callback's own name for it

        original, count = evaluation.split_episodes, itertools.count()

        def marked(agent, cfg, split, *args, **kwargs):
            (Path(self.folder) / f"split{next(count)}_{split}").touch()
            return original(agent, cfg, split, *args, **kwargs)

        evaluation.split_episodes = marked


class SlowCheckpoints(L.Callback):
    """Make the save of checkpoint file `name` take `seconds` longer (a slow disk), touching
    `<folder>/saving_<name>` as it starts, so that a test can signal a real run while it saves."""

    def __init__(self, folder: str, name: str = "update00000.ckpt", seconds: float = 4.0):
        self.folder, self.name, self.seconds = folder, name, seconds

    def setup(self, trainer, pl_module, stage):
        import time
        from pathlib import Path

        io = trainer.strategy.checkpoint_io
        original = io.save_checkpoint

        def slow(checkpoint, path, storage_options=None):
            if Path(path).name == self.name:
                (Path(self.folder) / f"saving_{self.name}").touch()
                time.sleep(self.seconds)
            return original(checkpoint, path, storage_options=storage_options)

        io.save_checkpoint = slow


class SlowFigures(L.Callback):
    """Make every diagnostics figure (src/diagnostics/figures.py) take `seconds` longer to draw,
    touching `<folder>/figure<k>_<name>` as each one starts (k counts figures over the run)."""

    def __init__(self, folder: str, seconds: float = 4.0):
        self.folder, self.seconds = folder, seconds

    def setup(self, trainer, pl_module, stage):
        import itertools
        import time
        from pathlib import Path

        import src.diagnostics.figures as figures

        count = itertools.count()

        def slowed(name, draw):
            def slow(*args, **kwargs):
                (Path(self.folder) / f"figure{next(count)}_{name}").touch()
                time.sleep(self.seconds)
                return draw(*args, **kwargs)
            return slow

        for name in ("alpha_over_time", "confusion_over_time", "contribution_bars", "confusion_histogram"):
            setattr(figures, name, slowed(name, getattr(figures, name)))


class RemoveStore(L.Callback):
    """Remove the folder `folder` (the run's sqlite store) when update `at_update` (0-based) starts:
    the run's next metrics go to a store that is gone."""

    def __init__(self, folder: str, at_update: int = 1):
        self.folder, self.at_update = folder, at_update

    def on_train_epoch_start(self, trainer, pl_module):
        if trainer.current_epoch == self.at_update:
            import shutil

            shutil.rmtree(self.folder)
