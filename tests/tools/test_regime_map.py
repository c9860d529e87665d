"""tools/regime_map.py: the fixed grid, the per-run measures from real MLflow histories, the paired
comparison and power statement against a hand computation, and a tiny real sweep end to end."""
import json
import subprocess
import sys
from pathlib import Path

import mlflow
import numpy as np
import pytest

from src import sweep
from src.errors import ConfigError
from src.config import load_config
from tools import regime_map as rm

ROOT = Path(__file__).resolve().parents[2]


def test_every_setting_of_the_fixed_grid_loads_for_every_critic_and_cells_are_ordered():
    for name, (overrides, _) in rm.SETTINGS.items():
        for critic in rm.CRITICS:
            cfg = load_config(f"multiscene_{critic}.yaml", list(overrides))
            assert cfg.model.critic == critic
    args = rm.parse_args(["--settings", "no_cue,shared_goal", "--seeds", "3", "--tracking-uri", "sqlite:///x.db"])
    d = rm.definition(args)
    assert len(d.cells) == 2 * 2 * 3 and d.experiment == "multiscene"
    assert d.cells[3].config == "multiscene_dynamic.yaml" and d.cells[3].labels == (("setting", "no_cue"),
                                                                                    ("critic", "dynamic"), ("seed", 0))
    assert "env.multiscene.cue=none" in d.cells[0].overrides and "trainer.total_steps=40960" in d.cells[0].overrides
    assert "env.multiscene.goal_layout=shared" in d.cells[6].overrides
    for bad, says in [(["--settings", "nope"], "--settings"), (["--critics", "dynamic"], "--critics"),
                      (["--seeds", "0"], "--seeds"), (["--cell", "99", "--settings", "default"], "--cell 99")]:
        with pytest.raises(ConfigError, match=says):
            rm.parse_args(bad)


