"""tools/head_check.py on a real (tiny) multi-scene checkpoint: the written table and its refusals."""
import json

import mlflow
import pytest

from src.config import load_config
from src.errors import ConfigError
from src.train import train
from tools import head_check


def test_the_check_on_a_real_checkpoint_and_what_it_refuses(tmp_path, capsys):
    run = train(load_config("multiscene_dynamic.yaml", [
        "trainer.total_steps=1024", "eval.every_n_updates=0", "diagnostics.true_values=false",
        "logger.system_metrics_every_s=0", "eval.video_episodes=0", "diagnostics.frame_figures=false",
        f"logger.tracking_uri=sqlite:///{tmp_path}/mlflow.db", f"output_dir={tmp_path}/out"]))
    ckpt = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db").get_run(run["run_id"]).data.tags["checkpoint_dir"]
    ckpt = f"{ckpt}/last.ckpt"
    out = tmp_path / "check"
    assert head_check.main([ckpt, "--states", "16", "--rollouts", "1", "--restarts", "2", "--steps", "5",
                            "--out", str(out)]) == 0
    (result,) = json.loads((out / "head_check.json").read_text())
    assert result["setting"] == "default" and result["env_steps"] == 1024
    heads = result["check"]["true_value"]["heads"]
    assert set(heads) == {"linear", "dynamic", "dynamic_spread", "control", "oracle"} and len(heads["linear"]) == 2
    assert "accuracy" in heads["dynamic"][0] and "accuracy" not in heads["linear"][0]
    md = (out / "head_check.md").read_text()
    assert "## default (seed 0, 1024 env steps" in md and "| oracle |" in md
    for argv, says in [([str(tmp_path / "none.ckpt")], "no checkpoint file"), ([ckpt, "--states", "2"], "--states")]:
        with pytest.raises(ConfigError, match=says):
            head_check.parse_args(argv)
