"""src.runtime.tracking: tool_run's FINISHED and FAILED branches."""
import mlflow
import pytest

from src.runtime.tracking import tool_run


def test_tool_run_finishes_or_fails_with_its_block(mlflow_uri):
    with tool_run(mlflow_uri, "tools", "ok", {"kind": "test"}) as (client, ok_id):
        client.log_metric(ok_id, "x", 1.0)
    with pytest.raises(RuntimeError, match="boom"):
        with tool_run(mlflow_uri, "tools", "broken", {"kind": "test"}) as (client, bad_id):
            raise RuntimeError("boom")  # re-raised after the run is marked
    client = mlflow.MlflowClient(mlflow_uri)
    ok, bad = client.get_run(ok_id), client.get_run(bad_id)
    assert ok.info.status == "FINISHED" and ok.data.metrics == {"x": 1.0} and ok.data.tags["kind"] == "test"
    assert bad.info.status == "FAILED" and bad.info.run_name == "broken"
    assert ok.info.experiment_id == bad.info.experiment_id  # one experiment, found the second time
