"""MLflow's system metrics: sampled into the run while fit runs, stopped however it ends."""
import threading
import time
from types import SimpleNamespace

import mlflow
import pytest

from src.runtime.system_metrics import SystemMetricsCallback


def _monitors():
    return [t for t in threading.enumerate() if t.name == "SystemMetricsMonitor" and t.is_alive()]


@pytest.mark.parametrize("end", ["on_fit_end", "on_exception", "teardown"])
def test_the_monitor_samples_into_the_run_and_stops_with_fit(mlflow_uri, end):
    client = mlflow.MlflowClient(mlflow_uri)
    run_id = client.create_run(client.create_experiment("e")).info.run_id
    trainer = SimpleNamespace(is_global_zero=True, logger=SimpleNamespace(run_id=run_id, experiment=client))
    callback = SystemMetricsCallback(0.2)
    callback.on_fit_start(trainer, None)
    assert len(_monitors()) == 1
    deadline = time.monotonic() + 20
    while "system/system_memory_usage_megabytes" not in client.get_run(run_id).data.metrics:
        assert time.monotonic() < deadline, "no system metric logged"
        time.sleep(0.2)
    args = {"on_fit_end": (trainer, None), "on_exception": (trainer, None, RuntimeError()),
            "teardown": (trainer, None, "fit")}[end]
    getattr(callback, end)(*args)
    assert not _monitors() and callback.monitor is None
    callback.teardown(trainer, None, "fit")  # a second stop is harmless


def test_other_ranks_and_runs_without_mlflow_start_nothing():
    callback = SystemMetricsCallback(1)
    callback.on_fit_start(SimpleNamespace(is_global_zero=False, logger=None), None)
    callback.on_fit_start(SimpleNamespace(is_global_zero=True, logger=False), None)
    assert callback.monitor is None and not _monitors()
