"""Figures without pyplot: `subplots` makes a matplotlib Figure and its axes as plt.subplots does,
but the figure belongs to no global figure manager and no GUI backend (saved with fig.savefig or
MLflow's log_figure, drawn by Agg; nothing to close, safe on a headless machine or in a thread).
matplotlib loads with the first figure, so a tool's or a run's one-line error path stays fast."""
from __future__ import annotations


def subplots(nrows: int = 1, ncols: int = 1, *, figsize=None, **kwargs):
    """(Figure, axes) as plt.subplots(nrows, ncols, figsize=..., **kwargs) returns them."""
    from matplotlib.figure import Figure  # lazy: about 1 s, paid only when a figure is drawn

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kwargs)
