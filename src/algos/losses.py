"""PPO's loss terms as pure functions (Schulman et al. 2017), on flat or [T, B] tensors."""
from __future__ import annotations

import math

import torch


def normalize(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    return (x - x.mean()) / (x.std() + eps)


def policy_loss(new_logprob: torch.Tensor, old_logprob: torch.Tensor, advantages: torch.Tensor,
                clip_coef: float):
    """Clipped surrogate L^CLIP, negated for minimisation.

    Returns (loss, approx_kl, clipfrac); approx_kl is the low-variance k3 estimator
    E[(r - 1) - log r] of KL(pi_old || pi_new), and clipfrac the share of |r - 1| > clip.
    """
    logratio = new_logprob - old_logprob
    ratio = logratio.exp()
    unclipped = -advantages * ratio
    clipped = -advantages * ratio.clamp(1.0 - clip_coef, 1.0 + clip_coef)
    loss = torch.max(unclipped, clipped).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - logratio).mean()
        clipfrac = ((ratio - 1.0).abs() > clip_coef).float().mean()
    return loss, approx_kl, clipfrac


def value_loss(new_value: torch.Tensor, old_value: torch.Tensor, returns: torch.Tensor,
               clip_coef: float, clip: bool = True) -> torch.Tensor:
    """0.5 E[(V - R)^2], or with clipping 0.5 E[max((V - R)^2, (V_old + clip(V - V_old) - R)^2)]."""
    unclipped = (new_value - returns) ** 2
    if not clip:
        return 0.5 * unclipped.mean()
    v_clipped = old_value + (new_value - old_value).clamp(-clip_coef, clip_coef)
    return 0.5 * torch.max(unclipped, (v_clipped - returns) ** 2).mean()


def ppo_loss(new_logprob, entropy, new_value, batch: dict, clip_coef: float, ent_coef: float,
             vf_coef: float, clip_vloss: bool = True, norm_adv: bool = True) -> dict:
    """Total loss = L^CLIP - c_ent H + c_v L^V, with every term returned for logging."""
    advantages = normalize(batch["advantages"]) if norm_adv else batch["advantages"]
    pg, approx_kl, clipfrac = policy_loss(new_logprob, batch["logprob"], advantages, clip_coef)
    v = value_loss(new_value, batch["value"], batch["returns"], clip_coef, clip_vloss)
    ent = entropy.mean()
    return {"loss": pg - ent_coef * ent + vf_coef * v, "policy": pg, "value": v, "entropy": ent,
            "approx_kl": approx_kl, "clipfrac": clipfrac}


def a2c_loss(logprob, entropy, value, advantages, returns, ent_coef: float, vf_coef: float) -> dict:
    """A3C's loss (Mnih et al. 2016) in SAVN's form, on [T, B] tensors (T steps of B workers).

    Per worker, summed over its T steps as SAVN does: policy = -sum_t log pi(a_t|s_t) psi_t with
    psi the GAE advantage (held fixed), value = 0.5 sum_t (R_t - V_hat(s_t))^2, entropy =
    sum_t H_t; each is then averaged over the B workers, so the gradient is the mean of the B
    workers' A3C gradients (at the scale Adam's eps = 1e-3 and the clip at 100 were set for).
    total = policy + vf_coef value - ent_coef entropy (SAVN: 0.5 on its 0.5 (R - V)^2).
    """
    per_worker = lambda x: x.sum(0).mean()  # noqa: E731
    pg = per_worker(-logprob * advantages.detach())
    v = per_worker(0.5 * (returns.detach() - value) ** 2)
    ent = per_worker(entropy)
    return {"loss": pg + vf_coef * v - ent_coef * ent, "policy": pg, "value": v, "entropy": ent}


def balance_loss(alpha: torch.Tensor) -> torch.Tensor:
    """KL(mean alpha || uniform) = log N_b - H(mean over the minibatch's steps of alpha): 0 when every
    basis carries the same share of the steps on average, whatever alpha does in any one state. A
    load-balancing term against unused bases, as mixture-of-experts models use against dead experts;
    beyond the paper (algo.balance_coef, off by default)."""
    mean = alpha.float().reshape(-1, alpha.shape[-1]).mean(0)
    return math.log(alpha.shape[-1]) + (mean * torch.log(mean.clamp_min(1e-12))).sum()
