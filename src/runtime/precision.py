"""`trainer.precision: auto`: bf16 autocast of the conv trunk only where the hardware makes it faster.

With AMX-BF16, bf16-mixed updates are 1.7x as fast as fp32 (README, Speed), but without AMX
the CPU emulates bf16 convolutions: a tiny CoinRun run took 30.0 s in bf16-mixed against 10.3 s
in 32-true on an AVX-512 Xeon without AMX. So `auto` picks bf16-mixed on a CUDA
device with bf16 and on a CPU with AMX-BF16, and 32-true elsewhere. The resolved value is what
the run's config, MLflow params and checkpoint record: load_config resolves it, the one way a
config is made (a resume takes the resolved value from its checkpoint).
"""
from __future__ import annotations

from pathlib import Path

CPUINFO = Path("/proc/cpuinfo")


def cpu_has_amx_bf16(cpuinfo: Path | None = None) -> bool:
    """The CPU advertises the AMX-BF16 tile instructions (Linux /proc/cpuinfo flags)."""
    try:
        text = (cpuinfo or CPUINFO).read_text()
    except OSError:
        return False
    return any(line.startswith("flags") and "amx_bf16" in line.split() for line in text.splitlines())


def resolve_precision(precision: str, accelerator: str) -> str:
    """`precision` unchanged unless it is `auto`; then bf16-mixed where it pays off, else 32-true."""
    if precision != "auto":
        return precision
    import torch  # here, so that loading a config does not import torch

    on_cuda = accelerator in ("gpu", "cuda") or (accelerator == "auto" and torch.cuda.is_available())
    if on_cuda:
        return "bf16-mixed" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "32-true"
    return "bf16-mixed" if cpu_has_amx_bf16() else "32-true"
