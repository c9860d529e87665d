"""tools/paper_table.py on a sweep written to a real MLflow store: the numbers in Table 1 and
Table 2 against hand-computed ones, the paper's values beside them, the files and the artifacts."""
import csv

import mlflow
import numpy as np
import pytest

from src import stats
from tools import paper_table

RETURNS = {("coinrun", "baseline"): [5.0, 7.0], ("coinrun", "dynamic"): [8.0, 9.0, 10.0],
           ("coinrun", "control"): [6.0, 8.5], ("bigfish", "baseline"): [1.0, 2.0], ("bigfish", "dynamic"): [1.5, 0.5]}
NAV = {"baseline": [(0.10, 0.30, 1.2), (0.20, 0.40, 1.4)], "dynamic": [(0.15, 0.35, 1.6), (0.25, 0.45, 1.8)]}


def _sweep(uri, with_nav=False):
    client = mlflow.MlflowClient(uri)
    exp = client.create_experiment("sweeps")
    parent = client.create_run(exp, run_name="s", tags={"kind": "sweep", "sweep_key": "abc"}).info.run_id
    cell = 0

    def child(tags, metrics, status="FINISHED"):
        nonlocal cell
        rid = client.create_run(exp, tags={"mlflow.parentRunId": parent, "sweep_cell": str(cell), **tags}).info.run_id
        cell += 1
        for k, v in metrics.items():
            client.log_metric(rid, k, v, step=2048)
        client.log_param(rid, "trainer.total_steps", 2048)
        client.log_param(rid, "env.num_envs", 8)
        client.log_param(rid, "trainer.devices", 1)
        client.set_terminated(rid, status)

    for (game, variant), values in RETURNS.items():
        for seed, value in enumerate(values):
            child({"env": game, "env_family": "procgen", "variant": variant, "algo": "ppo", "seed": str(seed)},
                  {"eval/train_levels/episode_return": value, "charts/episode_return": -1.0})
    child({"env": "coinrun", "env_family": "procgen", "variant": "baseline", "algo": "ppo"},
          {"eval/train_levels/episode_return": 100.0}, status="FAILED")  # not counted
    if with_nav:
        for variant, rows in NAV.items():
            for spl, success, reward in rows:
                child({"env": "navigation", "env_family": "navigation", "variant": variant, "algo": "a3c"},
                      {f"eval/{s}/{k}": v for s in ("val", "test")
                       for k, v in (("spl", spl), ("success", success), ("total_reward", reward))})
    return client, parent


def test_table1_numbers_and_paper_values(tmp_path, mlflow_uri, capsys):
    client, parent = _sweep(mlflow_uri, with_nav=True)
    out = tmp_path / "tables"
    assert paper_table.main(["--sweep", parent, "--tracking-uri", mlflow_uri, "--out", str(out), "--reps", "500"]) == 0
    md = (out / "table1.md").read_text()
    coinrun = next(line for line in md.splitlines() if line.startswith("| coinrun |"))
    base = stats.mean_ci(np.array(RETURNS["coinrun", "baseline"]), reps=500)
    assert f"{base[0]:.2f} [{base[1]:.2f}, {base[2]:.2f}] (n=2)" in coinrun  # the FAILED run is left out
    assert "9.00" in coinrun and "(n=3)" in coinrun and coinrun.rstrip().endswith("| 7.75 | 9.16 |")
    assert md.index("| coinrun |") < md.index("| bigfish |")  # the paper's game order
    p_coin = stats.probability_of_improvement({"c": np.array([8.0, 9.0, 10.0])}, {"c": np.array([5.0, 7.0])})
    p_all = stats.probability_of_improvement({"c": np.array([8.0, 9.0, 10.0]), "b": np.array([1.5, 0.5])},
                                             {"c": np.array([5.0, 7.0]), "b": np.array([1.0, 2.0])})
    assert p_coin == 1.0 and p_all == pytest.approx(0.625)
    assert f"| P(dynamic > baseline) | coinrun | {p_coin:.2f} |" in md
    assert f"| P(dynamic > baseline) | all games | {p_all:.2f} |" in md
    assert "| P(dynamic > control) | coinrun | 0.83 |" in md  # 5 of the 6 pairs and "bigfish | " not in md.split("P(dynamic > control)")[1]
    assert "2048 env steps per run" in md and "200M" in md
    rows = list(csv.DictReader(open(out / "table1.csv")))
    assert {"game": "bigfish", "column": "dynamic", "n": "2", "mean": "1.0"}.items() <= rows[
        [(r["game"], r["column"]) for r in rows].index(("bigfish", "dynamic"))].items()
    assert any(r["column"] == "paper/dynamic" and r["mean"] == "18.2" for r in rows)

    md2 = (out / "table2.md").read_text()
    dyn = next(line for line in md2.splitlines() if line.startswith("| Dynamic A3C |"))
    assert "20.00" in dyn and "40.00" in dyn and "1.70" in dyn and dyn.rstrip().endswith("| 15.4 | 36.5 | 1.638 |")
    assert "| A3C |" in md2 and "SPL and success in %" in md2
    for f in ("table1.png", "table2.png"):
        assert (out / f).stat().st_size > 5000
    logged = {a.path for a in client.list_artifacts(parent, "paper_table")}
    assert logged == {f"paper_table/table{i}.{x}" for i in (1, 2) for x in ("md", "csv", "png")}
    assert "# Table 1" in capsys.readouterr().out


def test_refusals_are_one_line(tmp_path, mlflow_uri, capsys):
    client, parent = _sweep(mlflow_uri)
    child = client.search_runs([client.get_experiment_by_name("sweeps").experiment_id], "tags.sweep_cell = '0'")[0]
    for sweep_id in ("0" * 32, child.info.run_id):
        assert paper_table.main(["--sweep", sweep_id, "--tracking-uri", mlflow_uri, "--out", str(tmp_path / "t")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: --sweep"), err
    assert not (tmp_path / "t").exists()
