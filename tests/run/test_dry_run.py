"""`python -m src.train --dry-run`: the report's numbers against the real objects, and nothing written."""
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from src.config import load_config
from src.errors import ConfigError
from src.models.build import build_agent
from src.run.dry_run import (FIGURE_STEP_S, VIDEO_FRAME_S, busy_note, eval_seconds, media_seconds,
                                  parameter_parts, schedule, time_estimate, used_config)
from src.config.schema import updates_for

ROOT = Path(__file__).resolve().parents[2]


def _dry(tmp_path, config, *extra):
    return subprocess.run([sys.executable, "-m", "src.train", "--config", config, "--dry-run",
                           f"logger.tracking_uri=sqlite:///{tmp_path}/store/mlflow.db", f"output_dir={tmp_path}/out",
                           *extra], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_dry_run_reports_and_writes_nothing(tmp_path):
    extra = ["trainer.total_steps=100000", "eval.every_n_updates=10", "trainer.checkpoint_every_n_updates=25",
             "trainer.compile=auto"]
    proc = _dry(tmp_path, "multiscene_dynamic.yaml", *extra)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = proc.stdout
    cfg = load_config("multiscene_dynamic.yaml", extra)
    agent = build_agent(cfg)
    assert f"# parameters: {agent.num_parameters():,}" in out
    parts = parameter_parts(agent)
    assert sum(parts.values()) == agent.num_parameters() and {"trunk", "critic", "actor"} <= set(parts)
    for name, n in parts.items():
        assert f"  {name}: {n:,}" in out
    updates = updates_for(cfg)  # 100000 / (32 envs x 32 steps) -> 98
    assert updates == 98 and f"  updates: {updates}" in out
    assert "  evaluations: 10" in out  # after updates 10, 20, ..., 90, and the final one
    assert "3 x update<N>.ckpt (every 25)" in out and schedule(cfg)["evaluations"] == 10
    assert re.search(r"rollout storage: [0-9.]+ GB", out) and "total:" in out
    assert re.search(r"\n  ~[0-9.]+ (s|min|h|days) training and checkpoints, up to [0-9.]+ (s|min|h|days) evaluation"
                     r" and recording\n"
                     r"  training: 98 updates x \([0-9.]+ s rollout \+ [0-9.]+ s update\)\n"
                     r"  checkpoints: [0-9.]+ (s|min|h|days) \([0-9]+ ms each\)\n"
                     r"  evaluation: at most [0-9.]+ (s|min|h|days) \(9 x 64 \+ 1 x 64 episodes a split, each at most 16 "
                     r"steps\)", out), out
    assert "model:\n  critic: dynamic" in out and "seed: 0" in out  # the resolved config: the sections it uses
    assert "  multiscene:\n" in out and "  navigation:\n" not in out and "  savn:\n" not in out
    assert "\n  verdict: fits in the memory free now\n" in out
    assert "  trainer.compile=auto: the run first times its trunk eager against compiled" in out
    assert not (tmp_path / "store").exists() and not (tmp_path / "out").exists()


def test_the_dry_run_of_a_run_the_preflight_would_refuse_exits_2_with_the_runs_line(tmp_path):
    """The dry run gives the preflight's verdict with the machine's free memory: a SAVN run with 20
    workers (about 37 GB) is refused here as the run itself would be, with the same one line on
    stderr and exit 2, without a warm-up at the run's sizes; nothing is written."""
    from src.run import memory

    extra = ["algo.num_workers=20"]
    cfg = load_config("navigation_dynamic_savn.yaml", extra)
    total = sum(b for b, _ in memory.estimate(cfg)["parts"].values())
    free = memory.available_bytes()
    if free is None or free > total:  # the machine's free memory decides; the test is for one where it cannot fit
        extra = [f"algo.num_workers={20 * math.ceil(2 * (free or 0) / total)}"]
        cfg = load_config("navigation_dynamic_savn.yaml", extra)
    with pytest.raises(ConfigError) as real:
        memory.check(cfg)
    proc = _dry(tmp_path, "navigation_dynamic_savn.yaml", *extra)
    assert proc.returncode == 2, proc.stderr[-2000:]
    line = str(real.value).rsplit(" in all and ", 1)[0] + " in all and "  # the free memory moves between the two
    (error,) = proc.stderr.strip().splitlines()
    assert re.fullmatch(re.escape(f"error: {line}") + r"[0-9.]+ GB is available", error), error
    assert re.search(re.escape(f"\n  verdict: refused: {line}") + r"[0-9.]+ GB is available\n", proc.stdout)
    assert "# time: no estimate: the run would be refused before it starts (memory, above)" in proc.stdout
    assert not (tmp_path / "store").exists() and not (tmp_path / "out").exists()


def test_dry_run_of_a3c_without_scenes_leaves_no_scenes_behind(tmp_path):
    proc = _dry(tmp_path, "navigation_small.yaml", f"env.navigation.data_dir={tmp_path}/scenes")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "on scenes generated into a temporary folder, now removed" in proc.stdout
    # the worker count depends on this machine's cores: test_a3c_estimate_takes_the_usable_cores checks it
    assert re.search(r"\n  training: [0-9]+ env steps/s \([0-9]+ workers at a time", proc.stdout), proc.stdout
    assert "x 12 copies" in proc.stdout  # 4 workers' local copies and gradients, the shared model and Adam
    assert f"data_dir: {tmp_path}/scenes" in proc.stdout
    assert not (tmp_path / "scenes").exists() and not (tmp_path / "store").exists() and not (tmp_path / "out").exists()


@pytest.mark.parametrize("cores", [1, 2, 8])
def test_a3c_estimate_takes_the_usable_cores(monkeypatch, cores):
    """navigation_small runs 4 workers of 10-step segments: min(4, cores) of them run at a time, each
    at 10 x (step + forward/backward) s a segment, so env steps/s = parallel x 10 / segment."""
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cores)))
    monkeypatch.setattr(os, "cpu_count", lambda: cores)
    cfg = load_config("navigation_small.yaml", ["trainer.total_steps=100000", "eval.every_n_updates=0"])
    text = time_estimate(cfg, {"step_s": 0.004, "fb_s": 0.006, "envs": 1, "ckpt_s": 0.0})
    parallel = min(4, cores)
    sps = parallel * 10 / (10 * 0.01)  # 40, 80 or 160 env steps/s
    assert text.splitlines()[:2] == [f"~{100000 / sps / 60:.0f} min training and checkpoints, up to 0 s evaluation",
                                      f"  training: {sps:.0f} env steps/s ({parallel} workers at a time, 0.10 s a "
                                      "segment of 10 steps)"]


