"""tools/benchmark.py --config: the training-loop benchmark, on a tiny real run and on records."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from src.config import load_config
from tools.benchmarks.loop import LOOP_TARGETS, check_targets, summarize

ROOT = Path(__file__).resolve().parents[2]
TINY = ["env.num_envs=4", "algo.num_steps=16", "algo.num_minibatches=2", "algo.update_epochs=1",
        "trainer.torch_threads=1", "diagnostics.kl=false"]


def _bench(*args):
    return subprocess.run([sys.executable, "-m", "tools.benchmark", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


@pytest.mark.slow  # ~30 s; the planted-delay test covers the timer on the real loop
def test_loop_benchmark_on_a_tiny_real_run(tmp_path):
    out = tmp_path / "bench.json"
    proc = _bench("--config", "bossfight_baseline.yaml", *TINY, "--updates", "2", "--variants", "baseline",
                  "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = json.loads(out.read_text())
    base = results["variants"]["baseline"]
    record, summary = base["record"], base["summary"]
    assert len(record["updates"]) == 2 and summary["timed_updates"] == 1  # the warm-up is not timed
    update = record["updates"][1]
    assert update["env_steps"] == 4 * 16
    assert all(update[k] >= 0 for k in ("env", "inference", "update", "other"))
    assert summary["sps"] == pytest.approx(64 / update["wall"])
    assert record["peak_rss_mib"] > 100 and record["recurrent"]
    assert record["precision"] == load_config("bossfight_baseline.yaml").trainer.precision != "auto"  # resolved
    # the SPS targets are for the 64 x 256 reference shape; the fraction target applies to any run
    assert set(results["targets"]) == {"non_network_fraction_max/baseline"}
    assert "| baseline |" in proc.stdout


def test_bad_arguments_exit_2_in_one_line():
    for args in (["--config", "bossfight_baseline.yaml", "--variants", "baseline,fancy"],
                 ["--config", "no_such_config.yaml"],
                 ["--config", "bossfight_baseline.yaml", "env.num_envs=-1"]):
        proc = _bench(*args)
        assert proc.returncode == 2, args
        assert len(proc.stderr.strip().splitlines()) == 1 and proc.stderr.startswith("error:")


def _record(recurrent, precision, seconds, steps=64 * 256, **shape):
    updates = [{"wall": sum(seconds), "env": seconds[0], "inference": seconds[1], "update": seconds[2],
                "other": seconds[3], "env_steps": steps}] * 2
    record = {"updates": updates, "recurrent": recurrent, "precision": precision, "channels_last": True,
              "device": "cpu", "num_envs": 64, "num_steps": 256, "update_epochs": 3, "num_minibatches": 8}
    record.update(shape)
    return {"record": record, "summary": summarize(record)}


def test_targets_follow_the_settings():
    results = {"variants": {"baseline": _record(False, "bf16-mixed", [4.0, 6.0, 60.0, 2.0]),
                            "dynamic": _record(False, "bf16-mixed", [4.0, 6.0, 61.0, 2.0])}}
    results["overhead"] = {"dynamic": 73.0 / 72.0 - 1}
    checks = check_targets(results)
    ff = checks["feedforward_bf16_sps_min"]
    assert ff["measured"] == pytest.approx(64 * 256 / 72.0) and ff["met"] is (64 * 256 / 72.0 >= 200)
    assert checks["dynamic_overhead_max"]["met"] is (1 / 72 <= LOOP_TARGETS["dynamic_overhead_max"])
    assert checks["non_network_fraction_max/baseline"]["measured"] == pytest.approx(6.0 / 72.0)
    lstm_fp32 = check_targets({"variants": {"baseline": _record(True, "32-true", [1.0, 1.0, 1.0, 1.0])}})
    assert "lstm_fp32_sps_min" not in lstm_fp32  # no target stated for it
    small = check_targets({"variants": {"baseline": _record(False, "32-true", [1, 1, 1, 1], num_envs=8)}})
    assert not any(k.endswith("sps_min") for k in small)


def test_the_timer_puts_planted_delays_in_their_own_parts(tmp_path, monkeypatch):
    """A tiny in-process run timed by a fake clock that moves only by planted delays: in the env
    step (env), in each minibatch (update) and at each update's end (other). Each part of every timed
    update then reads exactly its own delays, and inference and everything else exactly 0, however
    fast or busy the machine is."""
    from types import SimpleNamespace

    import lightning as L

    import src.rollout.datamodule
    import src.rollout.runner
    import tools.benchmarks.loop
    from src.config import load_config
    from src.envs.multiscene import MultiSceneVecEnv
    from src.train import train
    from tools.benchmarks.loop import make_timer

    ENV_S, BATCH_S, END_S, T, BATCHES = 0.01, 0.15, 0.4, 16, 2
    clock = SimpleNamespace(now=0.0)
    fake_time = SimpleNamespace(perf_counter=lambda: clock.now)
    for module in (src.rollout.runner, src.rollout.datamodule, tools.benchmarks.loop):
        monkeypatch.setattr(module, "time", fake_time)

    def delay(seconds: float) -> None:
        clock.now += seconds

    class Delays(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            delay(BATCH_S)

        def on_train_epoch_end(self, trainer, pl_module):
            delay(END_S)

    step = MultiSceneVecEnv.step
    monkeypatch.setattr(MultiSceneVecEnv, "step", lambda self, a: (delay(ENV_S), step(self, a))[1])
    cfg = load_config("multiscene_baseline.yaml", [
        "trainer.total_steps=192", "env.num_envs=4", f"algo.num_steps={T}", f"algo.num_minibatches={BATCHES}",
        "algo.update_epochs=1", "eval.every_n_updates=0", "trainer.progress_bar=false",
        "diagnostics.true_values=false", f"logger.tracking_uri=sqlite:///{tmp_path}/mlflow.db",
        f"output_dir={tmp_path}/out"])
    timer = make_timer()
    train(cfg, callbacks=[timer, Delays()])
    planted = {"env": T * ENV_S, "inference": 0.0, "update": BATCHES * BATCH_S, "other": END_S}
    assert len(timer.updates) == 3
    for update in timer.updates[1:]:  # the warm-up update also holds the first rollout's setup
        assert {k: update[k] for k in planted} == pytest.approx(planted, abs=1e-9), update
        assert update["wall"] == pytest.approx(sum(planted.values()), abs=1e-9)
        assert update["env_steps"] == 4 * T


def test_cuda_work_is_waited_for_before_the_clock_is_read(monkeypatch):
    """CUDA kernels run asynchronously: the timers synchronize the device before each clock read
    (patched here: torch.cuda.synchronize counts its calls; a CPU device never calls it)."""
    import tools.benchmark as bench

    calls = []
    monkeypatch.setattr(torch.cuda, "synchronize", lambda *a: calls.append("sync"))
    bench.synchronize("cpu")
    assert calls == []
    bench.synchronize("cuda")
    bench.synchronize("cuda:1")
    assert calls == ["sync", "sync"]
    events = []
    clock = bench.time.perf_counter
    monkeypatch.setattr(bench, "synchronize", lambda device: events.append("sync"))
    monkeypatch.setattr(bench.time, "perf_counter", lambda: (events.append("clock"), clock())[1])
    cfg = load_config("coinrun_baseline.yaml", ["model.recurrent=false"])
    bench.bench_update(cfg, "fp32", "cpu", 4, 2, 2)
    assert events == ["sync", "clock", "sync", "clock"]


def test_the_nchw_mode_runs_nchw_weights():
    """An agent built channels_last (the default) and switched off runs contiguous (NCHW) weights."""
    from src.models.build import build_agent

    agent = build_agent(load_config("coinrun_baseline.yaml"))
    convs = [m.weight for m in agent.trunk.modules() if isinstance(m, torch.nn.Conv2d)]
    assert convs and all(w.is_contiguous(memory_format=torch.channels_last) and not w.is_contiguous() for w in convs)
    agent.trunk.use_channels_last(False)
    assert all(m.weight.is_contiguous() for m in agent.trunk.modules() if isinstance(m, torch.nn.Conv2d))
