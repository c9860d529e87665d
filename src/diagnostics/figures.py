"""Matplotlib figures of the cluster diagnostics (the paper's Fig. 7-8 style)."""
from __future__ import annotations

import numpy as np
import torch

from src.runtime.figures import subplots


def alpha_over_time(episodes: list):
    """Stacked alpha_i(t) within each sample episode."""
    fig, axes = subplots(len(episodes), 1, figsize=(8, 1.8 * len(episodes)), squeeze=False, sharex=False)
    for ax, ep in zip(axes[:, 0], episodes):
        alpha = ep["alpha"]
        ax.stackplot(np.arange(len(alpha)), alpha.T, labels=[f"α{i}" for i in range(alpha.shape[1])])
        ax.set_ylim(0, 1)
        ax.set_ylabel("α")
        status = ", in progress" if ep.get("in_progress") else ""
        ax.set_title(f"level {ep['level_seed']} ({len(alpha)} steps{status})", fontsize=9)
    axes[0, 0].legend(loc="upper right", ncol=min(alpha.shape[1], 10), fontsize=7)
    axes[-1, 0].set_xlabel("episode step t")
    fig.tight_layout()
    return fig


def confusion_over_time(episodes: list, confusion_fn):
    """delta(t) per sample episode."""
    fig, ax = subplots(figsize=(7, 3.5))
    for ep in episodes:
        delta = confusion_fn(torch.as_tensor(ep["alpha"])).numpy()
        ax.plot(np.arange(len(delta)), delta, lw=1, label=f"level {ep['level_seed']}")
    n_b = episodes[0]["alpha"].shape[1]
    ax.axhline(1.0 / n_b, color="gray", ls=":", lw=1)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("episode step t")
    ax.set_ylabel("confusion δ")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def contribution_bars(rows: list, max_levels: int = 8):
    """Mean rho_i per level for the most-visited levels (Fig. 8). rows: [level, episodes, rho_0..]."""
    rows = sorted(rows, key=lambda r: -r[1])[:max_levels]
    n_b = len(rows[0]) - 2
    fig, ax = subplots(figsize=(max(6, 1.1 * len(rows)), 3.5))
    width = 0.8 / n_b
    x = np.arange(len(rows))
    for i in range(n_b):
        ax.bar(x + i * width, [r[2 + i] for r in rows], width, label=f"ρ{i}")
    ax.set_xticks(x + 0.4 - width / 2, [f"{r[0]}\n(n={r[1]})" for r in rows], fontsize=7)
    ax.set_xlabel("level seed")
    ax.set_ylabel("contribution ρ")
    ax.legend(fontsize=7, ncol=min(n_b, 10))
    fig.tight_layout()
    return fig


def confusion_histogram(delta: np.ndarray, num_basis: int):
    fig, ax = subplots(figsize=(5, 3.2))
    ax.hist(delta, bins=50, range=(1.0 / num_basis, 1.0), color="tab:blue")
    ax.set_xlabel("confusion δ")
    ax.set_ylabel("steps")
    fig.tight_layout()
    return fig
