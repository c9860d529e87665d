"""The sweep engine on a real one-node SLURM (tools/slurm_local.sh): the job array, the time-limit
signal's checkpoint and requeue, scancel, a two-task DDP cell, and submissions SLURM refuses.

Marked `slurm` and `slow`: `.venv/bin/python -m pytest -m slurm tests/test_slurm.py` (docs/testing.md).
The module starts its own cluster (state in a temp folder, free ports) and stops it at the end; it
skips only where the cluster cannot start: no root, or neither SLURM nor apt-get."""
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import mlflow
import pytest

from tools import sweep as sweep_tool

pytestmark = [pytest.mark.slow, pytest.mark.slurm]

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "tools" / "slurm_local.sh"
TINY = ["trainer.torch_threads=1", "eval.every_n_updates=0", "diagnostics.true_values=false"]


def _free_port_pair() -> int:
    for port in range(21817, 29817, 2):
        with socket.socket() as a, socket.socket() as b:
            try:
                a.bind(("", port))
                b.bind(("", port + 1))
                return port
            except OSError:
                continue
    raise RuntimeError("no two free ports")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    if os.geteuid() != 0:
        pytest.skip("the local SLURM's daemons need root")
    if shutil.which("slurmctld") is None and shutil.which("apt-get") is None:
        pytest.skip("SLURM is not installed and apt-get is not there to install it")
    state = tmp_path_factory.mktemp("slurm")
    env = {**os.environ, "SLURM_LOCAL_PORT": str(_free_port_pair())}
    start = subprocess.run([str(SCRIPT), "start", str(state)], env=env, capture_output=True, text=True, timeout=600)
    assert start.returncode == 0, start.stderr[-3000:]
    saved = os.environ.get("SLURM_CONF")
    os.environ["SLURM_CONF"] = str(state / "slurm.conf")
    yield state
    subprocess.run([str(SCRIPT), "stop", str(state)], env=env, capture_output=True, timeout=120)
    if saved is None:
        os.environ.pop("SLURM_CONF", None)
    else:
        os.environ["SLURM_CONF"] = saved


def _sweep(tmp_path, *extra, configs="multiscene_dynamic.yaml", seeds=1, steps=1024, slurm=("--time", "10")):
    return ["--configs", configs, "--seeds", str(seeds), "--steps", str(steps),
            "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db", "--out", str(tmp_path / "sweep"),
            "--launcher", "slurm", "--cpus-per-task", "1", *slurm, *TINY, f"output_dir={tmp_path}/out", *extra]


def _jobs(tmp_path) -> list:
    return sweep_tool.json.loads((tmp_path / "sweep" / "slurm_jobs.json").read_text())["job_ids"]


def _submit(argv, tmp_path, capsys) -> tuple:
    """Submit the sweep; (its parent run, its one array task's job id)."""
    assert sweep_tool.main(argv) == 0
    parent = capsys.readouterr().out.strip()
    (job,) = _jobs(tmp_path)
    return parent, job


def _queued(job: str) -> list:
    out = subprocess.run(["squeue", "-h", "-j", job.split("_")[0], "-o", "%i %T"], capture_output=True, text=True)
    return out.stdout.split("\n")[:-1]


def _wait_until(done, limit_s: float, what: str, cluster=None):
    deadline = time.monotonic() + limit_s
    while not done():
        if time.monotonic() > deadline:
            logs = "" if cluster is None else (cluster / "log" / "slurmctld.log").read_text()[-2000:]
            raise AssertionError(f"not within {limit_s} s: {what}\n{logs}")
        time.sleep(1)


def _children(tmp_path, parent: str) -> list:
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    exp = client.get_experiment_by_name("sweeps")
    return client.search_runs([exp.experiment_id], f"tags.`mlflow.parentRunId` = '{parent}'")


def _history(tmp_path, run_id: str, metric: str) -> dict:
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    hist = client.get_metric_history(run_id, metric)
    steps = [m.step for m in hist]
    assert len(steps) == len(set(steps)), f"{metric}: an env step logged twice: {sorted(steps)}"
    return {m.step: m.value for m in hist}


def _training_processes(tmp_path) -> list:
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if "src.train" in line and str(tmp_path) in line]


@pytest.mark.timeout(900)
def test_the_array_runs_every_cell_as_one_finished_child_and_collect_completes_the_parent(cluster, tmp_path, capsys):
    argv = _sweep(tmp_path, configs="multiscene_baseline.yaml,multiscene_dynamic.yaml", seeds=2)
    assert sweep_tool.main([*argv, "--jobs", "4"]) == 0
    parent = capsys.readouterr().out.strip()
    jobs = _jobs(tmp_path)
    assert len(jobs) == 4 and len({j.split("_")[0] for j in jobs}) == 1  # one sbatch: one array of 4 tasks
    _wait_until(lambda: not _queued(jobs[0]), 600, "the array's tasks to end", cluster)
    runs = _children(tmp_path, parent)
    assert sorted(int(r.data.tags["sweep_cell"]) for r in runs) == [0, 1, 2, 3]
    assert {r.info.status for r in runs} == {"FINISHED"}
    assert {r.data.tags["variant"] for r in runs} == {"baseline", "dynamic"}
    assert all(int(r.data.metrics["charts/env_steps"]) == 1024 for r in runs)
    assert sweep_tool.main([*argv, "--collect"]) == 0
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    assert client.get_run(parent).info.status == "FINISHED"


