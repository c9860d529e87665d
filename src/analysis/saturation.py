"""Advantage variance against the number of training levels (paper App. B, Fig. 8): the library of
tools/variance_saturation.py. Per run the mean of diagnostics/advantage_variance over its updates
(E[psi^2] of the raw GAE advantages, in normalized-reward units); per level count the mean and 95%
t-interval over seeds (src/stats.py)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from src import stats
from src.analysis.outputs import save_figure
from src.runtime.runs import metric_history
from src.runtime.figures import subplots

METRIC = "diagnostics/advantage_variance"


def collect(client, done: dict, cells: list, parent: str, config: str, steps: int) -> dict:
    """Per cell (levels, seed) the mean E[psi^2] over its run's updates (finished children `done` =
    {cell: [run, ...]}), per level count the mean and 95% t-interval over seeds."""
    records = []
    for i, (L, seed) in enumerate(cells):
        if i not in done:
            records.append({"cell": i, "levels": L, "seed": seed, "run_id": None, "mean_advantage_variance": None})
            continue
        run = done[i][0]
        hist = metric_history(client, run.info.run_id, METRIC)
        mean = float(np.mean([m.value for m in hist])) if hist else None
        records.append({"cell": i, "levels": L, "seed": seed, "run_id": run.info.run_id, "updates": len(hist),
                      "mean_advantage_variance": mean})
    per_level = []
    for L in dict.fromkeys(L for L, _ in cells):
        x = np.array([c["mean_advantage_variance"] for c in records
                      if c["levels"] == L and c["mean_advantage_variance"] is not None], dtype=float)
        row = {"levels": L, "seeds": int(x.size)}
        if x.size:
            row["mean"], row["ci_low"], row["ci_high"] = stats.mean_ci(x)
        per_level.append(row)
    return {"parent_run_id": parent, "config": config, "steps": steps, "cells": records,
            "per_level": per_level}


def plot(result: dict, path: Path, title: str) -> None:
    """Each seed's mean E[psi^2] and the mean over seeds (95% CI) against the level count (log x)."""
    fig, ax = subplots(figsize=(5.5, 3.8))
    pts = [(c["levels"], c["mean_advantage_variance"]) for c in result["cells"] if c["mean_advantage_variance"]]
    if pts:
        ax.scatter(*zip(*pts), s=14, color="gray", alpha=0.7, label="one seed")
    rows = [r for r in result["per_level"] if r["seeds"]]
    if rows:
        L = np.array([r["levels"] for r in rows])
        m = np.array([r["mean"] for r in rows])
        ax.errorbar(L, m, yerr=[m - [r["ci_low"] for r in rows], [r["ci_high"] for r in rows] - m], marker="o",
                    capsize=3, label="mean over seeds (95% CI)")
    ys = [v for _, v in pts]
    log_y = bool(ys) and min(ys) > 0 and max(ys) / min(ys) > 100  # values orders of magnitude apart
    ax.set(xscale="log", yscale="log" if log_y else "linear", xlabel="training levels",
           ylabel="mean E[psi^2] over the run", title=title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    save_figure(fig, path)


def markdown(result: dict, failures: list) -> str:
    """Per cell and per level count, as collect gives them; the failed cells."""
    lines = ["| levels | seed | mean advantage variance | updates | run |", "|---|---|---|---|---|"]
    for c in result["cells"]:
        v = c["mean_advantage_variance"]
        lines.append(f"| {c['levels']} | {c['seed']} | {'missing' if v is None else f'{v:.4g}'} | "
                     f"{c.get('updates', '')} | {c['run_id'] or ''} |")
    lines += ["", "| levels | seeds | mean | 95% CI |", "|---|---|---|---|"]
    for r in result["per_level"]:
        lines.append(f"| {r['levels']} | {r['seeds']} | " + (f"{r['mean']:.4g} | [{r['ci_low']:.4g}, {r['ci_high']:.4g}] |"
                                                            if r["seeds"] else "n/a | |"))
    for f in failures:
        lines.append(f"\nfailed: cell {f['cell']} (levels={f['levels']} seed={f['seed']}) exit {f['exit_code']}, "
                     f"log {f['log']}")
    return "\n".join(lines) + "\n"
