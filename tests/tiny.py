"""Tiny real-Procgen runs for the reliability tests: bossfight (short episodes), 128 env steps an update."""
from __future__ import annotations

import sqlite3
from pathlib import Path

from src.config import load_config

CONFIG = "bossfight_dynamic.yaml"
STEPS_PER_UPDATE = 4 * 32
TINY = ["env.num_envs=4", "algo.num_steps=32", "algo.num_minibatches=2", "algo.update_epochs=1",
        "eval.every_n_updates=0", "trainer.progress_bar=false", "trainer.checkpoint_every_n_updates=1",
        "trainer.torch_threads=1",  # subprocesses too: a busy machine makes thread pools spin
        "diagnostics.kl=false", "diagnostics.advantage_variance=false", "diagnostics.clusters=false"]


def tiny_overrides(tmp_path: Path, uri: str, updates: int, *extra: str) -> list:
    return TINY + [f"trainer.total_steps={updates * STEPS_PER_UPDATE}", f"logger.tracking_uri={uri}",
                   f"output_dir={tmp_path}/out", *extra]


def tiny_cfg(tmp_path: Path, uri: str, updates: int, *extra: str):
    return load_config(CONFIG, tiny_overrides(tmp_path, uri, updates, *extra))


_TEMPLATE: list = []


def fresh_store(folder: Path) -> str:
    """sqlite:///<folder>/mlflow.db, an empty MLflow store copied from one made once per process
    (creating the tables runs MLflow's migrations: seconds per store). conftest's `mlflow_uri`
    fixture does the same for tests that take fixtures."""
    import shutil
    import tempfile

    if not _TEMPLATE:
        import mlflow

        path = Path(tempfile.mkdtemp(prefix="mlflow_template_")) / "mlflow.db"
        mlflow.MlflowClient(f"sqlite:///{path}").search_experiments()
        _TEMPLATE.append(path)
    Path(folder).mkdir(parents=True, exist_ok=True)
    shutil.copy(_TEMPLATE[0], Path(folder) / "mlflow.db")
    return f"sqlite:///{folder}/mlflow.db"


def db_path(uri: str) -> Path:
    return Path(uri[len("sqlite:///"):])


def count_runs(uri: str) -> int:
    with sqlite3.connect(db_path(uri)) as con:
        return con.execute("SELECT COUNT(*) FROM runs").fetchone()[0]


def metric_steps(uri: str, key: str = "losses/policy") -> list:
    """Steps of a metric's history in the store's only run (read with sqlite3: no MLflow import)."""
    with sqlite3.connect(db_path(uri)) as con:
        return [r[0] for r in con.execute("SELECT step FROM metrics WHERE key = ? ORDER BY step, timestamp", (key,))]


def snapshot(folder: Path) -> dict:
    """name -> (bytes, mtime_ns) of every file under `folder`, to prove nothing was overwritten."""
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def tiny_multiscene_run(tmp_path: Path, *extra: str) -> Path:
    """A real multi-scene dynamic run of 1,024 env steps (no evaluation, true values or media) in
    its own store under `tmp_path`; its checkpoint folder."""
    import mlflow

    from src.train import train

    uri = fresh_store(tmp_path / "tiny_store")
    run = train(load_config("multiscene_dynamic.yaml", [
        "trainer.total_steps=1024", "eval.every_n_updates=0", "diagnostics.true_values=false",
        "logger.system_metrics_every_s=0", "eval.video_episodes=0", "diagnostics.frame_figures=false",
        f"logger.tracking_uri={uri}", f"output_dir={tmp_path}/tiny_out", *extra]))
    return Path(mlflow.MlflowClient(uri).get_run(run["run_id"]).data.tags["checkpoint_dir"])
