"""Writing an analysis's outputs, once for every tool: a figure saved, and the files of a
result logged to its MLflow run and copied where the docs keep them."""
from __future__ import annotations

import shutil
from pathlib import Path


def save_figure(fig, path: Path, dpi: int = 120, tight: bool = True) -> Path:
    """`fig` (a matplotlib Figure, e.g. from src.runtime.figures.subplots) written to `path`."""
    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    return Path(path)


def publish(files, client=None, run_id: str | None = None, artifact_path: str | None = None,
            copy_to: Path | None = None) -> None:
    """Each of `files` logged as an artifact of MLflow run `run_id` (under `artifact_path`) when a
    client is given, and copied into `copy_to` when given."""
    if copy_to is not None:
        Path(copy_to).mkdir(parents=True, exist_ok=True)
    for f in files:
        if client is not None:
            client.log_artifact(run_id, str(f), artifact_path)
        if copy_to is not None:
            shutil.copy(f, Path(copy_to) / Path(f).name)
