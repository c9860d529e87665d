"""What this machine offers a run, read at each call (so that tests can patch `os.sched_getaffinity`,
`os.cpu_count` and `torch.cuda.is_available` and derive their expected figures from the same
patched inputs): the cores this process may run on, and whether a run's accelerator is CUDA."""
from __future__ import annotations

import os


def usable_cores() -> int:
    """The CPU affinity (taskset, SLURM's cgroup) where the OS reports one, else the core count."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def on_cuda(accelerator: str) -> bool:
    """Whether a run with this trainer.accelerator runs on a CUDA device (`auto`: when one is there)."""
    if accelerator in ("gpu", "cuda"):
        return True
    if accelerator != "auto":
        return False
    import torch  # here, so that loading a config does not import torch

    return torch.cuda.is_available()
