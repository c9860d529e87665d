"""tools/precision_check.py on the sweep engine: the comparison against a hand computation on a real
MLflow store, and a tiny real sweep end to end."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import mlflow
import numpy as np
import pytest

from src import sweep
from src.errors import ConfigError
from tools import precision_check as pc

ROOT = Path(__file__).resolve().parents[2]


def test_the_finals_per_precision_and_their_paired_difference_as_by_hand(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    args = pc.parse_args(["--seeds", "3", "--tracking-uri", uri, "--out", str(tmp_path / "out")])
    assert args.cells == [(0, "32-true"), (0, "bf16-mixed"), (1, "32-true"), (1, "bf16-mixed"), (2, "32-true"),
                          (2, "bf16-mixed")]
    definition = pc.definition(args)
    assert [c.overrides[-1] for c in definition.cells] == [f"trainer.precision={p}" for _, p in args.cells]
    tracker, parent = sweep.open_sweep(definition)
    client = tracker.client
    values = {(s, p): 1.0 + s + (0.25 if p == "bf16-mixed" else 0.0) * (s + 1) for s, p in args.cells}
    for i, cell in enumerate(args.cells):
        rid = client.create_run(tracker.exp_id, tags={"mlflow.parentRunId": parent, "sweep_cell": str(i)}).info.run_id
        client.log_metric(rid, "eval/test_levels/episode_return", 0.0, step=0)
        client.log_metric(rid, "eval/test_levels/episode_return", values[cell], step=1)  # the final one counts
        client.set_terminated(rid, "FINISHED")
    final = pc.collect(args, tracker, parent)
    assert final["bf16-mixed"]["return_test"] == [1.25, 2.5, 3.75] and final["32-true"]["return_test"] == [1.0, 2.0, 3.0]
    assert final["32-true"]["prediction_error"] == []
    rows = pc.summarize(final)
    d = rows["paired_difference"]["return_test"]
    assert np.isclose(d["mean"], 0.5) and d["ci_low"] <= 0.5 <= d["ci_high"] and d["n"] == 3
    assert np.isclose(rows["32-true"]["return_test"]["mean"], 2.0)
    p = rows["p_bf16_gt_fp32_test_return"]["p"]
    assert np.isclose(p, np.mean([(a > b) + 0.5 * (a == b) for a in (1.25, 2.5, 3.75) for b in (1.0, 2.0, 3.0)]))
    diffs = np.array([0.25, 0.5, 0.75])
    assert np.isclose(d["p_t"], __import__("scipy").stats.ttest_1samp(diffs, 0).pvalue)
    assert np.isclose(d["p_perm"], 2 / 8)  # all 3 differences positive: 2 of the 2^3 sign patterns as extreme
    assert np.isclose(d["p_holm"], d["p_perm"])  # the only measure with data: a family of one
    assert rows["verdict"]["verdict"] == "inconclusive"  # p 0.25, and the interval is wider than +-2% of 2.0
    md = pc.markdown(rows, args, parent)
    assert "| bf16 − fp32 (paired by seed) | +0.5 [" in md and parent in md
    assert "sign flip 0.25 (Holm 0.25)" in md and "**inconclusive**" in md


@pytest.mark.parametrize("diffs, expected", [([-0.1] * 7 + [-0.2, -0.05, -0.15], "changes learning"),
                                             ([0.01, -0.01, 0.02, -0.02, 0.0, 0.01, -0.01, 0.015, -0.005, 0.0],
                                              "equivalent"),
                                             ([0.5, -0.5, 0.4, -0.3, 0.2, -0.6, 0.1, 0.3, -0.2, 0.0], "inconclusive")])
def test_the_pre_registered_verdict(diffs, expected):
    fp32 = [5.0 + 0.1 * s for s in range(10)]
    final = {"32-true": {k: [] for k in pc.METRICS}, "bf16-mixed": {k: [] for k in pc.METRICS}}
    final["32-true"]["return_test"] = fp32
    final["bf16-mixed"]["return_test"] = [a + d for a, d in zip(fp32, diffs)]
    v = pc.summarize(final)["verdict"]
    assert v["verdict"] == expected and np.isclose(v["margin"], 0.02 * np.mean(fp32))
    with pytest.raises(ConfigError, match="--seeds must be >= 2"):
        pc.parse_args(["--seeds", "1"])
    with pytest.raises(ConfigError, match="--cell 6: this sweep has cells 0..5"):
        pc.parse_args(["--seeds", "3", "--cell", "6"])


@pytest.mark.slow  # ~1 min: four tiny real runs
def test_a_tiny_real_precision_check_on_the_sweep_engine(tmp_path, mlflow_uri):
    out = tmp_path / "out"
    argv = ["--seeds", "2", "--tracking-uri", mlflow_uri, "--out", str(out), "--jobs", "2", "trainer.total_steps=512",
            "env.num_envs=8", "algo.num_steps=32", "algo.num_minibatches=2", "algo.update_epochs=1",
            "eval.every_n_updates=2", "eval.num_episodes=8", "eval.num_envs=8", "diagnostics.true_values_states=4",
            "diagnostics.true_values_final_states=4", "diagnostics.true_values_rollouts=2", "trainer.torch_threads=1",
            f"output_dir={tmp_path}/ck"]
    proc = subprocess.run([sys.executable, "-m", "tools.precision_check", *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((out / "precision_check.json").read_text())
    assert all(len(result["final"][p]["return_test"]) == 2 for p in pc.PRECISIONS), (result, proc.stderr[-2000:])
    client = mlflow.MlflowClient(mlflow_uri)
    parent = client.get_run(result["parent_run_id"])
    assert parent.info.status == "FINISHED" and parent.data.tags["kind"] == "precision_check"
    assert {a.path for a in client.list_artifacts(parent.info.run_id)} == {"precision_check.md", "precision_check.json"}
    children = client.search_runs([parent.info.experiment_id], f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'")
    assert sorted(c.data.params["trainer.precision"] for c in children) == ["32-true", "32-true", "bf16-mixed",
                                                                           "bf16-mixed"]
    again = subprocess.run([sys.executable, "-m", "tools.precision_check", *argv], cwd=ROOT, capture_output=True,
                           text=True, timeout=300)  # resumable: every cell is finished, none runs again
    assert again.returncode == 0 and "skipping finished cells [0, 1, 2, 3]" in again.stderr
