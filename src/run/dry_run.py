"""`python -m src.train --config X --dry-run`: what a run would do, with nothing written.

It prints the config sections the run uses (all of it with --verbose), the parameters per part of
the agent, the memory estimate (src/run/memory.py) with the preflight's verdict (a run that
would be refused exits 2, as the run would, with the same line), the number of updates,
evaluations and checkpoints, and a time estimate from a short timed warm-up with the run's own
thread settings: a few real env steps of the policy (the rollout), the median of three forward and
backward passes over a few steps of a minibatch, and a checkpoint's serialisation, scaled to the
run's sizes; evaluation is bounded by its episode caps. When the machine is busy (load average
against its cores) it says so, and when the run has more torch threads than idle cores it says the
run can take several times the estimate and which thread count avoids that (busy_note). No MLflow run, no outputs folder, no
checkpoint; navigation scenes that are not there yet are generated into a temporary folder for the
estimates and removed.
"""
from __future__ import annotations

import io
import math
import os
import statistics
import tempfile
import time

import torch
from omegaconf import DictConfig, OmegaConf

from src.config import merge_overrides
from src.config.algorithms import algo_spec
from src.config.families import FAMILIES, family_spec
from src.config.schema import final_episodes, rollout_envs, steps_per_update, updates_for
from src.diagnostics.media import frame_figures_enabled, media_enabled
from src.diagnostics.recording import MAX_ENVS
from src.envs import env_spec, eval_splits, family_class, make_env
from src.envs.obs import allocate_obs, map_obs
from src.errors import ConfigError
from src.machine import on_cuda, usable_cores
from src.models.build import build_agent
from src.rollout.runner import RecurrentRunner
from src.run import compile_choice, memory
from src.runtime.quiet import quiet_third_party

WARMUP_STEPS = 8
FB_REPEATS = 3
BUSY_LOAD = 0.5              # load average per usable core above which the machine counts as busy


def used_config(cfg: DictConfig) -> DictConfig:
    """The sections of the resolved config the run reads: the env family's own subsection only
    (env.multiscene, env.navigation) and algo.savn only for SAVN."""
    out = OmegaConf.to_container(cfg, resolve=True)
    for section in {f.section for f in FAMILIES.values()} - {family_spec(cfg).section, None}:
        out["env"].pop(section, None)
    if not algo_spec(cfg).adapts:
        out["algo"].pop("savn", None)
    return OmegaConf.create(out)


def parameter_parts(agent) -> dict:
    """{top-level part (trunk, lstm, actor, critic, ...): parameter count}."""
    return {name: sum(p.numel() for p in child.parameters()) for name, child in agent.named_children()
            if any(True for _ in child.parameters())}


