"""What the algorithms share, as LightningModule bases.

`ActorCriticModule` (PPO, A2C and A3C): the agent, the update's rollout, the epoch's metrics
(synced across DDP ranks in its own hook), checkpoint hooks; a subclass names its DataModule.
Each module owns "collect, then learn": `update_batches()` is one update, a generator of the
batches `training_step` takes, which the module hands to its DataModule (`hand_over`) and the
DataModule's dataloader only yields. Lightning may ask for an update's first batch before that
update's epoch-start hook (it prefetches an unsized dataloader, A3C's, when fit starts), so each
update's generator is handed over ahead: at fit start, and at the end of the update before; it
runs only when its first batch is asked for. The update keeps its rollout as `self.rollout`
(src/rollout/rollout.py; the one copy, and the documented read-point for callbacks).
`MinibatchModule` (PPO and A2C): the RolloutDataModule collects a rollout with the module's agent,
then the update is its minibatches. A subclass defines its optimizer (`configure_optimizers`), its loss on a minibatch (`loss`,
returning the total and its terms named in LOSS_TERMS) and its update schedule
(`minibatch_schedule`: which env sequences form each minibatch of one update). Metrics use
cleanrl's names, logged once per update with the env-step count as the MLflow step.
"""
from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import Iterator, Optional

import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn
from torch.distributions import Categorical
from torchmetrics import MeanMetric
from torchmetrics.functional import explained_variance

from src.algos.losses import balance_loss
from src.envs import env_spec
from src.models.build import build_agent
from src.rollout.datamodule import RolloutDataModule
from src.rollout.rollout import Rollout
from src.rollout.storage import replay_inputs
from src.runtime.rng import rng_state, set_rng_state
from src.runtime.distributed import EpisodeMetrics, reseed_per_rank, world_size

class ActorCriticModule(L.LightningModule, ABC):
    LOSS_TERMS: tuple = ()  # logged as losses/<term>, means over the update's minibatches

    def __init__(self, cfg: DictConfig):
        super().__init__()
        # the checkpoint keeps the config as plain data (torch.load(weights_only=True) reads it back;
        # src/run/checkpoints.py merges it into the schema again); the module reads the run's own cfg
        self.save_hyperparameters({"cfg": OmegaConf.to_container(cfg, resolve=True)}, logger=False)
        self.cfg = cfg
        self.agent = build_agent(self.cfg)
        self.rollout: Optional[Rollout] = None
        self._fit_start = None
        self._steps_at_start = None
        # episode means (return, length, and the env family's own fields), synced across ranks
        self.episode_metrics = EpisodeMetrics(fields=env_spec(self.cfg.env).episode_fields)
        # (torchmetrics' NaN check syncs with the device every minibatch, but its nan_strategy="disable"
        # drops the weights in torchmetrics 1.9, so the check stays)
        self.loss_means = nn.ModuleDict({k: MeanMetric() for k in self.loss_terms()})

    def loss_terms(self) -> tuple:
        """LOSS_TERMS, and "balance" where algo.balance_coef adds the load-balancing term."""
        return self.LOSS_TERMS + (("balance",) if self.cfg.algo.balance_coef else ())

    def optimizer_params(self):
        """The agent's parameters for its optimizer: one group, or with algo.critic_lr_scale != 1 the
        critic head's in a group of its own at lr x the scale."""
        a = self.cfg.algo
        if a.critic_lr_scale == 1.0:
            return self.agent.parameters()
        head = {id(p) for p in self.agent.critic.parameters()}
        return [{"params": [p for p in self.agent.parameters() if id(p) not in head]},
                {"params": list(self.agent.critic.parameters()), "lr": a.lr * a.critic_lr_scale}]

    @abstractmethod
    def make_datamodule(self) -> L.LightningDataModule:
        """The DataModule that feeds this algorithm (it owns the envs)."""

    @abstractmethod
    def update_batches(self) -> Iterator:
        """One update, as the batches `training_step` takes, in order: collect (keeping
        `self.rollout`), then learn."""

    # ---- training --------------------------------------------------------------------------
    def on_fit_start(self) -> None:
        self._fit_start = time.perf_counter()
        self._steps_at_start = None
        reseed_per_rank(self.trainer)
        self.trainer.datamodule.hand_over(self.update_batches())  # the first update's (see the module docstring)

    def track_losses(self, terms: dict, batch_size: int) -> None:
        """Accumulate this minibatch's loss terms (weighted by its size) for the update's means."""
        for name, metric in self.loss_means.items():
            metric.update(terms[name].detach().float(), weight=float(batch_size))

    def on_train_epoch_end(self) -> None:
        r = self.rollout
        if self._steps_at_start is None:  # this session's first update: SPS counts from its start
            self._steps_at_start = r.env_steps - r.num_transitions
        workers = world_size(self.trainer)
        # env steps per worker (the x axis, and trainer.total_steps); SPS counts all workers.
        metrics = {"losses/explained_variance": explained_variance(r.cat("value"), r.cat("returns")),
                   "charts/env_steps": float(r.env_steps),
                   "charts/SPS": workers * (r.env_steps - self._steps_at_start) / (time.perf_counter() - self._fit_start),
                   "charts/rollout_seconds": r.seconds}
        if workers > 1:
            metrics["charts/env_steps_all_workers"] = float(workers * r.env_steps)
        # The collectives, in the same order on every rank: the loss means, then the episodes.
        for name, metric in self.loss_means.items():
            metrics[f"losses/{name}"] = metric.compute()
            metric.reset()
        metrics.update(self.episode_metrics(r.episodes, self.device))
        for name, value in metrics.items():
            self.log(name, torch.as_tensor(value, dtype=torch.float32), on_step=False, on_epoch=True)
        # Lightning's logger connector takes a logged "step" as the x axis: env steps, not Adam steps.
        self.log("step", float(r.env_steps), on_step=False, on_epoch=True)
        self.trainer.datamodule.hand_over(self.update_batches())  # the next update's, ahead

    # ---- checkpoints -----------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        logger = self.logger
        if logger is not None and hasattr(logger, "run_id"):
            checkpoint["mlflow"] = {"tracking_uri": logger._tracking_uri, "run_id": logger.run_id,
                                    "experiment_id": logger.experiment_id}
        checkpoint["rng"] = rng_state()  # torch, numpy and python generators, restored on resume

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        if "rng" in checkpoint:
            set_rng_state(checkpoint["rng"])


