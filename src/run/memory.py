"""A memory preflight: what a run will allocate per machine, estimated before anything is created.

The parts (bytes):
* rollout storage: src/rollout/storage.py's RolloutStorage itself, built on PyTorch's meta device
  at the run's [T, B] (no memory), with the initial recurrent state and what one step keeps of the
  agent's output (src/rollout/runner.py kept_outputs: the logits, the dynamic critic's alpha and mu,
  the navigation model's dropout masks), from one forward pass; its buffers' bytes, summed;
* model: the agent's parameters, counted exactly by building it on PyTorch's meta device (no
  memory), with its gradients and Adam's two moments (x4 in all); A3C workers add a local copy
  with gradients each (x2 per worker);
* activations: one minibatch's forward and backward, every layer's outputs counted per sample
  on the meta device, x2 (kept for backward, and their gradients): an estimate;
* recording (Procgen): the frames rank zero holds while it records the final videos and frame
  figures (`recording_bytes`).

DDP ranks on one machine (`trainer.devices`) each hold their own. `check(cfg)` compares the total
with the machine's available RAM (MemAvailable) and raises a one-line ConfigError naming the part
and the settings that dominate. On a GPU run (`trainer.accelerator` gpu, cuda, or auto on a CUDA
host) each rank's device holds its model, activations and rollout storage (the storage lives on
the learner's device) plus the CUDA context and cuDNN's workspace, checked against the free
memory of every device the ranks use; the host holds, per rank, the process and the CPU copy of
the rollout the diagnostics read. A GPU run is sized on the meta device only: nothing is built
or run on the CPU for it (but the small navigation model), and nothing is compiled.
"""
from __future__ import annotations

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from src.config.algorithms import algo_spec
from src.config.families import family_spec
from src.config.schema import rollout_envs
from src.diagnostics.media import frame_figures_enabled, media_enabled
from src.diagnostics.recording import MAX_ENVS
from src.envs import env_spec
from src.envs.obs import allocate_obs
from src.errors import ConfigError
from src.machine import on_cuda
from src.models.build import build_agent
from src.rollout.runner import kept_outputs
from src.rollout.storage import RolloutStorage

GB = 1e9


def _obs_bytes(spec) -> int:
    shapes = spec.obs_shape if isinstance(spec.obs_shape, dict) else {"obs": spec.obs_shape}
    dtypes = spec.obs_dtype if isinstance(spec.obs_dtype, dict) else {k: spec.obs_dtype for k in shapes}
    return sum(int(np.prod(s)) * np.dtype(dtypes[k]).itemsize for k, s in shapes.items())


def _uncompiled(cfg: DictConfig) -> DictConfig:
    """The config with trainer.compile off: sizing an agent must not compile it."""
    return OmegaConf.merge(cfg, {"trainer": {"compile": False}}) if cfg.trainer.compile else cfg


def meta_agent(cfg: DictConfig):
    """The run's agent on PyTorch's meta device (shapes only, no memory), never compiled."""
    with torch.device("meta"):
        return build_agent(_uncompiled(cfg))


def _forward_probe(cfg: DictConfig, spec, params: int) -> tuple[int, dict]:
    """One forward step of the agent at batch 1: per sample, the sum of every layer's outputs, and
    what a step keeps of its output (kept_outputs, [1, ...]). A small agent runs for real; one over
    1 GB, or one for a GPU run, is not built: its conv trunk is traced on the meta device, its heads
    on the meta device too (the navigation model, which has no trunk, is small enough to run;
    30 MB, a millisecond on the CPU). Never compiled."""
    total = []
    hook = lambda m, i, o: total.append(sum(t.numel() for t in (o if isinstance(o, tuple) else (o,))  # noqa: E731
                                            if torch.is_tensor(t)))
    agent = meta_agent(cfg)
    heads = None
    if hasattr(agent, "trunk") and (4 * params > GB or on_cuda(cfg.trainer.accelerator)):
        run = lambda: agent.trunk(torch.zeros((1, *spec.obs_shape), dtype=torch.uint8, device="meta"))  # noqa: E731
        feats = torch.zeros((1, 1, agent.hidden_size), device="meta")  # what the heads read: [T, B, hidden]
        scene = (torch.zeros((1, 1), dtype=torch.long, device="meta"),) * 2 if getattr(agent, "reads_scene", False) else None
        heads = lambda: {**(agent.critic(feats, scene) if scene else agent.critic(feats)), "logits": agent.actor(feats)}  # noqa: E731
    else:
        agent = build_agent(_uncompiled(cfg))
        zeros = torch.zeros((1, 1))
        scene = {"scene": (zeros.long(), zeros.long())} if getattr(agent, "reads_scene", False) else {}
        run = lambda: agent(allocate_obs((1, 1), spec.obs_shape, spec.obs_dtype), zeros.long(), zeros,  # noqa: E731
                            zeros.bool(), agent.initial_state(1), **scene)
    hooks = [m.register_forward_hook(hook) for m in agent.modules() if not list(m.children())]
    try:
        with torch.no_grad():
            out = run()
    finally:
        for h in hooks:
            h.remove()
    if heads is not None:
        with torch.no_grad():
            out = heads()
    return sum(total), kept_outputs(out)