def schedule(cfg: DictConfig) -> dict:
    updates = updates_for(cfg)
    every, ckpt = cfg.eval.every_n_updates, cfg.trainer.checkpoint_every_n_updates
    return {"updates": updates, "env steps per update": steps_per_update(cfg),
            "evaluations": ((updates - 1) // every + 1) if every else 0,
            "checkpoints": f"last.ckpt after every update; {updates // ckpt} x update<N>.ckpt (every {ckpt})"}


def warmup_device(cfg: DictConfig) -> str | None:
    """Where the warm-up runs: the run's device ("cuda" for a GPU run on a machine with CUDA,
    else "cpu"); None for a GPU run on a machine without CUDA (a CPU warm-up would mislead)."""
    if not on_cuda(cfg.trainer.accelerator):
        return "cpu"
    return "cuda" if torch.cuda.is_available() else None


def warmup(cfg: DictConfig, device: str = "cpu") -> dict:
    """Seconds per env step of the policy in the run's env batch, and of one minibatch's forward and
    backward per time step, on `device` (the device's queue drained before each clock read)."""
    def sync():
        if device != "cpu":
            torch.cuda.synchronize()

    if cfg.trainer.torch_threads:
        torch.set_num_threads(cfg.trainer.torch_threads)
    a3c = algo_spec(cfg).asynchronous
    envs = 1 if a3c else rollout_envs(cfg)
    agent = build_agent(cfg).to(device)
    env = make_env(cfg, "train", num_envs=envs)
    if algo_spec(cfg).adapts:
        try:
            return _savn_warmup(agent, env)
        finally:
            env.close()
    try:
        runner = RecurrentRunner(env, agent)
        with torch.no_grad():
            runner.step(runner.act())  # first step: lazy init, not timed
            sync()
            start = time.perf_counter()
            for _ in range(WARMUP_STEPS):
                runner.step(runner.act())
            sync()
            step_s = (time.perf_counter() - start) / WARMUP_STEPS
    finally:
        env.close()
    batch = envs if a3c else max(1, envs // cfg.algo.num_minibatches)
    T = min(WARMUP_STEPS, cfg.algo.num_steps)
    spec = env_spec(cfg.env)
    obs = map_obs(lambda x: x.to(device), allocate_obs((T, batch), spec.obs_shape, spec.obs_dtype))
    zeros = torch.zeros((T, batch), device=device)
    half = {"bf16-mixed": torch.bfloat16, "16-mixed": torch.float16}.get(cfg.trainer.precision)
    scene = {"scene": (zeros.long(), zeros.long())} if getattr(agent, "reads_scene", False) else {}  # the oracle critic's

    def forward_backward():
        with torch.autocast(device, dtype=half or torch.bfloat16, enabled=half is not None):
            out = agent(obs, zeros.long(), zeros, zeros.bool(), agent.initial_state(batch, device), **scene)
        (out["logits"].float().sum() + out["value"].float().sum()).backward()

    forward_backward()  # first pass: lazy init, not timed
    times = []
    for _ in range(FB_REPEATS):
        sync()
        start = time.perf_counter()
        forward_backward()
        sync()
        times.append((time.perf_counter() - start) / T)
    return {"step_s": step_s, "fb_s": statistics.median(times), "envs": envs, "ckpt_s": checkpoint_seconds(agent)}


def checkpoint_seconds(agent) -> float:
    """Seconds to serialise the weights and Adam's two moments (a checkpoint's bulk), in memory."""
    state = {k: v.detach().cpu() for k, v in agent.state_dict().items()}
    start = time.perf_counter()
    torch.save({"weights": state, "exp_avg": state, "exp_avg_sq": state}, io.BytesIO())
    return time.perf_counter() - start


def _savn_warmup(agent, env) -> dict:
    """SAVN acts with autograd on, takes its inner steps within the episode and backpropagates
    through them: time a worker's WARMUP_STEPS + 1 steps that way (its first inner step included)
    and the backward of their outputs."""
    with torch.enable_grad():
        runner = RecurrentRunner(env, agent.episode_policy(meta=True))
        runner.step(runner.act())  # first step: lazy init, not timed
        start, outs = time.perf_counter(), []
        for _ in range(WARMUP_STEPS):
            outs.append(runner.act())
            runner.step(outs[-1])
        step_s = (time.perf_counter() - start) / WARMUP_STEPS
        start = time.perf_counter()
        torch.stack([o.logits.sum() + o.value.sum() for o in outs]).sum().backward()
        fb_s = (time.perf_counter() - start) / WARMUP_STEPS
    return {"step_s": step_s, "fb_s": fb_s, "envs": 1, "ckpt_s": checkpoint_seconds(agent)}


def eval_seconds(cfg: DictConfig, w: dict) -> tuple[float, str]:
    """At most how long evaluation takes: every evaluation's splits played until each env has its
    episodes, every episode at its cap (or eval.max_steps batched steps), at the warm-up's speed per env."""
    every = cfg.eval.every_n_updates
    if not every:
        return 0.0, "no evaluation"

    def one(episodes: int) -> float:
        envs = min(cfg.eval.num_envs, episodes)
        steps = min(cfg.eval.max_steps, math.ceil(episodes / envs) * memory.eval_episode_cap(cfg))
        return len(eval_splits(cfg)) * steps * w["step_s"] * envs / w["envs"]

    periodic = (updates_for(cfg) - 1) // every
    total = periodic * one(cfg.eval.num_episodes) + one(final_episodes(cfg))
    return total, (f"{periodic} x {cfg.eval.num_episodes} + 1 x {final_episodes(cfg)} episodes a split, "
                   f"each at most {memory.eval_episode_cap(cfg)} steps")


def media_seconds(cfg: DictConfig, w: dict) -> tuple[float, str]:
    """At most how long the videos and frame figures take (src/diagnostics/media.py): every recording
    plays each split until each of its envs (up to MAX_ENVS side by side) has its episodes, every
    episode at its cap, at the warm-up's speed per env step, plus the drawing of each video frame
    (VIDEO_FRAME_S) and the picture of each frame-figure step (FIGURE_STEP_S)."""
    if not media_enabled(cfg):
        return 0.0, "no videos or frame figures"
    e, cap = cfg.eval, memory.eval_episode_cap(cfg)

    def steps(episodes: int) -> int:  # batched steps to play `episodes` on min(episodes, MAX_ENVS) envs
        return math.ceil(episodes / min(episodes, MAX_ENVS)) * cap

    per_env = w["step_s"] / w["envs"]
    total, parts = 0.0, []
    if e.video_episodes:
        periodic = (updates_for(cfg) - 1) // e.every_n_updates
        recordings = 1 + (periodic // e.video_every_n_evals if e.video_every_n_evals else 0)
        splits = len(eval_splits(cfg))
        frames = recordings * splits * e.video_episodes * cap
        total += recordings * splits * steps(e.video_episodes) * min(e.video_episodes, MAX_ENVS) * per_env + \
            frames * VIDEO_FRAME_S
        parts.append(f"videos: {recordings} x {e.video_episodes} episodes a split")
    if frame_figures_enabled(cfg):
        levels = cfg.diagnostics.frame_levels
        total += steps(levels) * min(levels, MAX_ENVS) * (per_env + FIGURE_STEP_S)
        parts.append(f"frame figures: {levels} levels")
    return total, f"{'; '.join(parts)}; each at most {cap} steps"


VIDEO_FRAME_S = 0.015   # a video frame's render, picture, strip, palette and GIF share (18 ms measured on a
                        # 2-core EPYC for CoinRun at 256 px, the env step and the forward included)
FIGURE_STEP_S = 0.002   # a frame-figure step's picture (Procgen's 64x64 observation, no large render)


def time_estimate(cfg: DictConfig, w: dict) -> str:
    """Training (rollouts and updates, or A3C's parallel segments), checkpoints, and evaluation's bound."""
    T, upd = cfg.algo.num_steps, updates_for(cfg)
    ckpt = (upd + upd // cfg.trainer.checkpoint_every_n_updates) * w["ckpt_s"]  # last.ckpt and update<N>.ckpt
    if algo_spec(cfg).asynchronous:
        segment = T * (w["step_s"] + w["fb_s"])
        parallel = min(cfg.algo.num_workers, usable_cores())
        sps = parallel * T / segment
        train = cfg.trainer.total_steps / sps
        what = f"{sps:.0f} env steps/s ({parallel} workers at a time, {segment:.2f} s a segment of {T} steps)"
    else:
        rollout = T * w["step_s"]
        update = cfg.algo.update_epochs * cfg.algo.num_minibatches * T * w["fb_s"]
        train = upd * (rollout + update)
        what = f"{upd} updates x ({rollout:.1f} s rollout + {update:.1f} s update)"
    ev, ev_what = eval_seconds(cfg, w)
    media, media_what = media_seconds(cfg, w)
    return (f"~{_duration(train + ckpt)} training and checkpoints, up to {_duration(ev + media)} evaluation"
            f"{' and recording' if media else ''}\n"
            f"  training: {what}\n  checkpoints: {_duration(ckpt)} ({w['ckpt_s'] * 1000:.0f} ms each)\n"
            f"  evaluation: at most {_duration(ev)} ({ev_what})" +
            (f"\n  recording: at most {_duration(media)} ({media_what})" if media else ""))


def _count(n: int, noun: str) -> str:
    """'1 torch thread', '2 torch threads'."""
    return f"{n} {noun}" + ("" if n == 1 else "s")


def busy_note(cfg: DictConfig) -> str:
    """A line when other work loads the machine (load average against the usable cores). With more
    torch threads than idle cores the run slows far more than the short warm-up does (measured on
    2 cores, one busy: the quick look's training took 6x the estimate with 2 threads, 1.4x with 1)."""
    cores = usable_cores()
    load = os.getloadavg()[0]
    if load <= BUSY_LOAD * cores:
        return ""
    idle = max(1, int(cores - load + 0.5))
    threads = cfg.trainer.torch_threads or cores
    head = f"\n  machine busy: load average {load:.1f} on {cores} usable cores before the warm-up"
    if threads <= idle:
        return head + ", timed under that load"
    return (head + f"; with {_count(threads, 'torch thread')} and about {_count(idle, 'idle core')} the run can take several times "
            f"this estimate (threads wait for busy cores): trainer.torch_threads={idle} keeps it near the estimate")


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    if s < 3 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} days"


def report(cfg: DictConfig, verbose: bool = False) -> tuple[str, str | None]:
    """The dry run's text, and the memory preflight's refusal (None when the run fits): the line the
    real run would stop with. Data the family reads and lacks (navigation's scenes: the first real
    run would generate them) are generated into a temporary folder for the estimates, and removed."""
    quiet_third_party()
    key = family_class(cfg.env).missing_data(cfg.env)
    if key is None:
        return _report(cfg, cfg, "", verbose)

    with tempfile.TemporaryDirectory(prefix="dve_dry_run_scenes_") as tmp:

        work = cfg.copy()
        OmegaConf.set_readonly(work, False)
        work = merge_overrides(work, [f"{key}={tmp}"])
        return _report(cfg, work, f" (on scenes generated into a temporary folder, now removed; the first run "
                                  f"generates them into {OmegaConf.select(cfg, key)})", verbose)


def _report(cfg: DictConfig, work: DictConfig, note: str, verbose: bool) -> tuple[str, str | None]:
    est = memory.estimate(work)
    agent = memory.meta_agent(work)
    try:
        memory.check(work)  # the real run's preflight, with this machine's free memory
        refused = None
    except ConfigError as exc:
        refused = str(exc)
    shown = OmegaConf.to_yaml(cfg, resolve=True) if verbose else OmegaConf.to_yaml(used_config(cfg))
    lines = ["# resolved config" + ("" if verbose else " (the sections this run uses; --verbose: all)"),
             shown.rstrip(), "",
             f"# parameters: {est['parameters']:,}"]
    lines += [f"  {name}: {n:,}" for name, n in parameter_parts(agent).items()]
    lines += ["", "# memory (per machine)", memory.describe(est),
              f"  verdict: {'refused: ' + refused if refused else 'fits in the memory free now'}", "", "# schedule"]
    lines += [f"  {k}: {v}" for k, v in schedule(cfg).items()]
    device = warmup_device(work)
    if refused:  # a warm-up at the run's sizes could itself exhaust the memory
        lines += ["", "# time: no estimate: the run would be refused before it starts (memory, above)"]
    elif device is None:
        lines += ["", "# time: no estimate: the run is for a CUDA device and this machine has none "
                      "(a CPU warm-up would not tell the GPU's speed)"]
    else:
        busy = busy_note(cfg)
        threads = _count(cfg.trainer.torch_threads, "torch thread") if cfg.trainer.torch_threads else "torch's default threads"
        lines += ["", f"# time (estimate from a warm-up on {device}, {threads}: {WARMUP_STEPS} env "
                  f"steps, {FB_REPEATS} forward/backward passes, a checkpoint; diagnostics not included){note}",
                  "  " + time_estimate(cfg, warmup(work, device)) + busy]
        if cfg.trainer.compile == "auto" and compile_choice.timed(cfg):
            lines.append("  trainer.compile=auto: the run first times its trunk eager against compiled (a compilation, "
                         "not in this estimate, which is eager)")
    return "\n".join(lines) + "\n", refused
