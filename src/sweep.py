"""One sweep engine for every grid of runs (Table 1's games x variants x seeds, Table 2's systems,
App. B's level counts x seeds), launched through submitit (local processes or a SLURM job array).

A sweep is a list of cells, each a config plus overrides. In MLflow it is one parent run (tag
`kind`, `sweep_key` = a hash of the definition); every cell is an ordinary `python -m src.train`
run nested under it (tags `mlflow.parentRunId`, `sweep`, `sweep_cell`, `sweep_<label>`), so it is
tracked, checkpointed and resumable like any run. Rerunning a sweep skips its FINISHED cells and
reruns the others: with `--resume` from the cell's newest checkpoint when `src.run.resume`
accepts it (a cell killed by a signal, a time limit or a crash), from scratch otherwise. A failed
cell never stops the others; it is reported with its exit code and its log (`<out>/cell<i>.log`).

Each cell runs as one submitit job (`CellJob`, src/sweep_cell.py), which starts the training
process and forwards signals to it; on a SLURM time limit or preemption it checkpoints and
requeues itself, so the requeued job resumes.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Collection
from pathlib import Path

from src.runtime.runs import children_by_cell
from src.config import load_config
from src.config.validation import validate
from src.machine import usable_cores
from src.runtime.quiet import quiet_loggers
from src.runtime.tracking import check_tracking_uri, store_exists, store_lock
from src.errors import ConfigError
from src.sweep_cell import STOP_GRACE_S, CellJob

POLL_S = 0.5
LOCAL_TIMEOUT_MIN = 60 * 24 * 30  # submitit's local default (2 min) would kill any real cell
MAX_REQUEUES = 1000  # time-limit requeues of one SLURM cell (submitit's default, 3, would end a long cell)


@dataclass(frozen=True)
class Cell:
    """One run of a sweep: `python -m src.train --config <config> <overrides>`; labels become tags."""
    config: str
    overrides: tuple = ()
    labels: tuple = ()   # ((name, value), ...), e.g. (("levels", 16), ("seed", 0))

    def describe(self) -> str:
        return " ".join(f"{k}={v}" for k, v in self.labels) or self.config


@dataclass
class Sweep:
    kind: str                 # the parent's `kind` tag, e.g. "sweep", "variance_saturation"
    name: str                 # the parent's run name
    experiment: str           # MLflow experiment of the parent and of every cell
    uri: str
    cells: list
    out: Path | None = None   # logs, pid files, submitit folders; default outputs/<kind>/<key>
    params: dict = field(default_factory=dict)   # logged on the parent
    key: str | None = None    # default: a hash of the kind, experiment and cells

    def __post_init__(self):
        if self.key is None:
            spec = [self.kind, self.experiment, [(c.config, list(c.overrides)) for c in self.cells]]
            self.key = hashlib.sha1(json.dumps(spec, default=str).encode()).hexdigest()[:16]
        self.out = Path(self.out or Path("outputs") / self.kind / self.key)

    def overrides(self, index: int, parent: str) -> list:
        """The cell's overrides plus the sweep's: the store, the experiment, quiet output, the tags."""
        cell = self.cells[index]
        return [f"logger.tracking_uri={self.uri}", f"logger.experiment={self.experiment}",
                "trainer.progress_bar=false", *cell.overrides, f"logger.tags.mlflow.parentRunId={parent}",
                f"logger.tags.sweep={self.key}", f"logger.tags.sweep_cell={index}",
                *(f"logger.tags.sweep_{k}={v}" for k, v in cell.labels)]

    def validate(self, only: int | None = None) -> None:
        """Every cell's config and overrides load and validate (a ConfigError otherwise), or cell `only`'s
        alone (one cell's job: the sweep's launch checked them all); nothing is created."""
        if not self.cells:
            raise ConfigError("the sweep has no cells")
        for i in range(len(self.cells)) if only is None else [only]:
            validate(load_config(self.cells[i].config, self.overrides(i, "0" * 32)))


class Tracker:
    """The sweep's parent run and its children in MLflow."""

    def __init__(self, sweep: Sweep, create: bool = True):
        import mlflow  # lazy: ~3 s; the sweep tools' one-line errors come before any store is opened

        quiet_loggers()  # a new store's migrations print INFO lines otherwise
        check_tracking_uri(sweep.uri)
        with store_lock(sweep.uri) if create else nullcontext():  # cells may start at once on a fresh store
            self.sweep, self.client = sweep, mlflow.MlflowClient(sweep.uri)
            exp = self.client.get_experiment_by_name(sweep.experiment) if create or store_exists(sweep.uri) else None
            self.exp_id = exp.experiment_id if exp else (self.client.create_experiment(sweep.experiment) if create else None)

    def find_parent(self) -> str | None:
        if self.exp_id is None:
            return None
        runs = self.client.search_runs([self.exp_id], f"tags.kind = '{self.sweep.kind}' and "
                                       f"tags.sweep_key = '{self.sweep.key}'", order_by=["attributes.start_time ASC"])
        return runs[0].info.run_id if runs else None

    def create_parent(self) -> str:
        s = self.sweep
        rid = self.client.create_run(self.exp_id, run_name=s.name, tags={"kind": s.kind, "sweep_key": s.key}).info.run_id
        for k, v in {**s.params, "cells": len(s.cells)}.items():
            self.client.log_param(rid, k, str(v)[:6000])
        return rid

    def children(self, parent: str, status: str | None = None) -> dict:
        """cell index -> its child runs, newest first (optionally only those with `status`)."""
        return children_by_cell(self.client, self.exp_id, parent, status)

    def finish(self, parent: str, status: str | None = None, elsewhere: Collection[int] = ()) -> list:
        """Mark the parent FINISHED when every cell has a FINISHED run, here or (`elsewhere`) in another
        store (else FAILED, or `status`); the missing cells."""
        done = self.children(parent, "FINISHED")
        missing = [i for i in range(len(self.sweep.cells)) if i not in done and i not in elsewhere]
        self.client.set_tag(parent, "missing_cells", ",".join(map(str, missing)))
        if elsewhere:
            self.client.set_tag(parent, "cells_measured_elsewhere", ",".join(map(str, sorted(elsewhere))))
        self.client.set_terminated(parent, status or ("FAILED" if missing else "FINISHED"))
        return missing


