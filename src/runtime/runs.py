"""Loading runs from an MLflow store, once for every tool: the store (checked), every run of a search
(all pages), a sweep parent's children per cell, and a metric's history in logging order."""
from __future__ import annotations

from src.errors import ConfigError
from src.runtime.tracking import store_exists, tracking_uri


def open_store(uri: str | None):
    """A client of `uri` (None: the project's tracking URI); a one-line error when it is a sqlite
    file that does not exist (MLflow would create an empty one)."""
    import mlflow  # here: the sweep engine and the tools import this module before any store is needed

    uri = tracking_uri() if uri is None else uri
    if not store_exists(uri):
        raise ConfigError(f"no MLflow store at {uri}")
    return mlflow.MlflowClient(uri)


def search_all(client, experiment_ids: list, filter_string: str = "", order_by=None, page_size: int = 1000) -> list:
    """Every run matching `filter_string`, across all result pages."""
    runs, token = [], None
    while True:
        page = client.search_runs(experiment_ids, filter_string, order_by=order_by, max_results=page_size,
                                  page_token=token)
        runs += list(page)
        token = page.token
        if not token:
            return runs


def children_by_cell(client, experiment_id: str, parent: str, status: str | None = None) -> dict:
    """A sweep parent's children: cell index (their sweep_cell tag) -> runs, newest first
    (optionally only those with `status`)."""
    query = f"tags.`mlflow.parentRunId` = '{parent}'" + (f" and attributes.status = '{status}'" if status else "")
    out: dict = {}
    for run in search_all(client, [experiment_id], query, order_by=["attributes.start_time DESC"]):
        if "sweep_cell" in run.data.tags:
            out.setdefault(int(run.data.tags["sweep_cell"]), []).append(run)
    return out


def metric_history(client, run_id: str, name: str) -> list:
    """The metric's logged values (mlflow Metric objects) in step order, ties in logging order."""
    return sorted(client.get_metric_history(run_id, name), key=lambda m: (m.step, m.timestamp))


def curve(client, run_id: str, name: str) -> tuple[list, list]:
    """(steps, values) of the metric's history."""
    hist = metric_history(client, run_id, name)
    return [m.step for m in hist], [m.value for m in hist]
