"""The startup line of what bf16 would give on this machine.

The default precision is 32-true: at 10 paired seeds the precision check could not tell bf16's
learning from fp32's either way (docs/speed.md), so no default takes bf16 silently. Where the CPU
does bf16 dot products natively (`amx_bf16` or `avx512_bf16`, src/precision.py), bf16-mixed ran
the CoinRun loop 1.8-2x faster, a speed a user should know is there. So a CPU run in 32-true on such
a CPU times its conv trunk's forward+backward in both precisions, at the run's minibatch capped to
PROBE_FRAMES frames (the median of compile_choice.STEPS calls after a warm-up, a few seconds), and
prints one line with the ratio; both timings go to MLflow as `bf16_probe.*` params. Nothing is
timed where bf16 would be emulated (3-7x slower), on CUDA, or for an agent without a conv trunk.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from omegaconf import DictConfig, OmegaConf

from src.config.schema import rollout_envs
from src.machine import on_cuda
from src.precision import cpu_native_bf16
from src.run.compile_choice import per_call

PROBE_FRAMES = 256  # the probe's batch: a minibatch's shape, small enough to cost seconds


@dataclass(frozen=True)
class Bf16Note:
    flag: str          # the cpuinfo flag of native bf16
    frames: int
    fp32_s: float      # median seconds of one forward+backward, 32-true
    bf16_s: float      # the same under bf16 autocast

    def params(self) -> dict:
        return {"bf16_probe.fp32_s": round(self.fp32_s, 4), "bf16_probe.bf16_s": round(self.bf16_s, 4),
                "bf16_probe.frames": self.frames}

    def line(self) -> str:
        return (f"precision 32-true: bf16-mixed would be {self.fp32_s / self.bf16_s:.2f}x as fast here ({self.flag}; "
                f"the conv trunk's forward+backward at {self.frames} frames, {self.bf16_s:.3f} s against "
                f"{self.fp32_s:.3f} s); its learning is not shown equal to fp32's (docs/speed.md): "
                "trainer.precision=bf16-mixed takes it")


def probe_frames(cfg: DictConfig) -> int:
    """The probe's batch: the run's minibatch, capped to PROBE_FRAMES."""
    a = cfg.algo
    return max(1, min(PROBE_FRAMES, rollout_envs(cfg) * a.num_steps // a.num_minibatches))


def probe(cfg: DictConfig) -> Bf16Note | None:
    """The timing, for a 32-true CPU run on a CPU with native bf16 and a conv trunk; else None."""
    flag = cpu_native_bf16()
    if cfg.trainer.precision != "32-true" or on_cuda(cfg.trainer.accelerator) or flag is None:
        return None
    return time_trunk(cfg, flag)


def time_trunk(cfg: DictConfig, flag: str = "") -> Bf16Note | None:
    """The trunk's forward+backward at probe_frames(cfg) frames in 32-true and under bf16 autocast,
    on the CPU, whatever it does natively (the speed tables time emulated bf16 this way too); None
    for an agent without a conv trunk. The run's RNG is left as it was."""
    from src.models.build import build_agent  # here: loading this module must not build models

    frames = probe_frames(cfg)
    with torch.random.fork_rng(devices=[]):
        trunk = getattr(build_agent(OmegaConf.merge(cfg, {"trainer": {"compile": False}})), "trunk", None)
        if trunk is None:
            return None
        fp32 = per_call(trunk, frames, "cpu", None, backward=True)
        bf16 = per_call(trunk, frames, "cpu", torch.bfloat16, backward=True)
    return Bf16Note(flag, frames, fp32, bf16)