def storage_buffers(cfg: DictConfig, spec, kept: dict) -> dict:
    """{buffer: bytes} of the run's RolloutStorage at [T, B], built on the meta device, with the
    agent's initial state and one step's kept outputs (`kept`, [1, ...]) stored as the collector
    stores them."""
    T, B = cfg.algo.num_steps, rollout_envs(cfg)
    with torch.device("meta"):
        storage = RolloutStorage(T, B, spec.obs_shape, obs_dtype=spec.obs_dtype)
        state = meta_agent(cfg).initial_state(B, device="meta")
    storage.device = torch.device("meta")
    storage.init_state = None if state is None else tuple(x.float() for x in state)
    for name, value in kept.items():
        storage.store_extra(name, 0, value.to("meta").expand(B, *value.shape[1:]))
    return storage.buffer_bytes()


WORKER_PROCESS_BYTES = int(0.35e9)  # an A3C worker's RSS above its parent's (330 MiB), measured on the default scenes
# Per CUDA device, besides the tensors: the CUDA context (300-600 MB with torch's kernels) and
# cuDNN's workspace (its autotuner may pick algorithms with workspaces of hundreds of MB).
CUDA_CONTEXT_BYTES, CUDNN_WORKSPACE_BYTES = int(0.6e9), int(0.5e9)
GPU_RANK_HOST_BYTES = int(2.0e9)  # a rank process on the host with torch's CUDA libraries loaded


def estimate(cfg: DictConfig) -> dict:
    """{part: (bytes per machine, what dominates it)} and the parameter count, without allocating."""
    spec = env_spec(cfg.env)
    T, B = cfg.algo.num_steps, rollout_envs(cfg)
    ranks = cfg.trainer.devices  # the local ranks: one process (and on a GPU run one device) each
    agent = meta_agent(cfg)
    params = sum(p.numel() for p in agent.parameters())
    elems, kept = _forward_probe(cfg, spec, params)
    buffers = storage_buffers(cfg, spec, kept)
    storage = sum(buffers.values())
    algo = algo_spec(cfg)
    asynchronous, envs = algo.asynchronous, algo.env_batch
    obs = sum(b for k, b in buffers.items() if k == "obs" or k.startswith("obs."))
    largest = max((k for k in buffers if not (k == "obs" or k.startswith("obs."))), key=buffers.get)
    if obs >= buffers[largest]:
        dominant = f"{envs}={B} x algo.num_steps={T} x {_obs_bytes(spec):,} bytes an observation"
    else:
        dominant = f"{largest}: {buffers[largest] // (T * B):,} bytes a step x algo.num_steps={T} x {envs}={B}"
    # A worker: its local agent and its gradient. SAVN's also keeps, until the meta-update, each
    # inner step's graph: its fast weights, its graph-carrying gradient and per-step weight-gradient
    # terms, about 2k parameter copies per inner step (calibrated: a SAVN worker on the default
    # scenes, k = 6, 4 inner steps, 7.5M parameters, peaked 1.43 GB above an A3C worker's RSS).
    s = cfg.algo.savn
    per_worker = 2 + (2 * s.adapt_every * s.gradient_limit if algo.adapts else 0)
    copies = 4 + (per_worker * cfg.algo.num_workers if asynchronous else 0)
    model = 4 * params * copies
    if asynchronous:  # every worker's segment at once
        samples, batch = T * B, f"algo.num_workers={B} x algo.num_steps={T} samples"
    else:
        samples = T * B // cfg.algo.num_minibatches
        batch = (f"algo.num_steps={T} x {envs}={B} / algo.num_minibatches={cfg.algo.num_minibatches} = "
                 f"{samples:,} samples a minibatch")
    activations = 2 * 4 * samples * elems
    size = (f"model.hidden_size={cfg.model.hidden_size}, model.num_basis={cfg.model.num_basis}: "
            f"{params:,} parameters x {copies} copies"
            + (f" = 4 + algo.num_workers={cfg.algo.num_workers} x {per_worker}" if asynchronous else ""))
    parts = {"rollout storage": (ranks * storage, dominant), "model": (ranks * model, size),
             "activations (estimate)": (ranks * activations, batch)}
    if asynchronous:  # each worker is a process of its own: interpreter, torch and its env
        parts["worker processes"] = (cfg.algo.num_workers * WORKER_PROCESS_BYTES,
                                     f"algo.num_workers={cfg.algo.num_workers} x {WORKER_PROCESS_BYTES / GB:.2f} GB")
    recording = recording_bytes(cfg)
    if recording[0] and not on_cuda(cfg.trainer.accelerator):
        parts["recording (at the end)"] = recording
    gpu = on_cuda(cfg.trainer.accelerator)
    if gpu:  # per device: the tensors above for one rank, and the CUDA context and cuDNN workspace
        parts["CUDA context and cuDNN workspace"] = (ranks * (CUDA_CONTEXT_BYTES + CUDNN_WORKSPACE_BYTES),
                                                     f"{(CUDA_CONTEXT_BYTES + CUDNN_WORKSPACE_BYTES) / GB:.1f} GB "
                                                     "per device")
    host = None
    if gpu:
        host = {"rank processes": (ranks * GPU_RANK_HOST_BYTES, f"{GPU_RANK_HOST_BYTES / GB:.1f} GB per rank"),
                "rollout copies": (ranks * storage, "the CPU copy of each rank's rollout for the diagnostics")}
        if recording[0]:
            host["recording (at the end)"] = recording
    return {"parts": parts, "parameters": params, "ranks": ranks, "gpu": gpu, "host": host}


