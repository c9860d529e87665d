"""The wiring of a run, above the algorithms: the preflight (memory.py, dry_run.py), the trainer and
its callbacks (trainer.py), one run's fit and how it ends (fit.py), the checkpoints a run writes
and reads (checkpoints.py) and resume plans (resume.py). src.train and src.evaluate, the entry
points, use this package; nothing below it (algos, rollout, models, envs, diagnostics, runtime's
services) imports it."""
from __future__ import annotations
