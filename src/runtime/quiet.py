"""Known third-party noise on a run's terminal, silenced at its source (issue 32): logger levels and
warning filters for the lines that say nothing about this run, never a hidden stderr. A real
warning or error from these libraries still shows.

  Lightning   INFO lines: "GPU available ...", "TPU available ...", the LitLogger tip,
              "`Trainer.fit` stopped: `max_epochs=N` reached." (inside the bar's line),
              "`weights_only` was not set ..." when a checkpoint is read
  Lightning   its MLflow logger's "Experiment with name X not found. Creating it." (a WARNING)
  MLflow      INFO lines of the sqlite store's migrations ("Creating initial MLflow database tables")
  torch       the FutureWarning "`isinstance(treespec, LeafSpec)` is deprecated" that Lightning's
              pytree helper triggers
  Gym         the four-line "unmaintained" notice printed on import (procgen imports gym 0.26)
  MLflow      the "Downloading artifacts" bar of a tool that reads artifacts back
  MLflow      the sqlite store's traceback of a failed write, logged before it raises: a run stops on
              that exception in one line that names the store and the checkpoint to resume from
  Lightning   the hint that `srun` is on PATH but not used, on any machine with SLURM installed: a
              run started outside SLURM is not a SLURM run, and the sweep engine's SLURM cells start
              their training inside an srun task (src/sweep_cell.py), where Lightning does not warn
"""
from __future__ import annotations

import logging
import os
import warnings

INFO_LOGGERS = ("lightning.pytorch", "lightning.fabric", "mlflow", "alembic")
WARNING_MESSAGES = (r"`isinstance\(treespec, LeafSpec\)` is deprecated",
                    r"The `srun` command is available on your system but is not used",
                    r"Encountered `nan` values in tensor")  # a NaN loss: the guard stops the run in one line


def quiet_loggers() -> None:
    """Only the INFO loggers (MLflow's and alembic's store migrations, Lightning's): for a tool that
    opens a store without starting Lightning. Call after `import mlflow`, which sets its own level."""
    for name in INFO_LOGGERS:
        logging.getLogger(name).setLevel(logging.WARNING)


def quiet_third_party() -> None:
    """Idempotent; call before the libraries print (Lightning and MLflow set their own levels when
    imported, so they are imported here first)."""
    import lightning.pytorch  # noqa: F401
    import mlflow  # noqa: F401

    quiet_loggers()
    logging.getLogger("lightning.pytorch.loggers.mlflow").setLevel(logging.ERROR)
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)  # a failed store's traceback: the
    # run stops on the exception it re-raises, in one line (src/runtime/tracking.py StoreLost)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    for message in WARNING_MESSAGES:
        warnings.filterwarnings("ignore", message=message)
    quiet_gym_notice()


def quiet_gym_notice() -> None:
    """gym prints gym_notices' entry for its version at import: drop the entries before it looks."""
    try:
        import gym_notices.notices as notices  # lazy and optional: only with gym installed
    except ImportError:
        return
    notices.notices.clear()
