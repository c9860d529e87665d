"""The headline runs view of an experiment in MLflow's UI: the critics side by side.

MLflow's runs list shows no metric or tag column until one is picked by hand. MLflow 3.x keeps a
shared view of the runs page as an experiment tag, `mlflow.sharedViewState.<key>`, whose value the
UI reads as JSON (columns, grouping, sorting) when the page is opened with `?viewStateShareKey=<key>`.
Every training run writes the `headline` view into its experiment: the tags variant, algo and seed,
the final evaluation's train and test numbers of the env family, grouped by variant (the mean over
its runs), newest first. `python -m tools.mlflow_view` writes it into existing experiments and
prints the URL. The format is the UI's own (checked in headless Chromium against MLflow 3.18); a
UI version that reads it differently shows its default page instead.
"""
from __future__ import annotations

import json

from src.config.families import reports_success

VIEW_KEY = "headline"
TAG_PREFIX = "mlflow.sharedViewState."
FINAL_METRICS = {  # what the env family reports -> the final evaluation's headline metrics, train first
    "success": ("eval/val/success", "eval/test/success", "eval/test/spl"),
    "return": ("eval/train_levels/episode_return", "eval/test_levels/episode_return"),
}


def headline_state(family: str) -> dict:
    metrics = FINAL_METRICS["success" if reports_success(family) else "return"]
    return {"selectedColumns": [*(f"tags.`{t}`" for t in ("variant", "algo", "seed")),
                                *(f"metrics.`{m}`" for m in (*metrics, "charts/episode_return"))],
            "groupBy": {"aggregateFunction": "average", "groupByKeys": [{"mode": "tag", "groupByData": "variant"}]},
            "orderByKey": "attributes.start_time", "orderByAsc": False}


def write_headline_view(client, experiment_id: str, family: str, key: str = VIEW_KEY) -> None:
    """Set the view (idempotent: the same JSON for the same family)."""
    client.set_experiment_tag(experiment_id, TAG_PREFIX + key, json.dumps(headline_state(family)))


def view_url(experiment_id: str, key: str = VIEW_KEY, host: str = "http://127.0.0.1:5000") -> str:
    return f"{host}/#/experiments/{experiment_id}/runs?viewStateShareKey={key}&workflowType=machine_learning"
