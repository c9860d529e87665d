"""`trainer.precision: auto` resolves to bf16-mixed only on hardware that does bf16 natively."""
from __future__ import annotations

import pytest

from src.config import load_config
from src import precision
from src.precision import cpu_native_bf16, resolve_precision

# The four CPU kinds met (flags abridged from real /proc/cpuinfo lines): a Sapphire Rapids Xeon (AMX),
# a Zen 5 EPYC (AVX-512 with avx512_bf16, no AMX), a Cascade Lake Xeon (AVX-512, no bf16), a Zen 3 EPYC (AVX2).
CPU_KINDS = {
    "amx": ("flags\t\t: fpu avx2 avx512f avx512bw avx512_vnni avx512_bf16 amx_bf16 amx_tile amx_int8\n",
            "amx_bf16", "bf16-mixed"),
    "avx512_bf16": ("flags\t\t: fpu avx2 avx512f avx512bw avx512_vnni avx512_bf16 avx512_vbmi2\n",
                    "avx512_bf16", "bf16-mixed"),
    "avx512": ("flags\t\t: fpu avx2 avx512f avx512bw avx512cd avx512dq avx512vl avx512_vnni\n", None, "32-true"),
    "avx2": ("flags\t\t: fpu sse4_2 avx avx2 fma bmi2 sha_ni vaes vpclmulqdq\n", None, "32-true"),
}


@pytest.mark.parametrize("kind", list(CPU_KINDS))
def test_native_bf16_is_read_from_the_cpuinfo_flags(tmp_path, kind):
    cpuinfo, flag, _ = CPU_KINDS[kind]
    (tmp_path / "cpuinfo").write_text("processor\t: 0\n" + cpuinfo + "processor\t: 1\n" + cpuinfo)
    assert cpu_native_bf16(tmp_path / "cpuinfo") == flag


@pytest.mark.parametrize("kind", list(CPU_KINDS))
def test_the_cpu_kind_of_the_speed_tables(tmp_path, kind):
    from src.precision import cpu_kind

    (tmp_path / "cpuinfo").write_text(CPU_KINDS[kind][0])
    assert cpu_kind(tmp_path / "cpuinfo") == kind
    assert cpu_kind(tmp_path / "missing") == "other"


def test_only_whole_flags_on_the_flags_line_count(tmp_path):
    (tmp_path / "near").write_text("flags\t\t: fpu amx_bf16x avx512_bf16_x\nbugs\t\t: amx_bf16 avx512_bf16\n")
    assert cpu_native_bf16(tmp_path / "near") is None
    assert cpu_native_bf16(tmp_path / "missing") is None


@pytest.mark.parametrize("kind", list(CPU_KINDS))
def test_auto_on_cpu_follows_native_bf16_and_explicit_values_pass_through(tmp_path, monkeypatch, kind):
    import torch

    cpuinfo, _, expected = CPU_KINDS[kind]
    (tmp_path / "cpuinfo").write_text(cpuinfo)
    monkeypatch.setattr(precision, "CPUINFO", tmp_path / "cpuinfo")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_precision("auto", "cpu") == expected
    assert resolve_precision("auto", "auto") == expected  # accelerator auto without CUDA: the CPU's rule
    for explicit in ("32-true", "bf16-mixed", "16-mixed"):
        assert resolve_precision(explicit, "cpu") == explicit
    assert load_config("coinrun_dynamic.yaml").trainer.precision == "32-true"  # the default: bf16 is not settled
    assert load_config("coinrun_dynamic.yaml", ["trainer.precision=auto"]).trainer.precision == expected
    assert load_config("coinrun_dynamic.yaml", ["trainer.precision=bf16-mixed"]).trainer.precision == "bf16-mixed"
    assert load_config("multiscene_dynamic.yaml").trainer.precision == "32-true"  # set in its config


def test_auto_on_cuda_asks_for_native_bf16(monkeypatch):
    """A GPU that only emulates bf16 (V100, T4: torch counts emulation unless asked not to) gets
    16-mixed; a native one bf16-mixed."""
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    for native, expected in ((True, "bf16-mixed"), (False, "16-mixed")):
        def supported(including_emulation=True, native=native):
            return True if including_emulation else native
        monkeypatch.setattr(torch.cuda, "is_bf16_supported", supported)
        assert resolve_precision("auto", "gpu") == expected
        assert resolve_precision("auto", "auto") == expected
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_precision("auto", "gpu") == "32-true"  # refused later by the device preflight


def test_asynchronous_algorithms_stay_on_the_cpu_of_a_cuda_host(monkeypatch):
    """accelerator=auto on a CUDA host: A3C and SAVN resolve to the CPU (their workers share CPU
    memory); PPO and A2C keep auto; an explicit gpu is refused for A3C in one line."""
    import torch

    from src.errors import ConfigError
    from src.config.algorithms import algo_spec
    from src.precision import resolve_accelerator

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: True)
    spec = lambda name: algo_spec(name).asynchronous  # noqa: E731
    assert resolve_accelerator("auto", spec("a3c")) == resolve_accelerator("auto", spec("savn")) == "cpu"
    assert resolve_accelerator("auto", spec("ppo")) == "auto" and resolve_accelerator("gpu", spec("a2c")) == "gpu"
    cfg = load_config("navigation_dynamic_a3c.yaml", ["trainer.accelerator=auto", "trainer.precision=auto"])
    assert cfg.trainer.accelerator == "cpu"
    ppo = load_config("coinrun_dynamic.yaml", ["trainer.accelerator=auto", "trainer.precision=auto"])
    assert ppo.trainer.accelerator == "auto" and ppo.trainer.precision == "bf16-mixed"  # on the (patched) GPU
    with pytest.raises(ConfigError, match=r"runs its workers on this machine's CPU.*accelerator='gpu'"):
        load_config("navigation_dynamic_a3c.yaml", ["trainer.accelerator=gpu"])


def test_a_bad_precision_names_the_allowed_values():
    from src.errors import ConfigError

    with pytest.raises(ConfigError, match="trainer.precision.*auto"):
        load_config("coinrun_dynamic.yaml", ["trainer.precision=fp8"])
