"""src/sweep.py through tools/sweep.py, with real submitit local jobs and real training processes:
a signal stops the sweep and its running cell (checkpoint, KILLED, nothing left running), the rerun
skips the finished cell and resumes the killed one in the same MLflow run; SLURM submission is
checked against a fake `sbatch` that records what submitit gives it."""
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest

from src import sweep
from src.errors import ConfigError
from tools import sweep as sweep_tool

ROOT = Path(__file__).resolve().parents[1]
# tiny multiscene cells: 8 envs x 32 steps an update, no evaluation, no Monte Carlo diagnostics
CELL = ["env.num_envs=8", "algo.num_steps=32", "algo.num_minibatches=2", "algo.update_epochs=1",
        "eval.every_n_updates=0", "diagnostics.true_values=false", "diagnostics.kl=false",
        "diagnostics.clusters=false", "trainer.torch_threads=1"]


def _argv(tmp_path, uri, steps, *extra):
    return ["--configs", "multiscene_baseline", "--seeds", "2", "--steps", str(steps), "--tracking-uri", uri,
            "--out", str(tmp_path / "sweep"), *extra, *CELL, f"output_dir={tmp_path}/ck"]


def _children(uri):
    client = mlflow.MlflowClient(uri)
    exp = client.get_experiment_by_name("sweeps")
    if exp is None:
        return {}
    runs = client.search_runs([exp.experiment_id], "tags.sweep_cell != ''")
    return {r.info.run_id: r for r in runs}


def _alive(pattern: str) -> list:
    out = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True).stdout.split()
    return [p for p in out if int(p) != os.getpid()]


