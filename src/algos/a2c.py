"""A2C: the synchronous form of A3C (Mnih et al. 2016) as a LightningModule, for visual navigation.

This is NOT asynchronous A3C. SAVN's A3C (the paper's navigation baseline, §5) runs 12 workers
that each roll out up to `num_steps` = 50 steps and apply their own gradient to shared weights
whenever they finish, with no locking. Here the `algo.num_workers` workers are the env batch of
one RolloutDataModule: all of them step in lockstep for `num_steps` steps, then, by default, ONE
Adam step is taken on the gradient of the whole T x B rollout (update_epochs = num_minibatches =
1), so every gradient is on-policy and nothing is stale. Rollouts run on across episode boundaries
(the bootstrap is cut at `first`) instead of stopping at an episode's end as SAVN's workers do.
So A2C makes one optimizer step per num_workers x num_steps env steps, A3C one per worker
rollout (<= 50 steps): at the same lr, far fewer steps per env step. `algo.num_minibatches =
num_workers` takes one Adam step per worker's rollout instead, in turn: A3C's number of steps,
each later worker's gradient computed on weights its rollout did not see (as A3C's are stale).

Loss: src.algos.losses.a2c_loss on GAE advantages (gamma 0.99, lambda = SAVN's tau = 1.0, i.e.
the bootstrapped Monte Carlo return minus V_hat), entropy 0.01, value coefficient 0.5,
gradient-norm clip 100 (the Trainer's), Adam lr 1e-4, eps 1e-3, AMSGrad, as SAVN. The schedule
is one pass over the rollout in `num_minibatches` minibatches (algo.update_epochs is PPO's).
Logging, step axis (env steps), SPS, checkpoint and fault hooks are the ActorCriticModule's.
"""
from __future__ import annotations

import torch

from src.algos.base import MinibatchModule
from src.algos.losses import a2c_loss


class A2CModule(MinibatchModule):
    LOSS_TERMS = ("policy", "value", "entropy")

    def configure_optimizers(self):
        a = self.cfg.algo
        return torch.optim.Adam(self.optimizer_params(), lr=a.lr, eps=a.adam_eps, amsgrad=a.amsgrad)

    def loss(self, batch, out, dist) -> dict:
        a = self.cfg.algo
        return a2c_loss(dist.log_prob(batch["action"]), dist.entropy(), out["value"].float(),
                        batch["advantages"], batch["returns"], a.ent_coef, a.vf_coef)

    def minibatch_schedule(self, num_envs: int):
        return iter(torch.randperm(num_envs).chunk(self.cfg.algo.num_minibatches))

    def minibatches_per_update(self) -> int:
        return self.cfg.algo.num_minibatches
