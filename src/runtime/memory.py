"""A memory preflight: what a run will allocate per machine, estimated before anything is created.

The parts (bytes):
* rollout storage: the preallocated [T, B] buffers of src/rollout/storage.py: observations in
  the env's dtype, the eleven per-step scalars, the logits kept for the KL, the dynamic critic's
  alpha and mu (N_b each), and the initial recurrent state;
* model: the agent's parameters, counted exactly by building it on PyTorch's meta device (no
  memory), with its gradients and Adam's two moments (x4 in all); A3C workers add a local copy
  with gradients each (x2 per worker);
* activations: one minibatch's forward and backward, every layer's outputs counted per sample
  on the meta device, x2 (kept for backward, and their gradients): an estimate.

DDP ranks on one machine (`trainer.devices` on CPU) each hold their own. `check(cfg)` compares the
total with the machine's available RAM (MemAvailable) and raises a one-line ConfigError naming the
part and the settings that dominate.
"""
from __future__ import annotations

import numpy as np
from omegaconf import DictConfig

from src.errors import ConfigError
from src.schema import ASYNCHRONOUS, rollout_envs

GB = 1e9
STEP_SCALARS = 11   # first, prev_action, prev_reward, action, logprob, value, reward, raw_reward,
                    # level_seed, advantages, returns (int64 ones counted as 8 bytes below)


def _obs_bytes(spec) -> int:
    shapes = spec.obs_shape if isinstance(spec.obs_shape, dict) else {"obs": spec.obs_shape}
    dtypes = spec.obs_dtype if isinstance(spec.obs_dtype, dict) else {k: spec.obs_dtype for k in shapes}
    return sum(int(np.prod(s)) * np.dtype(dtypes[k]).itemsize for k, s in shapes.items())


def meta_agent(cfg: DictConfig):
    import torch

    from src.models.build import build_agent

    with torch.device("meta"):
        return build_agent(cfg)


def _activation_elems(cfg: DictConfig, spec, params: int) -> int:
    """Per sample: the sum of every layer's outputs in one forward step of a real batch-1 agent;
    an agent over 1 GB is not built, and only its conv trunk is traced on the meta device."""
    import torch

    from src.models.build import build_agent
    from src.rollout.obs import allocate_obs

    total = []
    hook = lambda m, i, o: total.append(sum(t.numel() for t in (o if isinstance(o, tuple) else (o,))  # noqa: E731
                                            if torch.is_tensor(t)))
    if 4 * params > GB:
        agent = meta_agent(cfg)
        run = lambda: agent.trunk(torch.zeros((1, *spec.obs_shape), dtype=torch.uint8, device="meta"))  # noqa: E731
    else:
        agent = build_agent(cfg)
        zeros = torch.zeros((1, 1))
        run = lambda: agent(allocate_obs((1, 1), spec.obs_shape, spec.obs_dtype), zeros.long(), zeros,  # noqa: E731
                            zeros.bool(), agent.initial_state(1))
    hooks = [m.register_forward_hook(hook) for m in agent.modules() if not list(m.children())]
    try:
        with torch.no_grad():
            run()
    finally:
        for h in hooks:
            h.remove()
    return sum(total)


WORKER_PROCESS_BYTES = int(0.35e9)  # an A3C worker's RSS above its parent's (330 MiB), measured on the default scenes


