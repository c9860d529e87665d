"""The generators' states stored in checkpoints: a round trip, and CUDA states across GPU counts."""
from __future__ import annotations

import random

import numpy as np
import torch

from src.runtime.rng import rng_state, set_rng_state


def test_rng_state_round_trip():
    state = rng_state()
    first = (torch.rand(3), np.random.rand(3), random.random())
    set_rng_state(state)
    again = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(first[0], again[0]) and np.array_equal(first[1], again[1]) and first[2] == again[2]


class _FakeCuda:
    """torch.cuda's RNG calls on a machine with `count` GPUs (patched in; no CUDA needed)."""

    def __init__(self, count: int, current: int = 0):
        self.states = [torch.full((8,), i, dtype=torch.uint8) for i in range(count)]
        self.current, self.set = current, []

    def _set(self, state, device: int) -> None:
        if device >= len(self.states):
            raise IndexError(f"no CUDA device {device} (this machine has {len(self.states)})")
        self.set.append(state.clone())

    def install(self, monkeypatch):
        for name, value in (("is_available", lambda: True), ("is_initialized", lambda: True),
                            ("device_count", lambda: len(self.states)), ("current_device", lambda: self.current),
                            ("get_rng_state", lambda device="cuda": self.states[self.current].clone()),
                            ("get_rng_state_all", lambda: [s.clone() for s in self.states]),
                            ("set_rng_state", lambda state, device="cuda": self._set(state, self.current)),
                            ("set_rng_state_all", lambda states: [self._set(s, i) for i, s in enumerate(states)])):
            monkeypatch.setattr(torch.cuda, name, value)


def test_a_checkpoint_from_two_gpus_resumes_on_one(monkeypatch):
    """The RNG state holds the current device's CUDA generator only; an older checkpoint with every
    visible GPU's state (two here) restores on a one-GPU machine from its first entry, with no
    IndexError (torch.cuda.set_rng_state_all would index a second GPU that is not there)."""
    two = _FakeCuda(2, current=1)
    two.install(monkeypatch)
    saved = rng_state()
    assert torch.equal(saved["cuda"], two.states[1])  # the current device's, not a list
    one = _FakeCuda(1)
    one.install(monkeypatch)
    set_rng_state(saved)
    assert len(one.set) == 1 and torch.equal(one.set[0], two.states[1])
    old = {**saved, "cuda": [s.clone() for s in two.states]}  # the older format: every GPU's
    set_rng_state(old)
    assert len(one.set) == 2 and torch.equal(one.set[1], two.states[0])
