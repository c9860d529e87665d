"""Scene-specific true values V(s, M) of a trained agent (paper §7.1) as an [N levels x K states] matrix.

    python tools/estimate_true_values.py --checkpoint PATH [--levels 50] [--states 1000]
        [--method finetune|rollout|both] [--rollouts 4] [--finetune-envs 16] [--finetune-steps 256]
        [--epochs 30] [--lr 1e-3] [--max-start-step 200] [--seed 0] [--out FILE.npz] [--force]
        [--threads 1] [--tracking-uri URI] [--no-log]

Levels: N level seeds drawn (without replacement, --seed) from the checkpoint's training levels
(Procgen [start_level, start_level + num_levels); multiscene scenes [0, num_scenes)).
States: K states sampled under the common policy pi (the checkpoint's, frozen), state k in its own
level M0(k) = levels[k % N]: a fresh env of that level runs pi from reset for t* steps (t* uniform
in [0, horizon) on multiscene, [0, --max-start-step) on Procgen). A state is the env snapshot, the
LSTM state before o_t* and the RL^2 inputs (a_{t*-1}, r_{t*-1}) (src/diagnostics/true_values.py's
sample_on_policy); its features h_k are the frozen trunk + LSTM output on it.

--method finetune (the paper's): for each level M, a copy of the critic head (the only trainable
part; trunk, LSTM and actor frozen) is fitted with the value loss 0.5 (V - R)^2 alone on
--finetune-envs x --finetune-steps steps of level M under pi; R are lambda-returns (algo.gamma,
algo.gae_lambda) bootstrapped with the head's own values, recomputed every epoch as in PPO.
  V_finetune[M, k] = head_M(h_k): level M's critic reading state k (sampled in level M0(k)).
--method rollout (Monte Carlo ground truth): the snapshot and the cloned recurrent state are
restored and pi rolled out --rollouts times per first action (monte_carlo_q: V = sum_a pi(a) Q(a)).
  multiscene: V_rollout[M, k] = return in scene M from state k's position, time, observation and
  context (the env state's scene set to M): the full matrix, comparable entry by entry;
  Procgen: a snapshot carries its level, so only V_rollout[M0(k), k] exists (NaN elsewhere).
Both are compared on the state's own level (the "diagonal" entries M = M0(k)), and on multiscene
also over the whole matrix and split into other levels of the state's designed cluster and levels
of other clusters: rmse, bias, the MC standard error, and rmse^2 - se^2 (the error with the
Monte Carlo noise removed). The common critic V_hat(h_k) is scored the same way, for reference.
Units: the critic is trained on rewards divided by the checkpoint's reward-normalizer scale
sigma (1 without norm_reward), so fine-tuning uses r / sigma and every value is saved in raw
reward units (x sigma), like the Monte Carlo returns.

Output: an npz (values = the fine-tuned matrix, or the rollout one with --method rollout; levels,
state_level, each method's matrix, stderr, v_hat, meta = JSON) written atomically, and an MLflow run
in experiment 'analysis' (tags kind=true_values, source_run_id = the checkpoint's run) with the
npz, summary.json and values.png. Bad arguments or files: one 'error:' line, exit 2, nothing written.
The estimators themselves are in src/analysis/true_value_methods.py.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from src.analysis.outputs import publish, save_figure
from src.analysis.true_value_methods import (
    Features,
    compare,
    finetune_matrix,
    reward_scale,
    rollout_values,
    sample_states,
    training_levels,
)
from src.errors import ConfigError
from tools.cli import ArgumentParser, one_line_errors, require_positive

EXPERIMENT = "analysis"


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.estimate_true_values", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True, type=Path, help="the trained run's checkpoint (.ckpt)")
    p.add_argument("--levels", type=int, default=50, help="N levels (default 50)")
    p.add_argument("--states", type=int, default=1000, help="K sampled states (default 1000)")
    p.add_argument("--method", choices=("finetune", "rollout", "both"), default="finetune",
                   help="finetune a critic per level (the paper's), Monte Carlo rollouts, or both")
    p.add_argument("--rollouts", type=int, default=4, help="MC rollouts per (state, first action)")
    p.add_argument("--finetune-envs", type=int, default=16, help="envs collecting each level's finetuning data")
    p.add_argument("--finetune-steps", type=int, default=256, help="steps per env of each level's data")
    p.add_argument("--epochs", type=int, default=30, help="passes over each level's data")
    p.add_argument("--lr", type=float, default=1e-3, help="finetuning learning rate")
    p.add_argument("--max-start-step", type=int, default=200, help="Procgen: t* < this")
    p.add_argument("--seed", type=int, default=0, help="level and state sampling seed")
    p.add_argument("--out", type=Path, default=None, help="default outputs/true_values/<run>_<method>.npz")
    p.add_argument("--force", action="store_true", help="overwrite --out")
    p.add_argument("--tracking-uri", default=None, help="default: the checkpoint's store")
    p.add_argument("--no-log", action="store_true", help="write the npz only; log nothing to MLflow")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: tiny batches contend)")
    args = p.parse_args(argv)
    require_positive(args, "threads", "levels", "states", "rollouts", "finetune_envs", "finetune_steps", "epochs",
                     "max_start_step", "lr")
    if args.states < args.levels:
        raise ConfigError(f"--states={args.states} must be >= --levels={args.levels} (states are drawn per level)")
    return args


# ---- figure and outputs ---------------------------------------------------------------------------
def figure(result: dict, title: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    V = result["values"]
    has_mc = "rollout_values" in result and "finetune_values" in result
    fig, axes = plt.subplots(1, 2 if has_mc else 1, figsize=(10 if has_mc else 5.5, 3.8), squeeze=False)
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


def estimate(args, log=print) -> dict:
    import torch

    from src.run.checkpoints import datamodule_state, load_checkpoint

    torch.set_num_threads(args.threads)
    cfg, agent, ckpt = load_checkpoint(args.checkpoint)
    lo, hi = training_levels(cfg)
    if args.levels > hi - lo:
        raise ConfigError(f"--levels={args.levels} but the checkpoint trained on {hi - lo} levels [{lo}, {hi})")
    for p in agent.parameters():
        p.requires_grad_(False)  # frozen: only the copies of the critic head are trained
    levels = np.sort(np.random.default_rng(args.seed).choice(np.arange(lo, hi), args.levels, replace=False))
    scale = reward_scale(cfg, ckpt)
    feats = Features(agent)
    times, result = {}, {"levels": levels}
    start = time.perf_counter()
    snap, result["state_level"], h_eval, v_hat = sample_states(agent, cfg, levels, args.states,
                                                               args.max_start_step, args.seed, feats)
    result["v_hat"] = v_hat * scale
    times["sample"] = time.perf_counter() - start
    if args.method in ("finetune", "both"):
        start = time.perf_counter()
        for p in agent.critic.parameters():
            p.requires_grad_(True)  # the head copies inherit it
        result["finetune_values"] = finetune_matrix(agent, cfg, levels, h_eval, scale, args, feats, log)
        for p in agent.critic.parameters():
            p.requires_grad_(False)
        times["finetune"] = time.perf_counter() - start
    if args.method in ("rollout", "both"):
        start = time.perf_counter()
        result["rollout_values"], result["rollout_stderr"] = rollout_values(
            agent, cfg, snap, levels, result["state_level"], args.rollouts, args.seed)
        times["rollout"] = time.perf_counter() - start
    feats.close()
    result["values"] = result["finetune_values" if args.method != "rollout" else "rollout_values"]
    summary = {}
    if args.method == "both":
        own = levels[:, None] == result["state_level"][None, :]
        mc, se = result["rollout_values"], result["rollout_stderr"]
        summary["finetune_own_level"] = compare(result["finetune_values"][own], mc[own], se[own])
        summary["common_critic_own_level"] = compare(np.broadcast_to(result["v_hat"], own.shape)[own], mc[own],
                                                     se[own])
        if cfg.env.name == "multiscene":
            summary["finetune_all_entries"] = compare(result["finetune_values"], mc, se)
            cluster = scene_cluster(cfg, hi)
            same = cluster[levels][:, None] == cluster[result["state_level"]][None, :]
            for name, mask in (("same_cluster_other_level", same & ~own), ("other_cluster", ~same)):
                if mask.any():
                    summary[f"finetune_{name}"] = compare(result["finetune_values"][mask], mc[mask], se[mask])
    run = ckpt.get("mlflow") or {}
    meta = {"checkpoint": str(Path(args.checkpoint).resolve()), "source_run_id": run.get("run_id"),
            "env_family": cfg.env.name, "game": cfg.env.game, "critic": cfg.model.critic,
            "env_steps": int(datamodule_state(ckpt).get("env_steps", 0)),
            "method": args.method, "num_levels": int(len(levels)), "num_states": int(args.states),
            "rollouts": args.rollouts, "finetune_envs": args.finetune_envs, "finetune_steps": args.finetune_steps,
            "epochs": args.epochs, "lr": args.lr, "seed": args.seed, "gamma": cfg.algo.gamma,
            "gae_lambda": cfg.algo.gae_lambda, "reward_scale": scale, "seconds": times, "summary": summary,
            "source_tracking_uri": run.get("tracking_uri"),
            "config_yaml": __import__("omegaconf").OmegaConf.to_yaml(cfg),
            "values_rows": "levels", "values_columns": "states"}
    if cfg.env.name == "multiscene":
        meta["designed_clusters"] = int(cfg.env.multiscene.num_clusters)
        result["level_cluster"] = scene_cluster(cfg, hi)[levels]
    result["meta"] = meta
    return result


def scene_cluster(cfg, num_scenes: int) -> np.ndarray:
    """The designed cluster of multiscene scenes 0..num_scenes-1."""
    from src.envs.multiscene import scene_table
    m = cfg.env.multiscene
    return scene_table(num_scenes, m.num_clusters, m.cluster_gap, m.cluster_std, m.design_seed)[0]


def write_npz(path: Path, result: dict) -> None:
    with open(path, "wb") as f:
        np.savez(f, **{k: v for k, v in result.items() if k != "meta"}, meta=json.dumps(result["meta"]))


def log_run(uri: str, out: Path, result: dict) -> str:
    from src.runtime.tracking import tool_run

    meta = result["meta"]
    tags = {"kind": "true_values", "source_run_id": str(meta["source_run_id"]),
            "source_checkpoint": meta["checkpoint"], "method": meta["method"]}
    with tool_run(uri, EXPERIMENT, f"true_values_{meta['game']}_{meta['method']}", tags) as (client, rid):
        for key in ("method", "num_levels", "num_states", "rollouts", "finetune_steps", "epochs", "seed", "game"):
            client.log_param(rid, key, meta[key])
        for name, part in meta["summary"].items():
            for key, value in part.items():
                client.log_metric(rid, f"{name}/{key}", float(value))
        for key, value in meta["seconds"].items():
            client.log_metric(rid, f"seconds/{key}", value)
        with tempfile.TemporaryDirectory() as tmp:
            summary = Path(tmp) / "summary.json"
            summary.write_text(json.dumps({k: v for k, v in meta.items() if k != "config_yaml"}, indent=2))
            fig = figure(result, f"{meta['game']} {meta['critic']} @ {meta['env_steps']} env steps: "
                                 f"N={meta['num_levels']} levels, K={meta['num_states']} states")
            publish((out, summary, save_figure(fig, Path(tmp) / "values.png", tight=False)), client, rid)
    return rid


def default_out(args, result) -> Path:
    return args.out or Path("outputs/true_values") / f"{result['meta']['source_run_id'] or 'checkpoint'}_{args.method}.npz"


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.out is not None and args.out.exists() and not args.force:
        raise ConfigError(f"--out {args.out} exists; pass --force to overwrite")
    start = time.perf_counter()
    result = estimate(args, log=lambda m: print(m, file=sys.stderr))
    meta = result["meta"]
    out = default_out(args, result)
    if out.exists() and not args.force:
        raise ConfigError(f"--out {out} exists; pass --force to overwrite")
    meta["seconds"]["total"] = time.perf_counter() - start
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=".true_values."))
    rid = None
    try:  # written and logged under its final name in a temp folder, then renamed into place
        write_npz(tmp / out.name, result)
        if not args.no_log:
            from src.runtime.tracking import tracking_uri
            rid = log_run(args.tracking_uri or meta["source_tracking_uri"] or tracking_uri(), tmp / out.name,
                          result)
        os.replace(tmp / out.name, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps({"out": str(out), "analysis_run_id": rid, "shape": list(result["values"].shape),
                      "seconds": meta["seconds"], "summary": meta["summary"]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
