"""One sweep cell's submitit job (`CellJob`): it starts the cell's training process, resumed
from the cell's newest checkpoint when `--resume` accepts it, forwards SIGINT/SIGTERM to it, and
on submitit's time-limit / preemption signal stops it with SIGTERM (it writes its checkpoint) and
requeues itself. The training process gets SIGTERM if the job process dies (Linux parent-death
signal). The sweep itself (cells, MLflow parent, launching) is src/sweep.py.
"""
from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from src.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
STOP_GRACE_S = 300   # how long a stopped cell may take to write its checkpoint before SIGKILL


def _die_with_parent() -> None:
    """preexec_fn: SIGTERM this process when the process that started it dies (Linux prctl), and
    ignore SIGUSR1/SIGUSR2: SLURM sends its time-limit signal (and `scancel --signal`) to every
    process of the job step, and their default action would end the training without a
    checkpoint; the job process handles it (CellJob.checkpoint) and stops the training with SIGTERM."""
    for s in (signal.SIGUSR1, signal.SIGUSR2):
        signal.signal(s, signal.SIG_IGN)
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _exited(proc, timeout: float) -> bool:
    """Whether `proc` ends within `timeout` seconds, without reaping it: the job's main thread may
    be inside proc.wait() (submitit calls the checkpoint hook from a signal handler that interrupts
    it, and that wait holds Popen's lock, so a second proc.wait() here could only time out); the
    interrupted wait reaps it and keeps its exit code."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            if os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None:
                return True
        except ChildProcessError:  # already reaped
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.1)


def resume_target(client, exp_id: str, parent: str, index: int) -> str | None:
    """The newest checkpoint of the cell's newest run, if `--resume` would accept it."""
    from src.run.resume import plan_resume  # lazy: checkpoints load torch; the sweep tools import this module

    runs = client.search_runs([exp_id], f"tags.`mlflow.parentRunId` = '{parent}' and tags.sweep_cell = '{index}'",
                              order_by=["attributes.start_time DESC"], max_results=1)
    folder = runs[0].data.tags.get("checkpoint_dir") if runs else None
    if not folder or not (Path(folder) / "last.ckpt").is_file():
        return None
    try:
        plan_resume(str(Path(folder) / "last.ckpt"))
    except ConfigError as exc:  # CheckpointError and TrackingError are ConfigErrors
        print(f"cell {index}: not resumable ({exc}); rerunning it from scratch", file=sys.stderr)
        return None
    return str(Path(folder) / "last.ckpt")


def task_rank() -> int:
    """This SLURM task's rank within its job (submitit's JobEnvironment); 0 outside a submitit job
    and in local jobs."""
    try:
        import submitit  # lazy, as in checkpoint

        return int(submitit.JobEnvironment().global_rank)
    except RuntimeError:  # not inside a submitit job (a --cell run in this process)
        return 0


class CellJob:
    """What one submitit job runs: one cell's training process (resumed when it can be).

    `spec`: {index, describe, fresh (argv after `python -m src.train`), uri, exp_id, parent, log, pid}.
    Returns {cell, exit_code, log, resumed}. On a non-zero exit, the cell's runs still RUNNING
    (a crash, SIGKILL) are marked FAILED with tag `sweep_failure`. A cell of several SLURM tasks
    (trainer.devices > 1: one task per DDP rank) runs this in every task; a task of rank r > 0
    logs to cell<i>.rank<r>.log and leaves the MLflow run to rank zero.
    """

    def __init__(self):
        self._proc = None

    def __getstate__(self):
        return {}

    def __setstate__(self, state):
        self._proc = None

    def __call__(self, spec: dict) -> dict:
        import mlflow  # lazy: runs in the cell's job process, not in the tool that imports this module

        client = mlflow.MlflowClient(spec["uri"])
        ckpt = resume_target(client, spec["exp_id"], spec["parent"], spec["index"])
        argv = ["--resume", ckpt] if ckpt else list(spec["fresh"])
        rank = task_rank()  # a cell of several SLURM tasks (DDP ranks): each task runs its rank's process
        log, pid = (Path(spec[k]) if rank == 0 else Path(spec[k]).with_suffix(f".rank{rank}{Path(spec[k]).suffix}")
                    for k in ("log", "pid"))
        forward = lambda signum, frame: self._proc and self._proc.poll() is None and self._proc.send_signal(signum)
        saved = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            with open(log, "a") as f:
                f.write(f"$ python -m src.train {' '.join(argv)}\n")
                f.flush()
                self._proc = subprocess.Popen([sys.executable, "-m", "src.train", *argv], stdout=f,
                                              stderr=subprocess.STDOUT, cwd=ROOT, preexec_fn=_die_with_parent)
                pid.write_text(str(self._proc.pid))
                rc = self._proc.wait()
        finally:
            for s, h in saved.items():
                signal.signal(s, h)
            pid.unlink(missing_ok=True)
        if rc != 0 and rank == 0:  # rank zero's process owns the MLflow run
            for run in client.search_runs([spec["exp_id"]], f"tags.`mlflow.parentRunId` = '{spec['parent']}' and "
                                          f"tags.sweep_cell = '{spec['index']}' and attributes.status = 'RUNNING'"):
                client.set_tag(run.info.run_id, "sweep_failure", f"exit code {rc}")
                client.set_terminated(run.info.run_id, "FAILED")
        return {"cell": spec["index"], "exit_code": rc, "log": str(log), "resumed": ckpt is not None}

    def checkpoint(self, spec: dict):
        """submitit's time-limit / preemption hook: stop the training (it writes its checkpoint), requeue."""
        from submitit.helpers import DelayedSubmission  # lazy: called by submitit only, with it loaded

        if self._proc is not None and self._proc.returncode is None and not _exited(self._proc, 0):
            self._proc.send_signal(signal.SIGTERM)
            if not _exited(self._proc, STOP_GRACE_S):
                self._proc.kill()
                _exited(self._proc, 10)
        return DelayedSubmission(CellJob(), spec)
