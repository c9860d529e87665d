"""MLflow tracking through Lightning's MLFlowLogger: sqlite store, one experiment per game."""
from __future__ import annotations

import fcntl
import os
import sqlite3
import time
from contextlib import contextmanager
from typing import TYPE_CHECKING
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from src.errors import ConfigError
from src.config.families import family_spec
from src.config.schema import flat_tags
from src.runtime.mlflow_view import write_headline_view

if TYPE_CHECKING:
    from lightning.pytorch.loggers import MLFlowLogger

DEFAULT_TRACKING_URI = "sqlite:///mlruns/mlflow.db"


def tracking_uri(cfg: DictConfig | None = None) -> str:
    """Config first, then $MLFLOW_TRACKING_URI, then the project's sqlite store under mlruns/."""
    if cfg is not None and cfg.logger.tracking_uri:
        return cfg.logger.tracking_uri
    return os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI


def sqlite_path(uri: str) -> Path | None:
    """The database file of a sqlite:/// store; None for any other store."""
    return Path(uri[len("sqlite:///"):]) if uri.startswith("sqlite:///") else None


def artifact_location(cfg: DictConfig, uri: str) -> str | None:
    if cfg.logger.artifact_location:
        return cfg.logger.artifact_location
    if (db := sqlite_path(uri)) is not None:
        # Keep artifacts beside the sqlite file (mlruns/artifacts for the default store).
        return (db.parent / "artifacts").resolve().as_uri()
    return None  # a tracking server decides


def prepare_store(uri: str) -> None:
    if (db := sqlite_path(uri)) is not None:
        db.parent.mkdir(parents=True, exist_ok=True)


def store_exists(uri: str) -> bool:
    """False only for a sqlite store whose file is not there (opening it would create an empty one)."""
    db = sqlite_path(uri)
    return db is None or db.exists()