def test_ppo_estimate_does_not_depend_on_the_cores(monkeypatch):
    """The synchronous estimate is updates x (rollout + update) from the warm-up's timings alone."""
    cfg = load_config("multiscene_dynamic.yaml", ["trainer.total_steps=100000"])
    texts = set()
    w = {"step_s": 0.01, "fb_s": 0.002, "envs": cfg.env.num_envs, "ckpt_s": 0.0}
    for cores in (1, 2, 8):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid, n=cores: set(range(n)))
        texts.add(time_estimate(cfg, w).splitlines()[1])
    rollout, update = 32 * 0.01, cfg.algo.update_epochs * cfg.algo.num_minibatches * 32 * 0.002
    assert texts == {f"  training: 98 updates x ({rollout:.1f} s rollout + {update:.1f} s update)"}


def test_evaluation_and_checkpoints_in_the_estimate_against_a_hand_computation():
    """Evaluation's bound: each evaluation plays every split until each of its envs has its share of
    the episodes, every episode at its cap, at the warm-up's time per env step; checkpoints: last.ckpt
    after every update plus the periodic ones, at the warm-up's serialisation time."""
    cfg = load_config("multiscene_dynamic.yaml", ["trainer.total_steps=100000", "eval.every_n_updates=10",
                                                  "eval.num_episodes=40", "eval.final_num_episodes=100",
                                                  "eval.num_envs=32", "trainer.checkpoint_every_n_updates=25"])
    w = {"step_s": 0.064, "fb_s": 0.0, "envs": 32, "ckpt_s": 0.4}  # 2 ms per env step
    per_step = 0.064 / 32
    periodic = 2 * 16 * 2 * 32 * per_step   # 2 splits x 16 steps x ceil(40 / 32) = 2 episodes an env, 32 envs
    final = 2 * 16 * 4 * 32 * per_step      # ceil(100 / 32) = 4 episodes an env
    total, what = eval_seconds(cfg, w)
    assert math.isclose(total, 9 * periodic + final) and what.startswith("9 x 40 + 1 x 100 episodes a split")
    capped = load_config("multiscene_dynamic.yaml", ["trainer.total_steps=100000", "eval.max_steps=20",
                                                     "eval.every_n_updates=10"])
    assert math.isclose(eval_seconds(capped, w)[0], 10 * 2 * 20 * 32 * per_step)  # eval.max_steps batched steps
    assert eval_seconds(load_config("multiscene_dynamic.yaml", ["eval.every_n_updates=0"]), w) == (0.0, "no evaluation")
    text = time_estimate(cfg, w)
    assert "  checkpoints: 40 s (400 ms each)" in text  # 98 x last.ckpt + 3 x update<N>.ckpt, at 0.4 s


