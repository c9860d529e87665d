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


def test_default_run_names_show_critic_algo_and_seed_and_differ_between_two_runs_of_one_config():
    import time

    from src.config import load_config
    from src.runtime.tracking import default_run_name

    cfg = load_config("multiscene_dynamic.yaml", ["seed=3"])
    now = time.mktime((2026, 12, 21, 22, 30, 5, 0, 0, -1))
    assert default_run_name(cfg, now) == "multiscene_dynamic_s3_1221-223005"
    assert default_run_name(cfg, now + 1) != default_run_name(cfg, now)
    nav = load_config("navigation_dynamic_savn.yaml", ["seed=1"])
    assert default_run_name(nav, now).startswith(f"{nav.env.game}_dynamic_savn_s1_")
