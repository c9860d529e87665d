"""tools/ablation.py and src/analysis/ablation.py: the fixed grid, every cell's config, and the
collect on a real MLflow store with known histories (variant against the default, paired by seed)."""
import mlflow
import numpy as np
import pytest

from src import sweep
from src.analysis import ablation, regime
from src.runtime.runs import children_by_cell
from src.errors import ConfigError
from tools import ablation as tool


def test_the_grid_and_every_cells_config():
    args = tool.parse_args(["--seeds", "2", "--tracking-uri", "sqlite:///x.db"])
    d = tool.definition(args)
    d.validate()  # every cell's config loads and validates
    assert len(d.cells) == 2 * len(ablation.VARIANTS) * 2 and d.experiment == "multiscene"
    cell = d.cells[len(ablation.VARIANTS) * 2 + 2]  # delayed_cue, alpha_gain_1, seed 0
    assert cell.labels == (("setting", "delayed_cue"), ("variant_choice", "alpha_gain_1"), ("seed", 0))
    assert {"env.multiscene.cue=delayed", "model.alpha_init_gain=1.0", "seed=0"} <= set(cell.overrides)
    for bad, says in [(["--variants", "default"], "--variants"), (["--variants", "default,nope"], "--variants"),
                      (["--settings", "nope"], "--settings"), (["--seeds", "0"], "--seeds"),
                      (["--alpha-episodes", "-1"], "--alpha-episodes")]:
        with pytest.raises(ConfigError, match=says):
            tool.parse_args(bad)


def test_collect_compares_each_variant_with_the_default_paired_by_seed(tmp_path, capsys):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    args = tool.parse_args(["--settings", "default", "--variants", "default,balance_0.1", "--seeds", "3",
                            "--tracking-uri", uri, "--alpha-episodes", "0"])
    tracker, parent = sweep.open_sweep(tool.definition(args))
    client = tracker.client
    truth = {}
    for i, (g, v, seed) in enumerate(args.cells):
        rid = client.create_run(tracker.exp_id, tags={"mlflow.parentRunId": parent, "sweep_cell": str(i)}).info.run_id
        for metric, _, _ in regime.MEASURES.values():
            for step in range(3):
                client.log_metric(rid, metric, float(step + seed + (0.5 if v == "balance_0.1" else 0.0)), step=step)
        client.set_terminated(rid, "FINISHED")
        truth[v, seed] = 1.0 + seed + (0.5 if v == "balance_0.1" else 0.0)  # the mean of steps 0..2
    result = ablation.collect(args.grid, client, children_by_cell(client, tracker.exp_id, parent, "FINISHED"), parent, 0)
    row = next(r for r in result["rows"] if r["variant"] == "balance_0.1")
    auc = row["vs_default"]["return_auc"]
    assert auc["pairs"] == 3 and np.isclose(auc["diff"], 0.5) and np.isclose(row["means"]["return_auc"], 2.5)
    assert row["vs_default"]["alpha_accuracy"] == {"pairs": 0}  # no checkpoints measured
    md = ablation.markdown(result)
    assert "| balance_0.1 (mean) | 2.5 |" in md and "Runs finished: 6 of 6" in md
    assert tool.main(["--settings", "default", "--variants", "default,balance_0.1", "--seeds", "3",
                      "--tracking-uri", uri, "--alpha-episodes", "0", "--collect", "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "ablation.md").read_text() == md
