"""tools/mlflow_view.py and src/runtime/mlflow_view.py: the headline view per env family, written
into a real store's experiments, with the URL that opens it; bad input exits 2."""
import json

import mlflow

from src.runtime.mlflow_view import TAG_PREFIX, headline_state, view_url
from tools import mlflow_view


def test_the_headline_view_names_each_familys_final_numbers_and_groups_by_variant():
    nav, procgen = headline_state("navigation"), headline_state("procgen")
    assert "metrics.`eval/test/spl`" in nav["selectedColumns"] and "metrics.`eval/test/success`" in nav["selectedColumns"]
    assert "metrics.`eval/test_levels/episode_return`" in procgen["selectedColumns"]
    for state in (nav, procgen):
        assert state["selectedColumns"][:3] == ["tags.`variant`", "tags.`algo`", "tags.`seed`"]
        assert state["groupBy"] == {"aggregateFunction": "average",
                                    "groupByKeys": [{"mode": "tag", "groupByData": "variant"}]}
    assert view_url("7") == "http://127.0.0.1:5000/#/experiments/7/runs?viewStateShareKey=headline&workflowType=machine_learning"


def test_the_tool_writes_the_view_into_a_stores_experiments(tmp_path, capsys):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = mlflow.MlflowClient(uri)
    nav = client.create_experiment("navigation", artifact_location=str(tmp_path / "a"))
    client.create_run(nav, tags={"env_family": "navigation"})
    coin = client.create_experiment("coinrun", artifact_location=str(tmp_path / "b"))
    assert mlflow_view.main(["--tracking-uri", uri]) == 0
    out = capsys.readouterr().out
    assert f"navigation: {view_url(nav)}" in out and f"coinrun: {view_url(coin)}" in out
    assert json.loads(client.get_experiment(nav).tags[TAG_PREFIX + "headline"]) == headline_state("navigation")
    assert json.loads(client.get_experiment(coin).tags[TAG_PREFIX + "headline"]) == headline_state("other")
    assert mlflow_view.main(["--tracking-uri", uri, "--experiment", "nope"]) == 2
    assert capsys.readouterr().err.strip() == f"error: --experiment nope: no such experiment in {uri}"
    assert mlflow_view.main(["--tracking-uri", f"sqlite:///{tmp_path}/none.db"]) == 2
    assert not (tmp_path / "none.db").exists()
