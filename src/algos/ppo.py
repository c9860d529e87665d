"""Recurrent PPO (Schulman et al. 2017) as the ActorCriticModule's PPO form.

One update is `update_epochs` shuffled passes over the rollout, each split into `num_minibatches`
minibatches: of whole env sequences, each starting from its stored LSTM state (recurrent), or of
single steps (feed-forward, as cleanrl's ppo_procgen); one Adam step per minibatch on the clipped
objective of src.algos.losses.ppo_loss.
"""
from __future__ import annotations

import torch

from src.algos.base import MinibatchModule
from src.algos.losses import ppo_loss


class PPOModule(MinibatchModule):
    LOSS_TERMS = ("policy", "value", "entropy", "approx_kl", "clipfrac")

    def configure_optimizers(self):
        a = self.cfg.algo
        return torch.optim.Adam(self.optimizer_params(), lr=a.lr, eps=a.adam_eps)

    def loss(self, batch, out, dist) -> dict:
        a = self.cfg.algo
        return ppo_loss(dist.log_prob(batch["action"]), dist.entropy(), out["value"].float(), batch,
                        a.clip_coef, a.ent_coef, a.vf_coef, a.clip_vloss, a.norm_adv)

    def minibatch_schedule(self, num_envs: int):
        for _ in range(self.cfg.algo.update_epochs):
            yield from torch.randperm(num_envs).chunk(self.cfg.algo.num_minibatches)

    def minibatches(self, storage):
        """Recurrent: minibatches of whole env sequences (`minibatch_schedule`). Feed-forward: each
        epoch shuffles the rollout's T x B single steps and splits them into `num_minibatches`, as
        cleanrl's ppo_procgen and baselines' ppo2 do for a feed-forward policy."""
        if self.cfg.model.recurrent:
            yield from MinibatchModule.minibatches(self, storage)
            return
        for _ in range(self.cfg.algo.update_epochs):
            for step_idx in torch.randperm(storage.num_steps * storage.num_envs).chunk(self.cfg.algo.num_minibatches):
                yield storage.step_minibatch(step_idx)

    def minibatches_per_update(self) -> int:
        return self.cfg.algo.update_epochs * self.cfg.algo.num_minibatches