def _thread_overrides(cell: Cell, jobs: int) -> list:
    """Cells that share this machine split its cores: torch and env threads per cell, unless set."""
    if jobs <= 1:
        return []
    cores = usable_cores()
    given = {item.split("=", 1)[0].strip() for item in cell.overrides}
    return [f"{key}={max(1, cores // jobs)}" for key in ("trainer.torch_threads", "env.num_threads")
            if key not in given]


def cell_spec(sweep: Sweep, tracker: Tracker, parent: str, index: int, local_jobs: int = 1) -> dict:
    """What a CellJob needs. `local_jobs`: cells at a time on this machine (their threads are split)."""
    cell = sweep.cells[index]
    fresh = ["--config", cell.config, *sweep.overrides(index, parent), *_thread_overrides(cell, local_jobs)]
    return {"index": index, "describe": cell.describe(), "uri": sweep.uri, "exp_id": tracker.exp_id,
            "parent": parent, "fresh": fresh,
            "log": str((sweep.out / f"cell{index}.log").resolve()), "pid": str((sweep.out / f"cell{index}.pid").resolve())}


def _report(sweep: Sweep, result: dict) -> dict:
    i, rc = result["cell"], result["exit_code"]
    where = "" if rc == 0 else f", log {result['log']}"
    print(f"[cell {i}: {sweep.cells[i].describe()}] exit {rc}{where}", file=sys.stderr)
    return {**result, **dict(sweep.cells[i].labels)}


class _Stop:
    """SIGINT/SIGTERM in the sweep's own process: stop submitting, stop the running cells, then exit."""

    def __init__(self):
        self.signum = None

    def __enter__(self):
        self._saved = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def _handle(self, signum, frame):
        self.signum = self.signum or signum

    def __exit__(self, *exc):
        for s, h in self._saved.items():
            signal.signal(s, h)


