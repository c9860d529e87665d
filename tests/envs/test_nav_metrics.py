"""SPL, success rate and total reward against hand-built episodes, counted as allenai/savn counts
them (src/envs/nav_metrics.py): SPL = S * (L + 1) / P with L the shortest path in actions and P the
agent's actions with the final Done; the L >= 5 bucket holds paths of >= 5 states (L >= 4)."""
import math

import numpy as np
import pytest
import torch

from src.envs.nav_metrics import SPL, SuccessRate, TotalReward, in_long_bucket, navigation_metrics
from src.stats import wilson_interval


def ep(success, L, P, ret):
    return {"success": success, "shortest_path": L, "length": P, "return": ret}


# L, P as the env reports them: P counts the final Done, L does not
EPISODES = [ep(True, 4, 5, 4.96),      # shortest path then Done: 5 states / 5 actions = 1
            ep(True, 6, 12, 4.89),     # detour: 7 / 12
            ep(False, 5, 30, -0.30),   # timed out
            ep(True, 2, 3, 4.99),      # optimal again: 1
            ep(False, 8, 3, -0.03)]    # gave up early: a failure scores 0 however short


@pytest.mark.parametrize("L", [0, 1, 4, 9])
def test_an_optimal_agent_scores_one_and_two_extra_moves_score_l_plus_1_over_l_plus_3(L):
    """An optimal agent: L moves, then Done (P = L + 1 actions); SAVN's best = L + 1 states."""
    optimal, detour = SPL(), SPL()
    optimal.update(torch.tensor([True]), torch.tensor([L]), torch.tensor([L + 1]))
    detour.update(torch.tensor([True]), torch.tensor([L]), torch.tensor([L + 3]))
    assert optimal.compute().item() == 1.0
    assert detour.compute().item() == pytest.approx((L + 1) / (L + 3))


def test_the_long_bucket_starts_at_a_shortest_path_of_four_actions():
    """SAVN's GreaterThan/5: best >= 5 states, so L = 4 actions is in it and L = 3 is not."""
    assert [in_long_bucket(L) for L in (0, 3, 4, 5, 12)] == [False, False, True, True, True]
    out = navigation_metrics([ep(True, 4, 5, 4.96), ep(True, 3, 4, 4.97)])
    assert out["episodes"] == 2 and out["episodes_L5"] == 1
    assert out["spl_L5"] == 1.0 and out["total_reward_L5"] == pytest.approx(4.96)


def test_metric_classes_by_hand():
    spl, rate, reward = SPL(), SuccessRate(), TotalReward()
    for e in EPISODES[:2]:
        spl.update(torch.tensor([e["success"]]), torch.tensor([e["shortest_path"]]), torch.tensor([e["length"]]))
    spl.update(torch.tensor([False, True, False]), torch.tensor([5, 2, 8]), torch.tensor([30, 3, 3]))
    assert spl.compute().item() == pytest.approx((1 + 7 / 12 + 0 + 1 + 0) / 5)
    rate.update(torch.tensor([e["success"] for e in EPISODES]))
    assert rate.compute().item() == pytest.approx(3 / 5)
    reward.update(torch.tensor([e["return"] for e in EPISODES]))
    assert reward.compute().item() == pytest.approx((4.96 + 4.89 - 0.30 + 4.99 - 0.03) / 5)
    # max(P, L + 1): a path shorter than a shortest one (impossible on the graph) cannot score above 1
    one = SPL()
    one.update(torch.tensor([True]), torch.tensor([3]), torch.tensor([1]))
    assert one.compute().item() == pytest.approx(1.0)
    at_start = SPL()  # the target in view at the start: Done at once scores 1
    at_start.update(torch.tensor([True]), torch.tensor([0]), torch.tensor([1]))
    assert at_start.compute().item() == 1.0
    spl.reset()
    with pytest.warns(UserWarning, match="before the ``update``"):
        assert math.isnan(spl.compute().item())  # no episodes: nan from the class itself


def test_navigation_metrics_with_the_L5_split():
    out = navigation_metrics(EPISODES)
    assert out["episodes"] == 5 and out["episodes_L5"] == 4  # L = 4, 6, 5, 8
    assert out["spl"] == pytest.approx((1 + 7 / 12 + 0 + 1 + 0) / 5)
    assert out["success"] == pytest.approx(0.6)
    assert out["total_reward"] == pytest.approx(14.51 / 5)
    assert out["spl_L5"] == pytest.approx((1 + 7 / 12) / 4)
    assert out["success_L5"] == pytest.approx(2 / 4)
    assert out["total_reward_L5"] == pytest.approx((4.96 + 4.89 - 0.30 - 0.03) / 4)
    assert navigation_metrics(EPISODES, min_states=7)["episodes_L7"] == 2  # L = 6, 8


def test_each_mean_has_its_95_percent_interval():
    """Success: Wilson's interval of 3/5; SPL and reward: the percentile bootstrap of the episode
    means (recomputed here with the same seed), each around its mean."""
    out = navigation_metrics(EPISODES)
    assert (out["success_ci_low"], out["success_ci_high"]) == pytest.approx(wilson_interval(3, 5))
    assert wilson_interval(3, 5) == pytest.approx((0.2307, 0.8824), abs=1e-4)  # the textbook values
    spl = np.array([1, 7 / 12, 0, 1, 0])
    boots = spl[np.random.default_rng(0).integers(0, 5, (2000, 5))].mean(1)
    assert (out["spl_ci_low"], out["spl_ci_high"]) == pytest.approx(tuple(np.quantile(boots, [0.025, 0.975])))
    for key in ("spl", "success", "total_reward", "spl_L5", "success_L5", "total_reward_L5"):
        assert out[f"{key}_ci_low"] <= out[key] <= out[f"{key}_ci_high"], key
    none = navigation_metrics([ep(False, 3, 100, -1.0)] * 1000)
    assert none["success_ci_low"] == pytest.approx(0.0, abs=1e-12) and 0.0 < none["success_ci_high"] < 0.004  # not a point at 0


def test_empty_groups_are_reported_not_nan():
    assert navigation_metrics([]) == {"episodes": 0, "episodes_L5": 0}
    short = navigation_metrics([ep(True, 1, 3, 5.0)])
    assert {k: v for k, v in short.items() if "_ci_" not in k} == \
        {"episodes": 1, "spl": pytest.approx(2 / 3), "success": 1.0, "total_reward": 5.0, "episodes_L5": 0}
