"""src/runtime/runs.py on a real MLflow store (sqlite)."""
from __future__ import annotations

import time

import mlflow
import pytest

from src.runtime.runs import children_by_cell, curve, metric_history, open_store, search_all
from src.errors import ConfigError


def test_search_pages_children_per_cell_and_histories_in_logging_order(tmp_path):
    mlflow.MlflowClient(f"sqlite:///{tmp_path}/m.db").search_experiments()  # creates the store
    client = open_store(f"sqlite:///{tmp_path}/m.db")
    exp = client.create_experiment("e")
    parent = client.create_run(exp).info.run_id
    made = {}
    for cell, status in [(0, "FINISHED"), (1, "FAILED"), (0, "FINISHED"), (1, "FINISHED")]:
        rid = client.create_run(exp, tags={"mlflow.parentRunId": parent, "sweep_cell": str(cell)}).info.run_id
        client.set_terminated(rid, status)
        made.setdefault(cell, []).append(rid)
        time.sleep(0.01)  # distinct start times: newest first is well defined
    client.create_run(exp, tags={"mlflow.parentRunId": parent})  # no cell: not a sweep child
    assert len(search_all(client, [exp], page_size=2)) == 6  # three pages
    assert {r.info.run_id for r in search_all(client, [exp], "tags.sweep_cell = '1'", page_size=1)} == set(made[1])
    every = children_by_cell(client, exp, parent)
    assert {c: [r.info.run_id for r in runs] for c, runs in every.items()} == {0: made[0][::-1], 1: made[1][::-1]}
    finished = children_by_cell(client, exp, parent, "FINISHED")
    assert [r.info.run_id for r in finished[1]] == [made[1][1]] and len(finished[0]) == 2
    rid = made[0][0]
    for step, value in [(2, 5.0), (0, 1.0), (2, 6.0), (1, 3.0)]:  # step 2 logged twice: the later one last
        client.log_metric(rid, "m", value, step=step)
        time.sleep(0.002)
    assert [(m.step, m.value) for m in metric_history(client, rid, "m")] == [(0, 1.0), (1, 3.0), (2, 5.0), (2, 6.0)]
    assert curve(client, rid, "m") == ([0, 1, 2, 2], [1.0, 3.0, 5.0, 6.0]) and curve(client, rid, "none") == ([], [])


def test_a_missing_sqlite_store_is_a_one_line_error_and_none_is_created(tmp_path):
    with pytest.raises(ConfigError, match="no MLflow store at sqlite:///"):
        open_store(f"sqlite:///{tmp_path}/absent.db")
    assert not (tmp_path / "absent.db").exists()