def _stop_cells(specs: list, jobs: list) -> None:
    """SIGTERM every running training process (each writes its checkpoint); SIGKILL what is left after the grace."""
    pids = []
    for spec in specs:
        try:
            pids.append(int(Path(spec["pid"]).read_text()))
        except (OSError, ValueError):
            continue
    for pid in pids:
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.time() + STOP_GRACE_S
    while time.time() < deadline and not all(job.done() for job in jobs):
        time.sleep(POLL_S)
    for job in jobs:
        if not job.done():
            job.cancel()
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def run_local(sweep: Sweep, tracker: Tracker, parent: str, todo: list, jobs: int) -> tuple[list, int | None]:
    """At most `jobs` cells at a time as submitit local jobs; (results, the signal that stopped the sweep or None)."""
    import submitit  # lazy: only when cells are launched (the tools' --help and errors stay fast)

    executor = submitit.LocalExecutor(folder=sweep.out / "submitit")
    executor.update_parameters(timeout_min=LOCAL_TIMEOUT_MIN)
    queue, running, results = list(todo), [], []
    with _Stop() as stop:
        while (queue or running) and stop.signum is None:
            while queue and len(running) < jobs:
                spec = cell_spec(sweep, tracker, parent, queue.pop(0), jobs)
                running.append((spec, executor.submit(CellJob(), spec)))
            time.sleep(POLL_S)
            for spec, job in [r for r in running if r[1].done()]:
                running.remove((spec, job))
                results.append(_report(sweep, _result(spec, job)))
        if stop.signum is not None:
            print(f"sweep: {signal.Signals(stop.signum).name}: stopping {len(running)} running cell(s); "
                  "the same command resumes the sweep", file=sys.stderr)
            _stop_cells([s for s, _ in running], [j for _, j in running])
            results += [_report(sweep, _result(s, j)) for s, j in running]
    return results, stop.signum


def _result(spec: dict, job) -> dict:
    try:
        return job.result()
    except Exception as exc:  # the job process itself died (killed, out of memory)
        line = (str(exc).strip().splitlines() or [type(exc).__name__])[-1][:300]
        return {"cell": spec["index"], "exit_code": None, "log": spec["log"], "resumed": False, "error": line}


def slurm_tasks(sweep: Sweep) -> dict:
    """One SLURM task per device: the cells' trainer.devices as tasks per node and trainer.num_nodes
    as nodes, which Lightning's SLURM environment joins into one DDP run; one shape per array."""
    shapes = {}
    for i, cell in enumerate(sweep.cells):
        t = load_config(cell.config, sweep.overrides(i, "0" * 32)).trainer
        shapes.setdefault((int(t.devices), int(t.num_nodes)), i)
    if len(shapes) > 1:
        (a, i), (b, j) = list(shapes.items())[:2]
        raise ConfigError(f"--launcher slurm: cells {i} and {j} ask for trainer.devices x num_nodes {a[0]} x {a[1]} "
                          f"and {b[0]} x {b[1]}; one job array has one shape: sweep them separately")
    (devices, nodes), = shapes
    return {"ntasks_per_node": devices, "nodes": nodes}


def slurm_executor(sweep: Sweep, slurm: dict, jobs: int):
    """submitit's SlurmExecutor with the sweep's parameters; a ConfigError off a SLURM login node."""
    import submitit  # lazy, as in run_local

    missing = [tool for tool in ("sbatch", "srun") if shutil.which(tool) is None]
    if missing:
        raise ConfigError(f"--launcher slurm: {' and '.join(missing)} not found on PATH; run it on a SLURM "
                          "login node (or --launcher local)")
    # every requeue resumes the cell from its checkpoint, so the time limit bounds a job, not a cell
    executor = submitit.SlurmExecutor(folder=sweep.out / "submitit", max_num_timeout=MAX_REQUEUES)
    executor.update_parameters(array_parallelism=jobs, job_name=f"{sweep.kind}-{sweep.key}", **slurm_tasks(sweep),
                               **{k: v for k, v in slurm.items() if v is not None})
    return executor


def _submission_refused(exc: BaseException) -> str:
    """sbatch's own message of a refused submission, in one line."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    said = [line for line in lines if "error" in line.lower()] or lines or [type(exc).__name__]
    return " ".join(said)[:400]


def submitit_errors() -> tuple:
    """What submitit raises when sbatch refuses a submission."""
    from submitit.core.utils import FailedJobError, FailedSubmissionError  # lazy, as in run_local

    return FailedJobError, FailedSubmissionError


def submit_slurm(sweep: Sweep, tracker: Tracker, parent: str, todo: list, executor) -> list:
    """One SLURM job array of the cells to do; the array's job ids."""
    specs = [cell_spec(sweep, tracker, parent, i) for i in todo]
    submitted = executor.map_array(CellJob(), specs)
    ids = [job.job_id for job in submitted]
    (sweep.out / "slurm_jobs.json").write_text(json.dumps({"cells": todo, "job_ids": ids}, indent=2))
    return ids


