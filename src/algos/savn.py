"""SAVN (Wortsman et al. 2019): A3C's Hogwild workers, with inner adaptation steps on a learned
interaction loss during each episode and a meta-update through them.

Per rollout, a worker (`SAVNRollouts`, SAVN's `savn_train.py`):
1. copies the shared weights: theta_0;
2. runs one whole training episode (at most env.navigation.train_max_steps = SAVN's 30 steps)
   through the recurrent runner with `SAVNAgent.episode_policy(meta=True)`: after every
   `algo.savn.adapt_every` steps (k = 6), up to `algo.savn.gradient_limit` (4) times, one SGD step
   of `algo.savn.inner_lr` (1e-4) on the learned loss, with create_graph (src/models/savn.py);
   each step acts with the weights in effect at that step, theta_j;
3. computes A3C's loss (src.algos.losses.a2c_loss: GAE with SAVN's tau = 1, entropy and value
   terms) on the episode's log-probs, entropies and values, as produced under theta_0 ... theta_j;
4. backpropagates it to theta_0: the meta-gradient, which flows through every inner step and so
   also reaches the learned loss's parameters; clips it and steps the shared optimizer with it,
   as A3C's workers do.
`SAVNModule` is A3C's module plus the inner loop's metrics: savn/inner_steps (per episode) and
savn/learned_loss (mean over the update's inner steps).
"""
from __future__ import annotations

import torch
from omegaconf import DictConfig
from torch.distributions import Categorical
from torchmetrics import MeanMetric

from src.algos.a3c import A3CModule, WorkerRollouts
from src.algos.losses import a2c_loss
from src.rollout.rollout import WorkerReport
from src.algos.worker_pool import WorkerDataModule


class SAVNModule(A3CModule):
    def __init__(self, cfg: DictConfig):
        super().__init__(cfg)
        self.savn_means = torch.nn.ModuleDict({"inner_steps": MeanMetric(), "learned_loss": MeanMetric()})

    def make_datamodule(self):
        return WorkerDataModule(self.cfg, SAVNRollouts)

    def training_step(self, report: WorkerReport, batch_idx: int):
        self.savn_means["inner_steps"].update(torch.tensor(float(report.extra["inner_steps"])))
        for loss in report.extra["learned_losses"]:
            self.savn_means["learned_loss"].update(torch.tensor(loss))
        return super().training_step(report, batch_idx)

    def on_train_epoch_end(self) -> None:
        super().on_train_epoch_end()
        for name, metric in self.savn_means.items():
            if metric.update_count:
                self.log(f"savn/{name}", metric.compute(), on_step=False, on_epoch=True)
            metric.reset()


class SAVNRollouts(WorkerRollouts):
    """A worker's side of SAVN: one episode with inner steps, then its meta-update."""

    def rollout_and_update(self) -> WorkerReport:
        a, runner = self.cfg.algo, self.runner
        self.agent.load_state_dict(self.shared.state_dict())  # theta_0: the shared weights
        if not bool(runner.carry.first.all()):
            raise RuntimeError("a SAVN rollout must start at an episode's start")
        policy = self.agent.episode_policy(meta=True)
        runner.agent = policy
        # One whole episode (algo.num_steps >= train_max_steps, validated), acting with the graph
        # kept: each step's outputs under theta_0 ... theta_j, through the inner steps.
        seg = self.collect(keep_graph=True)
        if not bool(seg.storage.next_first.all()):
            raise RuntimeError(f"a SAVN episode ran past algo.num_steps={a.num_steps} steps without ending")
        # The next episode starts from a fresh state; drop this one's graph.
        runner.carry.state = tuple(s.detach() for s in runner.carry.state)
        stack = lambda xs: torch.stack(xs).float()  # noqa: E731  [T, 1]
        outs = seg.outputs
        entropy = [Categorical(logits=out.logits, validate_args=False).entropy() for out in outs]
        terms = a2c_loss(stack([o.logprob for o in outs]), stack(entropy), stack([o.value for o in outs]),
                         seg.storage.advantages, seg.storage.returns, a.ent_coef, a.vf_coef)
        self._update(terms["loss"])  # backward to theta_0 through the inner steps: the meta-gradient
        return self.report(seg, terms, inner_steps=policy.inner_steps, learned_losses=policy.learned_losses)
