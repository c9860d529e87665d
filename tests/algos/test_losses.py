"""PPO loss terms against hand-computed values on 4 samples."""
import math

import pytest
import torch

from src.algos.losses import balance_loss, normalize, policy_loss, ppo_loss, value_loss

CLIP = 0.2
# ratios r = [1.0, 1.5, 0.5, 1.1]; |r-1| > 0.2 for samples 1 and 2 -> clipfrac = 0.5.
RATIOS = [1.0, 1.5, 0.5, 1.1]
ADV = [1.0, 2.0, 1.0, -2.0]
OLD_LOGPROB = [-1.0, -2.0, -0.5, -1.5]


def logprobs():
    old = torch.tensor(OLD_LOGPROB, dtype=torch.float64)
    new = (old + torch.tensor(RATIOS, dtype=torch.float64).log()).requires_grad_(True)
    return new, old


def test_policy_loss_hand_computed():
    new, old = logprobs()
    loss, approx_kl, clipfrac = policy_loss(new, old, torch.tensor(ADV, dtype=torch.float64), CLIP)
    # per sample max(-A r, -A clip(r, 0.8, 1.2)):
    #   s0: r=1.0, A=1:  max(-1.0, -1.0)  = -1.0
    #   s1: r=1.5, A=2:  max(-3.0, -2.4)  = -2.4   (clipped)
    #   s2: r=0.5, A=1:  max(-0.5, -0.8)  = -0.5   (outside the range but unclipped is pessimistic)
    #   s3: r=1.1, A=-2: max( 2.2,  2.2)  =  2.2
    assert loss.item() == pytest.approx((-1.0 - 2.4 - 0.5 + 2.2) / 4)   # -0.425
    assert clipfrac.item() == pytest.approx(0.5)
    kl = [(r - 1.0) - math.log(r) for r in RATIOS]  # [0, 0.0945, 0.1931, 0.0047]
    assert approx_kl.item() == pytest.approx(sum(kl) / 4)                # 0.07309
    assert approx_kl.item() == pytest.approx(0.0730930, abs=1e-6)
    # d loss / d new_logprob = -A r / 4 where the unclipped term is active, 0 where clipped.
    loss.backward()
    expected_grad = [-1.0 * 1.0 / 4, 0.0, -1.0 * 0.5 / 4, 2.0 * 1.1 / 4]
    assert new.grad.tolist() == pytest.approx(expected_grad)


def test_policy_loss_at_ratio_one_is_minus_mean_advantage():
    lp = torch.tensor([-0.3, -1.2, -2.0])
    adv = torch.tensor([1.0, -3.0, 0.5])
    loss, kl, clipfrac = policy_loss(lp, lp.clone(), adv, CLIP)
    assert loss.item() == pytest.approx(-adv.mean().item())
    assert kl.item() == pytest.approx(0.0, abs=1e-7)
    assert clipfrac.item() == 0.0


NEW_V = [1.0, 2.0, 0.0, 3.0]
OLD_V = [1.0, 1.0, 0.5, 3.5]
RET = [2.0, 1.5, 0.0, 2.0]


def test_value_loss_clipped_hand_computed():
    new, old, ret = (torch.tensor(x, dtype=torch.float64) for x in (NEW_V, OLD_V, RET))
    # unclipped (V - R)^2             = [1, 0.25, 0, 1]
    # V_clip = V_old + clip(V - V_old) = [1.0, 1.2, 0.3, 3.3]
    # (V_clip - R)^2                   = [1, 0.09, 0.09, 1.69]
    # max                              = [1, 0.25, 0.09, 1.69]  (samples 2, 3: clipped is larger)
    assert value_loss(new, old, ret, CLIP, clip=True).item() == pytest.approx(0.5 * 3.03 / 4)
    assert value_loss(new, old, ret, CLIP, clip=False).item() == pytest.approx(0.5 * 2.25 / 4)


