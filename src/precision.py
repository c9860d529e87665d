"""`trainer.precision: auto`: bf16 autocast of the conv trunk only where the hardware makes it
faster; and `trainer.accelerator: auto` for the asynchronous algorithms, which run on the CPU.

With AMX-BF16, bf16-mixed updates are 1.7x as fast as fp32 (docs/speed.md), but without AMX
the CPU emulates bf16 convolutions: a tiny CoinRun run took 30.0 s in bf16-mixed against 10.3 s
in 32-true on an AVX-512 Xeon without AMX. GPUs before compute capability 8 (V100, T4) emulate
bf16 too. So `auto` picks bf16-mixed on a CUDA device with native bf16 and on a CPU with
AMX-BF16, 16-mixed (fp16 with Lightning's gradient scaler) on a CUDA device without native
bf16, and 32-true elsewhere. The resolved values are what the run's config, MLflow params and
checkpoint record: load_config resolves them, the one way a config is made (a resume takes the
resolved values from its checkpoint).
"""
from __future__ import annotations

from pathlib import Path

from src.machine import on_cuda

CPUINFO = Path("/proc/cpuinfo")


def cpu_has_amx_bf16(cpuinfo: Path | None = None) -> bool:
    """The CPU advertises the AMX-BF16 tile instructions (Linux /proc/cpuinfo flags)."""
    try:
        text = (cpuinfo or CPUINFO).read_text()
    except OSError:
        return False
    return any(line.startswith("flags") and "amx_bf16" in line.split() for line in text.splitlines())


def resolve_accelerator(accelerator: str, asynchronous: bool) -> str:
    """`accelerator` unchanged, except `auto` for an asynchronous algorithm (A3C, SAVN): `cpu`. Their Hogwild workers share
    the agent and SharedAdam's state through CPU shared memory (`share_memory_()` does nothing on
    CUDA tensors, and a CPU worker cannot hand its gradient to a CUDA parameter), so on a CUDA host
    Lightning's `auto` would break them; validation refuses `gpu`/`cuda` for them in one line."""
    return "cpu" if accelerator == "auto" and asynchronous else accelerator


def resolve_precision(precision: str, accelerator: str) -> str:
    """`precision` unchanged unless it is `auto`; then bf16-mixed where bf16 is native, 16-mixed on
    a CUDA device without native bf16, else 32-true."""
    if precision != "auto":
        return precision
    import torch  # here, so that loading a config does not import torch

    if on_cuda(accelerator):
        if not torch.cuda.is_available():
            return "32-true"
        return "bf16-mixed" if torch.cuda.is_bf16_supported(including_emulation=False) else "16-mixed"
    return "bf16-mixed" if cpu_has_amx_bf16() else "32-true"