class MinibatchModule(ActorCriticModule):
    """PPO and A2C: updates on minibatches of whole env sequences from the RolloutDataModule."""

    @abstractmethod
    def loss(self, batch: dict, out: dict, dist: Categorical) -> dict:
        """{"loss": total, term: value for each of LOSS_TERMS} on one minibatch."""

    @abstractmethod
    def minibatch_schedule(self, num_envs: int) -> Iterator[torch.Tensor]:
        """The env indices of each minibatch of one update, in order."""

    @abstractmethod
    def minibatches_per_update(self) -> int:
        """How many minibatches `minibatches` yields (the DataModule's epoch length)."""

    def minibatches(self, storage) -> Iterator[dict]:
        """The batches of one update from the rollout's storage: whole env sequences, in the
        order of `minibatch_schedule`."""
        for env_idx in self.minibatch_schedule(storage.num_envs):
            yield storage.minibatch(env_idx)

    def make_datamodule(self):
        return RolloutDataModule(self.cfg, self.agent, self.minibatches_per_update())

    def update_batches(self) -> Iterator[dict]:
        """Collect, then learn: a rollout with the current agent (kept as `self.rollout`; a signal
        abandons it at the next env step), then its minibatches in the schedule's order."""
        dm = self.trainer.datamodule
        with self.trainer.profiler.profile("rollout"):  # the phase a failed DDP collective names
            self.rollout = dm.collect()
        yield from self.minibatches(dm.storage)

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        out = self.agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"],
                         batch.get("state"), **replay_inputs(batch, self.agent))
        # no argument validation: it syncs with the device, and the NaN guard checks the update
        terms = self.loss(batch, out, Categorical(logits=out["logits"].float(), validate_args=False))
        if self.cfg.algo.balance_coef:
            terms["balance"] = balance_loss(out["alpha"])
            terms["loss"] = terms["loss"] + self.cfg.algo.balance_coef * terms["balance"]
        self.track_losses(terms, batch["action"].numel())
        return terms["loss"]
