"""`trainer.precision: auto`: bf16 autocast of the conv trunk only where the hardware does bf16
dot products natively; and `trainer.accelerator: auto` for the asynchronous algorithms, which run
on the CPU.

A CPU does bf16 convolutions natively with AMX-BF16 tiles (Sapphire Rapids and later) or with
AVX-512 BF16 (`avx512_bf16`: Cooper Lake, Zen 4, Zen 5); oneDNN emulates them everywhere else
(AVX2 only, or AVX-512 without `avx512_bf16`), 3-7x slower than fp32: a tiny CoinRun run took
30.0 s in bf16-mixed against 10.3 s in 32-true on an AVX-512 Xeon without either (docs/speed.md).
GPUs before compute capability 8 (V100, T4) emulate bf16 too. So `auto` picks bf16-mixed on a
CUDA device with native bf16 and on a CPU whose /proc/cpuinfo flags name `amx_bf16` or
`avx512_bf16`, 16-mixed (fp16 with Lightning's gradient scaler) on a CUDA device without native
bf16, and 32-true elsewhere. The resolved values are what the run's config, MLflow params and
checkpoint record: load_config resolves them, the one way a config is made (a resume takes the
resolved values from its checkpoint).
"""
from __future__ import annotations

from pathlib import Path

from src.machine import on_cuda

CPUINFO = Path("/proc/cpuinfo")


NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo flags of native bf16 dot products


def cpu_flags(cpuinfo: Path | None = None) -> set:
    """The whole flags of the flags lines of /proc/cpuinfo (empty where it cannot be read)."""
    try:
        text = (cpuinfo or CPUINFO).read_text()
    except OSError:
        return set()
    return {f for line in text.splitlines() if line.startswith("flags") for f in line.split()}


def cpu_native_bf16(cpuinfo: Path | None = None) -> str | None:
    """The first flag of NATIVE_BF16_FLAGS that the CPU advertises, or None where bf16 would be emulated."""
    flags = cpu_flags(cpuinfo)
    return next((f for f in NATIVE_BF16_FLAGS if f in flags), None)


def cpu_kind(cpuinfo: Path | None = None) -> str:
    """The CPU kinds the speed tables are kept for (docs/speed.md): amx (AMX-BF16 tiles),
    avx512_bf16 (AVX-512 with native bf16), avx512 (without), avx2, else other."""
    flags = cpu_flags(cpuinfo)
    if "amx_bf16" in flags:
        return "amx"
    if "avx512_bf16" in flags:
        return "avx512_bf16"
    return "avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else "other"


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
    return "bf16-mixed" if cpu_native_bf16() else "32-true"
