"""The random generators' states, stored in and restored from Lightning checkpoints: torch's, numpy's,
python's and CUDA's (the current device's)."""
from __future__ import annotations

import random

import numpy as np
import torch


def rng_state() -> dict:
    """The generators' states as tensors and plain Python values (loadable with weights_only=True):
    torch's, numpy's, python's and, once CUDA is in use, the current device's (not every visible
    GPU's, so that a machine with fewer GPUs can resume it)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": {"kind": str(kind), "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "cached_gaussian": float(gauss)}}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state()  # this process's device: one rank, one GPU
    return state


def set_rng_state(state: dict) -> None:
    n = state["numpy"]
    torch.set_rng_state(state["torch"])
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        cuda = state["cuda"]
        if isinstance(cuda, (list, tuple)):  # an older checkpoint: every visible GPU's state
            cuda = cuda[min(torch.cuda.current_device(), len(cuda) - 1)] if len(cuda) else None
        if cuda is not None:
            torch.cuda.set_rng_state(cuda)  # whatever the GPU count of the machine that saved it
