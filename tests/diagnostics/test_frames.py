"""The paper's frame figures: the most and least confused steps, and levels grouped by their top basis."""
import numpy as np

from src.diagnostics.frames import FrameSample, confusion_frames, contribution_frames
from src.diagnostics.recording import RecordedEpisode


def _episode(level, alpha):
    T = len(alpha)
    views = [{"pos": (2, 2), "t": t, "horizon": T, "level_seed": level, "cluster": 0, "num_clusters": 2,
              "goal": (0, 2), "goals": [(0, 2), (4, 2)], "background": 0.0, "cue": None} for t in range(T)]
    return RecordedEpisode("train", level, views, np.zeros(T, int), np.zeros(T), np.zeros(T), np.asarray(alpha, float),
                           {"return": 0.0, "length": T, "level_seed": level, "env": 0})


def test_the_most_and_least_confused_steps_are_picked_by_delta():
    alpha = [[0.5, 0.5], [0.9, 0.1], [0.6, 0.4], [1.0, 0.0], [0.55, 0.45]]   # delta 1, .61, .96, .5, .99
    s = FrameSample.of(_episode(7, alpha), "multiscene", k=2, size=64)
    assert s.most == [0, 4] and s.least == [3, 1]
    assert set(s.pictures) == {0, 1, 3, 4}  # only the steps the figures show (and the first)
    np.testing.assert_allclose(s.rho, (s.delta[:, None] * np.asarray(alpha)).mean(0))


def test_levels_that_share_a_top_basis_are_one_row():
    samples = [FrameSample.of(_episode(level, [[a, 1 - a]] * 4), "multiscene", k=1, size=64)
               for level, a in ((1, 0.9), (2, 0.8), (3, 0.2))]
    assert [int(np.argmax(s.rho)) for s in samples] == [0, 0, 1]
    fig = contribution_frames(samples)
    grid = {(ax.get_subplotspec().rowspan.start, ax.get_subplotspec().colspan.start): ax.get_title()
            for ax in fig.axes}
    assert len(grid) == 2 * 2  # 2 top bases x at most 2 levels each
    # strongest first: rho_0 = mean(delta alpha_0) is 0.588 for level 2 (alpha_0 .8) but 0.549 for level 1 (.9)
    assert grid[(0, 0)].startswith("level 2\nbasis 0: rho 0.588") and grid[(0, 1)].startswith("level 1\nbasis 0")
    assert grid[(1, 0)].startswith("level 3\nbasis 1") and grid[(1, 1)] == ""
    fig = confusion_frames(samples)
    assert len(fig.axes) == 3 * 2
