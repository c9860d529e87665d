"""diagnostics/kl_old_new: KL(pi_old || pi_new) over the rollout, after the update (paper App. C)."""
from __future__ import annotations

import torch

from src.diagnostics.base import DiagnosticCallback
from src.envs.obs import map_obs
from src.rollout.storage import replay_inputs


def kl_old_new(old_logits: torch.Tensor, new_logits: torch.Tensor) -> torch.Tensor:
    """Exact mean KL(pi_old || pi_new) = E_s[sum_a pi_old(a|s) (log pi_old - log pi_new)]."""
    old = torch.log_softmax(old_logits.float(), dim=-1)
    new = torch.log_softmax(new_logits.float(), dim=-1)
    return (old.exp() * (old - new)).sum(-1).mean()


class KLCallback(DiagnosticCallback):
    """Re-runs the updated policy on `num_envs` random env sequences of the rollout.

    A random subset (default 8 of 64 sequences, one minibatch) keeps the cost near 1% of an
    update; the estimate is unbiased for the rollout mean. Comes on top of losses/approx_kl,
    which is measured per minibatch during the update.
    """

    def __init__(self, num_envs: int = 8):
        super().__init__()
        self.num_envs = num_envs

    @torch.no_grad()
    def measure(self, trainer, pl_module) -> None:
        segments = pl_module.rollout.segments
        if len(segments) == 1:  # PPO, A2C: a random subset of the env sequences
            s = segments[0].storage
            picks = [(s, torch.randperm(s.num_envs)[: min(self.num_envs, s.num_envs)])]
        else:  # A3C: a random subset of the workers' rollouts (one sequence each)
            chosen = torch.randperm(len(segments))[: self.num_envs].tolist()
            picks = [(segments[i].storage, torch.arange(segments[i].storage.num_envs)) for i in chosen]
        total, steps = 0.0, 0
        for s, idx in picks:
            n = s.num_steps * len(idx)
            total += self._kl(trainer, pl_module, s, idx) * n
            steps += n
        self.log_metrics(pl_module, {"diagnostics/kl_old_new": total / steps})

    @staticmethod
    def _kl(trainer, pl_module, s, idx) -> torch.Tensor:
        """KL(pi_old || pi_new) over the sequences `idx` of storage `s`, re-run from their stored state."""
        device = pl_module.device
        batch = {k: (tuple(x.to(device) for x in v) if isinstance(v, tuple) else map_obs(lambda x: x.to(device), v))
                 for k, v in s.minibatch(idx).items()}
        agent = pl_module.agent
        with trainer.precision_plugin.forward_context():
            if hasattr(agent, "episode_policy"):
                new_logits = _adapted_logits(agent.episode_policy(), batch)
            else:
                new_logits = agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"],
                                   batch.get("state"), **replay_inputs(batch, agent))["logits"]
        return kl_old_new(s.extras["logits"][:, idx].to(device), new_logits)


def _adapted_logits(policy, batch: dict) -> torch.Tensor:
    """SAVN: the updated agent's logits along the stored episodes, with the inner steps it takes
    on them (the acting policy was adapted too, so comparing with theta_0 alone would mix the
    update with the adaptation)."""
    state, logits, replayed = batch.get("state"), [], replay_inputs(batch)
    for t in range(batch["first"].shape[0]):
        step = slice(t, t + 1)
        out = policy(map_obs(lambda x: x[step], batch["obs"]), batch["prev_action"][step], batch["prev_reward"][step],
                     batch["first"][step], state, **{k: v[step] for k, v in replayed.items()})
        state = out["state"]
        logits.append(out["logits"])
    return torch.cat(logits)
