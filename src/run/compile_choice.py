"""`trainer.compile: auto`: compile the conv trunk only where it measures faster, on this machine,
for this run's shapes and precision.

Whether torch.compile pays depends on the CPU and the precision: on a Zen 5 EPYC it made the
feed-forward fp32 loop 1.21x faster, on an AMX Xeon it made the bf16 loop slower (docs/speed.md).
So `auto` times the trunk's share of one update both ways, on synthetic frames, before the run
starts: T rollout steps of inference at the env batch B, and update_epochs x num_minibatches
forward+backward passes at a minibatch's B*T/num_minibatches frames, each the median of STEPS
calls after a warm-up call (the compiled trunk compiles in its warm-up, its dynamic batch serving
both sizes). The faster wins. The choice replaces `auto` in the run's config, so MLflow params,
the checkpoint and a resume record true or false; both timings go to MLflow as
`compile_auto.*` params and to one console line. The run's RNG is left as it was.

Nothing is timed (auto means false) where nothing would be compiled the same way in every
process: the navigation agent (no conv trunk) and the asynchronous workers of A3C and SAVN.
Validation refuses auto with DDP, where ranks could choose differently.
"""
from __future__ import annotations

import copy
import statistics
import time
from dataclasses import dataclass

import torch
from omegaconf import DictConfig, OmegaConf

from src.config.algorithms import algo_spec
from src.config.families import family_spec
from src.config.schema import rollout_envs
from src.machine import on_cuda

STEPS = 3  # timed calls per shape and mode, after one warm-up call
TIMER = time.perf_counter  # the clock (tests patch it)


@dataclass(frozen=True)
class CompileChoice:
    compile: bool
    eager_s: float | None = None      # the trunk's seconds per update, eager
    compiled_s: float | None = None   # the same, compiled (its compilation excluded)
    reason: str = ""

    def params(self) -> dict:
        """The MLflow params of a timed choice (none when nothing was timed)."""
        if self.eager_s is None:
            return {}
        return {"compile_auto.eager_s_per_update": round(self.eager_s, 4),
                "compile_auto.compiled_s_per_update": round(self.compiled_s, 4),
                "compile_auto.choice": self.compile}

    def line(self) -> str:
        if self.eager_s is None:
            return f"compile auto: eager ({self.reason})"
        return (f"compile auto: {'compiled' if self.compile else 'eager'}, the conv trunk's share of an update "
                f"{self.compiled_s:.3f} s compiled against {self.eager_s:.3f} s eager ({self.reason})")


def timed(cfg: DictConfig) -> bool:
    """Whether `auto` is decided by timing for this config (else it means false)."""
    return family_spec(cfg).impala_agent and not algo_spec(cfg).asynchronous


def resolve(cfg: DictConfig) -> tuple[DictConfig, CompileChoice | None]:
    """`cfg` with trainer.compile true or false; the choice when it was `auto`, else None."""
    if cfg.trainer.compile != "auto":
        return cfg, None
    choice = choose(cfg) if timed(cfg) else CompileChoice(False, reason="no conv trunk shared by every process")
    resolved = OmegaConf.merge(cfg, {"trainer": {"compile": choice.compile}})
    OmegaConf.set_readonly(resolved, OmegaConf.is_readonly(cfg))
    return resolved, choice


def choose(cfg: DictConfig) -> CompileChoice:
    """Time the trunk of cfg's agent eager and compiled; the faster wins (ties stay eager)."""
    from src.models.build import build_agent  # here: loading this module must not build models

    a = cfg.algo
    B, T = rollout_envs(cfg), a.num_steps
    minibatch = max(1, B * T // a.num_minibatches)
    passes = (1 if algo_spec(cfg).single_pass else a.update_epochs) * a.num_minibatches
    device = "cuda" if on_cuda(cfg.trainer.accelerator) and torch.cuda.is_available() else "cpu"
    half = {"bf16-mixed": torch.bfloat16, "16-mixed": torch.float16}.get(cfg.trainer.precision)
    with torch.random.fork_rng(devices=[] if device == "cpu" else None):
        eager = build_agent(OmegaConf.merge(cfg, {"trainer": {"compile": False}})).trunk.to(device)
        compiled = copy.deepcopy(eager)
        compiled.compile()
        seconds = {}
        for name, trunk in (("eager", eager), ("compiled", compiled)):
            infer = per_call(trunk, B, device, half, backward=False)
            train = per_call(trunk, minibatch, device, half, backward=True)
            seconds[name] = T * infer + passes * train
    faster = seconds["compiled"] < seconds["eager"]
    return CompileChoice(faster, seconds["eager"], seconds["compiled"],
                         reason=f"median of {STEPS} calls at {B} and {minibatch} frames, {cfg.trainer.precision}")


def per_call(trunk, frames: int, device: str, half, backward: bool) -> float:
    """Median seconds of one trunk call on `frames` random frames (+ backward), after a warm-up call."""
    obs = torch.randint(0, 256, (frames, *trunk.obs_shape), dtype=torch.uint8, device=device)

    def call():
        with torch.set_grad_enabled(backward), \
                torch.autocast(device, dtype=half or torch.bfloat16, enabled=half is not None):
            out = trunk(obs)
        if backward:
            out.float().sum().backward()
        if device != "cpu":
            torch.cuda.synchronize()

    call()  # warm-up: lazy init, and the compiled trunk's compilation
    times = []
    for _ in range(STEPS):
        start = TIMER()
        call()
        times.append(TIMER() - start)
    trunk.zero_grad(set_to_none=True)
    return statistics.median(times)
