"""`python -m src.train --config X --dry-run`: what a run would do, with nothing written.

It prints the resolved config, the parameters per part of the agent, the memory estimate
(src/runtime/memory.py) with the preflight's verdict (a run that would be refused exits 2, as
the run would, with the same line), the number of updates, evaluations and checkpoints, and a time estimate
from a short timed warm-up: a few real env steps of the policy (the rollout) and one forward and
backward pass over a few steps of a minibatch, scaled to the run's sizes. No MLflow run, no
outputs folder, no checkpoint; navigation scenes that are not there yet are generated into a
temporary folder for the estimates and removed.
"""
from __future__ import annotations

import time

from omegaconf import DictConfig, OmegaConf

from src.machine import on_cuda, usable_cores
from src.schema import ASYNCHRONOUS, rollout_envs, steps_per_update, updates_for

WARMUP_STEPS = 8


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


def _scenes_missing(cfg: DictConfig) -> bool:
    if cfg.env.name != "navigation":
        return False
    from src.envs.navigation import data_dir

    return not (data_dir(cfg.env.navigation) / "embeddings.hdf5").exists()


def warmup_device(cfg: DictConfig) -> str | None:
    """Where the warm-up runs: the run's device ("cuda" for a GPU run on a machine with CUDA,
    else "cpu"); None for a GPU run on a machine without CUDA (a CPU warm-up would mislead)."""
    import torch

    if not on_cuda(cfg.trainer.accelerator):
        return "cpu"
    return "cuda" if torch.cuda.is_available() else None


def warmup(cfg: DictConfig, device: str = "cpu") -> dict:
    """Seconds per env step of the policy in the run's env batch, and of one minibatch's forward and
    backward per time step, on `device` (the device's queue drained before each clock read)."""
    import torch

    from src.envs import env_spec, make_env
    from src.models.build import build_agent
    from src.rollout.obs import allocate_obs, map_obs
    from src.rollout.runner import RecurrentRunner

    def sync():
        if device != "cpu":
            torch.cuda.synchronize()

    if cfg.trainer.torch_threads:
        torch.set_num_threads(cfg.trainer.torch_threads)
    a3c = cfg.algo.name in ASYNCHRONOUS
    envs = 1 if a3c else rollout_envs(cfg)
    agent = build_agent(cfg).to(device)
    env = make_env(cfg, "train", num_envs=envs)
    if cfg.algo.name == "savn":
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
    spec = env_spec(cfg)
    obs = map_obs(lambda x: x.to(device), allocate_obs((T, batch), spec.obs_shape, spec.obs_dtype))
    zeros = torch.zeros((T, batch), device=device)
    half = {"bf16-mixed": torch.bfloat16, "16-mixed": torch.float16}.get(cfg.trainer.precision)

    def forward_backward():
        with torch.autocast(device, dtype=half or torch.bfloat16, enabled=half is not None):
            out = agent(obs, zeros.long(), zeros, zeros.bool(), agent.initial_state(batch, device))
        (out["logits"].float().sum() + out["value"].float().sum()).backward()

    forward_backward()  # first pass: lazy init, not timed
    sync()
    start = time.perf_counter()
    forward_backward()
    sync()
    fb_s = (time.perf_counter() - start) / T
    return {"step_s": step_s, "fb_s": fb_s}


def _savn_warmup(agent, env) -> dict:
    """SAVN acts with autograd on, takes its inner steps within the episode and backpropagates
    through them: time a worker's WARMUP_STEPS + 1 steps that way (its first inner step included)
    and the backward of their outputs."""
    import torch

    from src.rollout.runner import RecurrentRunner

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
    return {"step_s": step_s, "fb_s": fb_s}


def time_estimate(cfg: DictConfig, w: dict) -> str:
    T, upd = cfg.algo.num_steps, updates_for(cfg)
    if cfg.algo.name in ASYNCHRONOUS:
        segment = T * (w["step_s"] + w["fb_s"])
        parallel = min(cfg.algo.num_workers, usable_cores())
        sps = parallel * T / segment
        total = cfg.trainer.total_steps / sps
        what = f"{sps:.0f} env steps/s ({parallel} workers at a time, {segment:.2f} s a segment of {T} steps)"
    else:
        rollout = T * w["step_s"]
        update = cfg.algo.update_epochs * cfg.algo.num_minibatches * T * w["fb_s"]
        total = upd * (rollout + update)
        what = f"{upd} updates x ({rollout:.1f} s rollout + {update:.1f} s update)"
    return f"~{_duration(total)}: {what}"


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    if s < 3 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} days"


def report(cfg: DictConfig) -> tuple[str, str | None]:
    """The dry run's text, and the memory preflight's refusal (None when the run fits): the line the
    real run would stop with. Navigation scenes that are missing (the first real run would generate
    them) are generated into a temporary folder for the estimates, and removed."""
    if not _scenes_missing(cfg):
        return _report(cfg, cfg, "")
    import tempfile

    with tempfile.TemporaryDirectory(prefix="dve_dry_run_scenes_") as tmp:
        from src.config import merge_overrides

        work = cfg.copy()
        OmegaConf.set_readonly(work, False)
        work = merge_overrides(work, [f"env.navigation.data_dir={tmp}"])
        return _report(cfg, work, f" (on scenes generated into a temporary folder, now removed; the first run "
                                  f"generates them into {cfg.env.navigation.data_dir})")


def _report(cfg: DictConfig, work: DictConfig, note: str) -> tuple[str, str | None]:
    from src.errors import ConfigError
    from src.runtime import memory

    est = memory.estimate(work)
    agent = memory.meta_agent(work)
    try:
        memory.check(work)  # the real run's preflight, with this machine's free memory
        refused = None
    except ConfigError as exc:
        refused = str(exc)
    lines = ["# resolved config", OmegaConf.to_yaml(cfg, resolve=True).rstrip(), "",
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
        lines += ["", f"# time (estimate from a warm-up of {WARMUP_STEPS} env steps and one forward/backward on "
                  f"{device}; evaluation and diagnostics not included){note}",
                  "  " + time_estimate(cfg, warmup(work, device))]
    return "\n".join(lines) + "\n", refused
