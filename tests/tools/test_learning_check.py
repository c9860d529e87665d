"""tools/benchmarks/learning_check.py: both sides put on one footing, the table's numbers by hand."""
from __future__ import annotations

import json

import mlflow
import numpy as np
import pytest

from src.stats import mean_ci
from tools.benchmarks import learning_check as lc


SHAPE = {"env.num_levels": "0", "env.distribution_mode": "easy", "env.num_envs": "64", "algo.num_steps": "256"}


def test_episodes_are_averaged_per_update_of_16384_env_steps():
    steps = np.array([100, 16384, 16385, 20000, 40000, 49152])
    returns = np.array([1.0, 3.0, 5.0, 7.0, 2.0, 4.0])
    x, y = lc.per_update(steps, returns)
    assert x.tolist() == [16384, 32768, 49152]
    assert y.tolist() == [2.0, 6.0, 3.0]  # an episode ending at the update's last step counts in it
    m = lc.last_tenth(np.arange(1, 21) * 16384.0, np.arange(20.0))
    assert m == mean_ci([18.0, 19.0])  # the updates past 90% of the run's env steps


def test_the_figure_and_table_read_the_reference_csv_and_the_projects_mlflow_runs(tmp_path, mlflow_uri):
    """... and the JSON they write redraws the same table without the stores (a fresh clone has no MLflow store)."""
    ref = tmp_path / "cleanrl" / "seed1"
    ref.mkdir(parents=True)
    rows = [(16384 * k + 64 * j, float(k)) for k in range(10) for j in (1, 2)]
    np.savetxt(ref / "returns.csv", rows, delimiter=",", header="env_step,episodic_return", comments="")
    (ref / "meta.json").write_text(json.dumps({"seed": 1, "steps": 170000, "wall_seconds": 3600.0}))  # 10 updates: 163,840
    client = mlflow.MlflowClient(mlflow_uri)
    exp = client.create_experiment("starpilot")
    for recurrent, critic, status in (("False", "baseline", "FINISHED"), ("True", "dynamic", "RUNNING")):
        run = client.create_run(exp)
        for k, v in {**SHAPE, "model.recurrent": recurrent, "model.critic": critic, "seed": "0"}.items():
            client.log_param(run.info.run_id, k, v)
        for k in range(1, 11):
            client.log_metric(run.info.run_id, "charts/episode_return", 2.0 * k, step=16384 * k)
            client.log_metric(run.info.run_id, "charts/env_steps", 16384 * k, step=16384 * k)
        client.log_metric(run.info.run_id, "eval/train_levels/episode_return", 11.5, step=163840)
        client.log_metric(run.info.run_id, "eval/test_levels/episode_return", 10.25, step=163840)
        if status != "RUNNING":
            client.set_terminated(run.info.run_id, status)
    for changed in ({"env.num_levels": "500"}, {"env.num_envs": "2"}):  # another setting; a tiny check's run
        other = client.create_run(exp)
        for k, v in {**SHAPE, "model.recurrent": "False", "model.critic": "control", "seed": "0", **changed}.items():
            client.log_param(other.info.run_id, k, v)
        client.log_metric(other.info.run_id, "charts/episode_return", 99.0, step=64)
    untrained = tmp_path / "untrained.json"
    untrained.write_text(json.dumps({"metrics": {"eval/train_levels/episode_return": 1.75,
                                                 "eval/test_levels/episode_return": 1.5}}))
    assert lc.main(["figure", "--tracking-uri", mlflow_uri, "--untrained", str(untrained), "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "learning_check.json").read_text())
    assert record["untrained"] == 1.75
    labels = [r["label"] for r in record["runs"]]
    assert labels == ["cleanrl ppo_procgen, seed 1", "project feed-forward, seed 0", "project LSTM (RL²) dynamic, seed 0"]
    ref_row, ff_row = record["runs"][0], record["runs"][1]
    # cleanrl: episodes at k*16384+64 and +128 fall in update k+1, whose mean is k; the last update past 90%: k = 9
    assert ref_row["last_tenth"][0] == pytest.approx(9.0)
    assert ref_row["steps"] == 163840  # the env steps it trained, not the --total-timesteps asked for
    assert ff_row["last_tenth"][0] == pytest.approx(20.0) and ff_row["eval_train"] == 11.5 and ff_row["steps"] == 163840
    assert record["runs"][2]["eval_train"] is None  # a run in progress: its last periodic evaluation is not a final one
    table = (tmp_path / "learning_check.md").read_text()
    assert "| project feed-forward, seed 0 | 163,840 | 20.00 (no interval: 1 update) | 11.50 | 10.25 |" in table
    assert "| project LSTM (RL²) dynamic, seed 0 | 163,840 (unfinished) | 20.00 (no interval: 1 update) | — | — |" in table
    assert (tmp_path / "learning_check.png").stat().st_size > 10_000
    assert record["runs"][0]["y"] == [float(k) for k in range(10)]  # the per-update curve, for --record
    assert lc.main(["figure", "--record", str(tmp_path / "learning_check.json"), "--out", str(tmp_path / "redrawn")]) == 0
    for name in ("learning_check.md", "learning_check.json"):
        assert (tmp_path / "redrawn" / name).read_text() == (tmp_path / name).read_text()


def test_merge_puts_a_stored_run_in_place_of_the_records_line_of_its_label_and_adds_the_rest(tmp_path, mlflow_uri, capsys):
    """A record of two runs (one unfinished), and a store holding a finished run of the unfinished one's
    label and a run the record lacks; with no store at all, the record alone."""
    x = [16384.0 * k for k in range(1, 11)]
    line = lambda label, y, status: {"label": label, "x": x, "y": [y] * 10, "reference": False,  # noqa: E731
                                     "status": status, "steps": 163840, "wall_seconds": 7200.0}
    record = tmp_path / "record.json"
    record.write_text(json.dumps({"untrained": 1.25, "runs": [line("project feed-forward, seed 0", 4.0, "FINISHED"),
                                                              line("project LSTM (RL²) baseline, seed 0", 2.0, "RUNNING")]}))
    client = mlflow.MlflowClient(mlflow_uri)
    exp = client.create_experiment("starpilot")
    for critic, value in (("baseline", 3.0), ("dynamic", 5.0)):
        run = client.create_run(exp)
        for k, v in {**SHAPE, "model.recurrent": "True", "model.critic": critic, "seed": "0"}.items():
            client.log_param(run.info.run_id, k, v)
        for k in range(1, 21):
            client.log_metric(run.info.run_id, "charts/episode_return", value, step=16384 * k)
            client.log_metric(run.info.run_id, "charts/env_steps", 16384 * k, step=16384 * k)
        client.set_terminated(run.info.run_id, "FINISHED")
    assert lc.main(["figure", "--merge", str(record), "--tracking-uri", mlflow_uri, "--out", str(tmp_path / "m")]) == 0
    runs = json.loads((tmp_path / "m" / "learning_check.json").read_text())["runs"]
    assert [(r["label"], r["steps"], r["last_tenth"][0], r["status"]) for r in runs] == [
        ("project feed-forward, seed 0", 163840, 4.0, "FINISHED"),
        ("project LSTM (RL²) baseline, seed 0", 327680, 3.0, "FINISHED"),  # the stored run, in the record's place
        ("project LSTM (RL²) dynamic, seed 0", 327680, 5.0, "FINISHED")]
    assert "2 run(s)" in capsys.readouterr().out
    untrained = tmp_path / "untrained.json"
    untrained.write_text(json.dumps({"metrics": {"eval/train_levels/episode_return": 1.75}}))
    none = f"sqlite:///{tmp_path / 'no_store.db'}"
    assert lc.main(["figure", "--merge", str(record), "--tracking-uri", none, "--untrained", str(untrained),
                    "--out", str(tmp_path / "r")]) == 0
    alone = json.loads((tmp_path / "r" / "learning_check.json").read_text())
    assert alone["untrained"] == 1.75 and [r["y"][0] for r in alone["runs"]] == [4.0, 2.0]
    assert not (tmp_path / "no_store.db").exists()  # a missing store is read as empty, not created


def test_nothing_to_plot_a_missing_reference_venv_and_a_bad_record_are_one_line_errors(tmp_path, mlflow_uri, capsys):
    assert lc.main(["figure", "--tracking-uri", mlflow_uri, "--out", str(tmp_path)]) == 2
    assert lc.main(["cleanrl", "--seed", "0", "--venv", str(tmp_path / "none"), "--out", str(tmp_path)]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"runs": [{"label": "a"}]}))  # no per-update curve
    assert lc.main(["figure", "--record", str(bad), "--out", str(tmp_path / "x")]) == 2
    with pytest.raises(SystemExit) as stop:
        lc.main(["figure", "--record", str(bad), "--untrained", str(bad)])
    assert stop.value.code == 2
    assert lc.main(["figure", "--merge", str(bad), "--out", str(tmp_path / "x")]) == 2
    with pytest.raises(SystemExit) as stop:
        lc.main(["figure", "--record", str(bad), "--merge", str(bad)])
    assert stop.value.code == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 6 and "nothing to plot" in err[0] and "setup" in err[1], err
    assert "runs[].x" in err[2] and "not both" in err[3] and "runs[].x" in err[4] and "one of them" in err[5], err
    assert not (tmp_path / "x").exists()  # nothing half-written


def test_a_runs_wall_time_leaves_out_its_interruptions():
    """Updates logged every 100 s, with a stop of an hour between two of them: 4 x 100 s, the
    interrupted interval counted as one update's."""
    assert lc.active_seconds([0, 100_000, 200_000, 3_800_000, 3_900_000]) == pytest.approx(400.0)
    assert lc.active_seconds([5_000]) == 0.0
