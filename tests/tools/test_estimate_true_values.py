"""tools/estimate_true_values.py end to end on checkpoints of real tiny runs (multiscene, Procgen)."""
import json
import shutil

import mlflow
import numpy as np
import pytest

from src.config import load_config
from src.train import train
from tests.tiny import tiny_cfg
from tools import estimate_true_values as etv

# A short multiscene run: 12 updates of 16 envs x 32 steps (about 10 s); the policy is far from
# converged, which does not matter: both estimates target the values of this same policy.
MULTISCENE = ["env.num_envs=16", "algo.num_minibatches=4", "trainer.total_steps=6144", "eval.every_n_updates=0",
              "diagnostics.true_values=false", "diagnostics.kl=false", "diagnostics.clusters=false",
              "env.multiscene.num_scenes=24"]


@pytest.fixture(scope="module")
def multiscene_ckpt(tmp_path_factory, _mlflow_template):
    tmp = tmp_path_factory.mktemp("ms")
    shutil.copy(_mlflow_template, tmp / "mlflow.db")
    uri = f"sqlite:///{tmp}/mlflow.db"
    result = train(load_config("multiscene_baseline.yaml", MULTISCENE + [f"logger.tracking_uri={uri}",
                                                                          f"output_dir={tmp}/out"]))
    return result["checkpoint_dir"] / "last.ckpt", uri, result["run_id"]


def _load(path):
    data = np.load(path, allow_pickle=False)
    return {k: data[k] for k in data.files}, json.loads(str(data["meta"]))


def test_multiscene_matrix_against_monte_carlo_truth(multiscene_ckpt, tmp_path, capsys):
    ckpt, uri, source = multiscene_ckpt
    out = tmp_path / "v.npz"
    assert etv.main(["--checkpoint", str(ckpt), "--levels", "6", "--states", "30", "--method", "both",
                     "--rollouts", "4", "--finetune-envs", "16", "--finetune-steps", "48", "--out", str(out)]) == 0
    data, meta = _load(out)
    assert data["values"].shape == data["finetune_values"].shape == data["rollout_values"].shape == (6, 30)
    assert (data["values"] == data["finetune_values"]).all() and np.isfinite(data["rollout_values"]).all()
    assert data["levels"].shape == (6,) and len(set(data["levels"])) == 6 and data["levels"].max() < 24
    assert sorted(data["state_level"].tolist()) == sorted(np.repeat(data["levels"], 5).tolist())
    assert data["level_cluster"].tolist() == (data["levels"] % 3).tolist()
    assert meta["num_levels"] == 6 and meta["num_states"] == 30 and meta["source_run_id"] == source
    assert meta["env_family"] == "multiscene" and meta["designed_clusters"] == 3 and meta["reward_scale"] == 1.0

    # The paper's estimate on the state's own level against the Monte Carlo truth (the benchmark's
    # known values, exact in expectation). Rewards differ by scene through the background b_M, so
    # the truth spreads over ~1.7 units: the fine-tuned heads must explain most of that spread.
    # Measured: converged run (40k steps, N=64, K=256) noise-corrected rmse 0.086, MC stderr 0.062,
    # truth std 1.70 (ratio 0.05); this toy run 0.108, 0.103, 0.545 (ratio 0.20), correlation 0.96;
    # the common critic's noise-corrected rmse 0.32 and 0.21: per-level heads are the better estimate.
    own, common = meta["summary"]["finetune_own_level"], meta["summary"]["common_critic_own_level"]
    assert own["entries"] == 30 and own["mc_stderr"] > 0
    assert own["rmse_noise_corrected"] < 0.25 * own["truth_std"]
    assert own["correlation"] > 0.9
    assert own["rmse"] < common["rmse"]
    parts = meta["summary"]
    assert parts["finetune_all_entries"]["entries"] == 180
    assert parts["finetune_same_cluster_other_level"]["entries"] + parts["finetune_other_cluster"]["entries"] == 150

    printed = json.loads(capsys.readouterr().out)
    client = mlflow.MlflowClient(uri)
    run = client.get_run(printed["analysis_run_id"])
    assert run.info.status == "FINISHED" and run.data.tags["source_run_id"] == source
    assert run.data.tags["kind"] == "true_values"
    assert client.get_experiment(run.info.experiment_id).name == "analysis"
    assert {"v.npz", "summary.json", "values.png"} <= {a.path for a in client.list_artifacts(run.info.run_id)}
    assert run.data.metrics["finetune_own_level/rmse"] == pytest.approx(own["rmse"])


def test_refusals_write_nothing(multiscene_ckpt, tmp_path, capsys):
    ckpt, _, _ = multiscene_ckpt
    out = tmp_path / "v.npz"
    cases = [["--checkpoint", str(tmp_path / "missing.ckpt")],
             ["--checkpoint", str(ckpt), "--levels", "25"],   # the run trained on 24 scenes
             ["--checkpoint", str(ckpt), "--levels", "4", "--states", "2"],
             ["--checkpoint", str(ckpt), "--rollouts", "0"]]
    (tmp_path / "bad.ckpt").write_bytes(b"not a checkpoint")
    cases.append(["--checkpoint", str(tmp_path / "bad.ckpt")])
    for argv in cases:
        assert etv.main(argv + ["--out", str(out), "--no-log"]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), err
    out.write_bytes(b"keep")
    assert etv.main(["--checkpoint", str(ckpt), "--levels", "2", "--states", "2", "--out", str(out), "--no-log"]) == 2
    assert "--force" in capsys.readouterr().err and out.read_bytes() == b"keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.ckpt", "v.npz"]


@pytest.mark.slow  # ~25 s of Procgen rollouts; the multiscene test covers both methods against known values
def test_procgen_bossfight_both_methods(tmp_path, mlflow_uri):
    result = train(tiny_cfg(tmp_path, mlflow_uri, 1, "trainer.precision=32-true"))
    out = tmp_path / "pg.npz"
    assert etv.main(["--checkpoint", str(result["checkpoint_dir"] / "last.ckpt"), "--levels", "2", "--states", "4",
                     "--method", "both", "--rollouts", "2", "--finetune-envs", "8", "--finetune-steps", "32",
                     "--epochs", "5", "--max-start-step", "20", "--out", str(out)]) == 0
    data, meta = _load(out)
    assert data["values"].shape == (2, 4) and np.isfinite(data["values"]).all()
    assert meta["env_family"] == "procgen" and meta["game"] == "bossfight" and meta["reward_scale"] > 0
    # a Procgen snapshot carries its level: Monte Carlo values exist on the own-level entries only
    own = data["levels"][:, None] == data["state_level"][None, :]
    assert own.sum() == 4 and np.isfinite(data["rollout_values"][own]).all()
    assert np.isnan(data["rollout_values"][~own]).all() and (data["rollout_stderr"][own] >= 0).all()
    assert meta["summary"]["finetune_own_level"]["entries"] == 4
