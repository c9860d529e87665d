"""SPL, success rate and total reward against hand-computed episodes (src/metrics.py)."""
import math

import pytest
import torch

from src.envs.nav_metrics import SPL, SuccessRate, TotalReward, navigation_metrics


def ep(success, L, P, ret):
    return {"success": success, "shortest_path": L, "length": P, "return": ret}


# L, P as the env reports them: P counts the final Done, L does not
EPISODES = [ep(True, 4, 5, 4.96),      # shortest path then Done: 4 / 5
            ep(True, 6, 12, 4.89),     # detour: 6 / 12
            ep(False, 5, 30, -0.30),   # timed out
            ep(True, 2, 2, 4.99),      # P == L (cannot happen with Done counted, still defined): 1
            ep(False, 8, 3, -0.03)]    # gave up early: a failure scores 0 however short


def test_metric_classes_by_hand():
    spl, rate, reward = SPL(), SuccessRate(), TotalReward()
    for e in EPISODES[:2]:
        spl.update(torch.tensor([e["success"]]), torch.tensor([e["shortest_path"]]), torch.tensor([e["length"]]))
    spl.update(torch.tensor([False, True, False]), torch.tensor([5, 2, 8]), torch.tensor([30, 2, 3]))
    assert spl.compute().item() == pytest.approx((4 / 5 + 6 / 12 + 0 + 1 + 0) / 5)
    rate.update(torch.tensor([e["success"] for e in EPISODES]))
    assert rate.compute().item() == pytest.approx(3 / 5)
    reward.update(torch.tensor([e["return"] for e in EPISODES]))
    assert reward.compute().item() == pytest.approx((4.96 + 4.89 - 0.30 + 4.99 - 0.03) / 5)
    # max(P, L): a path shorter than L (not possible on the graph) cannot score above 1
    one = SPL()
    one.update(torch.tensor([True]), torch.tensor([3]), torch.tensor([1]))
    assert one.compute().item() == pytest.approx(1.0)
    zero = SPL()  # L = P = 0 is guarded
    zero.update(torch.tensor([True]), torch.tensor([0]), torch.tensor([0]))
    assert zero.compute().item() == 0.0
    spl.reset()
    with pytest.warns(UserWarning, match="before the ``update``"):
        assert math.isnan(spl.compute().item())  # no episodes: nan from the class itself


def test_navigation_metrics_with_the_L5_split():
    out = navigation_metrics(EPISODES)
    assert out["episodes"] == 5 and out["episodes_L5"] == 3  # L = 6, 5, 8
    assert out["spl"] == pytest.approx((0.8 + 0.5 + 0 + 1 + 0) / 5)
    assert out["success"] == pytest.approx(0.6)
    assert out["total_reward"] == pytest.approx(14.51 / 5)
    assert out["spl_L5"] == pytest.approx(0.5 / 3)
    assert out["success_L5"] == pytest.approx(1 / 3)
    assert out["total_reward_L5"] == pytest.approx((4.89 - 0.30 - 0.03) / 3)
    assert set(navigation_metrics(EPISODES, min_length=7)) >= {"spl_L7", "episodes_L7"}
    assert navigation_metrics(EPISODES, min_length=7)["episodes_L7"] == 1


def test_empty_groups_are_reported_not_nan():
    assert navigation_metrics([]) == {"episodes": 0, "episodes_L5": 0}
    short = navigation_metrics([ep(True, 1, 2, 5.0)])
    assert short == {"episodes": 1, "spl": 0.5, "success": 1.0, "total_reward": 5.0, "episodes_L5": 0}
