"""tools/regime_map.py: the fixed grid loads for every critic, the command line, a tiny real
sweep end to end, and one stopped by SIGTERM that the same command resumes (the library:
tests/analysis/test_regime.py)."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import numpy as np
import pytest

from src.config.critics import CRITICS
from src.errors import ConfigError
from src.config import load_config
from src.analysis import regime
from tools import regime_map as rm


def _definition(args):
    """The sweep the tool runs for `args` (its main's own call)."""
    return regime.sweep_definition(args.grid, args.name, args.tracking_uri, args.out)

ROOT = Path(__file__).resolve().parents[2]


def test_every_setting_of_the_fixed_grid_loads_for_every_critic_and_cells_are_ordered():
    for name, (overrides, _) in regime.SETTINGS.items():
        for critic in regime.CRITICS:
            if CRITICS[critic].oracle and any("num_clusters" in o for o in overrides):
                with pytest.raises(ConfigError, match="one basis per designed cluster"):  # num_basis follows K
                    load_config(f"multiscene_{critic}.yaml", list(overrides))
                continue
            cfg = load_config(f"multiscene_{critic}.yaml", list(overrides))
            assert cfg.model.critic == critic
    args = rm.parse_args(["--settings", "no_cue,shared_goal", "--seeds", "3", "--tracking-uri", "sqlite:///x.db"])
    d = _definition(args)
    assert len(d.cells) == 2 * 2 * 3 and d.experiment == "multiscene"
    assert d.cells[3].config == "multiscene_dynamic.yaml" and d.cells[3].labels == (("setting", "no_cue"),
                                                                                    ("critic", "dynamic"), ("seed", 0))
    assert "env.multiscene.cue=none" in d.cells[0].overrides and "trainer.total_steps=40960" in d.cells[0].overrides
    assert "env.multiscene.goal_layout=shared" in d.cells[6].overrides
    later = _definition(rm.parse_args(["--settings", "small_net", "--seeds", "2", "--first-seed", "100",
                                         "--tracking-uri", "sqlite:///x.db"]))
    assert [c.labels[2] for c in later.cells] == [("seed", 100), ("seed", 101)] * 2
    assert "seed=101" in later.cells[3].overrides and later.key != d.key
    for bad, says in [(["--settings", "nope"], "--settings"), (["--critics", "dynamic"], "--critics"),
                      (["--seeds", "0"], "--seeds"), (["--first-seed", "-1"], "--first-seed"), (["--cell", "99", "--settings", "default"], "--cell 99")]:
        with pytest.raises(ConfigError, match=says):
            rm.parse_args(bad)


def test_by_default_the_map_writes_under_outputs_and_nothing_under_docs(tmp_path, monkeypatch):
    """Run from a clone's root (here tmp_path) as the docs show it: the outputs go to --out's default
    under outputs/, and docs/ (the published files) is written only with an explicit --docs."""
    monkeypatch.chdir(tmp_path)
    argv = ["--settings", "default", "--seeds", "1", "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db"]
    args = rm.parse_args(argv)
    assert args.docs is None and _definition(args).out == Path("outputs/regime_map") / args.grid.key
    assert rm.main([*argv, "--init"]) == 0
    assert rm.main([*argv, "--collect"]) == 1  # no cell has run: the map of nothing, its cells missing
    out = tmp_path / "outputs" / "regime_map" / args.grid.key
    assert sorted(p.name for p in out.iterdir()) == ["regime_map.json", "regime_map.md", "regime_map.png"]
    assert not (tmp_path / "docs").exists()
    assert rm.main([*argv, "--collect", "--docs", "published"]) == 1
    assert sorted(p.name for p in (tmp_path / "published").iterdir()) == sorted(p.name for p in out.iterdir())
    assert not (tmp_path / "docs").exists()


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
    assert (docs / "regime_map.png").exists() and "| shared_goal | dynamic − baseline | 1 |" in (docs / "regime_map.md").read_text()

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
    assert "| shared_goal | control − baseline | 1 |" in (docs / "regime_map.md").read_text()


@pytest.mark.slow  # ~1-2 min: nine tiny real cells; the analysis options and --previous are unit-tested too
def test_seed_blocks_with_the_oracle_arm_merge_into_one_pre_registered_test(tmp_path, mlflow_uri):
    """The functional plan's shape, tiny: two one-seed blocks of baseline, dynamic and oracle_after_cue
    on delayed_cue, each its own sweep; then the two-seed grid with both blocks as --previous trains
    nothing and writes the test with its families per measure, the sign-flip p and log-ratios."""
    tiny = ["--steps", "512", "--tracking-uri", mlflow_uri, "--jobs", "2", "env.num_envs=8", "algo.num_steps=32",
            "algo.num_minibatches=2", "algo.update_epochs=1", "eval.every_n_updates=0",
            "diagnostics.true_values_states=4", "diagnostics.true_values_final_states=4",
            "diagnostics.true_values_rollouts=2", "trainer.torch_threads=1", f"output_dir={tmp_path}/ck"]
    plan = ["--settings", "delayed_cue", "--critics", "baseline,dynamic,oracle_after_cue", "--families", "measure",
            "--p-key", "p_signflip", "--log-ratio", "pred_error_auc,pred_error_final"]
    for seed in (0, 1):
        argv = [*plan, "--seeds", "1", "--first-seed", str(seed), "--name", f"block{seed}", "--out",
                str(tmp_path / f"out{seed}"), "--docs", str(tmp_path / f"seed_{seed}"), *tiny]
        proc = subprocess.run([sys.executable, "-m", "tools.regime_map", *argv], cwd=ROOT, capture_output=True,
                              text=True, timeout=900)
        assert proc.returncode == 0, proc.stderr[-3000:]
    argv = [*plan, "--seeds", "2", "--name", "merged", "--out", str(tmp_path / "merged"), "--docs", str(tmp_path / "all"),
            "--previous", str(tmp_path / "seed_0" / "regime_map.json"), "--previous", str(tmp_path / "seed_1" / "regime_map.json"),
            *tiny]
    proc = subprocess.run([sys.executable, "-m", "tools.regime_map", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0 and "cells measured elsewhere [0, 1, 2, 3, 4, 5]" in proc.stderr, proc.stderr[-3000:]
    merged = json.loads((tmp_path / "all" / "regime_map.json").read_text())
    assert merged["analysis"] == {"families": "measure", "p_key": "p_signflip",
                                  "log_ratio": ["pred_error_auc", "pred_error_final"]}
    row, = merged["settings"]
    oracle = row["vs_dynamic"]["oracle_after_cue"]["pred_error_auc"]
    by = {(r["critic"], r["seed"]): r for r in merged["runs"]}
    logs = [np.log(by[("oracle_after_cue", s)]["pred_error_auc"]) - np.log(by[("dynamic", s)]["pred_error_auc"]) for s in (0, 1)]
    assert oracle["pairs"] == 2 and oracle["diff"] == pytest.approx(np.mean(logs)) and oracle["log_ratio"]
    md = (tmp_path / "all" / "regime_map.md").read_text()
    assert "| delayed_cue | oracle_after_cue − dynamic | 2 |" in md and "Family pred_error_auc: 3 tests." in md


@pytest.mark.slow  # ~1-2 min: two real tiny cells, the second stopped by SIGTERM and resumed
def test_a_sigterm_stops_the_regime_map_and_the_same_command_resumes_it(tmp_path, mlflow_uri):
    docs, out = tmp_path / "docs", tmp_path / "sweep"
    argv = ["--settings", "default", "--seeds", "1", "--steps", "2048", "--tracking-uri", mlflow_uri, "--out",
            str(out), "--docs", str(docs), "--jobs", "1", "env.num_envs=8", "algo.num_steps=32",
            "algo.num_minibatches=2", "algo.update_epochs=1", "eval.every_n_updates=0",
            "diagnostics.true_values_states=4", "diagnostics.true_values_final_states=4",
            "diagnostics.true_values_rollouts=2", "trainer.torch_threads=1", f"output_dir={tmp_path}/ck"]
    client = mlflow.MlflowClient(mlflow_uri)

    def children():
        exp = client.get_experiment_by_name("multiscene")
        runs = client.search_runs([exp.experiment_id], "tags.sweep_cell != ''") if exp else []
        return {r.data.tags["sweep_cell"]: r for r in runs}

    proc = subprocess.Popen([sys.executable, "-m", "tools.regime_map", *argv], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 400
    while True:  # cell 0 (baseline) has finished and cell 1 (dynamic) has logged an update
        assert time.time() < deadline and proc.poll() is None, "cell 1 never got going"
        runs = children()
        if (out / "cell1.pid").exists() and "1" in runs and "losses/policy" in runs["1"].data.metrics:
            break
        time.sleep(0.5)
    train_pid = int((out / "cell1.pid").read_text())
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 143, err[-3000:]
    with pytest.raises(ProcessLookupError):
        os.kill(train_pid, 0)
    runs = children()
    assert runs["0"].info.status == "FINISHED" and runs["1"].info.status == "KILLED" and len(runs) == 2
    first = json.loads((docs / "regime_map.json").read_text())  # what had finished, the parent KILLED
    assert client.get_run(first["parent_run_id"]).info.status == "KILLED"
    assert {r["critic"]: r["run_id"] for r in first["runs"]} == {"baseline": runs["0"].info.run_id, "dynamic": None}

    proc = subprocess.run([sys.executable, "-m", "tools.regime_map", *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = children()
    assert len(runs) == 2 and all(r.info.status == "FINISHED" for r in runs.values())
    assert runs["1"].data.tags["resumes"] == "1"
    result = json.loads((docs / "regime_map.json").read_text())
    assert {(r["critic"], r["run_id"]) for r in result["runs"]} == {("baseline", runs["0"].info.run_id),
                                                                     ("dynamic", runs["1"].info.run_id)}
    assert result["parent_run_id"] == first["parent_run_id"]
    assert client.get_run(result["parent_run_id"]).info.status == "FINISHED"
