"""Shared test setup.

* Make the repository root importable (``import src``) however pytest is launched, and the
  shared test helpers in tests/ (tiny.py, nav_tiny.py, coded_envs.py) from any test folder.
* One intra-op thread: the tests use tiny tensors, and with a busy machine torch's thread pool
  makes a 5 ms forward take 0.5 s (spin-waiting threads competing for the cores).
"""
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
for path in (ROOT, ROOT / "tests"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

torch.set_num_threads(1)


import shutil  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def _mlflow_template(tmp_path_factory):
    """An empty MLflow sqlite store, made once: creating the tables (alembic) takes seconds."""
    import mlflow

    path = tmp_path_factory.mktemp("mlflow_template") / "mlflow.db"
    mlflow.MlflowClient(f"sqlite:///{path}").search_experiments()
    return path


@pytest.fixture
def mlflow_uri(tmp_path, _mlflow_template):
    """A fresh, empty MLflow store for one test: sqlite:///<tmp_path>/mlflow.db."""
    shutil.copy(_mlflow_template, tmp_path / "mlflow.db")
    return f"sqlite:///{tmp_path}/mlflow.db"
