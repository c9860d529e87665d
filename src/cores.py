"""The cores this process may run on: its CPU affinity (taskset, SLURM's cgroup) where the OS
reports one, else the machine's count. Read at each call, so tests can patch `os.sched_getaffinity`
and `os.cpu_count` and derive their expected figures from the same patched inputs."""
from __future__ import annotations

import os


def usable_cores() -> int:
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)