@contextmanager
def store_lock(uri: str):
    """Hold an exclusive lock (flock) on a sqlite store's folder, created if need be, while the block
    creates the store's tables, an experiment or a run. MLflow checks, then creates each; two runs started
    at once on a fresh store race ('table experiments already exists'). Other stores: no lock."""
    prepare_store(uri)
    if (db := sqlite_path(uri)) is None:
        yield
        return
    fd = os.open(db.parent, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def experiment_name(cfg: DictConfig) -> str:
    return cfg.logger.experiment or cfg.env.game


def run_tags(cfg: DictConfig) -> dict:
    tags = {"variant": cfg.model.critic, "env": cfg.env.game, "env_family": cfg.env.name,
            "algo": cfg.algo.name, "seed": str(cfg.seed),
            "memory": "lstm" if cfg.model.recurrent else "feedforward"}
    tags.update({k: str(v) for k, v in flat_tags(cfg.logger.tags).items()})
    return tags


def flat_params(cfg: DictConfig) -> dict:
    """The full resolved config as dotted keys, e.g. {'env.num_levels': 500}."""
    out = {}

    def walk(node, prefix):
        for key, value in node.items():
            name = f"{prefix}{key}"
            if isinstance(value, dict):
                walk(value, name + ".")
            else:
                out[name] = value

    walk(OmegaConf.to_container(cfg, resolve=True), "")
    return out


class TrackingError(ConfigError):
    """The MLflow tracking store cannot be reached or written; one line naming the URI."""


@contextmanager
def _http_limits(timeout: int):
    """Short timeouts and no retries (MLflow's defaults retry for minutes)."""
    names = {"MLFLOW_HTTP_REQUEST_TIMEOUT": str(timeout), "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0"}
    saved = {k: os.environ.get(k) for k in names}
    os.environ.update(names)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _check_folder(uri: str, folder: Path) -> None:
    """`folder` exists as a writable folder, or its nearest existing ancestor lets us create it."""
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise TrackingError(f"MLflow tracking store {uri}: cannot write to {folder} ({probe} is not a writable folder)")


def _check_sqlite(uri: str, path: Path) -> None:
    if not path.exists():
        return _check_folder(uri, path.parent)
    if not path.is_file() or not os.access(path, os.R_OK | os.W_OK):
        raise TrackingError(f"MLflow tracking store {uri}: {path} is not a readable and writable file")
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as con:
            con.execute("PRAGMA schema_version").fetchone()
    except sqlite3.Error as exc:
        raise TrackingError(f"MLflow tracking store {uri}: {path} is not an sqlite database ({exc})") from None


def check_tracking_uri(uri: str, timeout: int = 5) -> None:
    """Fail fast if the tracking store cannot be used: before any run is created, not hours later.

    sqlite stores: the folder can be created and written (an existing sqlite file must be a database);
    file stores: refused as MLflow 3 refuses them, unless MLFLOW_ALLOW_FILE_STORE=true; servers (http, https, databricks, database URIs): one short request, no retries.
    """
    if (db := sqlite_path(uri)) is not None:
        return _check_sqlite(uri, db)
    if uri.startswith("file:") or "://" not in uri:
        folder = uri[len("file://"):] if uri.startswith("file://") else uri.removeprefix("file:")
        if os.environ.get("MLFLOW_ALLOW_FILE_STORE", "").lower() not in ("true", "1"):
            raise TrackingError(f"MLflow tracking store {uri}: MLflow 3 refuses file stores (MLFLOW_ALLOW_FILE_STORE=true "
                                f"allows one); use sqlite:///{Path(folder).as_posix().rstrip('/') or '.'}/mlflow.db")
        return _check_folder(uri, Path(folder))
    from mlflow.tracking import MlflowClient  # lazy: mlflow loads ~3 s; src.train imports this module before the config is checked

    try:
        with _http_limits(timeout):
            MlflowClient(uri).search_experiments(max_results=1)
    except Exception as exc:
        reason = " ".join(str(exc).split())
        for marker in ("Connection refused", "Name or service not known", "timed out", "Failed to resolve"):
            if marker in reason:
                reason = marker.lower()
                break
        raise TrackingError(f"MLflow tracking server {uri} cannot be reached: {reason[:200]}") from None


def make_logger(cfg: DictConfig, run_id: str | None = None, uri: str | None = None) -> "MLFlowLogger":
    """A logger for a new run of `cfg`, or one that reopens `run_id` (a resume): an MLFlowLogger
    that also tells the progress bar what it logs (src/runtime/progress.py)."""
    from src.runtime.progress import RunLogger  # heavy (Lightning): imported only when a run starts

    uri = uri or tracking_uri(cfg)
    run_name = cfg.logger.run_name or default_run_name(cfg)
    with store_lock(uri):
        logger = RunLogger(experiment_name=experiment_name(cfg), run_name=run_name, tracking_uri=uri,
                           tags=run_tags(cfg), artifact_location=artifact_location(cfg, uri), run_id=run_id)
        logger.experiment  # noqa: B018 -- the store's tables, the experiment and the run are made here, under the lock
    return logger


def default_run_name(cfg: DictConfig, now: float | None = None) -> str:
    """<game>_<critic>[_<algo> on navigation]_s<seed>_<MMDD-HHMMSS>: the critic and seed readable in
    MLflow's runs list, and two runs of one config told apart by their start time."""
    algo = f"_{cfg.algo.name}" if family_spec(cfg).run_name_algo else ""
    stamp = time.strftime("%m%d-%H%M%S", time.localtime(now))
    return f"{cfg.env.game}_{cfg.model.critic}{algo}_s{cfg.seed}_{stamp}"


def log_config(logger: "MLFlowLogger", cfg: DictConfig) -> None:
    """Params are the whole resolved config; the YAML itself is kept as an artifact; the experiment
    gets its headline runs view (src/runtime/mlflow_view.py)."""
    logger.log_hyperparams(flat_params(cfg))
    logger.experiment.log_text(logger.run_id, OmegaConf.to_yaml(cfg, resolve=True), "config.yaml")
    write_headline_view(logger.experiment, logger.experiment_id, cfg.env.name)


@contextmanager
def tool_run(uri: str, experiment: str, run_name: str, tags: dict):
    """A new MLflow run for an analysis tool's outputs: yields (client, run_id); the run ends
    FINISHED when the block completes and FAILED on any error (which is re-raised)."""
    import mlflow  # lazy, as in check_tracking_uri

    with store_lock(uri):
        client = mlflow.MlflowClient(uri)
        found = client.get_experiment_by_name(experiment)
        experiment_id = found.experiment_id if found else client.create_experiment(experiment)
        run_id = client.create_run(experiment_id, run_name=run_name, tags=tags).info.run_id
    try:
        yield client, run_id
    except BaseException:
        client.set_terminated(run_id, "FAILED")
        raise
    client.set_terminated(run_id, "FINISHED")

