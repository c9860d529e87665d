"""tools/multiscene_table.py --quick end to end: real tiny runs, table files and MLflow records."""
import csv

import mlflow
import pytest

from tools import multiscene_table


@pytest.mark.slow  # ~35 s: trains the quick table's runs
def test_quick_table_writes_everything(tmp_path, capsys):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    out = tmp_path / "table"
    assert multiscene_table.main(["--seeds", "2", "--quick", "--tracking-uri", uri, "--out", str(out),
                                  "--reps", "200"]) == 0
    for name in ("multiscene_table.md", "multiscene_table.csv", "prediction_error.png", "gmm_aic.png", "gmm.csv"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name

    rows = list(csv.DictReader(open(out / "multiscene_table.csv")))
    assert [r["variant"] for r in rows] == ["baseline", "dynamic", "control"]
    for r in rows:
        assert r["n_seeds"] == "2"
        for key in ("return_train", "prediction_error", "total"):
            assert float(r[f"{key}_ci_low"]) <= float(r[f"{key}_mean"]) <= float(r[f"{key}_ci_high"])
        assert float(r["prediction_error_mean"]) >= 0 and float(r["total_mean"]) >= 0

    gmm = list(csv.DictReader(open(out / "gmm.csv")))
    assert len(gmm) == 2 * 3 * 2  # runs x (true values, critic values)
    for r in gmm:
        assert r["designed_clusters"] == "3" and 1 <= int(r["best_components"]) <= 10
        aic = [float(r[f"aic_{n}"]) for n in range(1, 11)]
        assert int(r["best_components"]) == aic.index(min(aic)) + 1
        bic = [float(r[f"bic_{n}"]) for n in range(1, 11)]
        assert int(r["best_bic"]) == bic.index(min(bic)) + 1

    md = (out / "multiscene_table.md").read_text()
    assert md == capsys.readouterr().out
    for variant in ("baseline", "dynamic", "control"):
        assert f"| {variant} | 2 |" in md
    assert "GMM" in md and "designed: 3 clusters" in md and "AIC(3) - min AIC" in md

    client = mlflow.MlflowClient(uri)
    exp = client.get_experiment_by_name("multiscene")
    runs = client.search_runs([exp.experiment_id])
    table = [r for r in runs if r.data.tags.get("kind") == "multiscene_table"]
    training = [r for r in runs if r.data.tags.get("kind") != "multiscene_table"]
    assert len(table) == 1 and len(training) == 6 and table[0].info.status == "FINISHED"
    assert all(r.info.status == "FINISHED" and r.data.tags["mlflow.parentRunId"] == table[0].info.run_id
               for r in training)  # the sweep's children
    assert sorted((r.data.tags["variant"], r.data.tags["seed"]) for r in training) == \
        sorted((v, str(s)) for v in ("baseline", "dynamic", "control") for s in (0, 1))
    artifacts = {a.path for a in client.list_artifacts(table[0].info.run_id)}
    assert {"multiscene_table.md", "multiscene_table.csv", "prediction_error.png", "gmm.csv"} <= artifacts
    assert table[0].data.metrics["wall_seconds"] > 0
    # resumable: run again, nothing trains (every cell finished), the table is written again
    assert multiscene_table.main(["--seeds", "2", "--quick", "--tracking-uri", uri, "--out", str(out),
                                  "--reps", "200"]) == 0
    assert len(client.search_runs([exp.experiment_id])) == 7