def test_recording_in_the_estimate_against_a_hand_computation():
    """Videos: each recording plays each split until each of min(V, 8) envs has its ceil(V / envs)
    episodes at the cap, and draws every frame; frame figures: the levels' episodes on min(L, 8) envs."""
    cfg = load_config("multiscene_dynamic.yaml", ["trainer.total_steps=100000", "eval.every_n_updates=10",
                                                  "eval.video_episodes=10", "eval.video_every_n_evals=3",
                                                  "diagnostics.frame_levels=5"])
    w = {"step_s": 0.064, "fb_s": 0.0, "envs": 32, "ckpt_s": 0.0}
    per_env = 0.064 / 32
    recordings = 1 + 9 // 3                       # the final one and evaluations 3, 6, 9 of the 9 periodic ones
    videos = recordings * 2 * (2 * 16) * 8 * per_env + recordings * 2 * 10 * 16 * VIDEO_FRAME_S
    figures = 16 * 5 * (per_env + FIGURE_STEP_S)
    total, what = media_seconds(cfg, w)
    assert math.isclose(total, videos + figures)
    assert what == "videos: 4 x 10 episodes a split; frame figures: 5 levels; each at most 16 steps"
    assert "\n  recording: at most " in time_estimate(cfg, w)
    off = load_config("multiscene_baseline.yaml", ["eval.video_episodes=0"])
    assert media_seconds(off, w) == (0.0, "no videos or frame figures")
    assert "recording" not in time_estimate(off, w)


def test_a_busy_machine_is_named_with_the_thread_count_that_keeps_the_estimate(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    default = load_config("coinrun_dynamic.yaml")  # torch_threads 0: as many threads as cores
    monkeypatch.setattr(os, "getloadavg", lambda: (1.2, 1.0, 1.0))
    note = busy_note(default)
    assert "load average 1.2 on 2 usable cores" in note and "with 2 torch threads and about 1 idle core the run" in note
    assert note.endswith("trainer.torch_threads=1 keeps it near the estimate")
    one = load_config("coinrun_dynamic.yaml", ["trainer.torch_threads=1"])
    assert busy_note(one).endswith("before the warm-up, timed under that load")
    monkeypatch.setattr(os, "getloadavg", lambda: (0.9, 1.0, 1.0))
    assert busy_note(default) == "" and busy_note(one) == ""


def test_the_dry_run_shows_the_config_sections_the_run_uses():
    coinrun = used_config(load_config("coinrun_dynamic.yaml"))
    assert "multiscene" not in coinrun.env and "navigation" not in coinrun.env and "savn" not in coinrun.algo
    assert coinrun.model.critic == "dynamic" and coinrun.env.game == "coinrun"
    savn = used_config(load_config("navigation_dynamic_savn.yaml"))
    assert "navigation" in savn.env and "savn" in savn.algo and "multiscene" not in savn.env


def test_dry_run_takes_a_config_not_a_checkpoint(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "src.train", "--resume", "x.ckpt", "--dry-run"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr == ("error: python -m src.train: --dry-run takes --config, not --resume "
                                                    "(--help lists the options)\n")
    verbose = _dry(tmp_path, "coinrun_dynamic.yaml", "--verbose", "env.num_envs=8", "algo.num_steps=8",
                   "trainer.torch_threads=1")
    assert verbose.returncode == 0, verbose.stderr[-2000:]
    assert "# resolved config\n" in verbose.stdout and "  navigation:\n" in verbose.stdout


def test_a_gpu_run_warms_up_on_its_device_or_not_at_all(monkeypatch):
    """A GPU run's dry run times its warm-up on CUDA; on a machine without CUDA it gives no time
    estimate rather than a CPU one; CPU runs warm up on the CPU."""
    import torch

    from src.run.dry_run import warmup_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert warmup_device(load_config("coinrun_dynamic.yaml")) == "cpu"
    assert warmup_device(load_config("coinrun_dynamic.yaml", ["trainer.accelerator=gpu"])) is None
    assert warmup_device(load_config("coinrun_dynamic.yaml", ["trainer.accelerator=auto"])) == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: True)
    assert warmup_device(load_config("coinrun_dynamic.yaml", ["trainer.accelerator=auto"])) == "cuda"
    assert warmup_device(load_config("navigation_dynamic_a3c.yaml", ["trainer.accelerator=auto"])) == "cpu"  # A3C: CPU


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a machine without CUDA")
def test_the_dry_run_of_a_gpu_run_on_this_cpu_machine_says_it_cannot_time_it(tmp_path):
    proc = _dry(tmp_path, "multiscene_dynamic.yaml", "trainer.accelerator=gpu")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "# time: no estimate: the run is for a CUDA device and this machine has none" in proc.stdout
    assert "total on the GPUs" in proc.stdout and "CUDA context and cuDNN workspace" in proc.stdout


def test_the_dry_run_of_savn_times_its_warm_up_with_an_inner_step(tmp_path):
    """navigation_savn.yaml's dry run runs SAVN's own warm-up (autograd on, an inner step, the
    second-order backward) and exits 0 with a time estimate."""
    import sys as _sys

    _sys.path.insert(0, str(ROOT / "tests"))
    from nav_tiny import tiny_overrides, write_tiny_data_dir

    write_tiny_data_dir(tmp_path / "scenes")
    proc = _dry(tmp_path, "navigation_savn.yaml", *tiny_overrides(tmp_path / "scenes"), "algo.savn.adapt_every=3")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert re.search(r"\n  training: [0-9]+ env steps/s \([0-9]+ workers at a time, [0-9.]+ s a segment "
                     r"of 30 steps\)", proc.stdout), proc.stdout[-1500:]
    assert "name: savn" in proc.stdout
