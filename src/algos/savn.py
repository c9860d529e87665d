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
from torch.distributions import Categorical
from torchmetrics import MeanMetric

from src.algos.a3c import A3CModule, WorkerRollouts
from src.algos.losses import a2c_loss
from src.algos.returns import gae


class SAVNModule(A3CModule):
    def __init__(self, cfg: dict):
        super().__init__(cfg)
        self.savn_means = torch.nn.ModuleDict({"inner_steps": MeanMetric(), "learned_loss": MeanMetric()})

    def make_datamodule(self):
        from src.rollout.workers import WorkerDataModule

        return WorkerDataModule(self.cfg, self, SAVNRollouts)

    def training_step(self, report: dict, batch_idx: int):
        savn = report["savn"]
        self.savn_means["inner_steps"].update(torch.tensor(float(savn["inner_steps"])))
        for loss in savn["learned_losses"]:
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

    def rollout_and_update(self) -> dict:
        a, runner = self.cfg.algo, self.runner
        self.agent.load_state_dict(self.shared.state_dict())  # theta_0: the shared weights
        if not bool(runner.carry.first.all()):
            raise RuntimeError("a SAVN rollout must start at an episode's start")
        policy = self.agent.episode_policy(meta=True)
        runner.agent = policy
        env_start = runner.env_seconds
        steps, outs, logprob, entropy, value = [], [], [], [], []
        init_state = tuple(x.clone() for x in runner.carry.state)
        for _ in range(a.num_steps):  # >= train_max_steps (validated): the episode ends within it
            c = runner.carry
            steps.append({"obs": c.obs, "first": c.first, "prev_action": c.prev_action,
                          "prev_reward": c.prev_reward, "level_seed": c.level_seed})
            out = runner.act()
            dist = Categorical(logits=out.logits, validate_args=False)
            logprob.append(out.logprob)
            entropy.append(dist.entropy())
            value.append(out.value)
            res = runner.step(out)
            outs.append(out)
            steps[-1]["reward"] = runner.carry.prev_reward
            if bool(runner.carry.first.all()):
                break
        next_first = runner.carry.first.clone()
        if not bool(next_first.all()):
            raise RuntimeError(f"a SAVN episode ran past algo.num_steps={a.num_steps} steps without ending")
        episodes = [{**e, "env": self.rank} for e in res.episodes]  # the one episode, which just ended
        # The next episode starts from a fresh state; drop this one's graph.
        runner.carry.state = tuple(s.detach() for s in runner.carry.state)
        with torch.no_grad():
            s = self._storage(steps, outs, init_state, next_first)
            advantages, returns = gae(s.reward, s.value, s.first, torch.zeros(1), next_first, a.gamma, a.gae_lambda)
            s.advantages.copy_(advantages)
            s.returns.copy_(returns)
        stack = lambda xs: torch.stack(xs).float()  # noqa: E731  [T, 1]
        terms = a2c_loss(stack(logprob), stack(entropy), stack(value), s.advantages, s.returns, a.ent_coef, a.vf_coef)
        self._update(terms["loss"])  # backward to theta_0 through the inner steps: the meta-gradient
        return {"worker": self.rank, "env_steps": len(steps), "episodes": episodes,
                "losses": {k: float(terms[k].detach()) for k in A3CModule.LOSS_TERMS},
                "optimizer_steps": self.optimizer.steps, "env_seconds": runner.env_seconds - env_start,
                "savn": {"inner_steps": policy.inner_steps, "learned_losses": policy.learned_losses},
                "segment": {"storage": s.to_arrays(), "next_value": torch.zeros(1).numpy()}}
