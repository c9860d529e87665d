"""src.runtime.tracking: tool_run's FINISHED and FAILED branches, run names, and runs started at once on a fresh store."""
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


def _new_run(uri: str, barrier, results) -> None:
    from src.config import load_config
    from src.runtime.tracking import make_logger

    cfg = load_config("multiscene_dynamic.yaml", [f"logger.tracking_uri={uri}"])
    barrier.wait()  # all at once, on a store none has made yet
    try:
        results.put(make_logger(cfg).run_id)
    except Exception as exc:  # noqa: BLE001 -- what the parent asserts on
        results.put(f"{type(exc).__name__}: {str(exc).splitlines()[0]}")


def test_runs_started_at_once_on_a_fresh_store_each_get_a_run(tmp_path):
    """Three real processes make the store's tables, its experiment and a run each at the same moment:
    MLflow checks, then creates, so without the store's lock one fails ('table experiments already exists')."""
    import multiprocessing as mp

    uri = f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}"
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(3), ctx.Queue()
    procs = [ctx.Process(target=_new_run, args=(uri, barrier, results)) for _ in range(3)]
    for p in procs:
        p.start()
    try:
        got = sorted(results.get(timeout=300) for _ in procs)
    finally:
        for p in procs:
            p.join(timeout=60)
            p.kill()
    assert all(len(g) == 32 and g.isalnum() for g in got), got
    client = mlflow.MlflowClient(uri)
    exp = client.get_experiment_by_name("multiscene")
    assert sorted(r.info.run_id for r in client.search_runs([exp.experiment_id])) == got
