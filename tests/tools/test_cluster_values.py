"""tools/cluster_values.py: the AIC choice on synthetic values with a known number of clusters,
the figures and JSON, MLflow records, --write-config, refusals."""
import json

import mlflow
import numpy as np
import pytest

from src.config import load_config
from tools import cluster_values


def synthetic_values(clusters, levels_per_cluster=100, states=200, seed=0):
    """[N, K] values with the multiscene benchmark's structure (src/envs/multiscene.py): a scene's
    background reward b_M = 0.1 (k - (C-1)/2) + 0.015 z_M is paid every remaining step, so
    V(s_k, M) = b_M D(t_k) + g_k, D(t) = sum of gamma^i over the steps left; plus 0.05 estimation
    noise per entry (about the fine-tuning error measured on the benchmark)."""
    rng = np.random.default_rng(seed)
    N = clusters * levels_per_cluster
    k = np.arange(N) % clusters
    b = 0.1 * (k - (clusters - 1) / 2) + 0.015 * rng.standard_normal(N)
    steps_left = 16 - rng.integers(0, 16, states)
    D = (1 - 0.95 ** steps_left) / (1 - 0.95)
    return b[:, None] * D[None] + rng.uniform(0, 3, states)[None] + 0.05 * rng.standard_normal((N, states))


def _write(path, values, **meta):
    np.savez(path, values=values, meta=json.dumps({"game": "multiscene", "source_run_id": "abc", **meta}))
    return path


@pytest.mark.parametrize("clusters", [2, 4])
def test_aic_finds_the_known_number_of_clusters(tmp_path, mlflow_uri, clusters, capsys):
    # 100 levels per cluster, clusters 6.7 within-cluster std apart (the benchmark's design). With
    # about 20 levels per cluster the AIC over-estimates C (e.g. 4-6 for 3 clusters, N=64; see
    # docs/analysis.md): AIC is not a consistent criterion.
    values = _write(tmp_path / "v.npz", synthetic_values(clusters), designed_clusters=clusters,
                    source_tracking_uri=mlflow_uri)
    out = tmp_path / "out"
    assert cluster_values.main(["--values", str(values), "--out", str(out), "--n-init", "3"]) == 0
    printed = capsys.readouterr().out
    assert f"best C = {clusters} " in printed
    summary = json.loads((out / "clusters.json").read_text())[0]
    assert summary["best"] == clusters and summary["components"] == list(range(1, 11))
    assert int(np.argmin(summary["aic"])) + 1 == clusters and summary["pca_dims"] >= 1
    assert len(summary["plotted_states"]) == 4 and len(summary["per_state_components"]) == 50
    for name in ("aic.png", "states_gmm.png"):
        assert (out / name).stat().st_size > 10_000
    assert not [p for p in out.iterdir() if p.name.startswith(".")]

    client = mlflow.MlflowClient(mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("analysis").experiment_id])
    assert run.data.tags["kind"] == "clusters" and run.data.tags["source_run_id"] == "abc"
    assert run.data.metrics["best_num_components"] == clusters
    assert {"aic.png", "states_gmm.png", "clusters.json"} <= {a.path for a in client.list_artifacts(run.info.run_id)}
    history = client.get_metric_history(run.info.run_id, "aic_per_level")
    assert sorted(m.step for m in history) == list(range(1, 11))


def test_write_config_sets_num_basis_and_refuses_to_overwrite(tmp_path, capsys):
    values = _write(tmp_path / "v.npz", synthetic_values(3, levels_per_cluster=60, states=50))
    target = tmp_path / "cfgs" / "ms_nb.yaml"
    argv = ["--values", str(values), "--out", str(tmp_path / "out"), "--no-log", "--n-init", "2",
            "--write-config", str(target), "--base", "multiscene_dynamic.yaml"]
    assert cluster_values.main(argv) == 0
    best = json.loads((tmp_path / "out" / "clusters.json").read_text())[0]["best"]
    cfg = load_config(str(target))
    assert cfg.model.num_basis == best and cfg.model.critic == "dynamic" and cfg.env.name == "multiscene"
    assert "_base_:" in target.read_text()
    capsys.readouterr()
    target.write_text("# mine\n")
    assert cluster_values.main(argv) == 2
    assert "--force" in capsys.readouterr().err and target.read_text() == "# mine\n"
    assert cluster_values.main(argv + ["--force"]) == 0 and load_config(str(target)).model.num_basis == best


def test_refusals(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    nan = _write(tmp_path / "nan.npz", np.full((4, 5), np.nan))
    flat = _write(tmp_path / "flat.npz", np.zeros(5))
    np.savez(tmp_path / "other.npz", x=np.zeros((3, 3)))
    good = _write(tmp_path / "good.npz", np.random.default_rng(0).normal(size=(20, 6)))
    for argv in (["--values", str(tmp_path / "missing.npz")], ["--values", str(bad)], ["--values", str(nan)],
                 ["--values", str(flat)], ["--values", str(tmp_path / "other.npz")],
                 ["--values", str(good), "--pca-variance", "1.5"], ["--values", str(good), "--key", "nope"],
                 ["--values", str(good), str(good), "--write-config", str(tmp_path / "x.yaml")]):
        assert cluster_values.main(argv + ["--no-log", "--out", str(tmp_path / "out")]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), err
    assert not (tmp_path / "out").exists() and not (tmp_path / "x.yaml").exists()
