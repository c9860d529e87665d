"""Adam whose state lives in shared memory, for asynchronous (Hogwild) A3C workers.

As SAVN's `SharedAdam` (and ikostrikov's pytorch-a3c): the moment estimates and the step count
are allocated up front and moved to shared memory, so one optimizer state serves every worker
process; each worker copies its gradients onto the shared parameters and calls `step()`, without
locks (Recht et al. 2011).

Where eps enters (`eps_placement`):
  before_correction  SAVN's optimizers/shared_adam.py: p -= lr sqrt(1-b2^t)/(1-b1^t) * m / (sqrt(v) + eps),
                     eps added to sqrt(v) before the bias correction.
  after_correction   torch's Adam: p -= lr/(1-b1^t) * m / (sqrt(v)/sqrt(1-b2^t) + eps).
The two agree once eps' = eps / sqrt(1 - b2^t) replaces eps in torch's rule, so before_correction
sets each group's eps to that before every fused step, from the shared step count t (the same
count for every parameter, since every step updates them all). With eps = 1e-3 and gradients of
1e-4..1e-3, SAVN's first steps are 16-29x smaller than torch's; the two match from t ~ 5,000.
Under Hogwild another worker may step between the count's read and the update, as in SAVN's own
code, so t can be one step stale."""
from __future__ import annotations

import math

import torch

from src.config.schema import ADAM_EPS_PLACEMENTS


class SharedAdam(torch.optim.Adam):
    def __init__(self, params, lr: float, eps: float, amsgrad: bool, eps_placement: str = "after_correction"):
        if eps_placement not in ADAM_EPS_PLACEMENTS:
            raise ValueError(f"eps_placement={eps_placement!r}: choose one of {', '.join(ADAM_EPS_PLACEMENTS)}")
        # fused: one pass over each parameter, in place on the shared tensors (on this CPU 16 ms
        # per step of the 7.5M-parameter navigation agent, against 100 ms for the per-tensor loop);
        # betas as SAVN's (torch's defaults)
        super().__init__(params, lr=lr, eps=eps, amsgrad=amsgrad, betas=(0.9, 0.999), fused=True)
        self.eps, self.eps_placement = eps, eps_placement
        for group in self.param_groups:
            for p in group["params"]:
                state = self.state[p]
                state["step"] = torch.zeros((), dtype=torch.float32)  # fused Adam's float step count
                state["exp_avg"] = torch.zeros_like(p)
                state["exp_avg_sq"] = torch.zeros_like(p)
                if amsgrad:
                    state["max_exp_avg_sq"] = torch.zeros_like(p)
        self.share_memory()

    @torch.no_grad()
    def step(self, closure=None):
        if self.eps_placement == "before_correction":
            for group in self.param_groups:
                t = float(self.state[group["params"][0]]["step"]) + 1  # the count this step will reach
                group["eps"] = self.eps / math.sqrt(1.0 - group["betas"][1] ** t)
        return super().step(closure)

    def __getstate__(self) -> dict:  # a worker process gets the placement with the shared state
        return {**super().__getstate__(), "eps": self.eps, "eps_placement": self.eps_placement}

    def share_memory(self) -> "SharedAdam":
        """Move every state tensor to shared memory (again after load_state_dict, which copies)."""
        for state in self.state.values():
            for value in state.values():
                if torch.is_tensor(value):
                    value.share_memory_()
        return self

    def load_state_dict(self, state_dict: dict) -> None:
        super().load_state_dict(state_dict)
        self.share_memory()

    @property
    def steps(self) -> int:
        """Optimizer steps taken so far, by all workers together."""
        return int(next(iter(self.state.values()))["step"].item())
