"""Recurrent PPO as a LightningModule: it owns the agent and the update; the DataModule owns rollouts.

One Lightning epoch is one rollout plus `update_epochs` x `num_minibatches` Adam steps over
whole env sequences (each starting from its stored LSTM state). Metrics use cleanrl's names and
are logged once per epoch with the env-step count as the MLflow step. Under DDP the module syncs
its metrics itself, in its own epoch-end hook on every rank (see src/distributed.py).
"""
from __future__ import annotations

import time

import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn
from torch.distributions import Categorical
from torchmetrics import MeanMetric
from torchmetrics.functional import explained_variance

from src.checkpoints import rng_state, set_rng_state
from src.distributed import EpisodeMetrics, reseed_per_rank, world_size
from src.envs import env_spec
from src.losses import ppo_loss
from src.models import ActorCritic


def build_agent(cfg: DictConfig):
    """The agent for cfg's env family: SAVN's navigation model, else the IMPALA-LSTM ActorCritic."""
    spec = env_spec(cfg)
    m = cfg.model
    if cfg.env.name == "navigation":
        from src.models.nav_agent import NavigationAgent
        return NavigationAgent(spec.num_actions, tuple(spec.obs_shape["features"]), spec.obs_shape["target"][0],
                               critic=m.critic, num_basis=m.num_basis, hidden_size=m.hidden_size)
    agent = ActorCritic(spec.num_actions, spec.obs_shape, critic=m.critic, num_basis=m.num_basis,
                        recurrent=m.recurrent, rl2_inputs=m.rl2_inputs, channels=tuple(m.channels),
                        hidden_size=m.hidden_size)
    agent.trunk.use_channels_last(cfg.trainer.channels_last)
    if OmegaConf.select(cfg, "trainer.compile", default=False):
        agent.trunk.compile()  # in place: state_dict keys stay those of the eager module
    return agent


class PPOModule(L.LightningModule):
    LOSS_TERMS = ("policy", "value", "entropy", "approx_kl", "clipfrac")  # logged as losses/<term>

    def __init__(self, cfg: dict):
        super().__init__()
        self.save_hyperparameters({"cfg": cfg}, logger=False)
        self.cfg = OmegaConf.create(cfg)
        self.agent = build_agent(self.cfg)
        self._fit_start = None
        self._steps_at_start = 0
        self.episode_metrics = EpisodeMetrics(success=self.cfg.env.name == "navigation")  # synced across ranks
        # minibatch means of the loss terms over one update, synced across ranks at its end
        self.loss_means = nn.ModuleDict({k: MeanMetric() for k in self.LOSS_TERMS})

    def configure_optimizers(self):
        a = self.cfg.algo
        return torch.optim.Adam(self.agent.parameters(), lr=a.lr, eps=a.adam_eps)

    @property
    def datamodule(self):
        return self.trainer.datamodule

    def on_fit_start(self) -> None:
        self._fit_start = time.perf_counter()
        self._steps_at_start = self.datamodule.env_steps
        reseed_per_rank(self.trainer)

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        a = self.cfg.algo
        out = self.agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"],
                         batch.get("state"))
        dist = Categorical(logits=out["logits"].float())
        terms = ppo_loss(dist.log_prob(batch["action"]), dist.entropy(), out["value"].float(), batch,
                         a.clip_coef, a.ent_coef, a.vf_coef, a.clip_vloss, a.norm_adv)
        self.track_losses(terms, batch["action"].numel())
        if self._inject_nan("loss"):
            return terms["loss"] * float("nan")
        return terms["loss"]

    def track_losses(self, terms: dict, batch_size: int) -> None:
        """Accumulate this minibatch's loss terms (weighted by its size) for the update's means."""
        for name, metric in self.loss_means.items():
            metric.update(terms[name].detach().float(), weight=float(batch_size))

    def _inject_nan(self, into: str) -> bool:
        """The `debug.inject_nan_at_update` test hook (see src/config.py's DebugConfig)."""
        at = OmegaConf.select(self.cfg, "debug.inject_nan_at_update")
        return at is not None and at == self.current_epoch and \
            OmegaConf.select(self.cfg, "debug.inject_nan_into", default="loss") == into

    def on_after_backward(self) -> None:
        if self._inject_nan("grad"):
            next(p for p in self.agent.parameters() if p.grad is not None).grad.fill_(float("nan"))

    def on_train_epoch_end(self) -> None:
        dm, s = self.datamodule, self.datamodule.storage
        workers = world_size(self.trainer)
        # env steps per worker (the x axis, and trainer.total_steps); SPS counts all workers.
        metrics = {"losses/explained_variance": explained_variance(s.value.flatten(), s.returns.flatten()),
                   "charts/env_steps": float(dm.env_steps),
                   "charts/SPS": workers * (dm.env_steps - self._steps_at_start) / (time.perf_counter() - self._fit_start),
                   "charts/rollout_seconds": dm.last_rollout["seconds"]}
        if workers > 1:
            metrics["charts/env_steps_all_workers"] = float(workers * dm.env_steps)
        # The collectives, in the same order on every rank: the loss means, then the episodes.
        for name, metric in self.loss_means.items():
            metrics[f"losses/{name}"] = metric.compute()
            metric.reset()
        metrics.update(self.episode_metrics(dm.last_rollout["episodes"], self.device))
        for name, value in metrics.items():
            self.log(name, torch.as_tensor(value, dtype=torch.float32), on_step=False, on_epoch=True,
                     prog_bar=name in ("charts/env_steps", "charts/SPS", "charts/episode_return"))
        # Lightning's logger connector takes a logged "step" as the x axis: env steps, not Adam steps.
        self.log("step", float(dm.env_steps), on_step=False, on_epoch=True)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        logger = self.logger
        if logger is not None and hasattr(logger, "run_id"):
            checkpoint["mlflow"] = {"tracking_uri": logger._tracking_uri, "run_id": logger.run_id,
                                    "experiment_id": logger.experiment_id}
        checkpoint["rng"] = rng_state()  # torch, numpy and python generators, restored on resume

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        if "rng" in checkpoint:
            set_rng_state(checkpoint["rng"])
