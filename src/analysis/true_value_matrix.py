"""Scene-specific true values V(s, M) of a trained agent (paper §7.1) as an [N levels x K states]
matrix: the library of tools/estimate_true_values.py (its docstring describes the methods and the
output). The estimators are in true_value_methods.py; this module assembles them for a checkpoint,
compares them, and draws and saves the result."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from src.analysis.true_value_methods import (
    Features,
    compare,
    finetune_matrix,
    reward_scale,
    rollout_values,
    sample_states,
    training_levels,
)
from src.config.families import family_spec
from src.envs.multiscene import scene_table
from src.errors import ConfigError
from src.run.checkpoints import datamodule_state, load_checkpoint
from src.runtime.figures import subplots

METHODS = ("finetune", "rollout", "both")


@dataclass(frozen=True)
class Options:
    """What the estimate reads (tools/estimate_true_values.py's options of the same names)."""
    checkpoint: Path
    levels: int = 50
    states: int = 1000
    method: str = "finetune"
    rollouts: int = 4
    finetune_envs: int = 16
    finetune_steps: int = 256
    epochs: int = 30
    lr: float = 1e-3
    max_start_step: int = 200
    seed: int = 0
    threads: int = 1


def figure(result: dict, title: str):
    """The value matrix (states grouped by their own level) and, with both methods, the own-level
    fine-tuned and common-critic values against the Monte Carlo ones."""
    V = result["values"]
    has_mc = "rollout_values" in result and "finetune_values" in result
    fig, axes = subplots(1, 2 if has_mc else 1, figsize=(10 if has_mc else 5.5, 3.8), squeeze=False)
    order = np.argsort(result["state_level"], kind="stable")
    im = axes[0, 0].imshow(V[:, order], aspect="auto", cmap="viridis", interpolation="nearest")
    axes[0, 0].set(xlabel="state k (grouped by its own level)", ylabel="level M", title="V(s_k, M)")
    fig.colorbar(im, ax=axes[0, 0])
    if has_mc:
        own = result["levels"][:, None] == result["state_level"][None, :]
        ax = axes[0, 1]
        mc, se = result["rollout_values"][own], result["rollout_stderr"][own]
        ax.errorbar(mc, result["finetune_values"][own], xerr=1.96 * se, fmt="o", ms=3, alpha=0.6,
                    label="fine-tuned head of the state's level")
        ax.scatter(mc, result["v_hat"], s=6, color="gray", alpha=0.5, label="common critic V_hat")
        lo, hi = np.nanmin(mc), np.nanmax(mc)
        ax.plot([lo, hi], [lo, hi], "k:", lw=1)
        ax.set(xlabel="Monte Carlo V (±1.96 se)", ylabel="estimate", title="own-level entries")
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


def estimate(opts: Options, log=print) -> dict:
    """The checkpoint's value matrix by `opts.method`, the states' own levels, V_hat, the methods'
    comparison (summary) and the meta data saved with it."""
    torch.set_num_threads(opts.threads)
    cfg, agent, ckpt = load_checkpoint(opts.checkpoint)
    lo, hi = training_levels(cfg)
    if opts.levels > hi - lo:
        raise ConfigError(f"--levels={opts.levels} but the checkpoint trained on {hi - lo} levels [{lo}, {hi})")
    for p in agent.parameters():
        p.requires_grad_(False)  # frozen: only the copies of the critic head are trained
    levels = np.sort(np.random.default_rng(opts.seed).choice(np.arange(lo, hi), opts.levels, replace=False))
    scale = reward_scale(cfg, ckpt)
    feats = Features(agent)
    times, result = {}, {"levels": levels}
    start = time.perf_counter()
    snap, result["state_level"], h_eval, v_hat = sample_states(agent, cfg, levels, opts.states,
                                                               opts.max_start_step, opts.seed, feats)
    result["v_hat"] = v_hat * scale
    times["sample"] = time.perf_counter() - start
    if opts.method in ("finetune", "both"):
        start = time.perf_counter()
        for p in agent.critic.parameters():
            p.requires_grad_(True)  # the head copies inherit it
        result["finetune_values"] = finetune_matrix(agent, cfg, levels, h_eval, scale, opts, feats, log)
        for p in agent.critic.parameters():
            p.requires_grad_(False)
        times["finetune"] = time.perf_counter() - start
    if opts.method in ("rollout", "both"):
        start = time.perf_counter()
        result["rollout_values"], result["rollout_stderr"] = rollout_values(
            agent, cfg, snap, levels, result["state_level"], opts.rollouts, opts.seed)
        times["rollout"] = time.perf_counter() - start
    feats.close()
    result["values"] = result["finetune_values" if opts.method != "rollout" else "rollout_values"]
    summary = {}
    if opts.method == "both":
        own = levels[:, None] == result["state_level"][None, :]
        mc, se = result["rollout_values"], result["rollout_stderr"]
        summary["finetune_own_level"] = compare(result["finetune_values"][own], mc[own], se[own])
        summary["common_critic_own_level"] = compare(np.broadcast_to(result["v_hat"], own.shape)[own], mc[own],
                                                     se[own])
        if family_spec(cfg).designed_scenes:
            summary["finetune_all_entries"] = compare(result["finetune_values"], mc, se)
            cluster = scene_cluster(cfg, hi)
            same = cluster[levels][:, None] == cluster[result["state_level"]][None, :]
            for name, mask in (("same_cluster_other_level", same & ~own), ("other_cluster", ~same)):
                if mask.any():
                    summary[f"finetune_{name}"] = compare(result["finetune_values"][mask], mc[mask], se[mask])
    run = ckpt.get("mlflow") or {}
    meta = {"checkpoint": str(Path(opts.checkpoint).resolve()), "source_run_id": run.get("run_id"),
            "env_family": cfg.env.name, "game": cfg.env.game, "critic": cfg.model.critic,
            "env_steps": int(datamodule_state(ckpt).get("env_steps", 0)),
            "method": opts.method, "num_levels": int(len(levels)), "num_states": int(opts.states),
            "rollouts": opts.rollouts, "finetune_envs": opts.finetune_envs, "finetune_steps": opts.finetune_steps,
            "epochs": opts.epochs, "lr": opts.lr, "seed": opts.seed, "gamma": cfg.algo.gamma,
            "gae_lambda": cfg.algo.gae_lambda, "reward_scale": scale, "seconds": times, "summary": summary,
            "source_tracking_uri": run.get("tracking_uri"),
            "config_yaml": OmegaConf.to_yaml(cfg),
            "values_rows": "levels", "values_columns": "states"}
    if family_spec(cfg).designed_scenes:
        meta["designed_clusters"] = int(cfg.env.multiscene.num_clusters)
        result["level_cluster"] = scene_cluster(cfg, hi)[levels]
    result["meta"] = meta
    return result


def scene_cluster(cfg, num_scenes: int) -> np.ndarray:
    """The designed cluster of multiscene scenes 0..num_scenes-1."""
    m = cfg.env.multiscene
    return scene_table(num_scenes, m.num_clusters, m.cluster_gap, m.cluster_std, m.design_seed)[0]


def write_npz(path: Path, result: dict) -> None:
    """The result's arrays and its meta (as JSON) in one npz."""
    with open(path, "wb") as f:
        np.savez(f, **{k: v for k, v in result.items() if k != "meta"}, meta=json.dumps(result["meta"]))