def open_sweep(sweep: Sweep, create: bool = True, only: int | None = None) -> tuple[Tracker, str | None]:
    """Validate every cell (or cell `only`), then find the parent run (or create it, and the output folder)."""
    sweep.validate(only)
    tracker = Tracker(sweep, create)
    parent = tracker.find_parent()
    if parent is None and create:
        parent = tracker.create_parent()
    if parent is not None:
        sweep.out.mkdir(parents=True, exist_ok=True)
    return tracker, parent


def run(sweep: Sweep, launcher: str = "local", jobs: int = 1, slurm: dict | None = None,
        only: int | None = None, elsewhere: Collection[int] = ()) -> dict:
    """Validate, find or create the parent, skip finished cells and those measured `elsewhere` (in
    another store), run (local) or submit (slurm) the rest.

    Returns {parent, tracker, results, skipped, submitted, signal}. `only` runs that one cell in
    this process (a SLURM array task of a hand-written script), without touching the parent's status.
    """
    if launcher not in ("local", "slurm"):
        raise ConfigError(f"--launcher {launcher!r}: expected local or slurm")
    executor = slurm_executor(sweep, slurm or {}, jobs) if launcher == "slurm" and only is None else None
    fresh_out = not sweep.out.exists()
    tracker, parent = open_sweep(sweep, only=only)
    print(f"sweep {sweep.key}: parent run {parent}, {len(sweep.cells)} cells, experiment {sweep.experiment}",
          file=sys.stderr)
    done = tracker.children(parent, "FINISHED")
    wanted = [only] if only is not None else list(range(len(sweep.cells)))
    skipped = [i for i in wanted if i in done or i in elsewhere]
    todo = [i for i in wanted if i not in skipped]
    if skipped:
        print(f"skipping finished cells {[i for i in skipped if i in done]}"
              + (f" and cells measured elsewhere {[i for i in skipped if i not in done]}"
                 if any(i not in done for i in skipped) else ""), file=sys.stderr)
    out = {"parent": parent, "tracker": tracker, "results": [], "skipped": skipped, "submitted": [], "signal": None}
    if only is not None:
        out["results"] = [_report(sweep, CellJob()(cell_spec(sweep, tracker, parent, i))) for i in todo]
        return out
    if launcher == "slurm" and todo:
        try:
            out["submitted"] = submit_slurm(sweep, tracker, parent, todo, executor)
        except (submitit_errors() + (OSError,)) as exc:
            if fresh_out and not tracker.children(parent):  # nothing half-created: the parent and folder go again
                tracker.client.delete_run(parent)
                shutil.rmtree(sweep.out, ignore_errors=True)
            raise ConfigError(f"--launcher slurm: sbatch refused the array: {_submission_refused(exc)}") from None
    if todo:
        tracker.client.update_run(parent, "RUNNING")
    if launcher == "slurm":
        print(f"submitted {len(todo)} cell(s) as SLURM array job(s) {sorted(set(j.split('_')[0] for j in out['submitted']))}; "
              "when they are done, run the same command with --collect", file=sys.stderr)
    else:
        out["results"], out["signal"] = run_local(sweep, tracker, parent, todo, jobs)
    return out


def status_table(sweep: Sweep, tracker: Tracker, parent: str, failures: list) -> str:
    """Markdown: each cell's labels, newest run, its status and, for failures, the exit code and log."""
    runs = tracker.children(parent)
    failed = {f["cell"]: f for f in failures}
    names = [k for k, _ in sweep.cells[0].labels if k != "config"] if sweep.cells else []  # config: its own column
    lines = ["| cell | config | " + " | ".join(names) + " | status | run | note |",
             "|---|---|" + "---|" * len(names) + "---|---|---|"]
    for i, cell in enumerate(sweep.cells):
        run = runs.get(i, [None])[0]
        note = ""
        if i in failed:
            note = f"exit {failed[i]['exit_code']}, log {failed[i]['log']}" + (f" ({failed[i]['error']})"
                                                                               if failed[i].get("error") else "")
        lines.append(f"| {i} | {cell.config} | " + " | ".join(str(v) for k, v in cell.labels if k != "config") +
                     f" | {run.info.status if run else 'not run'} | {run.info.run_id if run else ''} | {note} |")
    return "\n".join(lines) + "\n"
