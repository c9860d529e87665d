"""A progress bar that shows env steps, SPS and the mean episode return."""
from __future__ import annotations

from lightning.pytorch.callbacks import TQDMProgressBar

_SHOWN = {"charts/env_steps": "env_steps", "charts/SPS": "SPS", "charts/episode_return": "return"}


class RLProgressBar(TQDMProgressBar):
    def get_metrics(self, trainer, pl_module) -> dict:
        metrics = super().get_metrics(trainer, pl_module)
        shown = {}
        for key, name in _SHOWN.items():
            if key in metrics:
                value = float(metrics[key])
                shown[name] = f"{value:.0f}" if name != "return" else f"{value:.2f}"
        return shown
