"""src/analysis/saturation.py: per-run means of E[psi^2] from real MLflow histories, the per-level
mean and interval over seeds against a hand computation, the table and the figure."""
import mlflow
import numpy as np

from src import stats
from src.analysis import saturation
from src.runtime.runs import children_by_cell


def test_collect_averages_each_run_then_each_level_count_and_reports_missing_cells(tmp_path):
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    exp = client.create_experiment("x")
    parent = client.create_run(exp).info.run_id
    cells = [(L, s) for L in (10, 50) for s in range(3)]
    rng = np.random.default_rng(1)
    means = {}
    for i, (L, seed) in enumerate(cells):
        if (L, seed) == (50, 2):
            continue  # not finished
        rid = client.create_run(exp, tags={"mlflow.parentRunId": parent, "sweep_cell": str(i)}).info.run_id
        values = rng.uniform(0.5, 1.5, size=4) / L
        for step, v in enumerate(values):
            client.log_metric(rid, saturation.METRIC, float(v), step=step)
        client.set_terminated(rid, "FINISHED")
        means[(L, seed)] = values.mean()
    result = saturation.collect(client, children_by_cell(client, exp, parent, "FINISHED"), cells, parent,
                                "multiscene_baseline.yaml", 4096)
    assert [c["mean_advantage_variance"] is None for c in result["cells"]] == [False] * 5 + [True]
    assert all(np.isclose(c["mean_advantage_variance"], means[(c["levels"], c["seed"])]) and c["updates"] == 4
               for c in result["cells"][:5])
    rows = {r["levels"]: r for r in result["per_level"]}
    assert rows[10]["seeds"] == 3 and rows[50]["seeds"] == 2
    want = stats.mean_ci(np.array([means[(50, 0)], means[(50, 1)]]))
    assert np.allclose([rows[50]["mean"], rows[50]["ci_low"], rows[50]["ci_high"]], want)
    md = saturation.markdown(result, [{"cell": 5, "levels": 50, "seed": 2, "exit_code": 1, "log": "cell5.log"}])
    assert "| 50 | 2 | missing |" in md and f"| 10 | 3 | {rows[10]['mean']:.4g} |" in md and "failed: cell 5" in md
    saturation.plot(result, tmp_path / "v.png", "title")
    assert (tmp_path / "v.png").stat().st_size > 10_000