def _first_run(tmp_path, parent: str, checkpoint: str):
    """The cell's run, once its folder holds `checkpoint`."""
    found = []

    def ready():
        runs = _children(tmp_path, parent)
        found[:] = [r for r in runs if r.data.tags.get("checkpoint_dir")
                    and (Path(r.data.tags["checkpoint_dir"]) / checkpoint).exists()]
        return bool(found)
    _wait_until(ready, 300, f"a run with {checkpoint}")
    return found[0]


@pytest.mark.timeout(900)
def test_the_time_limit_signal_checkpoints_requeues_and_resumes_the_same_run(cluster, tmp_path, capsys):
    """SLURM sends the batch script's --signal=USR2@90 before a time limit (here sent at once with
    scancel --signal, as it arrives): CellJob.checkpoint stops the training with its checkpoint and
    submitit requeues the task, which resumes the same MLflow run to the end."""
    argv = _sweep(tmp_path, "trainer.checkpoint_every_n_updates=1", steps=8192)
    parent, job = _submit(argv, tmp_path, capsys)
    first = _first_run(tmp_path, parent, "update00001.ckpt")
    subprocess.run(["scancel", "--signal=USR2", job], check=True)
    _wait_until(lambda: "DUE TO JOB REQUEUE" in "".join(p.read_text() for p in (tmp_path / "sweep" / "submitit")
                                                        .glob("*_log.err")), 120, "the requeue", cluster)
    _wait_until(lambda: not _queued(job), 600, "the requeued task to end", cluster)
    (run,) = _children(tmp_path, parent)
    log = (tmp_path / "sweep" / "cell0.log").read_text()
    assert run.info.run_id == first.info.run_id and run.info.status == "FINISHED", log[-3000:]
    assert "stopped: interrupted by SIGTERM" in log and "--resume" in log
    steps = _history(tmp_path, run.info.run_id, "charts/env_steps")
    assert max(steps) == 8192 and sorted(steps) == [1024 * (u + 1) for u in range(8)]


@pytest.mark.timeout(900)
def test_scancel_leaves_the_cell_killed_and_no_process_and_the_sweep_resumes_it(cluster, tmp_path, capsys):
    argv = _sweep(tmp_path, "trainer.checkpoint_every_n_updates=1", steps=8192)
    parent, job = _submit(argv, tmp_path, capsys)
    first = _first_run(tmp_path, parent, "update00001.ckpt")
    subprocess.run(["scancel", job], check=True)
    _wait_until(lambda: not _queued(job), 120, "the cancelled task to end", cluster)
    _wait_until(lambda: not _training_processes(tmp_path), 30, "no training process left")
    (run,) = _children(tmp_path, parent)
    assert run.info.status == "KILLED", (tmp_path / "sweep" / "cell0.log").read_text()[-3000:]
    assert sweep_tool.main(argv) == 0  # the same command: the cell again, resumed from its checkpoint
    (again,) = _jobs(tmp_path)
    _wait_until(lambda: not _queued(again), 600, "the resumed task to end", cluster)
    (run,) = _children(tmp_path, parent)
    assert run.info.run_id == first.info.run_id and run.info.status == "FINISHED"
    assert max(_history(tmp_path, run.info.run_id, "charts/env_steps")) == 8192
    assert "--resume" in (tmp_path / "sweep" / "cell0.log").read_text()


@pytest.mark.timeout(900)
def test_a_two_device_cell_runs_as_two_tasks_joined_into_one_ddp_run(cluster, tmp_path, capsys):
    argv = _sweep(tmp_path, "trainer.devices=2", steps=2048)
    parent, job = _submit(argv, tmp_path, capsys)
    script = next((tmp_path / "sweep" / "submitit").glob("*_submission.sh")).read_text()
    assert "#SBATCH --ntasks-per-node=2" in script and "#SBATCH --nodes=1" in script
    _wait_until(lambda: not _queued(job), 600, "the two-task cell to end", cluster)
    (run,) = _children(tmp_path, parent)
    assert run.info.status == "FINISHED", (tmp_path / "sweep" / "cell0.log").read_text()[-3000:]
    assert run.data.params["trainer.devices"] == "2"
    per_rank = sorted(_history(tmp_path, run.info.run_id, "charts/env_steps"))
    assert _history(tmp_path, run.info.run_id, "charts/env_steps_all_workers") == {s: 2.0 * s for s in per_rank}
    assert max(per_rank) == 2048
    assert "finished after" not in (tmp_path / "sweep" / "cell0.rank1.log").read_text()  # rank 1 ran; rank 0 reports


@pytest.mark.timeout(300)
@pytest.mark.parametrize("request_, says", [(("--partition", "nowhere"), "Invalid partition name specified"),
                                            (("--mem", "4096G"), "Requested node configuration is not available")])
def test_a_request_the_cluster_cannot_meet_is_refused_in_one_line_with_nothing_left(cluster, tmp_path, capsys,
                                                                                     request_, says):
    argv = _sweep(tmp_path, slurm=("--time", "10", *request_))
    assert sweep_tool.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: --launcher slurm: sbatch refused the array:") and says in err, err
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    exp = client.get_experiment_by_name("sweeps")
    assert client.search_runs([exp.experiment_id]) == [] and not (tmp_path / "sweep").exists()
