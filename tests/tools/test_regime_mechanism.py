"""tools/regime_mechanism.py: the whole tool on a regime-map sweep with known histories and
contribution tables in a real MLflow store (the per-cluster summary: tests/analysis/test_mechanism.py)."""
import csv
import json
from pathlib import Path

import mlflow
import numpy as np
import pytest

from src import sweep
from src.analysis import mechanism, regime, trained_alpha
from src.errors import ConfigError
from tiny import tiny_multiscene_run
from tools import regime_map as rm
from tools import regime_mechanism as mech


def test_the_tool_reads_a_regime_map_sweep_and_writes_curves_and_clusters(tmp_path, monkeypatch):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    # a real checkpoint of a 2-cluster dynamic agent, which the seed-0 dynamic cell names as its own
    folder = str(tiny_multiscene_run(tmp_path, "env.multiscene.num_clusters=2"))
    map_args = rm.parse_args(["--settings", "clusters_2", "--seeds", "2", "--tracking-uri", uri])
    mlflow.MlflowClient(uri).create_experiment("multiscene", artifact_location=str(tmp_path / "artifacts"))
    tracker, parent = sweep.open_sweep(regime.sweep_definition(map_args.grid, uri=uri))
    client = tracker.client
    for i, (g, critic, seed) in enumerate(map_args.cells):
        rid = client.create_run(tracker.exp_id, tags={"mlflow.parentRunId": parent, "sweep_cell": str(i)}).info.run_id
        for step in (1024, 2048, 4096):
            for metric in mechanism.CURVES:
                client.log_metric(rid, metric, step / 1024 + (seed if critic == "dynamic" else 0), step=step)
            client.log_metric(rid, "diagnostics/confusion", 1.0 - step / 8192, step=step)
        if critic == "dynamic":  # 2 clusters: own bases on seed 0, one shared basis on seed 1
            table = tmp_path / str(i) / "contribution_final.csv"
            table.parent.mkdir()
            with open(table, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["level_seed", "episodes", "rho_0", "rho_1", "rho_2"])
                for m in range(8):
                    w.writerow([m, 3, 0.6 if (m % 2 == 0 or seed == 1) else 0.1, 0.1, 0.6 if m % 2 and seed == 0 else 0.1])
            client.log_artifact(rid, str(table), "diagnostics/per_level")
            if seed == 0:
                client.set_tag(rid, "checkpoint_dir", folder)
        client.set_terminated(rid, "FINISHED")
    # the default run, from a clone's root (here tmp_path): its outputs under outputs/, nothing under docs/
    monkeypatch.chdir(tmp_path)
    assert mech.main(["--grid", "clusters_2", "--seeds", "2", "--tracking-uri", uri,
                      "--reps", "50", "--alpha-episodes", "16"]) == 0
    docs = tmp_path / "outputs" / "regime_mechanism" / map_args.grid.key
    assert not (tmp_path / "docs").exists()
    assert sorted(p.name for p in docs.iterdir()) == ["mechanism_alpha.md", "mechanism_clusters_2.json",
                                                       "mechanism_clusters_2.md", "mechanism_clusters_2.png"]
    s = json.loads((docs / "mechanism_clusters_2.json").read_text())
    alpha = s["dynamic_runs"][0]["alpha"]
    want = trained_alpha.measure_checkpoint(Path(folder) / "last.ckpt", 16, seed=0)
    assert alpha["env_steps"] == 1024 and alpha["train"] == want["train"] and alpha["test"] == want["test"]
    assert alpha["train"]["steps"] == 32 * 16 and s["dynamic_runs"][1]["alpha"] is None  # seed 1: no checkpoint
    assert s["own_basis_counts"] == [2, 0] and s["num_clusters"] == 2
    assert [r["final_confusion"] for r in s["dynamic_runs"]] == [0.5, 0.5]
    ret = s["curves"]["charts/episode_return"]
    assert ret["baseline"]["n"] == 2 and np.isclose(ret["baseline"]["mean"][-1], 4.0)
    assert np.isclose(ret["dynamic"]["mean"][-1], 4.5)  # seeds 0 and 1: 4 + 0 and 4 + 1
    record = {"runs": [{"setting": "clusters_2", "critic": c, "seed": r["seed"], **r["measures"]}
                       for c, recs in mechanism.gather(client, tracker.children(parent, "FINISHED"), map_args.grid,
                                                       ["clusters_2"], 0)["clusters_2"].items() for r in recs]}
    dynamic_only = {i: runs for i, runs in tracker.children(parent, "FINISHED").items() if map_args.cells[i][1] == "dynamic"}
    alone = mechanism.gather(client, dynamic_only, map_args.grid, ["clusters_2"], 0)["clusters_2"]
    assert alone["baseline"] == [] and [r["seed"] for r in alone["dynamic"]] == [0, 1]  # the dynamic cells rerun alone
    with pytest.raises(ConfigError, match="setting clusters_2: no finished dynamic runs"):
        mechanism.gather(client, {}, map_args.grid, ["clusters_2"], 0)
    record["runs"][3]["return_auc"] += 0.5  # dynamic, seed 1: another run
    (tmp_path / "map.json").write_text(json.dumps(record))
    again, published = tmp_path / "again", tmp_path / "published"  # --out, and --docs: a copy of every output
    assert mech.main(["--grid", "clusters_2", "--seeds", "2", "--tracking-uri", uri, "--out", str(again),
                      "--docs", str(published), "--reps", "50",
                      "--alpha-episodes", "0", "--same-as", str(tmp_path / "map.json")]) == 0
    assert "3 of 4 runs have identical regime-map measures (largest difference 0.5)" in \
        (again / "mechanism_alpha.md").read_text()
    assert sorted(p.name for p in published.iterdir()) == sorted(p.name for p in again.iterdir())
    assert (published / "mechanism_alpha.md").read_text() == (again / "mechanism_alpha.md").read_text()
    with pytest.raises(ConfigError, match="--same-as .*: not a readable regime_map.json"):
        mech.parse_args(["--grid", "clusters_2", "--same-as", str(tmp_path / "nothere.json")])
    md = (docs / "mechanism_clusters_2.md").read_text()
    a = alpha["test"]
    assert f"| 0 | test | {a['steps']} | {a['accuracy']:.2f} | {a['largest_share']:.2f} | {a['nmi']:.2f} |" in md
    assert "| 1 | – | no checkpoint |" in md
    overview = (docs / "mechanism_alpha.md").read_text()
    own = int(alpha["train"]["own_basis"])
    assert f"| clusters_2 | 1 of 2 | {alpha['train']['accuracy']:.2f} / {alpha['test']['accuracy']:.2f} |" in overview
    assert overview.rstrip().splitlines()[-1].endswith(" | " + " / ".join("1" if k == own else "0" for k in range(3)) + " |")
    assert "| 0 | 2 | 0.75, 0.75 | 0.500 |" in md and "mean 1.00 of 2 over 2 runs (all 2 in 1 runs)" in md
    assert (docs / "mechanism_clusters_2.png").stat().st_size > 10_000
    with pytest.raises(ConfigError, match="no regime-map sweep"):
        mech.finished_runs(mech.parse_args(["--settings", "clusters_2", "--grid", "clusters_2", "--seeds", "3",
                                            "--tracking-uri", uri])[2], uri)
    with pytest.raises(ConfigError, match="--settings"):
        mech.parse_args(["--settings", "nope"])