def estimate(cfg: DictConfig) -> dict:
    """{part: (bytes per machine, what dominates it)} and the parameter count, without allocating."""
    from src.envs import env_spec

    spec = env_spec(cfg)
    T, B = cfg.algo.num_steps, rollout_envs(cfg)
    ranks = cfg.trainer.devices if cfg.trainer.accelerator in ("cpu", "auto") else 1
    agent = meta_agent(cfg)
    params = sum(p.numel() for p in agent.parameters())
    hidden = getattr(agent, "hidden_size", cfg.model.hidden_size)
    per_step = _obs_bytes(spec) + 4 * STEP_SCALARS + 4 * spec.num_actions
    extras = 2 * 4 * cfg.model.num_basis if cfg.model.critic == "dynamic" else 0
    storage = T * B * (per_step + extras) + B * 4 * 3 * hidden
    asynchronous = cfg.algo.name in ASYNCHRONOUS
    envs = "algo.num_workers" if cfg.algo.name == "a2c" or asynchronous else "env.num_envs"
    dominant = (f"model.num_basis={cfg.model.num_basis} x {T} steps x {B} envs" if extras > per_step
                else f"{envs}={B} x algo.num_steps={T} x {_obs_bytes(spec):,} bytes an observation")
    # A worker: its local agent and its gradient. SAVN's also keeps, until the meta-update, each
    # inner step's graph: its fast weights, its graph-carrying gradient and per-step weight-gradient
    # terms, about 2k parameter copies per inner step (calibrated: a SAVN worker on the default
    # scenes, k = 6, 4 inner steps, 7.5M parameters, peaked 1.43 GB above an A3C worker's RSS).
    s = cfg.algo.savn
    per_worker = 2 + (2 * s.adapt_every * s.gradient_limit if cfg.algo.name == "savn" else 0)
    copies = 4 + (per_worker * cfg.algo.num_workers if asynchronous else 0)
    model = 4 * params * copies
    if asynchronous:  # every worker's segment at once
        samples, batch = T * B, f"algo.num_workers={B} x algo.num_steps={T} samples"
    else:
        samples = T * B // cfg.algo.num_minibatches
        batch = (f"algo.num_steps={T} x {envs}={B} / algo.num_minibatches={cfg.algo.num_minibatches} = "
                 f"{samples:,} samples a minibatch")
    activations = 2 * 4 * samples * _activation_elems(cfg, spec, params)
    size = (f"model.hidden_size={cfg.model.hidden_size}, model.num_basis={cfg.model.num_basis}: "
            f"{params:,} parameters x {copies} copies"
            + (f" = 4 + algo.num_workers={cfg.algo.num_workers} x {per_worker}" if asynchronous else ""))
    parts = {"rollout storage": (ranks * storage, dominant), "model": (ranks * model, size),
             "activations (estimate)": (ranks * activations, batch)}
    if asynchronous:  # each worker is a process of its own: interpreter, torch and its env
        parts["worker processes"] = (cfg.algo.num_workers * WORKER_PROCESS_BYTES,
                                     f"algo.num_workers={cfg.algo.num_workers} x {WORKER_PROCESS_BYTES / GB:.2f} GB")
    return {"parts": parts,
            "parameters": params, "ranks": ranks}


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


def check(cfg: DictConfig, available: int | None = None) -> dict:
    """Raise a one-line ConfigError when the estimate does not fit: everything in RAM on CPU; on a
    GPU the rollout storage in RAM, the model and activations in the first GPU's free memory."""
    est = estimate(cfg)
    available = available_bytes() if available is None else available
    parts = est["parts"]
    on_gpu = cfg.trainer.accelerator in ("gpu", "cuda")
    if on_gpu:
        import torch

        if torch.cuda.is_available():
            free, _ = torch.cuda.mem_get_info(0)
            _refuse({k: v for k, v in parts.items() if k != "rollout storage"}, free, "GPU memory", 1)
        parts = {"rollout storage": parts["rollout storage"]}
    if available is not None:
        _refuse(parts, available, "RAM", est["ranks"])
    return est


def describe(est: dict) -> str:
    rows = [f"  {part}: {b / GB:.3f} GB ({why})" for part, (b, why) in est["parts"].items()]
    total = sum(b for b, _ in est["parts"].values())
    return "\n".join(rows + [f"  total: {total / GB:.3f} GB" + (f" ({est['ranks']} ranks)" if est["ranks"] > 1 else "")])
