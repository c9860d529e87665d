"""The paper's frame figures (§7.2) from recorded episodes of the dynamic critic, one per level.

  confusion figure     per level, the K frames of highest and of lowest confusion delta_t, each
                       titled with its delta and alpha (the paper's Fig. of CoinRun's most and
                       least confused states)
  contribution figure  per level, one representative frame (its first: the level as the agent
                       meets it), labelled with the basis of highest contribution
                       rho_i = mean_t delta_t alpha_{i,t}; levels that share a top basis are one row
`FrameSample` keeps of a recorded episode only the pictures these need, so a long Procgen episode
is not held whole. `sample_levels` records them on distinct training levels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from src.diagnostics.clusters import contribution
from src.diagnostics.pictures import picture
from src.diagnostics.recording import record_episodes
from src.runtime.figures import subplots
from src.runtime.progress import RunHooks


@dataclass
class FrameSample:
    level_seed: int
    alpha: np.ndarray        # [T, N_b]
    delta: np.ndarray        # [T]
    pictures: dict           # step t -> PIL image (the steps the figures show)
    most: list               # the K steps of highest delta, highest first
    least: list              # the K steps of lowest delta, lowest first

    @property
    def rho(self) -> np.ndarray:
        return contribution(torch.from_numpy(self.alpha)).numpy()

    @classmethod
    def of(cls, ep, family: str, k: int, size: int) -> "FrameSample":
        order = np.argsort(-ep.delta, kind="stable")
        most, least = [int(t) for t in order[:k]], [int(t) for t in order[::-1][:k]]
        steps = sorted({0, *most, *least})
        return cls(ep.level_seed, ep.alpha, ep.delta, {t: picture(family, ep.views, t, size) for t in steps},
                   most, least)


def sample_levels(agent, cfg, levels: int, k: int, size: int = 128, seed_offset: int = 40_000,
                  hooks: RunHooks = RunHooks()) -> list:
    """FrameSamples of `levels` episodes on distinct training levels, within eval.max_steps env
    steps; Procgen's pictures are its 64x64 observations, as the paper's figures show them.
    `hooks`: the run's progress lines and stop (src/runtime/progress.py)."""
    seen = set()

    def keep(level: int) -> bool:
        if level in seen:
            return False
        seen.add(level)
        return True

    samples = []
    for ep in record_episodes(agent, cfg, "train", levels, seed_offset, size, hooks=hooks.labelled("frame figures"),
                              keep=keep, max_steps=cfg.eval.max_steps, render=False):
        samples.append(FrameSample.of(ep, cfg.env.name, k, size))
    return samples


def _alpha_text(alpha: np.ndarray) -> str:
    return " ".join(f"{a:.2f}" for a in alpha[:8]) + (" ..." if len(alpha) > 8 else "")


def confusion_frames(samples: list):
    """Rows: levels; columns: the K most confused frames, then the K least confused."""
    k = max(len(s.most) for s in samples)
    fig, axes = subplots(len(samples), 2 * k, figsize=(2.0 * 2 * k, 2.3 * len(samples)), squeeze=False)
    for row, s in zip(axes, samples):
        for j, ax in enumerate(row):
            ax.axis("off")
            steps = s.most if j < k else s.least
            if j % k >= len(steps):
                continue
            t = steps[j % k]
            ax.imshow(s.pictures[t])
            ax.set_title(f"level {s.level_seed} t={t}\ndelta {s.delta[t]:.3f}\nalpha {_alpha_text(s.alpha[t])}",
                         fontsize=6)
    fig.suptitle(f"highest confusion delta (left {k}) and lowest (right {k}) per level", fontsize=9)
    fig.tight_layout()
    return fig


def contribution_frames(samples: list):
    """One row per top basis (argmax_i rho_i), its levels' first frames, strongest first."""
    groups = {}
    for s in samples:
        groups.setdefault(int(np.argmax(s.rho)), []).append(s)
    width = max(len(g) for g in groups.values())
    fig, axes = subplots(len(groups), width, figsize=(2.0 * width, 2.3 * len(groups)), squeeze=False)
    for row, (basis, members) in zip(axes, sorted(groups.items())):
        members.sort(key=lambda s: -s.rho[basis])
        for j, ax in enumerate(row):
            ax.axis("off")
            if j < len(members):
                s = members[j]
                ax.imshow(s.pictures[0])
                ax.set_title(f"level {s.level_seed}\nbasis {basis}: rho {s.rho[basis]:.3f}", fontsize=7)
        row[0].text(-0.1, 0.5, f"basis {basis}", transform=row[0].transAxes, rotation=90, ha="right",
                    va="center", fontsize=9)
    fig.suptitle("levels by the basis of highest contribution rho", fontsize=9)
    fig.tight_layout()
    return fig
