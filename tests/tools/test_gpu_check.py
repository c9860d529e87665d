"""tools/gpu_check.py: its command line, and that its checks fail where they should (the GPU runs
themselves need a GPU; `--device cpu` runs the whole wiring, in the slow test)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tools import gpu_check

ROOT = Path(__file__).resolve().parents[2]


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "tools.gpu_check", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)


def test_help_says_what_it_runs_and_bad_devices_exit_2():
    proc = _cli("--help")
    assert proc.returncode == 0 and proc.stdout.startswith("usage: python -m tools.gpu_check")
    for word in ("--device", "--skip-benchmarks", "--out"):
        assert word in proc.stdout
    for what in ("CoinRun PPO run per critic", "true values", "navigation A2C", "benchmark"):
        assert what in gpu_check.__doc__
    bad = _cli("--device", "tpu")
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "cuda, cuda:N or cpu" in bad.stderr


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_asking_for_cuda_without_one_is_one_line():
    proc = _cli("--device", "cuda")
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0 and "has no CUDA device" in proc.stderr


def _run(status="FINISHED", **metrics):
    return {"status": status, "seconds": 1.0, "metrics": metrics}


def test_the_checks_fail_on_a_failed_run_non_finite_metrics_and_metrics_unlike_the_cpus(capsys):
    check = gpu_check.Checks()
    good = _run(**{"losses/entropy": 2.70, "losses/value": 0.10, "diagnostics/kl_old_new": 0.001})
    assert gpu_check.check_run(good, "good", check, ("losses/entropy",)) and not check.failed
    gpu_check.compare(good, _run(**{"losses/entropy": 2.68, "losses/value": 0.2, "diagnostics/kl_old_new": 0.002}),
                      "alike", check)
    assert not check.failed
    assert not gpu_check.check_run(_run("exit 1: boom"), "crashed", check)
    assert not gpu_check.check_run(_run(**{"losses/value": float("nan")}), "nan", check)
    assert not gpu_check.check_run(good, "missing", check, ("eval/val/spl",))
    gpu_check.compare(good, _run(**{"losses/entropy": 2.50, "losses/value": 0.1, "diagnostics/kl_old_new": 0.001}),
                      "entropy apart", check)
    gpu_check.compare(good, _run(**{"losses/entropy": 2.70, "losses/value": 0.5, "diagnostics/kl_old_new": 0.001}),
                      "value apart", check)
    gpu_check.compare(good, _run(**{"losses/entropy": 2.70, "losses/value": 0.1, "diagnostics/kl_old_new": 0.2}),
                      "kl large", check)
    failed = " ".join(check.failed)
    for what in ("crashed: FINISHED", "nan: every metric finite", "missing: logs eval/val/spl", "entropy apart: entropy",
                 "value apart: value loss", "kl large: KL"):
        assert what in failed, (what, check.failed)
    out = capsys.readouterr().out
    assert out.count("FAIL ") == len(check.failed) and "PASS good: FINISHED" in out


@pytest.mark.slow  # about 10 minutes on 2 cores: every run of the check, on the CPU
def test_the_dry_check_on_the_cpu_passes(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tools.gpu_check", "--device", "cpu", "--out", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=3600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "all checks passed" in proc.stdout and "FAIL" not in proc.stdout
    assert proc.stdout.count("PASS CoinRun PPO") == 9 and "env steps/s on cpu" in proc.stdout
