"""src/runtime/figures.py: figures shaped as plt.subplots makes them, held by no pyplot manager."""
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from src.runtime.figures import subplots


def test_subplots_returns_plt_subplots_shapes_and_leaves_pyplot_without_figures(tmp_path):
    before = plt.get_fignums()
    fig, ax = subplots(figsize=(3, 2))
    assert isinstance(fig, Figure) and tuple(fig.get_size_inches()) == (3, 2) and fig.axes == [ax]
    fig, axes = subplots(2, 3, squeeze=False)
    assert isinstance(axes, np.ndarray) and axes.shape == (2, 3)
    fig, axes = subplots(1, 2, sharex=True)
    assert axes.shape == (2,) and axes[0].get_shared_x_axes().joined(axes[0], axes[1])
    im = axes[0].imshow(np.eye(3))
    fig.colorbar(im, ax=axes[0])
    fig.tight_layout()
    fig.savefig(tmp_path / "f.png", dpi=40)
    assert (tmp_path / "f.png").stat().st_size > 500
    assert plt.get_fignums() == before  # nothing to close: pyplot never held them
