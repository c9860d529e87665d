"""The evaluation callback: every eval.every_n_updates updates and at the end of a run, the policy
on training and test levels (navigation: val and test scenes), through src/rollout/evaluation.py."""
from __future__ import annotations

import math

import lightning as L
from lightning.pytorch.utilities.exceptions import SIGTERMException
import torch
from omegaconf import DictConfig

from src.envs import eval_splits
from src.rollout.evaluation import EvaluationStopped, split_episodes, split_metrics
from src.runtime.progress import RunHooks, received_signal
from src.config.schema import final_episodes


class EvaluationCallback(L.Callback):
    """Every `eval.every_n_updates` updates and at the end: eval/{train,test}_levels/* metrics."""

    def __init__(self, cfg: DictConfig):
        self.cfg = cfg

    def _evaluate(self, trainer, pl_module, final: bool = False) -> bool:
        """Under DDP every rank runs its share of the episodes (its own envs and seeds; of a fixed
        list, its own part) and rank zero logs the pooled episodes: no rank idles in a collective
        while another evaluates. The final evaluation plays `final_episodes(cfg)` per split,
        the periodic ones eval.num_episodes. A signal stops it at the next env step: nothing is
        logged, and it returns False. Each env step also ticks the progress bar (an `evaluating`
        line every trainer.log_every_s)."""
        e, world, rank = self.cfg.eval, trainer.world_size, trainer.global_rank
        hooks = RunHooks.of(trainer, "evaluating")
        count = final_episodes(self.cfg) if final else e.num_episodes
        episodes = {}
        with trainer.profiler.profile("evaluation"):
            for split in eval_splits(self.cfg):
                try:
                    episodes[split] = split_episodes(pl_module.agent, self.cfg, split, count,
                                                     math.ceil(e.num_envs / world), e.max_steps,
                                                     seed_offset=10_000 + trainer.current_epoch * world + rank,
                                                     hooks=hooks.labelled(split), part=rank, parts=world)
                except EvaluationStopped:
                    return False
        if world > 1:
            gathered = [None] * world
            torch.distributed.all_gather_object(gathered, episodes)
            episodes = {split: [ep for part in gathered for ep in part[split]] for split in episodes}
        metrics = {}
        for split, finished in episodes.items():
            metrics.update(split_metrics(self.cfg, split, finished))
        if trainer.is_global_zero and trainer.logger is not None:
            trainer.logger.log_metrics(metrics, step=pl_module.rollout.env_steps)
        return True

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        """A periodic evaluation cut short by a signal returns quietly: the update's checkpoint is
        still written (ModelCheckpoint runs after this), then Lightning stops the loop."""
        every = self.cfg.eval.every_n_updates
        if every and (trainer.current_epoch + 1) % every == 0 and \
                trainer.current_epoch + 1 < trainer.max_epochs and not trainer.should_stop and \
                not received_signal(trainer):
            self._evaluate(trainer, pl_module)

    def on_train_end(self, trainer, pl_module) -> None:
        """The final evaluation; a signal during it (or before it) ends the run KILLED, not FINISHED."""
        if self.cfg.eval.every_n_updates and (received_signal(trainer) or
                                              not self._evaluate(trainer, pl_module, final=True)):
            raise SIGTERMException
