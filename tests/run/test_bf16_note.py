"""The bf16 note: a 32-true CPU run on a CPU with native bf16 times its trunk in both precisions (a
patched clock and patched cpuinfo here) and says in one line how much faster bf16-mixed would be."""
from __future__ import annotations

import mlflow
import pytest
import torch
from omegaconf import OmegaConf

from src import precision
from src.config import load_config
from src.models.impala import ImpalaCNN
from src.run import bf16_note, compile_choice
from src.train import train
from test_precision import CPU_KINDS
from tiny import tiny_cfg

SMALL = ["model.channels=[4,8,8]", "model.hidden_size=32", "env.num_envs=4", "algo.num_steps=8",
         "algo.num_minibatches=2"]


@pytest.fixture
def cpu(tmp_path, monkeypatch):
    """Set the CPU kind read from /proc/cpuinfo by writing its flags line."""
    def set_kind(kind):
        (tmp_path / "cpuinfo").write_text(CPU_KINDS[kind][0])
        monkeypatch.setattr(precision, "CPUINFO", tmp_path / "cpuinfo")
    return set_kind


@pytest.fixture
def clock(monkeypatch):
    """A clock that a trunk call advances by cost[precision] seconds per frame."""
    state = {"now": 0.0, "cost": {"32-true": 2.0, "bf16-mixed": 1.0}}
    forward = ImpalaCNN.forward

    def timed_forward(self, obs):
        state["now"] += state["cost"]["bf16-mixed" if torch.is_autocast_enabled("cpu") else "32-true"] * obs.shape[0]
        return forward(self, obs)

    monkeypatch.setattr(ImpalaCNN, "forward", timed_forward)
    monkeypatch.setattr(compile_choice, "TIMER", lambda: state["now"])
    return state


@pytest.mark.parametrize("kind", ["amx", "avx512_bf16"])
@pytest.mark.parametrize("bf16_cost, ratio", [(1.0, "2.00"), (4.0, "0.50")])
def test_a_32_true_run_on_native_bf16_times_both_precisions(cpu, clock, kind, bf16_cost, ratio):
    cpu(kind)
    clock["cost"]["bf16-mixed"] = bf16_cost
    cfg = load_config("coinrun_dynamic.yaml", SMALL)
    assert cfg.trainer.precision == "32-true"  # the default
    rng = torch.get_rng_state()
    note = bf16_note.probe(cfg)
    assert torch.equal(torch.get_rng_state(), rng)  # the run's init is untouched
    assert note.frames == 16  # a minibatch: 4 envs x 8 steps / 2 minibatches
    assert note.fp32_s == pytest.approx(2.0 * 16) and note.bf16_s == pytest.approx(bf16_cost * 16)
    assert note.params() == {"bf16_probe.fp32_s": 32.0, "bf16_probe.bf16_s": bf16_cost * 16, "bf16_probe.frames": 16}
    assert note.line().startswith(f"precision 32-true: bf16-mixed would be {ratio}x as fast here ({CPU_KINDS[kind][1]}; ")
    # the paper's minibatch (64 x 256 / 8 = 2,048 frames) is capped to PROBE_FRAMES
    assert bf16_note.probe_frames(load_config("coinrun_dynamic.yaml")) == bf16_note.PROBE_FRAMES == 256


def test_no_note_where_bf16_is_emulated_already_chosen_on_cuda_or_without_a_conv_trunk(cpu, clock, monkeypatch):
    monkeypatch.setattr(compile_choice, "per_call", lambda *a, **k: pytest.fail("timed"))
    for kind in ("avx512", "avx2"):
        cpu(kind)
        assert bf16_note.probe(load_config("coinrun_dynamic.yaml", SMALL)) is None
    cpu("avx512_bf16")
    for extra in ("trainer.precision=bf16-mixed", "trainer.precision=auto"):  # auto resolves to bf16 here
        assert bf16_note.probe(load_config("coinrun_dynamic.yaml", [*SMALL, extra])) is None, extra
    on_gpu = OmegaConf.merge(load_config("coinrun_dynamic.yaml", SMALL), {"trainer": {"accelerator": "gpu"}})
    assert bf16_note.probe(on_gpu) is None
    assert bf16_note.probe(load_config("navigation_dynamic_a3c.yaml")) is None  # no conv trunk


@pytest.mark.parametrize("kind, noted", [("avx512_bf16", True), ("avx2", False)])
def test_a_run_prints_the_note_on_stderr_and_records_both_timings(cpu, tmp_path, mlflow_uri, capsys, kind, noted):
    cpu(kind)
    result = train(tiny_cfg(tmp_path, mlflow_uri, 1))
    params = mlflow.MlflowClient(mlflow_uri).get_run(result["run_id"]).data.params
    captured = capsys.readouterr()
    assert "bf16-mixed would be" not in captured.out  # stdout is the run's log
    if noted:
        assert float(params["bf16_probe.fp32_s"]) > 0 and float(params["bf16_probe.bf16_s"]) > 0
        (line,) = [x for x in captured.err.splitlines() if x.startswith("precision 32-true: ")]
        assert "bf16-mixed would be " in line and "(avx512_bf16; " in line
    else:
        assert not [p for p in params if p.startswith("bf16_probe.")] and "precision 32-true" not in captured.err
