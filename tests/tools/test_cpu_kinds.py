"""tools/benchmarks/cpu_kinds.py: the per-CPU-kind speed table, on records and on tiny real runs."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tools.benchmarks import cpu_kinds

ROOT = Path(__file__).resolve().parents[2]
TINY = ["env.num_envs=4", "algo.num_steps=16", "algo.num_minibatches=2", "algo.update_epochs=1",
        "trainer.torch_threads=1", "diagnostics.kl=false"]


def _run(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "tools.benchmarks.cpu_kinds", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def test_the_table_puts_each_run_beside_the_mean_of_the_two_reference_figures():
    result = {"cpu_model": "AMD EPYC", "kind": "avx2", "cores": 2, "torch": "2.13.0", "shape": "64 envs × 256 steps",
              "reference": [{"sps": 120.0, "peak_rss_gib": 4.4}, {"sps": 140.0, "peak_rss_gib": 4.5}],
              "runs": [{"agent": "feedforward", "mode": "default", "precision": "32-true", "compile": False,
                        "sps": 143.0, "peak_rss_gib": 3.9},
                       {"agent": "lstm_dynamic", "mode": "compiled_bf16", "precision": "bf16-mixed", "compile": True,
                        "sps": 65.0, "peak_rss_gib": 2.8}]}
    md = cpu_kinds.markdown(result)
    assert "| cleanrl `ppo_procgen`, fp32 (before, after) | 120, 140 | 1.00 | 4.5 |" in md
    assert "| project, feed-forward, default (→ 32-true) | 143 | 1.10 | 3.9 |" in md  # 143 / 130
    assert "| project, LSTM + dynamic (the paper's agent), compiled bf16 | 65 | 0.50 | 2.8 |" in md
    assert "conv trunk alone" not in md  # a record without the probe
    result["trunk_probe"] = {"frames": 256, "fp32_s": 0.6, "bf16_s": 2.4}
    assert "0.600 s in 32-true, 2.400 s under bf16 autocast, bf16 0.25x as fast." in cpu_kinds.markdown(result)


def test_bad_arguments_exit_2_in_one_line(tmp_path):
    for args in (["--modes", "eager_fp32,fast"], ["--agents", "gru"], ["--updates", "1", "--no-reference"],
                 ["--venv", str(tmp_path / "none")], ["--no-reference", "env.num_envs=-1"]):
        proc = _run(*args, "--out", str(tmp_path / "out"), timeout=120)
        assert proc.returncode == 2, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1 and proc.stderr.startswith("error:"), proc.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow  # ~1 min: two tiny real loop benchmarks
def test_a_tiny_real_table_without_the_reference(tmp_path):
    from src.precision import cpu_kind

    proc = _run("--no-reference", "--agents", "feedforward", "--modes", "default,eager_fp32", "--out", str(tmp_path),
                *TINY)
    assert proc.returncode == 0, proc.stderr[-2000:]
    kind = cpu_kind()
    result = json.loads((tmp_path / f"cpu_{kind}.json").read_text())
    assert [(r["agent"], r["mode"]) for r in result["runs"]] == [("feedforward", "default"), ("feedforward", "eager_fp32")]
    assert result["runs"][1]["precision"] == "32-true" and result["runs"][1]["compile"] is False
    assert all(r["sps"] > 0 and r["record"]["num_envs"] == 4 and not r["record"]["recurrent"] for r in result["runs"])
    assert result["shape"] == "4 envs × 16 steps, 1 epochs × 2 minibatches" and result["reference"] == []
    probe = result["trunk_probe"]  # the minibatch, 4 x 16 / 2 frames, under the 256 cap
    assert probe["frames"] == 32 and probe["fp32_s"] > 0 and probe["bf16_s"] > 0
    assert "| project, feed-forward, eager fp32 |" in (tmp_path / f"cpu_{kind}.md").read_text()
