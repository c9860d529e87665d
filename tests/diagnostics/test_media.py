"""Videos, frame figures and system metrics in real runs: the real Trainer and an sqlite MLflow store."""
import json
import threading

import mlflow
import pytest
from PIL import Image

from src.errors import ConfigError
from src.config import load_config
from src.train import train
from tiny import fresh_store

RUN = ["trainer.total_steps=2048", "env.num_envs=8", "algo.num_steps=64", "algo.num_minibatches=2",
       "algo.update_epochs=1", "eval.every_n_updates=2", "eval.num_episodes=8", "eval.num_envs=8",
       "diagnostics.true_values=false", "eval.video_size=64", "diagnostics.frame_levels=3",
       "diagnostics.frame_k=2", "logger.system_metrics_every_s=1"]


def _train(tmp_path, critic, *extra):
    uri = fresh_store(tmp_path)
    cfg = load_config(f"multiscene_{critic}.yaml", RUN + [f"logger.tracking_uri={uri}", f"output_dir={tmp_path}/out",
                                                          *extra])
    run_id = train(cfg)["run_id"]
    return mlflow.MlflowClient(uri), run_id


def _files(client, run_id, path=None):
    out = []
    for a in client.list_artifacts(run_id, path):
        out.extend(_files(client, run_id, a.path) if a.is_dir else [a.path])
    return out


def test_a_dynamic_run_logs_videos_frame_figures_and_system_metrics(tmp_path):
    client, run_id = _train(tmp_path, "dynamic", "eval.video_every_n_evals=1")
    files = _files(client, run_id)
    videos = sorted(f for f in files if f.startswith("videos/"))
    # 4 updates, evaluations after update 2 (periodic: index 1 == video_every_n_evals) and at the end
    assert {f.split("/")[1] for f in videos} == {"update00001", "final"}
    final = [f for f in videos if f.startswith("videos/final/")]
    assert sorted(f.rsplit("/", 1)[1].split("_level")[0] + "." + f.rsplit(".", 1)[1] for f in final) == sorted(
        f"{split}_episode{k}{ext}" for split in ("train", "test") for k in (0, 1) for ext in (".json", ".gif"))
    for gif in (f for f in final if f.endswith(".gif")):
        local = client.download_artifacts(run_id, gif, str(tmp_path))
        numbers = json.load(open(client.download_artifacts(run_id, gif[:-4] + ".json", str(tmp_path))))
        frames = Image.open(local)
        assert frames.n_frames == numbers["length"] == len(numbers["value"]) == len(numbers["alpha"]) == 16
        assert frames.size == (64, 64 + 88)
    assert {"figures/confusion_frames_final.png", "figures/contribution_frames_final.png"} <= set(files)
    metrics = client.get_run(run_id).data.metrics
    assert metrics["eval/video_seconds_per_episode"] > 0 and metrics["eval/video_frames"] == 4 * 16
    assert {"system/cpu_utilization_percentage", "system/system_memory_usage_megabytes"} <= set(metrics)
    assert not [t for t in threading.enumerate() if "SystemMetrics" in type(t).__name__ + t.name]


def test_recording_switched_off_logs_no_video_and_a_baseline_no_frame_figure(tmp_path):
    client, run_id = _train(tmp_path, "baseline", "eval.video_episodes=0", "logger.system_metrics_every_s=0")
    files = _files(client, run_id)
    assert not [f for f in files if f.startswith("videos/") or "_frames_" in f]
    metrics = client.get_run(run_id).data.metrics
    assert "eval/video_seconds_per_episode" not in metrics and not [m for m in metrics if m.startswith("system/")]


@pytest.mark.parametrize("override, fragment", [
    ("eval.video_episodes=-1", "eval.video_episodes=-1 must be >= 0"),
    ("eval.video_every_n_evals=-2", "eval.video_every_n_evals=-2 must be >= 0"),
    ("eval.video_size=8", "eval.video_size=8 must lie in 64..1024"),
    ("eval.video_fps=0", "eval.video_fps=0"),
    ("diagnostics.frame_levels=0", "diagnostics.frame_levels=0 must be > 0"),
    ("logger.system_metrics_every_s=-1", "logger.system_metrics_every_s=-1"),
])
def test_bad_recording_settings_are_one_line_errors(override, fragment):
    with pytest.raises(ConfigError) as err:
        load_config("multiscene_dynamic.yaml", [override])
    assert fragment in str(err.value) and "\n" not in str(err.value)