def test_measures_and_the_paired_comparison_against_a_hand_computation(tmp_path):
    """Children with known histories in a real MLflow store: each measure is the mean or the last
    value of its metric; the comparison pairs by seed (a seed missing on one side drops out)."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    args = rm.parse_args(["--settings", "default", "--seeds", "4", "--tracking-uri", uri])
    definition = rm.definition(args)
    key = definition.key
    tracker, parent = sweep.open_sweep(definition)
    client = tracker.client
    rng = np.random.default_rng(0)
    truth = {}
    for i, (g, critic, seed) in enumerate(args.cells):
        if critic == "dynamic" and seed == 3:
            continue  # cell not finished: the pair drops out
        rid = client.create_run(tracker.exp_id, tags={"mlflow.parentRunId": parent, "sweep_cell": str(i)}).info.run_id
        hist = {m: rng.normal(size=5) + (1.0 if critic == "dynamic" else 0.0) for m in
                {metric for metric, _, _ in rm.MEASURES.values()}}
        for metric, values in hist.items():
            for step, v in enumerate(values):
                client.log_metric(rid, metric, float(v), step=step)
        client.set_terminated(rid, "FINISHED")
        truth[(critic, seed)] = {name: (hist[metric].mean() if how == "mean" else hist[metric][-1])
                                 for name, (metric, how, _) in rm.MEASURES.items()}
    result = rm.collect(args, tracker, parent, key)
    assert result["key"] == key and all(r["parent_run_id"] == parent for r in result["runs"] if r["run_id"])
    got = {(r["critic"], r["seed"]): r for r in result["runs"] if r["run_id"]}
    assert set(got) == set(truth)
    for k, want in truth.items():
        assert all(np.isclose(got[k][m], want[m]) for m in rm.MEASURES)
    cmp = result["settings"][0]["vs_baseline"]["dynamic"]["return_auc"]
    d = np.array([truth[("dynamic", s)]["return_auc"] - truth[("baseline", s)]["return_auc"] for s in range(3)])
    assert cmp["pairs"] == 3 and np.isclose(cmp["diff"], d.mean()) and cmp["ci_low"] <= d.mean() <= cmp["ci_high"]
    assert np.isclose(cmp["detectable"], 2.801585 * d.std(ddof=1) / np.sqrt(3), rtol=1e-5)
    dyn = np.array([truth[("dynamic", s)]["return_auc"] for s in range(3)])
    base = np.array([truth[("baseline", s)]["return_auc"] for s in range(3)])
    assert np.isclose(cmp["p_greater"], np.mean([(a > b) + 0.5 * (a == b) for a in dyn for b in base]))
    md = rm.markdown(result, [])
    assert "| default | dynamic | 3 | " in md and f"{cmp['p_greater']:.2f}" in md
    assert f"Runs finished: 7 of 8; by the parent run (store) they were measured in: {parent} 7." in md
    rm.plot(result, tmp_path / "map.png")
    assert (tmp_path / "map.png").stat().st_size > 10_000

    # --previous: an earlier store's record fills the cell this store has not finished, and only that one
    missing = next(i for i, c in enumerate(args.cells) if c == ("default", "dynamic", 3))
    earlier = {"parent_run_id": "elsewhere", "key": key, "runs": [
        {"cell": missing, "setting": "default", "critic": "dynamic", "seed": 3, "run_id": "r3",
         **{m: 100.0 for m in rm.MEASURES}},
        {"cell": 0, "setting": "default", "critic": "baseline", "seed": 0, "run_id": "r0", **{m: -100.0 for m in rm.MEASURES}}]}
    (tmp_path / "prev.json").write_text(json.dumps(earlier))
    args.previous = [tmp_path / "prev.json"]
    merged = rm.collect(args, tracker, parent, key)
    assert merged["runs"][missing]["run_id"] == "r3" and merged["runs"][missing]["parent_run_id"] == "elsewhere"
    assert merged["runs"][0]["run_id"] != "r0" and np.isclose(merged["runs"][0]["kl"], truth[("baseline", 0)]["kl"])
    assert merged["settings"][0]["vs_baseline"]["dynamic"]["return_auc"]["pairs"] == 4
    assert f"{parent} 7, elsewhere 1." in rm.markdown(merged, [])
    for change, says in [({"key": "0" * 16}, "sweep key 0000000000000000"),
                         ({"key": "0" * 16, "overrides": [], "steps": 99}, "same --steps"),
                         ({"settings": [{"setting": "default", "overrides": ["seed=1"]}]}, "setting default ran with"),
                         ({"runs": None}, "not a readable")]:
        (tmp_path / "prev.json").write_text(json.dumps({**earlier, **change}))
        with pytest.raises(ConfigError, match=says):
            rm.collect(args, tracker, parent, key)

    # another sweep of the grid with the same steps and overrides (here: with control too) takes the
    # runs by (setting, critic, seed) and does not run them: only its control cells are left to run
    (tmp_path / "prev.json").write_text(json.dumps({**earlier, "key": "0" * 16, "overrides": [], "steps": args.steps}))
    wider = rm.parse_args(["--settings", "default", "--seeds", "4", "--critics", "baseline,dynamic,control",
                           "--tracking-uri", uri, "--previous", str(tmp_path / "prev.json")])
    filled = rm.previous_runs(wider.previous, wider, rm.definition(wider).key)
    assert sorted(filled) == [0, 4 + 3]  # baseline seed 0 and dynamic seed 3, at their cells in the wider grid
    assert filled[7]["run_id"] == "r3" and filled[7]["cell"] == 7

    # --previous twice: the first file that has a cell fills it, the second fills what the first lacks
    second = {**earlier, "parent_run_id": "second", "key": "0" * 16, "overrides": [], "steps": args.steps, "runs": [
        {"cell": 0, "setting": "default", "critic": "dynamic", "seed": 3, "run_id": "other r3", **{m: 1.0 for m in rm.MEASURES}},
        {"cell": 1, "setting": "default", "critic": "control", "seed": 1, "run_id": "c1", **{m: 2.0 for m in rm.MEASURES}}]}
    (tmp_path / "second.json").write_text(json.dumps(second))
    wider.previous.append(tmp_path / "second.json")
    filled = rm.previous_runs(wider.previous, wider, rm.definition(wider).key)
    assert sorted(filled) == [0, 7, 8 + 1] and filled[7]["run_id"] == "r3" and filled[9]["parent_run_id"] == "second"


@pytest.mark.slow  # ~2 min: four real tiny training runs
def test_a_tiny_real_regime_map_writes_its_table_figure_and_parent_artifacts(tmp_path, mlflow_uri):
    docs = tmp_path / "docs"
    argv = ["--settings", "default,shared_goal", "--seeds", "1", "--steps", "512", "--tracking-uri", mlflow_uri,
            "--out", str(tmp_path / "sweep"), "--docs", str(docs), "--jobs", "2", "env.num_envs=8", "algo.num_steps=32",
            "algo.num_minibatches=2", "algo.update_epochs=1", "eval.every_n_updates=0",
            "diagnostics.true_values_states=4", "diagnostics.true_values_final_states=4",
            "diagnostics.true_values_rollouts=2", "trainer.torch_threads=1", f"output_dir={tmp_path}/ck"]
    proc = subprocess.run([sys.executable, "-m", "tools.regime_map", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((docs / "regime_map.json").read_text())
    assert [r["setting"] for r in result["settings"]] == ["default", "shared_goal"]
    assert all(r["run_id"] and r["return_auc"] is not None and r["pred_error_final"] is not None for r in result["runs"])
    client = mlflow.MlflowClient(mlflow_uri)
    parent = client.get_run(result["parent_run_id"])
    assert parent.info.status == "FINISHED"
    assert {a.path for a in client.list_artifacts(parent.info.run_id)} >= {"regime_map.md", "regime_map.png",
                                                                            "regime_map.json"}
    assert (docs / "regime_map.png").exists() and "| shared_goal | dynamic | 1 |" in (docs / "regime_map.md").read_text()

    # control added later: the baseline and dynamic runs come from the first sweep's record, only control runs
    argv_control = [*argv[:2], "--critics", "baseline,dynamic,control", "--previous", str(docs / "regime_map.json"),
                    *argv[2:]]
    proc = subprocess.run([sys.executable, "-m", "tools.regime_map", *argv_control], cwd=ROOT, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "cells measured elsewhere [0, 1, 3, 4]" in proc.stderr
    wider = json.loads((docs / "regime_map.json").read_text())
    assert wider["parent_run_id"] != result["parent_run_id"] and client.get_run(wider["parent_run_id"]).info.status == "FINISHED"
    by_critic = {(r["setting"], r["critic"]): r for r in wider["runs"]}
    first = {(r["setting"], r["critic"]): r for r in result["runs"]}
    assert all(by_critic[k]["run_id"] == first[k]["run_id"] and by_critic[k]["parent_run_id"] == result["parent_run_id"]
               for k in first)
    controls = [r for r in wider["runs"] if r["critic"] == "control"]
    assert len(controls) == 2 and all(r["run_id"] and r["parent_run_id"] == wider["parent_run_id"] for r in controls)
    assert "| shared_goal | control | 1 |" in (docs / "regime_map.md").read_text()
