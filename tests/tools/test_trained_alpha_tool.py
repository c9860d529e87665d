"""tools/trained_alpha.py: a run folder's checkpoints in step order, each measured as the library
measures it, and the refusals."""
import json

import mlflow
import pytest

from src.analysis.trained_alpha import curve as curve_of, curve_markdown, measure_checkpoint
from src.errors import ConfigError
from src.run.checkpoints import load_checkpoint
from src.runtime.tracking import tracking_uri
from tiny import tiny_multiscene_run
from tools import trained_alpha


def trained_alpha_uri(checkpoint):
    cfg, _, ckpt = load_checkpoint(checkpoint)
    return ckpt["mlflow"].get("tracking_uri") or tracking_uri(cfg)


def test_every_checkpoint_of_a_run_folder_in_step_order(tmp_path, capsys):
    folder = str(tiny_multiscene_run(tmp_path, "trainer.total_steps=2048", "trainer.checkpoint_every_n_updates=1"))
    curve = tmp_path / "curve" / "budget.md"
    assert trained_alpha.main([folder, "--episodes", "8", "--out", str(tmp_path / "a.json"), "--curve", str(curve)]) == 0
    records = json.loads((tmp_path / "a.json").read_text())
    assert curve.read_text().startswith("test scenes:\n\n" + curve_markdown(curve_of(records), "test"))
    assert "train scenes:" in curve.read_text() and curve.with_suffix(".png").stat().st_size > 1000
    assert [r["env_steps"] for r in records] == [1024, 2048]
    client = mlflow.MlflowClient(trained_alpha_uri(records[-1]["checkpoint"]))
    run_id = load_checkpoint(records[-1]["checkpoint"])[2]["mlflow"]["run_id"]
    logged = [m for m in client.get_metric_history(run_id, "variance/prediction_error") if m.step <= 1024]
    assert records[0]["logged"]["pred_error"] == (max(logged, key=lambda m: m.step).value if logged else None)
    assert records[-1]["test"] == measure_checkpoint(records[-1]["checkpoint"], 8)["test"]
    assert capsys.readouterr().out.count("| test |") == 2
    (tmp_path / "empty").mkdir()
    for argv, says in [([str(tmp_path / "empty")], "no update"), ([str(tmp_path / "nope.ckpt")], "no such checkpoint"),
                       ([folder, "--curve", "c.txt"], "a .md file")]:
        with pytest.raises(ConfigError, match=says):
            trained_alpha.parse_args(argv)


def test_a_baseline_checkpoint_gets_the_probe_alone_and_a_dynamic_one_its_null(tmp_path, capsys):
    folder = tiny_multiscene_run(tmp_path / "b", "trainer.total_steps=1024", "model.critic=baseline")
    assert trained_alpha.main([str(folder), "--episodes", "8", "--out", str(tmp_path / "b.json")]) == 0
    rec, = json.loads((tmp_path / "b.json").read_text())
    assert rec["critic"] == "baseline" and set(rec["test"]) == {"steps", "probe"}
    out = capsys.readouterr().out
    assert "| baseline | 1024 | test |" in out and "| – |" in out


def test_a_regime_map_record_is_measured_through_its_runs_checkpoint_folders(tmp_path, capsys):
    folder = tiny_multiscene_run(tmp_path, "trainer.total_steps=2048", "trainer.checkpoint_every_n_updates=1")
    _, _, ckpt = load_checkpoint(folder / "last.ckpt")
    run_id, uri = ckpt["mlflow"]["run_id"], trained_alpha_uri(folder / "last.ckpt")
    record = tmp_path / "regime_map.json"
    record.write_text(json.dumps({"runs": [{"run_id": run_id, "critic": "dynamic"},
                                           {"run_id": None, "critic": "baseline"}]}))  # unfinished: left out
    assert trained_alpha.record_checkpoints(record, uri) == [folder]
    assert trained_alpha.main(["--record", str(record), "--tracking-uri", uri, "--episodes", "8",
                               "--out", str(tmp_path / "r.json")]) == 0
    assert [r["env_steps"] for r in json.loads((tmp_path / "r.json").read_text())] == [1024, 2048]
    for argv, says in [(["--record", str(record), "--tracking-uri", f"sqlite:///{tmp_path}/none/mlflow.db"], "does not exist"),
                       (["--record", str(record), str(folder)], "not both")]:
        with pytest.raises(ConfigError, match=says):
            trained_alpha.parse_args(argv)
    assert not (tmp_path / "none").exists()