@pytest.mark.slow  # ~35-60 s of real cells; the regime map's and variance_saturation's slow tests resume too
def test_signal_stops_the_sweep_and_the_rerun_resumes_the_killed_cell(tmp_path, mlflow_uri):
    argv = _argv(tmp_path, mlflow_uri, 2048)
    proc = subprocess.Popen([sys.executable, "-m", "tools.sweep", *argv], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    pid_file, deadline = tmp_path / "sweep" / "cell1.pid", time.time() + 240
    while True:  # cell 0 has finished and cell 1 has logged an update
        assert time.time() < deadline and proc.poll() is None, "cell 1 never got going"
        runs = _children(mlflow_uri)
        cell1 = [r for r in runs.values() if r.data.tags["sweep_cell"] == "1"]
        if pid_file.exists() and cell1 and "losses/policy" in cell1[0].data.metrics:
            break
        time.sleep(0.2)
    train_pid = int(pid_file.read_text())
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 143, err
    assert "SIGTERM: stopping 1 running cell(s)" in err and "[cell 1: config=multiscene_baseline seed=1] exit 143" in err
    assert not _alive(str(tmp_path / "sweep")) and not _alive(f"output_dir={tmp_path}/ck")
    with pytest.raises(ProcessLookupError):
        os.kill(train_pid, 0)
    runs = _children(mlflow_uri)
    status = {r.data.tags["sweep_cell"]: (rid, r.info.status) for rid, r in runs.items()}
    assert status["0"][1] == "FINISHED" and status["1"][1] == "KILLED" and len(runs) == 2
    client = mlflow.MlflowClient(mlflow_uri)
    parent = client.get_run(runs[status["0"][0]].data.tags["mlflow.parentRunId"])
    assert parent.info.status == "KILLED" and parent.data.tags["kind"] == "sweep"
    assert parent.data.tags["missing_cells"] == "1"
    killed_at = max(m.step for m in client.get_metric_history(status["1"][0], "losses/policy"))
    assert 0 < killed_at < 2048

    # the same command again: cell 0 is skipped, cell 1 resumes in its own run and finishes
    assert sweep_tool.main(argv) == 0
    runs = _children(mlflow_uri)
    assert len(runs) == 2 and all(r.info.status == "FINISHED" for r in runs.values())
    resumed = runs[status["1"][0]]
    assert resumed.data.tags["resumes"] == "1" and int(resumed.data.tags["resumed_at_env_steps"]) == killed_at
    steps = [m.step for m in client.get_metric_history(status["1"][0], "losses/policy")]
    assert len(steps) == len(set(steps)) and max(steps) == 2048  # no update logged twice
    log = (tmp_path / "sweep" / "cell1.log").read_text()
    assert "$ python -m src.train --resume " in log
    parent = client.get_run(parent.info.run_id)
    assert parent.info.status == "FINISHED" and parent.data.tags["missing_cells"] == ""
    for r in runs.values():  # the tags the MLflow UI groups by
        assert {"variant", "env", "algo", "seed", "sweep"} <= set(r.data.tags)
        assert r.data.tags["sweep"] == parent.data.tags["sweep_key"] and r.info.experiment_id == parent.info.experiment_id
    assert {a.path for a in client.list_artifacts(parent.info.run_id)} >= {"sweep.md", "sweep.json"}


FAKE_SBATCH = """#!/bin/sh
echo "$@" >> "{log}"
cp "$1" "{script}"
echo "Submitted batch job 4242"
"""


def test_slurm_submission_goes_through_sbatch(tmp_path, mlflow_uri, monkeypatch, capsys):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    sbatch = bin_dir / "sbatch"
    sbatch.write_text(FAKE_SBATCH.format(log=tmp_path / "sbatch.args", script=tmp_path / "sbatch.sh"))
    sbatch.chmod(0o755)
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 1\n")  # submitit looks for srun; the test never runs it
    (bin_dir / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}:{os.environ['PATH']}")
    argv = ["--games", "coinrun,caveflyer", "--variants", "baseline,dynamic", "--seeds", "2", "--steps", "50000000",
            "--tracking-uri", mlflow_uri, "--out", str(tmp_path / "sweep"), "--launcher", "slurm", "--jobs", "3",
            "--partition", "gpu", "--gpus-per-task", "1", "--cpus-per-task", "8", "--time", "4320", "--mem", "64G"]
    assert sweep_tool.main(argv) == 0
    parent = capsys.readouterr().out.strip()
    (args,) = (tmp_path / "sbatch.args").read_text().splitlines()  # one sbatch call: one job array
    script = (tmp_path / "sbatch.sh").read_text()
    for line in ("#SBATCH --array=0-7%3", "#SBATCH --partition=gpu", "#SBATCH --gpus-per-task=1",
                 "#SBATCH --cpus-per-task=8", "#SBATCH --time=4320", "#SBATCH --mem=64G", "#SBATCH --signal=USR2@"):
        assert line in script, line
    assert "submitit.core._submit" in script and args.endswith(".sh")
    jobs = sweep_tool.json.loads((tmp_path / "sweep" / "slurm_jobs.json").read_text())
    assert jobs["cells"] == list(range(8)) and jobs["job_ids"] == [f"4242_{i}" for i in range(8)]
    # each array task unpickles to a CellJob and the spec of its cell
    pickles = sorted((tmp_path / "sweep" / "submitit").glob("*_submitted.pkl"))
    assert len(pickles) == 8
    specs = {}
    for path in pickles:
        with open(path, "rb") as f:
            delayed = pickle.load(f)
        assert isinstance(delayed.function, sweep.CellJob)
        spec = delayed.args[0]
        specs[spec["index"]] = spec
    assert specs[5]["fresh"][:2] == ["--config", "caveflyer_baseline.yaml"] and "seed=1" in specs[5]["fresh"]
    assert specs[5]["parent"] == parent and "trainer.total_steps=50000000" in specs[5]["fresh"]
    # before the array has run, --collect reports every cell missing
    assert sweep_tool.main(argv + ["--collect"]) == 1
    assert "0/8 cells finished" in capsys.readouterr().err


def test_bad_arguments_create_nothing(tmp_path, mlflow_uri, capsys, monkeypatch):
    base = ["--steps", "64", "--tracking-uri", mlflow_uri, "--out", str(tmp_path / "sweep")]
    monkeypatch.setenv("PATH", str(Path(sys.executable).parent))  # no sbatch, no srun
    for bad in (["--games", "coinrun,pong", *base], ["--games", "coinrun", "--variants", "dynamic,fancy", *base],
                ["--games", "coinrun,coinrun", *base], ["--configs", "nothere", *base],
                ["--games", "coinrun", "--seeds", "0", *base], ["--games", "coinrun", "--partition", "gpu", *base],
                ["--games", "coinrun", "--jobs", "0", *base], ["--games", "coinrun", *base, "no.such.key=1"],
                ["--games", "coinrun", "--collect", *base], ["--games", "coinrun", "--launcher", "slurm", *base],
                ["--games", "coinrun", "--launcher", "slurm", "--time", "60", *base]):
        assert sweep_tool.main(bad) == 2, bad
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), (bad, err)
    assert not (tmp_path / "sweep").exists()
    assert _children(mlflow_uri) == {}


