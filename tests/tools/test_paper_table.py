"""tools/paper_table.py on a sweep written to a real MLflow store: the numbers in Table 1 and
Table 2 against hand-computed ones, the paper's values beside them, the files and the artifacts."""
import csv

import mlflow
import numpy as np
import pytest
from scipy.stats import ttest_ind

from src import stats
from src.analysis import paper_tables
from tools import paper_table

RETURNS = {("coinrun", "baseline"): [5.0, 7.0], ("coinrun", "dynamic"): [8.0, 9.0, 10.0],
           ("coinrun", "control"): [6.0, 8.5], ("bigfish", "baseline"): [1.0, 2.0], ("bigfish", "dynamic"): [1.5, 0.5]}
NAV = {"baseline": [(0.10, 0.30, 1.2), (0.20, 0.40, 1.4)], "dynamic": [(0.15, 0.35, 1.6), (0.25, 0.45, 1.8)]}
# val = test + VAL_SHIFT, so a table that swapped the splits would show other numbers
VAL_SHIFT = {"spl": 0.02, "success": 0.04, "total_reward": 0.3}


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
        def split_metrics(prefix, spl, success, reward):
            return {f"{prefix}/{s}/{k}": v + (VAL_SHIFT[k] if s == "val" else 0.0) for s in ("val", "test")
                    for k, v in (("spl", spl), ("success", success), ("total_reward", reward))}

        for variant, rows in NAV.items():
            for spl, success, reward in rows:
                # the baseline runs were never model-selected: their final evaluation stands in
                prefix = "best" if variant == "dynamic" else "eval"
                child({"env": "navigation", "env_family": "navigation", "variant": variant, "algo": "a3c"},
                      {**split_metrics(prefix, spl, success, reward), **split_metrics("eval", 0.9, 0.9, 9.0)}
                      if prefix == "best" else split_metrics(prefix, spl, success, reward))
        # one SAVN seed: its own interval over episodes
        child({"env": "navigation", "env_family": "navigation", "variant": "baseline", "algo": "savn"},
              {**split_metrics("best", 0.12, 0.32, 1.3), "best/test/success_ci_low": 0.29, "best/test/success_ci_high": 0.35})
    return client, parent


def test_table1_numbers_and_paper_values(tmp_path, mlflow_uri, capsys):
    client, parent = _sweep(mlflow_uri, with_nav=True)
    out = tmp_path / "tables"
    assert paper_table.main(["--sweep", parent, "--tracking-uri", mlflow_uri, "--out", str(out), "--reps", "500"]) == 0
    md = (out / "table1.md").read_text()
    coinrun = next(line for line in md.splitlines() if line.startswith("| coinrun |"))
    base = stats.mean_ci(np.array(RETURNS["coinrun", "baseline"]))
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
    # the tests: dynamic - baseline on coinrun and bigfish, dynamic - control on coinrun; one family of 3
    p = {("baseline", "coinrun"): ttest_ind([8.0, 9.0, 10.0], [5.0, 7.0], equal_var=False).pvalue,
         ("baseline", "bigfish"): ttest_ind([1.5, 0.5], [1.0, 2.0], equal_var=False).pvalue,
         ("control", "coinrun"): ttest_ind([8.0, 9.0, 10.0], [6.0, 8.5], equal_var=False).pvalue}
    order = sorted(p, key=p.get)  # Holm by hand: p x (3, 2, 1) in ascending order, running maximum
    holm = dict(zip(order, np.maximum.accumulate([min(1.0, (3 - i) * p[k]) for i, k in enumerate(order)])))
    assert "Tests (one family of 3" in md
    for (other, game), raw in p.items():
        line = next(x for x in md.splitlines() if x.startswith(f"| dynamic − {other} | {game} |"))
        assert f"| {raw:.3g} |" in line and f"| {holm[other, game]:.3g} |" in line
    rows = list(csv.DictReader(open(out / "table1.csv")))
    assert {"game": "bigfish", "column": "dynamic", "n": "2", "mean": "1.0"}.items() <= rows[
        [(r["game"], r["column"]) for r in rows].index(("bigfish", "dynamic"))].items()
    assert any(r["column"] == "paper/dynamic" and r["mean"] == "18.2" for r in rows)

    md2 = (out / "table2.md").read_text()
    dyn = next(line for line in md2.splitlines() if line.startswith("| Dynamic A3C |")).split(" | ")
    # val SPL, success, reward, then test SPL, success, reward: best/* (not the eval/* 90s), in %
    assert [c.split(" [")[0] for c in dyn[1:7]] == ["22.00", "44.00", "2.00", "20.00", "40.00", "1.70"]
    assert " | ".join(dyn).rstrip().endswith("| 15.4 | 36.5 | 1.638 |")
    base = next(line for line in md2.splitlines() if line.startswith("| A3C |")).split(" | ")
    assert [c.split(" [")[0] for c in base[1:7]] == ["17.00", "39.00", "1.60", "15.00", "35.00", "1.30"]
    assert "† 2 run(s) had no best/* metrics" in md2 and "SPL and success in %" in md2
    savn = next(line for line in md2.splitlines() if line.startswith("| SAVN |")).split(" | ")
    assert savn[5] == "32.00 [29.00, 35.00] (n=1‡)" and savn[2].endswith("(n=1)")  # val success: no interval logged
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


def test_select_best_runs_on_the_navigation_runs_without_best_metrics(tmp_path, mlflow_uri, monkeypatch):
    """--select-best calls src.evaluate.select_best on each navigation run that lacks best/* (with
    its checkpoint_dir tag), then reads the run's metrics again; the others are left as they are."""
    client, parent = _sweep(mlflow_uri, with_nav=True)
    runs = paper_tables.load_runs(client, parent)
    lacking = [r["run_id"] for r in runs if r["tags"].get("env_family") == "navigation"
               and not any(k.startswith("best/") for k in r["metrics"])]
    assert len(lacking) == 2  # the two baseline A3C runs
    for rid in lacking:
        client.set_tag(rid, "checkpoint_dir", str(tmp_path / rid))
    runs = paper_tables.load_runs(client, parent)
    called = []

    def fake(folder, episodes, num_envs, max_steps, log=True, uri=None):
        rid = folder.name
        called.append(rid)
        client.log_metric(rid, "best/test/success", 0.5, step=1)

    monkeypatch.setattr(paper_tables, "select_best", fake)  # the selection the tables call
    after = paper_tables.select_missing(client, runs, 4)
    assert sorted(called) == sorted(lacking)
    assert all(r["metrics"]["best/test/success"] == 0.5 for r in after if r["run_id"] in lacking)
    assert [r["run_id"] for r in after] == [r["run_id"] for r in runs]
