"""MLflow's own system metrics for a run: CPU, memory, disk, network and, where there is one, GPU.

`SystemMetricsCallback` runs MLflow's SystemMetricsMonitor (psutil; nvidia-ml-py for GPUs) while
trainer.fit runs: system/cpu_utilization_percentage, system/system_memory_usage_megabytes,
system/gpu_0_utilization_percentage, ... every logger.system_metrics_every_s seconds, on the same
MLflow page as the run's curves. Rank zero only (one machine's view); a resumed run continues the
steps it logged before. It stops however fit ends (finished, failed or stopped by a signal).
"""
from __future__ import annotations

import logging

import lightning as L
from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor


class SystemMetricsCallback(L.Callback):
    def __init__(self, every_s: float):
        self.every_s = float(every_s)
        self.monitor = None

    def on_fit_start(self, trainer, pl_module) -> None:
        logger = trainer.logger
        if not trainer.is_global_zero or not hasattr(logger, "run_id") or self.monitor is not None:
            return

        logging.getLogger("mlflow.system_metrics").setLevel(logging.ERROR)  # its start/stop INFO lines
        self.monitor = SystemMetricsMonitor(logger.run_id, sampling_interval=self.every_s, resume_logging=True,
                                            tracking_uri=logger.experiment.tracking_uri)
        self.monitor.start()

    def stop(self) -> None:
        if self.monitor is not None:
            monitor, self.monitor = self.monitor, None
            monitor.finish()

    def on_fit_end(self, trainer, pl_module) -> None:
        self.stop()

    def on_exception(self, trainer, pl_module, exception) -> None:
        self.stop()

    def teardown(self, trainer, pl_module, stage: str) -> None:
        self.stop()
