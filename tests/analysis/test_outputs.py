"""src/analysis/outputs.py: a figure written; files logged to a real MLflow run and copied."""
from __future__ import annotations

import mlflow

from src.analysis.outputs import publish, save_figure
from src.runtime.figures import subplots


def test_a_figure_is_written_and_files_reach_the_run_and_the_docs(tmp_path):
    fig, ax = subplots()
    ax.plot([0, 1], [1, 0])
    path = save_figure(fig, tmp_path / "f.png")
    assert path.stat().st_size > 1000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (tmp_path / "t.md").write_text("| a |\n")
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/m.db")
    rid = client.create_run(client.create_experiment("e", artifact_location=str(tmp_path / "art"))).info.run_id
    publish([path, tmp_path / "t.md"], client, rid, "tables", copy_to=tmp_path / "docs")
    assert {a.path for a in client.list_artifacts(rid, "tables")} == {"tables/f.png", "tables/t.md"}
    assert (tmp_path / "docs" / "t.md").read_text() == "| a |\n" and (tmp_path / "docs" / "f.png").exists()
    publish([tmp_path / "t.md"], copy_to=tmp_path / "only_docs")  # no run: copied only
    assert (tmp_path / "only_docs" / "t.md").exists()
