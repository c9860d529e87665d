"""Does the trained alpha name the scene's cluster? A direct measure of a dynamic critic's alpha
(Eq. 8-9) on the multi-scene benchmark, from a checkpoint, on fresh episodes.

The agent plays `episodes` new episodes of the train and of the test scenes (its own sampled
actions, eval mode, env seeds apart from training's and evaluation's). Every step from the cue on
(t >= cue_delay with the delayed cue, every step otherwise) gives alpha_t and the scene's designed
cluster k(M) = M mod K; no weighting by confusion or by value. Per split:

  mean_alpha         K x N_b: each cluster's mean alpha
  accuracy           the share of steps whose argmax alpha names the cluster under the best basis ->
                     cluster map (each basis to the cluster most of its argmax steps belong to)
  largest_share      the largest cluster's share of the steps: what naming one cluster always scores
  nmi                the normalised mutual information of argmax alpha and the cluster
                     (sklearn.metrics.normalized_mutual_info_score: 0 independent, 1 one-to-one)
  own_basis          how many clusters have a basis of their own: a top basis (largest mean alpha)
                     no other cluster shares
  top_basis, top_alpha  per cluster its top basis and that basis' mean alpha

curve() summarises several runs' checkpoints along training: each measure's mean over the runs
per env-step count, with its t-interval.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from sklearn.metrics import normalized_mutual_info_score

from src.envs import make_env
from src.errors import ConfigError
from src.rollout.evaluation import acting
from src.rollout.runner import RecurrentRunner
from src.run.checkpoints import datamodule_state, load_checkpoint
from src.stats import mean_ci

SEED_OFFSET = 7_919  # the measure's env seeds, apart from training's and the evaluation's


def cue_start(env_cfg) -> int:
    """The first step whose alpha can know the cue: t = cue_delay for the delayed cue, else 0."""
    m = env_cfg.multiscene
    return int(m.cue_delay) if m.cue == "delayed" else 0


@torch.no_grad()
def play(agent, cfg, split: str, episodes: int, num_envs: int = 32, seed: int = 0) -> dict:
    """alpha [N, N_b] and cluster [N] of every step from the cue on, over `episodes` fresh episodes
    per split (whole batches of `num_envs`, rounded up)."""
    env = make_env(cfg, split, num_envs, seed_offset=SEED_OFFSET + seed)
    start, horizon = cue_start(cfg.env), int(cfg.env.multiscene.horizon)
    alphas, clusters = [], []
    torch.manual_seed(SEED_OFFSET + seed)
    with acting(agent) as policy:
        runner = RecurrentRunner(env, policy)
        for _ in range(-(-episodes // num_envs) * horizon):
            t, cluster = env.t.copy(), env.cluster[env.scene]
            out = runner.act()
            if "alpha" not in out.extras:
                raise ConfigError(f"model.critic={cfg.model.critic!r}: only the dynamic critic has an alpha to measure")
            keep = t >= start
            alphas.append(out.extras["alpha"].numpy()[keep])
            clusters.append(cluster[keep])
            runner.step(out)
    return {"alpha": np.concatenate(alphas), "cluster": np.concatenate(clusters)}


def measures(alpha: np.ndarray, cluster: np.ndarray, num_clusters: int) -> dict:
    """The module docstring's measures of steps' alpha [N, N_b] and their clusters [N]."""
    alpha, cluster = np.asarray(alpha, dtype=float), np.asarray(cluster, dtype=int)
    num_basis = alpha.shape[1]
    mean = np.array([alpha[cluster == k].mean(0) if (cluster == k).any() else np.full(num_basis, np.nan)
                     for k in range(num_clusters)])
    pred = alpha.argmax(1)
    counts = np.zeros((num_basis, num_clusters))
    np.add.at(counts, (pred, cluster), 1)
    top = [int(np.nanargmax(row)) if np.isfinite(row).any() else -1 for row in mean]
    return {"steps": int(len(cluster)), "mean_alpha": mean.tolist(),
            "accuracy": float(counts.max(1).sum() / len(cluster)),
            "largest_share": float(np.bincount(cluster, minlength=num_clusters).max() / len(cluster)),
            "nmi": float(normalized_mutual_info_score(cluster, pred)),
            "own_basis": int(sum(b >= 0 and top.count(b) == 1 for b in top)),
            "top_basis": top, "top_alpha": [float(row[b]) if b >= 0 else float("nan") for row, b in zip(mean, top)]}


def measure_agent(agent, cfg, episodes: int = 256, num_envs: int = 32, seed: int = 0) -> dict:
    """{split: measures} for train and test of a dynamic agent on its multi-scene config."""
    if cfg.env.name != "multiscene":
        raise ConfigError(f"env.name={cfg.env.name!r}: the trained-alpha measure needs the multi-scene benchmark, "
                          "whose scenes have designed clusters")
    k = int(cfg.env.multiscene.num_clusters)
    return {split: measures(**play(agent, cfg, split, episodes, num_envs, seed), num_clusters=k)
            for split in ("train", "test")}


def measure_checkpoint(path: Path, episodes: int = 256, num_envs: int = 32, seed: int = 0) -> dict:
    """measure_agent on a checkpoint's agent, with the env steps it was taken at."""
    cfg, agent, ckpt = load_checkpoint(Path(path))
    return {"checkpoint": str(path), "env_steps": int(datamodule_state(ckpt).get("env_steps", 0)),
            **measure_agent(agent, cfg, episodes, num_envs, seed)}


CURVE_MEASURES = ("accuracy", "largest_share", "nmi", "own_basis")


def curve(records: list, split: str = "test") -> list:
    """The measures along training: one row per env-step count of `records` (measure_checkpoint's,
    several runs' checkpoints), with each measure's mean over the runs and its Student t-interval
    (src/stats.py's mean_ci) as {measure: (mean, low, high)}, and n, the runs at that count."""
    by_steps = {}
    for rec in records:
        by_steps.setdefault(int(rec["env_steps"]), []).append(rec[split])
    return [{"env_steps": steps, "n": len(rows),
             **{m: mean_ci([r[m] for r in rows]) for m in CURVE_MEASURES}}
            for steps, rows in sorted(by_steps.items())]


def curve_markdown(rows: list, split: str = "test") -> str:
    """curve()'s rows as a markdown table: mean [95% t-interval] over the runs per env-step count."""
    def cell(v):
        mean, low, high = v
        return f"{mean:.2f}" if not np.isfinite(low) else f"{mean:.2f} [{low:.2f}, {high:.2f}]"
    head = (f"| env steps | runs | accuracy ({split}) | largest share | NMI | clusters with a basis of their own |\n"
            "|---|---|---|---|---|---|")
    return "\n".join([head, *(f"| {r['env_steps']:,} | {r['n']} | " + " | ".join(cell(r[m]) for m in CURVE_MEASURES)
                              + " |" for r in rows)])
