"""tools/variance_saturation.py end to end: real child training processes, one SIGKILLed and resumed,
one failing, MLflow parent/child records and the artifacts."""
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest

from src.analysis import saturation
from tools import variance_saturation as vs

ROOT = Path(__file__).resolve().parents[2]
# tiny multiscene cells: 8 envs x 32 steps an update, no evaluation and no Monte Carlo diagnostics
CELL = ["env.num_envs=8", "algo.num_steps=32", "algo.num_minibatches=2", "algo.update_epochs=1",
        "eval.every_n_updates=0", "diagnostics.true_values=false", "diagnostics.kl=false",
        "diagnostics.clusters=false"]


def _argv(tmp_path, uri, levels, steps, *extra):
    return ["--config", "multiscene_baseline.yaml", "--levels", levels, "--steps", str(steps), "--seeds", "1",
            "--tracking-uri", uri, "--out", str(tmp_path / "sweep"), *extra, *CELL, f"output_dir={tmp_path}/ck"]


def _cell_runs(uri):
    client = mlflow.MlflowClient(uri)
    exp = client.get_experiment_by_name("multiscene")
    runs = client.search_runs([exp.experiment_id], "tags.sweep_cell != ''")
    return {(int(r.data.tags["sweep_cell"]), r.info.run_id): r.info.status for r in runs}


def _run_exists(uri, cell):
    with sqlite3.connect(uri[len("sqlite:///"):]) as con:
        return con.execute("SELECT COUNT(*) FROM tags WHERE key = 'sweep_cell' AND value = ?", (str(cell),)).fetchone()[0]


