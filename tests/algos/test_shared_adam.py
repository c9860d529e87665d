"""src/algos/shared_adam.py: two real worker processes (spawn) step one shared state in turn; the
parameters follow SAVN's update rule written out by hand (eps on sqrt(v) before the bias
correction), and torch's placement, which the same test would fail, follows torch's."""
import math

import pytest
import torch
import torch.multiprocessing as mp

from src.algos.shared_adam import SharedAdam
from src.config import load_config
from src.errors import ConfigError

LR, EPS, B1, B2, STEPS = 1e-4, 1e-3, 0.9, 0.999, 10


def gradient(t: int) -> torch.Tensor:
    """The t-th step's gradient: elements of 1e-4..1e-3 (the range where the placements differ), both signs."""
    base = torch.linspace(1e-4, 1e-3, 6, dtype=torch.float64)
    return (base * (1 + 0.3 * math.sin(t)) * torch.tensor([1, -1, 1, 1, -1, 1.0], dtype=torch.float64)).float()


def worker(rank: int, params: list, optimizers: list, turns: list) -> None:
    """Worker `rank` takes the even (0) or odd (1) steps, waiting for its turn each time."""
    torch.set_num_threads(1)
    for t in range(rank, STEPS, 2):
        turns[rank].acquire()
        for p, opt in zip(params, optimizers):
            p.grad = gradient(t + 1)
            opt.step()
        turns[1 - rank].release()


def by_hand(placement: str) -> torch.Tensor:
    """AMSGrad Adam over the STEPS gradients, in float64: SAVN's shared_adam.py, or torch's rule."""
    p, m, v, vmax = (torch.zeros(6, dtype=torch.float64) for _ in range(4))
    for t in range(1, STEPS + 1):
        g = gradient(t).double()
        m = B1 * m + (1 - B1) * g
        v = B2 * v + (1 - B2) * g * g
        vmax = torch.maximum(vmax, v)
        bc1, bc2 = 1 - B1 ** t, 1 - B2 ** t
        if placement == "before_correction":
            p = p - LR * math.sqrt(bc2) / bc1 * m / (vmax.sqrt() + EPS)
        else:
            p = p - LR / bc1 * m / (vmax.sqrt() / math.sqrt(bc2) + EPS)
    return p


def test_two_workers_stepping_the_shared_state_follow_savns_formula():
    params = [torch.nn.Parameter(torch.zeros(6)) for _ in range(2)]
    optimizers = [SharedAdam([p], lr=LR, eps=EPS, amsgrad=True, eps_placement=where)
                  for p, where in zip(params, ("before_correction", "after_correction"))]
    for p in params:
        p.data.share_memory_()
    ctx = mp.get_context("spawn")
    turns = [ctx.Semaphore(1), ctx.Semaphore(0)]
    procs = [ctx.Process(target=worker, args=(rank, params, optimizers, turns)) for rank in (0, 1)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(timeout=120)
    assert [proc.exitcode for proc in procs] == [0, 0]
    assert [opt.steps for opt in optimizers] == [STEPS, STEPS]  # both workers' steps, on one shared count
    savn, torch_rule = by_hand("before_correction"), by_hand("after_correction")
    assert torch.allclose(params[0].data.double(), savn, rtol=1e-5, atol=0)
    assert torch.allclose(params[1].data.double(), torch_rule, rtol=1e-5, atol=0)
    # torch's placement moves these parameters 2-6x further in 10 steps: it would fail SAVN's formula
    ratio = (torch_rule / savn).abs()
    assert ratio.min() > 2 and not torch.allclose(params[1].data.double(), savn, rtol=0.5, atol=0)


def test_the_placement_is_a_choice_of_the_shared_adam():
    assert load_config("navigation_a3c.yaml").algo.adam_eps_placement == "before_correction"
    assert load_config("navigation_savn.yaml").algo.adam_eps_placement == "before_correction"
    assert load_config("navigation_a2c.yaml").algo.adam_eps_placement == "after_correction"
    with pytest.raises(ConfigError, match="applies to the shared Adam of a3c, savn; algo.name=a2c"):
        load_config("navigation_a2c.yaml", ["algo.adam_eps_placement=before_correction"])
    with pytest.raises(ConfigError, match="algo.adam_eps_placement='before' is not allowed; choose one of: before_correction, after_correction"):
        load_config("navigation_a3c.yaml", ["algo.adam_eps_placement=before"])
    with pytest.raises(ValueError, match="eps_placement='x'"):
        SharedAdam([torch.nn.Parameter(torch.zeros(1))], lr=LR, eps=EPS, amsgrad=True, eps_placement="x")
