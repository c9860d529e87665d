"""GAE and reward normalization, against hand-computed values."""
import numpy as np
import pytest
import torch

from src.rollout.returns import RewardNormalizer, RunningMeanStd, gae

F, T_ = False, True


def test_gae_hand_computed_with_boundary_and_bootstrap():
    gamma, lam = 0.9, 0.8                    # gamma * lam = 0.72
    # env 0: episode starts again at t=1 (first[1]); bootstraps from next_value=2.0 at the end.
    # env 1: no boundary inside; the episode ends after t=2 (next_first) so next_value=10 is cut.
    rewards = torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 1.0]], dtype=torch.float64)
    values = torch.tensor([[0.5, 0.2], [1.0, 0.4], [1.5, 0.6]], dtype=torch.float64)
    firsts = torch.tensor([[F, F], [T_, F], [F, F]])
    next_value = torch.tensor([2.0, 10.0], dtype=torch.float64)
    next_first = torch.tensor([F, T_])

    # env 0
    #   t=2: delta = 3 + 0.9*2.0 - 1.5 = 3.3                  A2 = 3.3
    #   t=1: delta = 2 + 0.9*1.5 - 1.0 = 2.35                 A1 = 2.35 + 0.72*3.3 = 4.726
    #   t=0: first[1] cuts: delta = 1 - 0.5 = 0.5             A0 = 0.5
    # env 1
    #   t=2: next_first cuts: delta = 1 - 0.6 = 0.4           A2 = 0.4
    #   t=1: delta = 0 + 0.9*0.6 - 0.4 = 0.14                 A1 = 0.14 + 0.72*0.4 = 0.428
    #   t=0: delta = 0 + 0.9*0.4 - 0.2 = 0.16                 A0 = 0.16 + 0.72*0.428 = 0.46816
    expected_adv = torch.tensor([[0.5, 0.46816], [4.726, 0.428], [3.3, 0.4]], dtype=torch.float64)
    # returns = advantages + values
    expected_ret = torch.tensor([[1.0, 0.66816], [5.726, 0.828], [4.8, 1.0]], dtype=torch.float64)

    adv, ret = gae(rewards, values, firsts, next_value, next_first, gamma, lam)
    assert torch.allclose(adv, expected_adv, atol=1e-9)
    assert torch.allclose(ret, expected_ret, atol=1e-9)
    assert torch.allclose(ret, adv + values)


def test_gae_returns_equal_advantages_plus_values():
    g = torch.Generator().manual_seed(0)
    T, B = 9, 4
    rewards, values = torch.randn(T, B, generator=g), torch.randn(T, B, generator=g)
    firsts = torch.rand(T, B, generator=g) < 0.2
    adv, ret = gae(rewards, values, firsts, torch.randn(B, generator=g),
                   torch.tensor([F, T_, F, T_]), 0.99, 0.95)
    assert adv.shape == ret.shape == (T, B)
    assert torch.allclose(ret, adv + values, atol=1e-6)


def test_gae_lambda1_gamma1_is_monte_carlo_minus_value():
    g = torch.Generator().manual_seed(1)
    T, B = 7, 3
    rewards = torch.randn(T, B, generator=g, dtype=torch.float64)
    values = torch.randn(T, B, generator=g, dtype=torch.float64)
    firsts = torch.zeros(T, B, dtype=torch.bool)
    next_value = torch.tensor([0.7, -1.3, 2.0], dtype=torch.float64)
    # Episode ends after the rollout: pure Monte Carlo return sum_{k>=t} r_k.
    adv, _ = gae(rewards, values, firsts, next_value, torch.ones(B, dtype=torch.bool), 1.0, 1.0)
    mc = rewards.flip(0).cumsum(0).flip(0)
    assert torch.allclose(adv, mc - values, atol=1e-9)
    # Episode continues: the tail is bootstrapped with next_value.
    adv, _ = gae(rewards, values, firsts, next_value, torch.zeros(B, dtype=torch.bool), 1.0, 1.0)
    assert torch.allclose(adv, mc + next_value - values, atol=1e-9)


# ---- RunningMeanStd ------------------------------------------------------------------------

def test_running_mean_std_matches_numpy():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=n) for n in (5, 17, 1, 40)]
    rms = RunningMeanStd(epsilon=1e-12)  # negligible prior
    for b in batches:
        rms.update(torch.from_numpy(b))
    allx = np.concatenate(batches)
    assert rms.mean == pytest.approx(allx.mean(), rel=1e-9)
    assert rms.var == pytest.approx(allx.var(), rel=1e-9)      # population variance (ddof=0)
    assert rms.count == pytest.approx(allx.size)


