"""One sweep cell's submitit job (`CellJob`): it starts the cell's training process, resumed
from the cell's newest checkpoint when `--resume` accepts it, forwards SIGINT/SIGTERM to it, and
on submitit's time-limit / preemption signal stops it with SIGTERM (it writes its checkpoint) and
requeues itself. The training process gets SIGTERM if the job process dies (Linux parent-death
signal). The sweep itself (cells, MLflow parent, launching) is src/sweep.py.
"""
from __future__ import annotations

import ctypes
import signal
import subprocess
import sys
from pathlib import Path

from src.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
STOP_GRACE_S = 300   # how long a stopped cell may take to write its checkpoint before SIGKILL


def _die_with_parent() -> None:
    """preexec_fn: SIGTERM this process when the process that started it dies (Linux prctl)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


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


class CellJob:
    """What one submitit job runs: one cell's training process (resumed when it can be).

    `spec`: {index, describe, fresh (argv after `python -m src.train`), uri, exp_id, parent, log, pid}.
    Returns {cell, exit_code, log, resumed}. On a non-zero exit, the cell's runs still RUNNING
    (a crash, SIGKILL) are marked FAILED with tag `sweep_failure`.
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
        log, pid = Path(spec["log"]), Path(spec["pid"])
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
        if rc != 0:
            for run in client.search_runs([spec["exp_id"]], f"tags.`mlflow.parentRunId` = '{spec['parent']}' and "
                                          f"tags.sweep_cell = '{spec['index']}' and attributes.status = 'RUNNING'"):
                client.set_tag(run.info.run_id, "sweep_failure", f"exit code {rc}")
                client.set_terminated(run.info.run_id, "FAILED")
        return {"cell": spec["index"], "exit_code": rc, "log": str(log), "resumed": ckpt is not None}

    def checkpoint(self, spec: dict):
        """submitit's time-limit / preemption hook: stop the training (it writes its checkpoint), requeue."""
        from submitit.helpers import DelayedSubmission  # lazy: called by submitit only, with it loaded

        if self._proc is not None and self._proc.poll() is None:
            self._proc.send_signal(signal.SIGTERM)
            try:
                self._proc.wait(timeout=STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                self._proc.kill()
        return DelayedSubmission(CellJob(), spec)