def test_a_slurm_cell_is_one_task_per_device_and_an_array_has_one_shape(capsys):
    """trainer.devices x num_nodes become the array's tasks per node and nodes; --time is required."""
    two = sweep.Sweep("sweep", "t", "e", "sqlite:///x.db", [sweep.Cell("multiscene_baseline.yaml", ("trainer.devices=2",))])
    assert sweep.slurm_tasks(two) == {"ntasks_per_node": 2, "nodes": 1}
    mixed = sweep.Sweep("sweep", "t", "e", "sqlite:///x.db", [sweep.Cell("multiscene_baseline.yaml"), *two.cells])
    with pytest.raises(ConfigError, match="cells 0 and 1 ask for trainer.devices x num_nodes 1 x 1 and 2 x 1"):
        sweep.slurm_tasks(mixed)
    assert sweep_tool.main(["--games", "coinrun", "--steps", "64", "--launcher", "slurm"]) == 2
    assert "--launcher slurm needs --time MINUTES" in capsys.readouterr().err


def test_cells_sharing_a_machine_split_its_cores_exactly(monkeypatch):
    """--jobs N on a machine of C usable cores: each cell gets C // N torch and env threads (at
    least 1), unless its own overrides set them; one job at a time sets nothing."""
    cell = sweep.Cell("multiscene_baseline.yaml", ("seed=0",))
    mine = sweep.Cell("multiscene_baseline.yaml", ("trainer.torch_threads=3",))
    for cores, jobs, each in ((8, 3, 2), (2, 2, 1), (1, 4, 1), (16, 4, 4)):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid, n=cores: set(range(n)))
        assert sweep._thread_overrides(cell, jobs) == [f"trainer.torch_threads={each}", f"env.num_threads={each}"]
        assert sweep._thread_overrides(mine, jobs) == [f"env.num_threads={each}"]
        assert sweep._thread_overrides(cell, 1) == []


def _cell_spec(tmp_path, uri, *overrides):
    """A one-cell spec as src.sweep builds it: a parent run, the cell's fresh arguments (tiny
    bossfight updates, tagged as cell 0 of that parent), its log and pid files."""
    from tiny import tiny_overrides

    client = mlflow.MlflowClient(uri)
    exp = client.create_experiment("bossfight")
    parent = client.create_run(exp, run_name="sweep", tags={"kind": "sweep"}).info.run_id
    fresh = ["--config", "bossfight_dynamic.yaml", *tiny_overrides(tmp_path, uri, 3), *overrides,
             f"logger.tags.mlflow.parentRunId={parent}", "logger.tags.sweep_cell=0"]
    return client, {"index": 0, "describe": "cell 0", "fresh": fresh, "uri": uri, "exp_id": exp, "parent": parent,
                    "log": str(tmp_path / "cell0.log"), "pid": str(tmp_path / "cell0.pid")}


def test_a_killed_cell_with_a_truncated_checkpoint_is_rerun_from_scratch(tmp_path, mlflow_uri, capsys, monkeypatch):
    """The cell's newest run left a truncated last.ckpt: the rerun starts the cell fresh (not with
    --resume) and says why on stderr."""
    from src.sweep_cell import CellJob

    client, spec = _cell_spec(tmp_path, mlflow_uri)
    run = client.create_run(spec["exp_id"], tags={"mlflow.parentRunId": spec["parent"], "sweep_cell": "0",
                                                  "checkpoint_dir": str(tmp_path / "ck")}).info.run_id
    client.set_terminated(run, "KILLED")
    (tmp_path / "ck").mkdir()
    (tmp_path / "ck" / "last.ckpt").write_bytes(b"PK\x03\x04 truncated")
    started = []

    class Done:
        pid = 1

        def wait(self):
            return 0

        def poll(self):
            return 0

    monkeypatch.setattr(subprocess, "Popen", lambda argv, **kw: (started.append(argv), Done())[1])
    result = CellJob()(spec)
    assert result["resumed"] is False and started[0][3:] == spec["fresh"]
    err = capsys.readouterr().err
    assert "cell 0: not resumable (checkpoint" in err and "cannot be read" in err and "rerunning it from scratch" in err