def test_value_loss_clipped_larger_only_case():
    # a: V_old=0 -> V=1, R=-1: unclipped (1+1)^2 = 4; clipped V=0.2: 1.2^2 = 1.44; max = 4.
    # b: V_old=0 -> V=-1, R=-1: unclipped 0; clipped V=-0.2: 0.8^2 = 0.64; max = 0.64 (clipped
    #    is larger: the value may not jump to the target in one update).
    new, old, ret = torch.tensor([1.0, -1.0]), torch.zeros(2), torch.tensor([-1.0, -1.0])
    assert value_loss(new, old, ret, CLIP).item() == pytest.approx(0.5 * (4.0 + 0.64) / 2)
    assert value_loss(new, old, ret, CLIP, clip=False).item() == pytest.approx(0.5 * 4.0 / 2)


def test_normalize():
    x = torch.tensor([1.0, 2.0, 3.0, 4.0])
    # mean 2.5, unbiased std sqrt(5/3) = 1.2909944
    s = math.sqrt(5.0 / 3.0)
    expected = [(v - 2.5) / s for v in (1.0, 2.0, 3.0, 4.0)]
    assert normalize(x).tolist() == pytest.approx(expected, abs=1e-6)
    y = normalize(torch.randn(100) * 7 + 3)
    assert y.mean().item() == pytest.approx(0.0, abs=1e-6)
    assert y.std().item() == pytest.approx(1.0, abs=1e-6)


def make_batch():
    new_lp, old_lp = logprobs()
    batch = {"advantages": torch.tensor(ADV, dtype=torch.float64), "logprob": old_lp,
             "value": torch.tensor(OLD_V, dtype=torch.float64),
             "returns": torch.tensor(RET, dtype=torch.float64)}
    entropy = torch.tensor([1.0, 2.0, 1.5, 0.5], dtype=torch.float64)     # mean 1.25
    return new_lp, entropy, torch.tensor(NEW_V, dtype=torch.float64), batch


def test_ppo_loss_total_without_adv_norm():
    new_lp, entropy, new_v, batch = make_batch()
    out = ppo_loss(new_lp, entropy, new_v, batch, CLIP, ent_coef=0.01, vf_coef=0.5,
                   clip_vloss=True, norm_adv=False)
    pg, v, ent = -0.425, 0.5 * 3.03 / 4, 1.25
    assert out["policy"].item() == pytest.approx(pg)
    assert out["value"].item() == pytest.approx(v)
    assert out["entropy"].item() == pytest.approx(ent)
    assert out["loss"].item() == pytest.approx(pg - 0.01 * ent + 0.5 * v)   # -0.2429375
    assert out["clipfrac"].item() == pytest.approx(0.5)
    assert out["approx_kl"].item() == pytest.approx(0.0730930, abs=1e-6)


def test_ppo_loss_with_adv_norm_and_no_value_clip():
    new_lp, entropy, new_v, batch = make_batch()
    out = ppo_loss(new_lp, entropy, new_v, batch, CLIP, ent_coef=0.01, vf_coef=0.5,
                   clip_vloss=False, norm_adv=True)
    # A = [1, 2, 1, -2]: mean 0.5, deviations [0.5, 1.5, 0.5, -2.5], unbiased std sqrt(9/3)=sqrt3.
    # Signs unchanged, so the same branches as before:
    #   s0: -0.5/sqrt3; s1: -1.5*1.2/sqrt3; s2: -0.5*0.5/sqrt3; s3: +2.5*1.1/sqrt3
    #   sum = (-0.5 - 1.8 - 0.25 + 2.75)/sqrt3 = 0.2/sqrt3
    pg = 0.2 / math.sqrt(3.0) / 4
    v = 0.5 * 2.25 / 4
    assert out["policy"].item() == pytest.approx(pg, abs=1e-7)
    assert out["value"].item() == pytest.approx(v)
    assert out["loss"].item() == pytest.approx(pg - 0.01 * 1.25 + 0.5 * v, abs=1e-7)
    # The batch's stored advantages are not modified in place.
    assert batch["advantages"].tolist() == ADV