PROCGEN_RENDER_BYTES = int(0.38 * GB)  # a Procgen env built with render_mode=rgb_array: 373 MB with 1 env, 383 MB
                                      # with 4 (measured, CoinRun), whatever the env count


def eval_episode_cap(cfg: DictConfig) -> int:
    """The longest an evaluation episode can be (the family table's: the multi-scene horizon,
    navigation's evaluation caps, Procgen's timeout)."""
    return family_spec(cfg).eval_episode_cap(cfg.env)


def recording_bytes(cfg: DictConfig) -> tuple[int, str]:
    """Rank zero's pictures while it records (src/diagnostics/media.py): Procgen keeps each step's
    frame of the envs recorded side by side until their episodes end (videos at eval.video_size,
    frame figures at 128 px), plus one video's palette frames; the other families' views are a few
    numbers a step; the videos' env renders at 512x512 (PROCGEN_RENDER_BYTES). Videos and frame
    figures come one after the other: the larger counts."""
    if not media_enabled(cfg) or not family_spec(cfg).frames:
        return 0, ""
    cap, e, size = eval_episode_cap(cfg), cfg.eval, cfg.eval.video_size
    videos = (PROCGEN_RENDER_BYTES + min(e.video_episodes, MAX_ENVS) * cap * size * size * 3 +
              cap * size * (size + 88)) if e.video_episodes else 0
    figures = min(cfg.diagnostics.frame_levels, MAX_ENVS) * cap * 128 * 128 * 3 if frame_figures_enabled(cfg) else 0
    if videos >= figures:
        return videos, (f"Procgen's 512x512 render, and eval.video_episodes={e.video_episodes} episodes side by side "
                        f"x {cap} steps x eval.video_size={size} px frames")
    return figures, f"diagnostics.frame_levels={cfg.diagnostics.frame_levels} episodes side by side x {cap} steps"


def available_bytes() -> int | None:
    """MemAvailable from /proc/meminfo (None where there is none)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def _refuse(parts: dict, available: int, where: str, ranks: int) -> None:
    total = sum(b for b, _ in parts.values())
    if total > available:
        part, (size, why) = max(parts.items(), key=lambda kv: kv[1][0])
        per = f", {ranks} ranks" if ranks > 1 else ""
        raise ConfigError(f"{part} needs {size / GB:.1f} GB ({why}{per}); the run needs {total / GB:.1f} GB of "
                          f"{where} in all and {available / GB:.1f} GB is available")


def check(cfg: DictConfig, available: int | None = None, gpu_free: list | None = None) -> dict:
    """Raise a one-line ConfigError when the estimate does not fit: on the CPU everything in RAM; on
    a GPU run one rank's share of the parts in the least free memory of the devices the ranks use
    (`gpu_free`: bytes per device, else torch.cuda.mem_get_info), and the rank processes and the
    rollouts' CPU copies in RAM."""
    est = estimate(cfg)
    available = available_bytes() if available is None else available
    parts = est["parts"]
    if est["gpu"]:
        if gpu_free is None:

            count = torch.cuda.device_count() if torch.cuda.is_available() else 0
            gpu_free = [torch.cuda.mem_get_info(i)[0] for i in range(min(count, cfg.trainer.devices))]
        if gpu_free:
            ranks = est["ranks"]
            per_device = {k: (b / ranks, why) for k, (b, why) in parts.items()}
            _refuse(per_device, min(gpu_free), "GPU memory on each device", 1)
        parts = est["host"]
    if available is not None:
        _refuse(parts, available, "RAM", est["ranks"])
    return est


def describe(est: dict) -> str:
    def rows(parts: dict, where: str) -> list:
        total = sum(b for b, _ in parts.values())
        ranks = f" ({est['ranks']} ranks)" if est["ranks"] > 1 else ""
        return [f"  {part}: {b / GB:.3f} GB ({why})" for part, (b, why) in parts.items()] + \
            [f"  total{where}: {total / GB:.3f} GB{ranks}"]

    if not est.get("host"):
        return "\n".join(rows(est["parts"], ""))
    return "\n".join(rows(est["parts"], " on the GPUs") + rows(est["host"], " in RAM"))