@pytest.mark.slow  # ~20-35 s: a real cell stopped by SIGUSR2 and requeued
@pytest.mark.timeout(600)
def test_slurms_time_limit_signal_stops_the_cell_and_its_resubmission_resumes_it(tmp_path, mlflow_uri):
    """CellJob.checkpoint (submitit's hook for SLURM's time-limit signal): the running training
    gets SIGTERM and exits 143 with its checkpoint; the returned resubmission of the same cell
    resumes that checkpoint in the same MLflow run and finishes it."""
    import threading

    from src.sweep_cell import CellJob

    client, spec = _cell_spec(tmp_path, mlflow_uri, "trainer.total_steps=1280")  # 10 tiny updates
    job, requeued = CellJob(), []

    def time_limit():  # submitit calls the hook from its signal handler; here a thread plays SLURM
        deadline = time.monotonic() + 240  # a hang guard
        while not list(tmp_path.glob("out/**/update00001.ckpt")) and time.monotonic() < deadline:
            time.sleep(0.2)
        requeued.append(job.checkpoint(spec))

    watcher = threading.Thread(target=time_limit)
    watcher.start()
    out = job(spec)  # the job runs in the main thread (it installs signal handlers)
    watcher.join(timeout=300)
    again = requeued[0]
    assert out["exit_code"] == 143 and out["resumed"] is False, Path(spec["log"]).read_text()[-2000:]
    (first,) = client.search_runs([spec["exp_id"]], "tags.sweep_cell = '0'")
    assert first.info.status == "KILLED"
    result = again.function(*again.args, **again.kwargs)  # what SLURM runs after the requeue
    assert result["exit_code"] == 0 and result["resumed"] is True
    (run,) = client.search_runs([spec["exp_id"]], "tags.sweep_cell = '0'")
    assert run.info.run_id == first.info.run_id and run.info.status == "FINISHED"
    assert int(run.data.metrics["charts/env_steps"]) == 1280


def test_the_status_table_has_one_column_per_label_and_the_config_once():
    from types import SimpleNamespace

    cells = [sweep.Cell("coinrun_baseline.yaml", ("seed=0",), (("config", "coinrun_baseline.yaml"), ("seed", 0))),
             sweep.Cell("coinrun_dynamic.yaml", ("seed=1",), (("config", "coinrun_dynamic.yaml"), ("seed", 1)))]
    s = sweep.Sweep("sweep", "t", "e", "sqlite:///x.db", cells)
    fake = SimpleNamespace(children=lambda parent: {})
    table = sweep.status_table(s, fake, "parent", [{"cell": 1, "exit_code": -9, "log": "cell1.log"}])
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in table.splitlines()]
    assert rows[0] == ["cell", "config", "seed", "status", "run", "note"]
    assert rows[2] == ["0", "coinrun_baseline.yaml", "0", "not run", "", ""]
    assert rows[3] == ["1", "coinrun_dynamic.yaml", "1", "not run", "", "exit -9, log cell1.log"]
    assert {len(r) for r in rows} == {6}


def test_one_cells_job_validates_its_own_cell_and_the_launch_validates_them_all(monkeypatch):
    """A --cell job (a SLURM array task, a hand-written loop) loads one config, not the sweep's: a
    240-cell regime map's cell spent minutes validating the other 239."""
    cells = [sweep.Cell("multiscene_baseline.yaml", (f"seed={s}",)) for s in range(4)]
    s = sweep.Sweep("sweep", "t", "e", "sqlite:///x.db", cells)
    seeds = []
    load = sweep.load_config
    monkeypatch.setattr(sweep, "load_config", lambda name, overrides: (seeds.append(overrides[3]), load(name, overrides))[1])
    s.validate(only=2)
    assert seeds == ["seed=2"]
    s.validate()
    assert seeds == ["seed=2", "seed=0", "seed=1", "seed=2", "seed=3"]