# ---- boundaries that the hand-computed cases above do not reach (found by mutation testing) --
def test_normalize_adds_eps_to_the_std():
    x = torch.tensor([0.0, 2e-8], dtype=torch.float64)  # std = sqrt(2) 1e-8, comparable to eps
    expected = 1e-8 / (2 ** 0.5 * 1e-8 + 1e-8)
    torch.testing.assert_close(normalize(x), torch.tensor([-expected, expected], dtype=torch.float64))


def test_policy_loss_clips_a_ratio_below_one_minus_clip():
    # A < 0 and r = 0.5 < 1 - 0.2: max(-A r, -A clip(r)) = -A (1 - 0.2) = 0.8
    loss, _, clipfrac = policy_loss(torch.log(torch.tensor([0.5])), torch.zeros(1), torch.tensor([-1.0]), 0.2)
    torch.testing.assert_close(loss, torch.tensor(0.8))
    assert clipfrac == 1.0


def test_value_loss_clips_an_increase_beyond_clip():
    # V_old 0, V 1, clip 0.2, R 2: max((1 - 2)^2, (0.2 - 2)^2) / 2 = 3.24 / 2
    v = value_loss(torch.tensor([1.0]), torch.tensor([0.0]), torch.tensor([2.0]), 0.2, clip=True)
    torch.testing.assert_close(v, torch.tensor(1.62))


def test_ppo_loss_defaults_clip_the_value_and_normalize_advantages():
    torch.manual_seed(0)
    batch = {"advantages": torch.randn(16) * 3 + 2, "logprob": torch.randn(16) * 0.1,
             "value": torch.zeros(16), "returns": torch.randn(16) * 2}
    new_logprob, entropy, new_value = batch["logprob"] + 0.3 * torch.randn(16), torch.rand(16), torch.randn(16)
    default = ppo_loss(new_logprob, entropy, new_value, batch, 0.2, 0.01, 0.5)
    explicit = ppo_loss(new_logprob, entropy, new_value, batch, 0.2, 0.01, 0.5, clip_vloss=True, norm_adv=True)
    for key in ("loss", "policy", "value"):
        torch.testing.assert_close(default[key], explicit[key])
    for flip in ({"clip_vloss": False}, {"norm_adv": False}):
        other = ppo_loss(new_logprob, entropy, new_value, batch, 0.2, 0.01, 0.5, **flip)
        assert not torch.allclose(default["loss"], other["loss"]), flip


def test_a_ratio_exactly_at_the_clip_edge_is_not_counted_as_clipped():
    # r = exp(log 2) = 2 exactly in float32, |r - 1| = clip_coef = 1: on the edge, not beyond it
    new_logprob = torch.log(torch.tensor([2.0, 3.0]))
    assert torch.exp(new_logprob)[0].item() == 2.0
    _, _, clipfrac = policy_loss(new_logprob, torch.zeros(2), torch.ones(2), 1.0)
    assert clipfrac.item() == 0.5


def test_the_balance_term_is_the_kl_of_the_mean_alpha_from_uniform():
    uniform = torch.full((4, 3, 5), 0.2)
    assert balance_loss(uniform).item() == pytest.approx(0.0, abs=1e-7)
    one_basis = torch.zeros(4, 3, 5)
    one_basis[..., 2] = 1.0
    assert balance_loss(one_basis).item() == pytest.approx(math.log(5), rel=1e-6)
    # sharp per state but balanced over the steps: half on basis 0, half on basis 1 of 2 -> 0
    split = torch.tensor([[1.0, 0.0], [0.0, 1.0]] * 3)
    assert balance_loss(split).item() == pytest.approx(0.0, abs=1e-7)
    skew = torch.tensor([[0.9, 0.1], [0.7, 0.3]])  # mean (0.8, 0.2)
    assert balance_loss(skew).item() == pytest.approx(math.log(2) + 0.8 * math.log(0.8) + 0.2 * math.log(0.2), rel=1e-5)