def test_running_mean_std_default_prior_is_a_pseudo_count():
    # Defaults mean=0, var=1 with count=1e-4: the exact result is the pooled mean/var of the
    # data plus a group of weight 1e-4 with mean 0 and variance 1.
    rng = np.random.default_rng(1)
    batches = [rng.normal(-1.0, 0.5, size=n).astype(np.float32) for n in (8, 3, 20)]
    rms = RunningMeanStd()
    for b in batches:
        rms.update(torch.from_numpy(b))
    x = np.concatenate(batches).astype(np.float64)
    eps, n = 1e-4, x.size
    mean = x.sum() / (n + eps)
    var = (eps * (1.0 + mean ** 2) + ((x - mean) ** 2).sum()) / (n + eps)
    assert rms.mean == pytest.approx(mean, rel=1e-9)
    assert rms.var == pytest.approx(var, rel=1e-9)
    assert rms.mean == pytest.approx(x.mean(), rel=1e-3)
    assert rms.var == pytest.approx(x.var(), rel=1e-3)


def test_running_mean_std_state_dict_round_trip():
    rms = RunningMeanStd()
    rms.update(torch.tensor([1.0, 2.0, 4.0]))
    other = RunningMeanStd()
    other.load_state_dict(rms.state_dict())
    assert (other.mean, other.var, other.count) == (rms.mean, rms.var, rms.count)


# ---- RewardNormalizer ------------------------------------------------------------------------

def pooled_var(xs, eps=1e-4):
    """Variance RunningMeanStd reports after seeing xs (its prior: weight eps, mean 0, var 1)."""
    x = np.asarray(xs, dtype=np.float64)
    mean = x.sum() / (x.size + eps)
    return (eps * (1.0 + mean ** 2) + ((x - mean) ** 2).sum()) / (x.size + eps)


def test_reward_normalizer_divides_by_discounted_return_std_and_resets_on_done():
    gamma = 0.9
    norm = RewardNormalizer(num_envs=2, gamma=gamma)
    # step 1: ret = [1, 2]; env 1 is done -> its return resets to 0 afterwards.
    r1 = torch.tensor([1.0, 2.0])
    out1 = norm(r1, torch.tensor([F, T_]))
    std1 = (pooled_var([1.0, 2.0]) + 1e-8) ** 0.5
    assert torch.allclose(out1, r1 / std1, atol=1e-6)
    assert norm.ret.tolist() == [1.0, 0.0]
    # step 2: ret = [0.9*1 + 1, 0.9*0 + 0.5] = [1.9, 0.5] (not 0.9*2 + 0.5 = 2.3 for env 1).
    r2 = torch.tensor([1.0, 0.5])
    out2 = norm(r2, torch.tensor([F, F]))
    assert norm.ret.tolist() == pytest.approx([1.9, 0.5])
    std2 = (pooled_var([1.0, 2.0, 1.9, 0.5]) + 1e-8) ** 0.5
    assert torch.allclose(out2, r2 / std2, atol=1e-6)
    assert out2.dtype == torch.float32


def test_reward_normalizer_clips():
    norm = RewardNormalizer(num_envs=1, gamma=0.99, clip=0.5)
    for _ in range(5):
        norm(torch.tensor([0.01]), torch.tensor([F]))
    out = norm(torch.tensor([1000.0]), torch.tensor([F]))
    assert out.item() == pytest.approx(0.5)
    out = norm(torch.tensor([-1e6]), torch.tensor([F]))
    assert out.item() == pytest.approx(-0.5)


def test_reward_normalizer_state_dict_round_trip():
    g = torch.Generator().manual_seed(2)
    a = RewardNormalizer(num_envs=3, gamma=0.99)
    for _ in range(4):
        a(torch.randn(3, generator=g), torch.rand(3, generator=g) < 0.3)
    state = a.state_dict()
    b = RewardNormalizer(num_envs=3, gamma=0.99)
    b.load_state_dict(state)
    assert torch.equal(b.ret, a.ret)
    r, d = torch.randn(3, generator=g), torch.tensor([F, T_, F])
    assert torch.equal(a(r, d), b(r, d))
    assert torch.equal(a.ret, b.ret) and a.rms.state_dict() == b.rms.state_dict()
    # The saved state is a copy, not a view of the live return.
    a(torch.ones(3), torch.tensor([F, F, F]))
    assert not torch.equal(state["ret"], a.ret)


# ---- the normalizer's clip and epsilon (found by mutation testing) ---------------------------
def test_reward_normalizer_clips_at_ten_by_default():
    norm = RewardNormalizer(1, gamma=0.99)
    done = torch.tensor([True])
    for _ in range(200):  # a constant return: its running variance shrinks towards 0
        norm(torch.tensor([1e-3]), done)
    assert float(norm(torch.tensor([1e3]), done)) == 10.0 and float(norm(torch.tensor([-1e3]), done)) == -10.0


def test_reward_normalizer_stays_finite_when_the_return_variance_vanishes():
    norm = RewardNormalizer(2, gamma=0.99)
    # a long run of the same return 0.5: mean 0.5, variance exactly 0
    norm.load_state_dict({"ret": torch.zeros(2, dtype=torch.float64), "rms": {"mean": 0.5, "var": 0.0, "count": 1e9}})
    out = norm(torch.tensor([0.5, 0.5]), torch.tensor([True, True]))
    assert norm.rms.var == 0.0
    assert torch.equal(out, torch.full((2,), 10.0))  # 0.5 / sqrt(0 + 1e-8) = 5000, clipped