@pytest.mark.slow  # ~70 s; the failed-child test below and tests/test_sweep.py cover the engine
def test_sweep_resumes_after_a_child_is_killed(tmp_path, mlflow_uri):
    argv = _argv(tmp_path, mlflow_uri, "4,16", 8192, "--jobs", "2",
                 "--levels-key", "env.multiscene.num_scenes", "trainer.torch_threads=1")
    sweep = subprocess.Popen([sys.executable, "-m", "tools.variance_saturation", *argv], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pid_file = tmp_path / "sweep" / "cell1.pid"
    deadline = time.time() + 120
    while not (pid_file.exists() and _run_exists(mlflow_uri, 1)):  # cell 1's run is training
        assert time.time() < deadline and sweep.poll() is None, "cell 1 never started"
        time.sleep(0.1)
    os.kill(int(pid_file.read_text()), signal.SIGKILL)
    out, err = sweep.communicate(timeout=180)
    assert sweep.returncode == 1, err
    assert "[cell 1: levels=16 seed=0] exit -9" in err and "1/2 cells finished" in err
    first = _cell_runs(mlflow_uri)
    assert sorted(first.values()) == ["FAILED", "FINISHED"]
    (finished0,) = [rid for (cell, rid), s in first.items() if cell == 0 and s == "FINISHED"]
    report = json.loads((tmp_path / "sweep" / "variance_saturation.json").read_text())
    assert [f["cell"] for f in report["failures"]] == [1] and report["failures"][0]["exit_code"] == -9
    assert report["cells"][1]["run_id"] is None and report["cells"][0]["mean_advantage_variance"] > 0

    # the same command again: cell 0 is skipped, the killed cell 1 is resumed from its checkpoint when
    # --resume accepts it (SIGKILL may land between an update's metrics and its checkpoint), else rerun
    assert vs.main(argv) == 0
    second = _cell_runs(mlflow_uri)
    assert [rid for (cell, rid), s in second.items() if cell == 0] == [finished0]
    resumed = "$ python -m src.train --resume " in (tmp_path / "sweep" / "cell1.log").read_text()
    assert sorted(s for (cell, _), s in second.items() if cell == 1) == (["FINISHED"] if resumed else ["FAILED", "FINISHED"])
    report = json.loads((tmp_path / "sweep" / "variance_saturation.json").read_text())
    assert report["failures"] == [] and all(c["mean_advantage_variance"] > 0 for c in report["cells"])
    assert [r["levels"] for r in report["per_level"]] == [4, 16] and all(r["seeds"] == 1 for r in report["per_level"])

    client = mlflow.MlflowClient(mlflow_uri)
    parent = client.get_run(report["parent_run_id"])
    assert parent.info.status == "FINISHED" and parent.data.tags["kind"] == "variance_saturation"
    assert {"variance_saturation.png", "variance_saturation.json", "variance_saturation.md"} <= \
        {a.path for a in client.list_artifacts(parent.info.run_id)}
    for c in report["cells"]:
        child = client.get_run(c["run_id"])
        assert child.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert child.data.params["env.multiscene.num_scenes"] == str(c["levels"])
        values = [m.value for m in client.get_metric_history(c["run_id"], saturation.METRIC)]
        assert len(values) == 32 and abs(sum(values) / len(values) - c["mean_advantage_variance"]) < 1e-9


@pytest.mark.slow  # ~20-40 s: a real sweep of three training runs
def test_a_failed_child_is_reported_and_the_others_finish(tmp_path, mlflow_uri, capsys):
    # a planted NaN (tests/helpers/faults.py) in the cell with 3 scenes: it fails at update 1 (exit 3,
    # run FAILED), the cell with 50 scenes finishes
    nan = "trainer.callbacks=[{_target_: tests.helpers.faults.InjectNaN, at_update: 1, when: env.multiscene.num_scenes=3}]"
    argv = _argv(tmp_path, mlflow_uri, "3,50", 512, "--jobs", "2", "--levels-key", "env.multiscene.num_scenes", nan)
    assert vs.main(argv) == 1
    captured = capsys.readouterr()
    assert "exit 3" in captured.err and "failed: cell 0" in captured.out
    runs = _cell_runs(mlflow_uri)
    assert sorted((cell, s) for (cell, _), s in runs.items()) == [(0, "FAILED"), (1, "FINISHED")]
    report = json.loads((tmp_path / "sweep" / "variance_saturation.json").read_text())
    assert report["cells"][1]["mean_advantage_variance"] > 0 and report["cells"][0]["run_id"] is None
    assert (tmp_path / "sweep" / "variance_saturation.png").stat().st_size > 5000
    assert "cell0.log" in report["failures"][0]["log"] and Path(report["failures"][0]["log"]).stat().st_size > 0
    # --collect alone reports the same, without training
    assert vs.main(argv + ["--collect"]) == 1


@pytest.mark.slow  # ~20 s: five child processes
def test_slurm_style_cells_then_collect(tmp_path, mlflow_uri, capsys):
    argv = _argv(tmp_path, mlflow_uri, "4,8", 256, "--levels-key", "env.multiscene.num_scenes")
    assert vs.main(argv + ["--cell", "0"]) == 2  # no parent yet: --init first
    assert "--init" in capsys.readouterr().err
    assert vs.main(argv + ["--init"]) == 0
    parent = capsys.readouterr().out.strip()
    assert vs.main(argv + ["--cell", "1"]) == 0 and vs.main(argv + ["--cell", "1"]) == 0  # second: skipped
    assert "skipping finished cells [1]" in capsys.readouterr().err
    assert vs.main(argv + ["--collect"]) == 1  # cell 0 missing
    assert vs.main(argv + ["--cell", "0"]) == 0 and vs.main(argv + ["--collect"]) == 0
    report = json.loads((tmp_path / "sweep" / "variance_saturation.json").read_text())
    assert report["parent_run_id"] == parent and len(_cell_runs(mlflow_uri)) == 2


def test_bad_arguments_create_nothing(tmp_path, mlflow_uri, capsys):
    def argv(config="multiscene_baseline.yaml", levels="4", steps="256", *extra):
        return ["--config", config, "--levels", levels, "--steps", steps, "--tracking-uri", mlflow_uri,
                "--out", str(tmp_path / "sweep"), *extra]

    for bad in (argv(levels="10,0"), argv(levels="a,b"), argv(steps="0"), argv("multiscene_baseline.yaml", "4", "256",
                "--cell", "7"), argv("multiscene_baseline.yaml", "4", "256", "no.such.key=1"), argv("missing.yaml")):
        assert vs.main(bad) == 2, bad
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), (bad, err)
    assert not (tmp_path / "sweep").exists()
    with sqlite3.connect(mlflow_uri[len("sqlite:///"):]) as con:
        assert con.execute("SELECT COUNT(*) FROM runs").fetchone()[0] == 0
